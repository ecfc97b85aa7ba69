"""What authenticated links cost (dfc_ros/nodes/auth.py): bytes per message, microseconds per
message, milliseconds per step at the observer and the robot.

1. **Bytes**: each message type serialized (CDR, 4-byte encapsulation header included, and
   padded to 4 as DDS sends it) without a tag field (the schema before authentication), with
   the shipped ``uint8[8] tag`` (a fixed array), and with the alternative a bounded sequence
   ``uint8[<=16] tag`` would be (empty when off, 8 bytes when on). The variants are encoded by
   mcap_ros2's dynamic encoder from the ``.msg`` text with the tag line changed; the shipped
   one is checked against rclpy's ``serialize_message``. Payload bits (the paper's cost:
   8 x v per Features message) are the same in every variant: the tag is link overhead.
2. **Sign / check**: median microseconds per message of ``LinkAuth.sign`` and ``check``.
3. **Per step** (shipped models, one thread, batch 1): the work of the observer's and the
   robot's message callbacks without DDS -- check the incoming bytes, decode, the per-step
   core, encode, sign -- with authentication on and off, in alternating blocks of steps so
   machine-speed drift hits both alike, and the time spent in ``check`` + ``sign`` inside it.
4. ``--system N``: ``dfc run``-style runs (``run_system``, lockstep, N episodes, no bag),
   alternately with and without authentication: steps/s, the nodes' own callback times.

    .venv/bin/python bench/auth.py [--steps 3000] [--system 5 --repeat 2] [--json results/auth.json]
"""

from __future__ import annotations

import argparse
import json
import platform
import re
import statistics
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

TAG_LINE = re.compile(r"^uint8\[8\] tag\b.*$", re.M)
VARIANTS = {"no tag field": None, "uint8[8] tag (shipped)": "uint8[8] tag",
            "uint8[<=16] tag": "uint8[<=16] tag"}


def _schema(msgtype: str, tag_decl: str | None) -> str:
    from dfc_ros.bag.schema import schema_text

    text = schema_text(msgtype)
    own, sep, deps = text.partition("\n" + "=" * 80 + "\n")
    assert TAG_LINE.search(own), f"{msgtype}: no tag field in the schema"
    own = TAG_LINE.sub(tag_decl or "", own)
    return own + sep + deps


def _samples() -> dict[str, tuple[str, dict[str, Any]]]:
    from dfc_ros.topics import TYPE_ACTION, TYPE_FEATURES, TYPE_SIM_STATE

    header = {"stamp": {"sec": 1_766_000_000, "nanosec": 123_456_789}, "frame_id": ""}
    out: dict[str, tuple[str, dict[str, Any]]] = {}
    for v in (0, 3, 6):
        out[f"Features v={v}"] = (TYPE_FEATURES, {"header": header, "episode": 7, "step": 120, "codebook_bits": v,
                                                  "payload": bytes(range(v))})
    out["Action"] = (TYPE_ACTION, {"header": header, "episode": 7, "step": 120, "action": 1, "prob_right": 0.75,
                                   "value": 12.5, "codebook_bits": 3})
    out["SimState"] = (TYPE_SIM_STATE, {"header": header, "episode": 7, "step": 121, "x": 0.1, "x_dot": -0.2,
                                        "theta": 0.01, "theta_dot": 0.3, "action": 1, "action_codebook_bits": 3,
                                        "reward": 0.9,
                                        "terminated": False, "truncated": False, "deadline_missed": False,
                                        "interrupted": False})
    return out


def message_bytes() -> list[dict[str, Any]]:
    """CDR bytes per message of every sample in every variant (see the module doc)."""
    from dfc_msgs.msg import Action, Features, SimState
    from mcap_ros2._dynamic import serialize_dynamic
    from rclpy.serialization import serialize_message

    from dfc_ros.nodes.process import wire_size
    from dfc_ros.topics import TYPE_ACTION, TYPE_FEATURES, TYPE_SIM_STATE

    classes = {TYPE_FEATURES: Features, TYPE_ACTION: Action, TYPE_SIM_STATE: SimState}
    rows = []
    for name, (msgtype, fields) in _samples().items():
        row: dict[str, Any] = {"message": name, "payload_bits": 8 * fields.get("codebook_bits", 0)
                               if msgtype == TYPE_FEATURES else 0}
        for label, decl in VARIANTS.items():
            enc = serialize_dynamic(msgtype, _schema(msgtype, decl))[msgtype]
            if decl is None:
                sizes = {"": len(enc(fields))}
            elif "<=" in decl:
                sizes = {" off": len(enc({**fields, "tag": b""})), " on": len(enc({**fields, "tag": bytes(8)}))}
            else:
                sizes = {"": len(enc({**fields, "tag": bytes(8)}))}
            for suffix, n in sizes.items():
                row[f"{label}{suffix}"] = {"cdr": n, "dds": wire_size(bytes(n))}
        # The shipped variant as the nodes serialize it.
        m = classes[msgtype]()
        for k, v in fields.items():
            if k != "header":
                setattr(m, k, v)
        stamp = fields["header"]["stamp"]
        m.header.stamp.sec, m.header.stamp.nanosec = stamp["sec"], stamp["nanosec"]
        n_rclpy = len(serialize_message(m))
        assert n_rclpy == row["uint8[8] tag (shipped)"]["cdr"], (name, n_rclpy, row)
        rows.append(row)
    return rows


def _relative(path: str) -> str:
    """A model path relative to the checkout (results stay the same on another machine)."""
    try:
        return str(Path(path).resolve().relative_to(ROOT))
    except ValueError:
        return path


def _median_us(fn: Any, n: int) -> float:
    times = []
    for _ in range(7):
        t0 = time.perf_counter()
        for _ in range(n):
            fn()
        times.append((time.perf_counter() - t0) / n)
    return 1e6 * statistics.median(times)


def sign_check_us(n: int = 20_000) -> dict[str, dict[str, float]]:
    """Median microseconds per ``sign`` / ``check`` (and rclpy's serialize for scale)."""
    from dfc_msgs.msg import Action, Features, SimState
    from rclpy.serialization import deserialize_message, serialize_message

    from dfc_ros.nodes.auth import Kind, LinkAuth, RunKey

    auth = LinkAuth(RunKey.new())
    out = {}
    for kind, m in ((Kind.FEATURES, Features(episode=7, step=120, codebook_bits=3, payload=b"abc")),
                    (Kind.ACTION, Action(episode=7, step=120, action=1)),
                    (Kind.SIM_STATE, SimState(episode=7, step=120, x=0.1))):
        data = serialize_message(m)
        signed = auth.sign(kind, data)
        assert auth.check(kind, signed) is None
        out[kind.name] = {"sign_us": _median_us(lambda k=kind, d=data: auth.sign(k, d), n),
                          "check_us": _median_us(lambda k=kind, d=signed: auth.check(k, d), n),
                          "serialize_us": _median_us(lambda m=m: serialize_message(m), n),
                          "deserialize_us": _median_us(lambda m=m, d=signed: deserialize_message(d, type(m)), n)}
    return out


def per_step(steps: int, block: int = 50) -> dict[str, Any]:
    """The observer's and robot's callback work without DDS (see the module doc): one observer
    and one robot core, stepping one episode after another; blocks of ``block`` steps alternate
    between authentication on and off (the tag changes no content, so the cores' memories are
    the same either way). Per step: the whole callback, and inside it the time in ``check`` and
    ``sign`` alone."""
    import torch
    from dfc_msgs.msg import Action, Features, SimState
    from gymnasium.envs.classic_control.cartpole import CartPoleEnv
    from rclpy.serialization import deserialize_message, serialize_message

    from dfc_ros.nodes.auth import Kind, LinkAuth, RunKey
    from dfc_ros.nodes.cores import (
        ObserverCore,
        RobotCore,
        features_cdr_problem,
        load_observer_models,
        load_robot_models,
    )

    torch.set_num_threads(1)
    vq, policy, info = load_observer_models("C", 0.1, "robust", None, None, -1)
    vq_r, robot, rinfo = load_robot_models(None, None, "robust")
    auths = {"on": LinkAuth(RunKey.new()), "off": LinkAuth(None)}
    obs, rob = ObserverCore(vq, policy), RobotCore(vq_r, robot)
    obs.warm_up()
    rob.warm_up()
    env = CartPoleEnv()
    times = {k: {n: [] for n in ("observer", "robot", "observer_auth", "robot_auth")} for k in auths}
    sm, fm, am = SimState(), Features(), Action()
    clock = time.perf_counter

    def observer_step(k: str, data: bytes) -> bytes:
        auth = auths[k]
        t0 = clock()
        why = auth.check(Kind.SIM_STATE, data)
        t1 = clock()
        assert why is None
        s = deserialize_message(data, SimState)
        assert obs.admit_state(s.episode, s.step, 0, 0.0) is None
        bits, payload = obs.step(int(s.episode), int(s.step), s.x, s.theta, int(s.action))
        fm.episode, fm.step, fm.codebook_bits, fm.payload = s.episode, s.step, bits, payload
        raw = serialize_message(fm)
        t2 = clock()
        out = auth.sign(Kind.FEATURES, raw)
        t3 = clock()
        times[k]["observer"].append(t3 - t0)
        times[k]["observer_auth"].append((t1 - t0) + (t3 - t2))
        return out

    def robot_step(k: str, data: bytes) -> int:
        auth = auths[k]
        t0 = clock()
        why = auth.check(Kind.FEATURES, data)
        t1 = clock()
        assert why is None and features_cdr_problem(data) is None
        m = deserialize_message(data, Features)
        payload = bytes(m.payload)
        assert rob.reason(m.episode, m.step, m.codebook_bits, len(payload)) is None
        r = rob.receive(m.episode, m.step, m.codebook_bits, payload)
        am.episode, am.step, am.action = r.episode, r.step, r.action
        am.prob_right, am.value, am.codebook_bits = r.prob_right, r.value, r.codebook_bits
        raw = serialize_message(am)
        t2 = clock()
        auth.sign(Kind.ACTION, raw)
        t3 = clock()
        times[k]["robot"].append(t3 - t0)
        times[k]["robot_auth"].append((t1 - t0) + (t3 - t2))
        return r.action

    episode, done = 0, 0
    while done < steps:
        env.reset(seed=episode)
        t, a_prev = 0, -1
        while t < 500 and done < steps:
            k = ("on", "off")[(done // block) % 2]
            sm.episode, sm.step = episode, t
            sm.x, sm.x_dot, sm.theta, sm.theta_dot = (float(v) for v in env.state)
            sm.action = a_prev
            state = auths[k].sign(Kind.SIM_STATE, serialize_message(sm))
            a = robot_step(k, observer_step(k, state))
            obs.robot_acted(episode, t, a)
            _, _, term, _, _ = env.step(a)
            a_prev, t, done = a, t + 1, done + 1
            if term:
                break
        episode += 1
    out: dict[str, Any] = {"models": {k: _relative(v) for k, v in {**info, **rinfo}.items()}, "steps": steps,
                           "block": block, "episodes": episode}
    for node in ("observer", "robot"):
        on, off = (np.array(times[k][node]) * 1e3 for k in ("on", "off"))
        part = np.array(times["on"][f"{node}_auth"]) * 1e6
        out[node] = {"on_ms_p50": float(np.median(on)), "off_ms_p50": float(np.median(off)),
                     "on_ms_mean": float(on.mean()), "off_ms_mean": float(off.mean()),
                     "auth_us_p50": float(np.median(part)), "auth_us_mean": float(part.mean()),
                     "auth_share_of_p50": float(np.median(part) / 1e3 / np.median(on))}
    return out


def system(episodes: int, repeat: int) -> list[dict[str, Any]]:
    """Alternating ``run_system`` runs with authentication on and off."""
    import tempfile

    from dfc_ros.nodes.launch import run_system

    rows = []
    for i in range(repeat):
        for auth in (True, False):
            with tempfile.TemporaryDirectory(prefix="dfc_bench_auth_") as tmp:
                s = run_system(episodes=episodes, record=False, seed=100, workdir=tmp, auth=auth,
                               print_summary=False, timeout_s=900)
                nodes = {n: json.loads((Path(tmp) / f"{n}.json").read_text()) for n in ("observer", "robot", "sim")}
            rows.append({"run": i, "auth": s["auth"]["scheme"], "steps": s["steps"],
                         "episode_lengths": s["episode_lengths"], "steps_per_second": s["steps_per_second"],
                         "observer_callback_ms_p50": nodes["observer"]["callback_ms"]["p50"],
                         "robot_callback_ms_p50": nodes["robot"]["callback_ms"]["p50"],
                         "observer_compute_ms_p50": nodes["observer"]["compute_ms"]["p50"],
                         "robot_compute_ms_p50": nodes["robot"]["compute_ms"]["p50"],
                         "bytes_per_message": {t: v["bytes"] / v["messages"] for t, v in s["topics"].items()},
                         "payload_bits": {t: v["payload_bits"] for t, v in s["topics"].items() if "payload_bits" in v},
                         "rejected": s["rejected_by_node"]})
            print(f"  system run {i} auth={auth}: {s['steps']} steps, {s['steps_per_second']:.0f} steps/s", flush=True)
    return rows


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--steps", type=int, default=3000, help="per-step part: steps (each timed on and off)")
    ap.add_argument("--system", type=int, default=0, metavar="N", help="also dfc-run-style runs of N episodes")
    ap.add_argument("--repeat", type=int, default=2, help="--system: pairs of runs (on, off)")
    ap.add_argument("--json", type=Path, default=None)
    a = ap.parse_args()
    result: dict[str, Any] = {"machine": platform.platform(), "python": platform.python_version()}
    result["bytes"] = message_bytes()
    columns = [k for k in result["bytes"][0] if k not in ("message", "payload_bits")]
    print("| message | payload bits | " + " | ".join(columns)
          + " |")
    for r in result["bytes"]:
        cells = [f"{v['cdr']} ({v['dds']})" for k, v in r.items() if k not in ("message", "payload_bits")]
        print(f"| {r['message']} | {r['payload_bits']} | " + " | ".join(cells) + " |")
    result["sign_check_us"] = sign_check_us()
    for kind, v in result["sign_check_us"].items():
        print(f"{kind}: sign {v['sign_us']:.2f} us, check {v['check_us']:.2f} us "
              f"(rclpy serialize {v['serialize_us']:.2f} us, deserialize {v['deserialize_us']:.2f} us)")
    if a.steps > 0:
        result["per_step"] = ps = per_step(a.steps)
        for node in ("observer", "robot"):
            v = ps[node]
            print(f"{node} callback work p50: auth on {v['on_ms_p50']:.3f} ms, off {v['off_ms_p50']:.3f} ms; "
                  f"in check + sign {v['auth_us_p50']:.1f} us ({100 * v['auth_share_of_p50']:.2f} % of the step)")
    if a.system > 0:
        result["system"] = system(a.system, a.repeat)
    if a.json:
        a.json.parent.mkdir(parents=True, exist_ok=True)
        a.json.write_text(json.dumps(result, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
