"""Observer and robot per-step compute at batch 1, the nodes' fast paths against the plain
modules, interleaved step by step in one run (so machine-speed drift hits both alike).

Observer rows: ``reference`` = ``VQVAE.encode`` + the policy's ``nn.LSTM`` step (what the
training code runs); ``node`` = ``ObserverCore.step`` as the observer node runs it
(``StepEncoder`` + ``GridLayers`` + ``FusedStep``), and its parts. Robot rows: ``reference``
= ``RobotRuntime`` with ``nn.LSTM``; ``node`` = ``RobotCore.receive`` (``FusedStep``).
Blocks of ``--block`` steps alternate between the paths (each with its weights warm in cache,
as in a node); the reference path replays the node path's observations and feedback, and must
choose the same codebooks and actions, which the script checks.

``--against REV``: also the observer node path of git revision REV (REV's whole ``dfc_ros``, in a
child process fed the same states and feedback in the same alternating blocks), which must
choose and pack the same: a before/after of a speed change that machine-speed drift cannot fake.
``--replica`` (or ``--observer-path``): time another shipped observer, e.g. the Level C one with
a robot replica that ``dfc run --replica`` runs. ``--gap-ms 18``: the process sleeps before every
timed step, as the real-time node idles ~18 ms between 50 Hz steps; on this VM a step after such
a gap takes about twice as long as back to back (the CPU wakes from idle).

    .venv/bin/python bench/observer_step.py [--steps 2000] [--replica] [--against REV] \
        [--json results/observer_step.json]
"""

from __future__ import annotations

import argparse
import json
import os
import pickle
import platform
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

AGAINST_SERVER = r"""
import pickle, sys, time
import torch
torch.set_num_threads(1)
try:
    from dfc_ros.nodes.cores import ObserverCore, load_observer_models as load
except ImportError:  # before the per-step cores had a module of their own
    from dfc_ros.nodes.observer_node import ObserverCore, load_models as load
level, beta, vqvae, observer, gap_s = pickle.load(sys.stdin.buffer)
vq, policy, _ = load(level, beta, "robust", vqvae, observer, -1)
core = ObserverCore(vq, policy)
sys.stdout.buffer.write(b"ready\n"); sys.stdout.buffer.flush()
with torch.inference_mode():
    while True:
        try:
            block = pickle.load(sys.stdin.buffer)
        except EOFError:
            break
        out = []
        for ep, t, x, theta, applied, robot_action in block:
            if gap_s:
                time.sleep(gap_s)  # --gap-ms: idle before the step, as between 50 Hz steps
            a = time.perf_counter()
            bits, payload = core.step(ep, t, x, theta, applied)
            out.append((time.perf_counter() - a, bits, payload))
            core.robot_acted(ep, t, robot_action)
        pickle.dump(out, sys.stdout.buffer); sys.stdout.buffer.flush()
"""


class AgainstRevision:
    """The observer node path of git revision REV, in a child process running REV's own
    ``dfc_ros`` (``git archive`` into a temp dir): it takes blocks of states and feedback over a
    pipe and returns each step's time and output, so the two paths still alternate block by
    block (only one computes at a time) and each times its own steps."""

    def __init__(self, rev: str, level: str, beta: float, vqvae: Path, observer: Path, gap_s: float = 0.0):
        root = Path(__file__).resolve().parents[1]
        self.dir = Path(tempfile.mkdtemp(prefix=f"dfc_at_{rev.replace('/', '_')}_"))
        try:
            archive = subprocess.run(["git", "archive", rev, "dfc_ros"], cwd=root, check=True,
                                     capture_output=True).stdout
        except subprocess.CalledProcessError as e:
            raise SystemExit(f"--against {rev}: {e.stderr.decode().strip()}") from None
        subprocess.run(["tar", "-x", "-C", str(self.dir)], input=archive, check=True)
        env = {**os.environ, "PYTHONPATH": str(self.dir)}
        self.proc = subprocess.Popen([sys.executable, "-c", AGAINST_SERVER], stdin=subprocess.PIPE,
                                     stdout=subprocess.PIPE, env=env, cwd=self.dir)
        pickle.dump((level, beta, str(vqvae), str(observer), gap_s), self.proc.stdin)
        self.proc.stdin.flush()
        if self.proc.stdout.readline() != b"ready\n":
            raise SystemExit(f"--against {rev}: its observer did not start")

    def run(self, block: list[tuple[int, int, float, float, int, int]]) -> list[tuple[float, int, bytes]]:
        pickle.dump(block, self.proc.stdin)
        self.proc.stdin.flush()
        return pickle.load(self.proc.stdout)

    def close(self) -> None:
        self.proc.stdin.close()
        self.proc.wait(10)
        shutil.rmtree(self.dir, ignore_errors=True)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--steps", type=int, default=2000, help="states to time each path on")
    ap.add_argument("--level", default="C")
    ap.add_argument("--beta", type=float, default=0.1)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--block", type=int, default=100, help="steps per path before switching to the other")
    ap.add_argument("--against", default=None, help="also time the observer node path of this git revision")
    ap.add_argument("--replica", action="store_true", help="the shipped observer of level/beta with a robot replica")
    ap.add_argument("--observer-path", type=Path, default=None, help="observer checkpoint (default: the shipped one)")
    ap.add_argument("--gap-ms", type=float, default=0.0,
                    help="sleep this long before every timed step (18: the idle time between 50 Hz steps in real time)")
    ap.add_argument("--json", type=Path, default=None, help="also write the numbers here")
    args = ap.parse_args()
    if args.steps < 10 or args.block < 1:
        ap.error("--steps must be >= 10 and --block >= 1")
    torch.set_num_threads(1)

    from dfc_ros import models_registry
    from dfc_ros.agents.observer import Observer, ObserverRuntime
    from dfc_ros.agents.robot import Robot, RobotRuntime
    from dfc_ros.codec import wire
    from dfc_ros.envs.remote_pomdp import FeatureLink
    from dfc_ros.nodes.cores import ObserverCore, RobotCore, load_observer_models
    from dfc_ros.sim import cartpole

    ob_path = args.observer_path or models_registry.observer_path(args.level, args.beta, "robust", replica=args.replica)
    vq, policy, info = load_observer_models(args.level, args.beta, "robust", None, ob_path, -1)
    node = ObserverCore(vq, policy)
    robot = Robot.load(models_registry.robot_path("robust"))
    ref_policy = ObserverRuntime.greedy_with(Observer.load(Path(info["observer"])), robot, FeatureLink(vq), 1)
    robot_node = RobotCore(vq, robot)
    ref_robot = RobotRuntime(robot, 1)
    rng = np.random.default_rng(args.seed)
    against = None
    if args.against:
        against = AgainstRevision(args.against, args.level, args.beta, Path(info["vqvae"]), Path(info["observer"]),
                                  args.gap_ms / 1e3)
    gap_s = args.gap_ms / 1e3
    timings: dict[str, list[float]] = {k: [] for k in ("observer reference", "observer node", "robot reference",
                                                         "robot node")}
    mismatches = {"codebook": 0, "action": 0}
    if against is not None:
        timings[f"observer node @{args.against}"] = []
        mismatches[f"@{args.against}"] = 0
    state = cartpole.reset_states(rng, 1)[0]
    episode, t, action = 0, 0, -1
    with torch.inference_mode():
        for _block in range(-(-args.steps // args.block)):
            # The node path for a block of steps, then the reference path on the same
            # observations: each runs with its own weights warm in cache, as in a node.
            record = []
            for _ in range(args.block):
                if gap_s:
                    time.sleep(gap_s)
                a = time.perf_counter()
                bits, payload = node.step(episode, t, float(state[0]), float(state[2]), action)
                b = time.perf_counter()
                step = robot_node.receive(episode, t, bits, payload)
                c = time.perf_counter()
                timings["observer node"].append(b - a)
                timings["robot node"].append(c - b)
                record.append((t, node.obs.clone(), bits, payload, step.action, episode, state, action))
                action = step.action
                node.robot_acted(episode, t, action)
                state = cartpole.step_batch(state[None], np.array([action]))[0]
                t += 1
                if bool(cartpole.terminated(state[None])[0]) or t >= cartpole.MAX_STEPS:
                    episode, t, action = episode + 1, 0, -1
                    state = cartpole.reset_states(rng, 1)[0]
            if against is not None:  # the same states and feedback through REV's node path
                block = [(ep, step_t, float(st[0]), float(st[2]), applied, node_action)
                         for step_t, _, _, _, node_action, ep, st, applied in record]
                for (dt, old_bits, old_payload), (_, _, bits, payload, *_) in zip(against.run(block), record):
                    timings[f"observer node @{args.against}"].append(dt)
                    mismatches[f"@{args.against}"] += (old_bits, old_payload) != (bits, payload)
            for i, (step_t, obs, bits, _payload, _node_action, *_) in enumerate(record):
                if gap_s:
                    time.sleep(gap_s)
                d = time.perf_counter()
                if step_t == 0:
                    ref_policy.reset()
                else:
                    ref_policy.robot_acted(np.array([record[i - 1][4]]))
                ref_bits = int(ref_policy.choose(vq.encode(obs))[0])
                e = time.perf_counter()
                timings["observer reference"].append(e - d)
                mismatches["codebook"] += ref_bits != bits
            for step_t, _obs, bits, payload, node_action, *_ in record:
                zq = (robot_node.tables[bits][torch.from_numpy(wire.unpack(payload, bits))].reshape(1, -1) if bits
                      else robot_node.zero)
                f = time.perf_counter()
                if step_t == 0:
                    ref_robot.reset()
                ref_action = int(ref_robot.act(zq, torch.tensor([bits]))[0][0])
                g = time.perf_counter()
                timings["robot reference"].append(g - f)
                mismatches["action"] += ref_action != node_action
    warm = args.steps // 10
    rows = {k: {"p50_ms": 1e3 * float(np.median(v[warm:])), "p90_ms": 1e3 * float(np.percentile(v[warm:], 90))}
            for k, v in timings.items()}
    for who in ("observer", "robot"):
        rows[f"{who} speed-up"] = rows[f"{who} reference"]["p50_ms"] / rows[f"{who} node"]["p50_ms"]
    if against is not None:
        rows[f"observer node vs @{args.against}"] = (rows[f"observer node @{args.against}"]["p50_ms"]
                                                     / rows["observer node"]["p50_ms"])
    out = {"steps": args.steps, "episodes": episode + 1, "mismatches": mismatches, "rows": rows,
           "models": {k: v for k, v in info.items()}, "machine": platform.processor() or platform.machine(),
           "torch_threads": 1, "command": "bench/observer_step.py " + " ".join(
               f"--{k.replace('_', '-')}" + ("" if v is True else f" {v}") for k, v in vars(args).items()
               if k != "json" and v is not None and v is not False)}
    for k, v in rows.items():
        shown = f"p50 {v['p50_ms']:.3f} ms  p90 {v['p90_ms']:.3f} ms" if isinstance(v, dict) else f"{v:.2f}x"
        print(f"{k:22s} {shown}")
    print(f"mismatches over {args.steps} steps: {mismatches}")
    if against is not None:
        against.close()
    if args.json:
        args.json.write_text(json.dumps(out, indent=2) + "\n")
    # Against REV the node path must choose exactly the same (a speed change must not change
    # choices); against the training path (nn.LSTM, dense encoder) float rounding can flip a
    # near-tie (the replica observer's what-if inputs have many): allowed up to 1 % of the
    # steps, reported either way.
    if any(v for k, v in mismatches.items() if k.startswith("@")) or mismatches["action"] or \
            mismatches["codebook"] > args.steps // 100:
        raise SystemExit("the node path chose differently")


if __name__ == "__main__":
    main()
