"""The system on two "hosts": network namespaces of our own joined by one veth link.

Host ``obs`` runs the observer; host ``ctl`` runs the sim, the robot, the channel relay (the
link's extra delay and jitter) and the recorder. Packets on the link are dropped at random in
both directions by an nftables ``numgen random`` rule in each namespace (this kernel has no
``tc netem``), and the observer side's veth is captured (``net.capture``) to measure the real
wire bytes per topic. Needs root, iproute2 and nftables (``apt-get install nftables``).

Every message carries the run's tag (``nodes/auth.py``): one key file, made for the run in its
workdir (mode 0600), is shared by the nodes on both hosts, as ``dfc run --key-file`` shares
one; ``--no-auth`` runs without (for comparison: the tag's bytes on the wire).

Network safety: each namespace has only its loopback and its end of the veth, so DDS discovery
(``ROS_AUTOMATIC_DISCOVERY_RANGE=SUBNET`` inside the namespaces) reaches the other namespace
and nothing else; FastDDS is limited to UDPv4 so that the two "hosts" cannot use shared memory
behind the link's back.

    sudo .venv/bin/python -m dfc_ros.net.two_hosts --episodes 3 --drop-percent 5 --json wire.json
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import signal
import subprocess
import sys
import tempfile
import time
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from dfc_ros.nodes.qos import TOPIC_ACTION, TOPIC_FEATURES, TOPIC_FEATURES_RX, TOPIC_SIM_STATE  # no rclpy import

LOSSY_LINK_PROFILE = Path(__file__).with_name("fastdds_lossy_link.xml")
NAMESPACE_ENV = {"ROS_AUTOMATIC_DISCOVERY_RANGE": "SUBNET", "FASTDDS_BUILTIN_TRANSPORTS": "UDPv4"}


class HostsUnavailable(RuntimeError):
    """This machine cannot make the namespaces (not root, no iproute2 / nftables)."""


def _run(*cmd: str) -> str:
    r = subprocess.run(cmd, capture_output=True, text=True)
    if r.returncode != 0:
        raise RuntimeError(f"{' '.join(cmd)}: {r.stderr.strip() or r.stdout.strip()}")
    return r.stdout


def missing_tools() -> str | None:
    """Why the two-host set-up cannot run here, or None."""
    if os.geteuid() != 0:
        return "needs root (network namespaces)"
    for tool in ("ip", "nft"):
        if shutil.which(tool) is None:
            return f"needs {tool!r} (Debian: apt-get install iproute2 nftables)"
    return None


@dataclass
class Hosts:
    obs: str  # namespace names
    ctl: str
    obs_if: str  # veth ends
    ctl_if: str
    obs_ip: str
    ctl_ip: str

    def exec_prefix(self, ns: str) -> list[str]:
        return ["ip", "netns", "exec", ns]

    def drop(self, percent: float) -> None:
        """Drop ``percent`` % of the UDP packets each namespace sends on the link."""
        for ns, iface in ((self.obs, self.obs_if), (self.ctl, self.ctl_if)):
            _run("ip", "netns", "exec", ns, "nft", "add", "table", "inet", "dfc")
            _run("ip", "netns", "exec", ns, "nft", "add chain inet dfc out { type filter hook output priority 0 ; }")
            _run("ip", "netns", "exec", ns, "nft",
                 f'add rule inet dfc out oifname "{iface}" meta l4proto udp numgen random mod 1000 '
                 f'< {int(10 * percent)} counter drop')

    def dropped(self) -> dict[str, int]:
        """Packets the drop rules have dropped, per namespace."""
        out = {}
        for ns in (self.obs, self.ctl):
            try:
                rules = json.loads(_run("ip", "netns", "exec", ns, "nft", "-j", "list", "table", "inet", "dfc"))
            except RuntimeError:
                out[ns] = 0
                continue
            out[ns] = sum(e["rule"]["expr"][-2]["counter"]["packets"] for e in rules["nftables"]
                          if "rule" in e and any("counter" in x for x in e["rule"]["expr"]))
        return out


@contextmanager
def two_hosts(tag: str | None = None) -> Iterator[Hosts]:
    """Create the two namespaces and their link; always removed on exit."""
    why = missing_tools()
    if why:
        raise HostsUnavailable(why)
    tag = tag or str(os.getpid() % 100_000)
    k = os.getpid() % 250 + 1
    h = Hosts(obs=f"dfc{tag}obs", ctl=f"dfc{tag}ctl", obs_if=f"dfo{tag}"[:15], ctl_if=f"dfc{tag}"[:15],
              obs_ip=f"10.251.{k}.1", ctl_ip=f"10.251.{k}.2")
    try:
        try:
            for ns in (h.obs, h.ctl):
                _run("ip", "netns", "add", ns)
        except RuntimeError as e:
            raise HostsUnavailable(f"cannot create network namespaces: {e}") from None
        _run("ip", "link", "add", h.obs_if, "type", "veth", "peer", "name", h.ctl_if)
        for ns, iface, ip in ((h.obs, h.obs_if, h.obs_ip), (h.ctl, h.ctl_if, h.ctl_ip)):
            _run("ip", "link", "set", iface, "netns", ns)
            _run("ip", "-n", ns, "addr", "add", f"{ip}/24", "dev", iface)
            _run("ip", "-n", ns, "link", "set", "lo", "up")
            _run("ip", "-n", ns, "link", "set", iface, "up")
        yield h
    finally:
        for ns in (h.obs, h.ctl):
            subprocess.run(["ip", "netns", "del", ns], capture_output=True)


def _spawn(cmd: list[str], log: Path, env: dict[str, str]) -> subprocess.Popen[bytes]:
    with open(log, "wb") as f:
        return subprocess.Popen(cmd, env=env, stdout=f, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL,
                                start_new_session=True)


def run(hosts: Hosts, workdir: Path, episodes: int = 2, seed: int = 0, static_bits: int = 3,
        drop_percent: float = 5.0, delay_ms: float = 3.0, jitter_ms: float = 2.0, domain_id: int = 42,
        models: dict[str, Path] | None = None, timeout_s: float = 240.0, ack_timeout_s: float = 30.0,
        dds_profile: Path | None = None, auth: bool = True, action_timeout_s: float = 120.0) -> dict[str, Any]:
    """Run ``episodes`` lockstep episodes across the link; returns every node's stats, the
    recorder's counts, the capture's per-topic wire bytes and the drop counters.

    ``ack_timeout_s``: how long each publishing node, once stopped, waits for its subscribers to
    acknowledge its last messages (``all_acked`` in its stats). Nobody waits for the sim's last
    state of an episode or for the far recorder's copy of a message, and on a lossy link a lost
    sample is only repaired after one of the writer's heartbeats (~3 s apart by default), each
    round lossy again; so the nodes stop in the order data flows (sim, observer, relay and robot,
    recorder), each draining its writer before the next is stopped.

    ``action_timeout_s``: the sim's lockstep action timeout (an unanswered step ends its episode
    as interrupted). Each step crosses the link twice (state out, features back), and with the
    default profile a lost sample waits for a heartbeat, each repair round lossy again: several
    rounds (over the sim's 10 s default) happen in a run now and then, so the default here is
    long enough that only a dead node, not a slow repair, interrupts an episode.

    ``dds_profile``: a Fast DDS XML profile for every process on both hosts (e.g.
    :data:`LOSSY_LINK_PROFILE`, short heartbeats so losses are repaired in milliseconds).

    ``auth``: one run key for the nodes of both hosts (``<workdir>/run.key``, mode 0600)."""
    from dfc_ros import models_registry
    from dfc_ros.nodes.auth import SCHEME, write_key_file
    from dfc_ros.nodes.common import child_env
    from dfc_ros.nodes.launch import node_command

    models = models or {}
    vq = models.get("vqvae") or models_registry.vqvae_path()
    robot = models.get("robot") or models_registry.robot_path("robust")
    workdir.mkdir(parents=True, exist_ok=True)
    env = {**child_env(domain_id), **NAMESPACE_ENV}
    if dds_profile is not None:
        env["FASTRTPS_DEFAULT_PROFILES_FILE"] = str(Path(dds_profile).resolve())
    stats = {n: workdir / f"{n}.json" for n in ("recorder", "robot", "channel", "observer", "sim")}
    for stats_path in stats.values():
        stats_path.unlink(missing_ok=True)
    key_file = None
    if auth:
        key_file = workdir.absolute() / "run.key"
        key_file.unlink(missing_ok=True)
        write_key_file(key_file)
    common = {"domain_id": domain_id, "match_timeout_s": 90.0, "mode": "lockstep", "ack_timeout_s": ack_timeout_s,
              "key_file": key_file}
    args = {
        "recorder": (hosts.ctl, {"domain_id": domain_id, "bag_path": workdir / "run.mcap",
                                 "received_features_topic": TOPIC_FEATURES_RX}),
        "robot": (hosts.ctl, {**common, "robot_path": robot, "vqvae_path": vq,
                              "action_subscribers": "dfc_sim,dfc_recorder",  # lockstep: action_readers
                              "features_topic": TOPIC_FEATURES_RX}),
        "channel": (hosts.ctl, {**common, "delay_ms": delay_ms, "jitter_ms": jitter_ms, "seed": seed,
                                "output_subscribers": "dfc_robot,dfc_recorder"}),
        "observer": (hosts.obs, {**common, "vqvae_path": vq, "static_bits": static_bits, "seed": seed,
                                 "features_subscribers": "dfc_channel,dfc_recorder"}),
        "sim": (hosts.ctl, {**common, "episodes": episodes, "seed": seed, "action_timeout_s": action_timeout_s,
                            "state_subscribers": "dfc_observer,dfc_recorder"}),
    }
    if drop_percent > 0:
        hosts.drop(drop_percent)
    ready = workdir / "capture.ready"
    ready.unlink(missing_ok=True)
    capture = _spawn([*hosts.exec_prefix(hosts.obs), sys.executable, "-m", "dfc_ros.net.capture", "--iface",
                      hosts.obs_if, "--json", str(workdir / "wire.json"), "--ready", str(ready)],
                     workdir / "capture.log", env)
    procs: dict[str, subprocess.Popen[bytes]] = {}
    t0 = time.monotonic()
    try:
        while not ready.exists():
            if capture.poll() is not None or time.monotonic() - t0 > 20:
                raise RuntimeError(f"capture did not start: {(workdir / 'capture.log').read_text()[-500:]}")
            time.sleep(0.05)
        for name, (ns, a) in args.items():
            a = {**a, "stats_json": stats[name]}
            procs[name] = _spawn([*hosts.exec_prefix(ns), *node_command(name, a)], workdir / f"{name}.log", env)
        while not stats["sim"].exists():
            for name, p in procs.items():
                if p.poll() is not None and name != "sim":
                    raise RuntimeError(f"{name} exited early: {(workdir / f'{name}.log').read_text()[-1500:]}")
            if procs["sim"].poll() not in (None, 0) or time.monotonic() - t0 > timeout_s:
                raise RuntimeError(f"sim did not finish: {(workdir / 'sim.log').read_text()[-1500:]}")
            time.sleep(0.1)
        wall = time.monotonic() - t0
        procs["sim"].wait(ack_timeout_s + 15)  # done, draining its last states
    finally:
        for group in (["sim"], ["observer"], ["channel", "robot"], ["recorder"]):
            for name in group:
                if name in procs and procs[name].poll() is None:
                    procs[name].send_signal(signal.SIGTERM)
            for name in group:
                if name in procs:
                    try:
                        procs[name].wait(ack_timeout_s + 15)
                    except subprocess.TimeoutExpired:
                        procs[name].kill()
        capture.send_signal(signal.SIGTERM)
        capture.wait(10)
    dropped = hosts.dropped()
    out: dict[str, Any] = {"episodes": episodes, "wall_s": wall, "drop_percent": drop_percent, "delay_ms": delay_ms,
                           "jitter_ms": jitter_ms, "dds_profile": str(dds_profile) if dds_profile else None,
                           "auth": SCHEME if auth else "off",
                           "dropped_packets": dropped,
                           "exit_codes": {n: p.returncode for n, p in procs.items()},
                           "nodes": {n: json.loads(p.read_text()) for n, p in stats.items() if p.exists()},
                           "wire": json.loads((workdir / "wire.json").read_text())}
    return out


def summary_table(result: dict[str, Any]) -> str:
    """Markdown: per topic, what the system counted vs what crossed the link."""
    obs = result["nodes"]["observer"]
    sim = result["nodes"]["sim"]
    counted = {**{t: v for t, v in obs.get("sent", {}).items()}, **{t: v for t, v in sim.get("sent", {}).items()},
               **result["nodes"]["robot"].get("sent", {})}
    lines = ["| topic on the link | direction (observer host) | messages counted by the system | CDR bytes counted | "
             "unique samples on the wire | extra copies (more readers, repairs) | payload bytes on the wire | "
             "frame bytes on the wire |",
             "|---|---|---|---|---|---|---|---|"]
    for topic, dirs in sorted(result["wire"]["by_topic"].items()):
        for direction, w in sorted(dirs.items()):
            ros = topic[2:] if topic.startswith("rt/") else None
            c = counted.get("/" + ros if ros and not ros.startswith("/") else ros or "", {})
            lines.append(f"| {topic} | {direction} | {c.get('messages', '-')} | {c.get('bytes', '-')} | "
                         f"{w['unique_samples']} | {w['data_submessages'] - w['unique_samples']} | "
                         f"{w['unique_payload_bytes']} | {w['frame_bytes']} |")
    return "\n".join(lines)


def sweep_row(result: dict[str, Any]) -> dict[str, Any]:
    """One line of the sweep: speed, the features' wire cost, repair traffic, counts intact."""
    nodes, by_topic = result["nodes"], result["wire"]["by_topic"]
    sim = nodes["sim"]
    steps = sim["steps"]
    sent = nodes["observer"]["sent"][TOPIC_FEATURES]
    received = nodes["robot"]["received"].get(TOPIC_FEATURES_RX, {}).get("messages")
    recorded = nodes["recorder"]["topics"].get(TOPIC_FEATURES, {}).get("messages")
    reliability = sum(d["frame_bytes"] for d in by_topic.get("reliability", {}).values())
    features_wire = by_topic.get(f"rt{TOPIC_FEATURES}", {}).get("out", {})  # the DDS topic name

    def per_sample(topic: str, direction: str) -> float | None:
        """Frame bytes per copy of a sample on the observer's link (IP/UDP/RTPS included)."""
        w = by_topic.get(f"rt{topic}", {}).get(direction, {})
        return w["frame_bytes"] / w["data_submessages"] if w.get("data_submessages") else None

    return {"drop_percent": result["drop_percent"], "profile": "fast-repair" if result["dds_profile"] else "default",
            "auth": result.get("auth", "none (no tag field)"),
            "frame_bytes_per_copy": {TOPIC_FEATURES: per_sample(TOPIC_FEATURES, "out"),
                                     TOPIC_ACTION: per_sample(TOPIC_ACTION, "in"),
                                     TOPIC_SIM_STATE: per_sample(TOPIC_SIM_STATE, "in")},
            "cdr_bytes_per_message": {t: v["bytes"] / v["messages"] for node in ("observer", "robot", "sim")
                                      for t, v in nodes[node]["sent"].items() if v["messages"]},
            "steps": steps, "run_s": sim["wall_s"], "steps_per_s": sim["steps_per_second"],
            "step_latency_ms": sim["latency_ms"],
            "dropped_packets": sum(result["dropped_packets"].values()),
            "features_cdr_bytes_per_step": sent["bytes"] / steps,
            "features_wire_bytes_per_step": features_wire.get("frame_bytes", 0) / steps,
            "reliability_bytes_per_step": reliability / steps,
            "features_sent": sent["messages"], "features_relayed": nodes["channel"]["passed"],
            "features_received": received, "features_recorded": recorded}


def sweep_table(rows: list[dict[str, Any]]) -> str:
    lines = ["| drop each way | Fast DDS profile | auth | steps | steps/s | step latency p50 / p99 / max ms | "
             "packets dropped | "
             "features: CDR B/step | features: wire B/step | heartbeats + acks: wire B/step | "
             "features sent / relayed / received / recorded |",
             "|---|---|---|---|---|---|---|---|---|---|---|"]
    for r in rows:
        lat = r["step_latency_ms"]
        lines.append(f"| {r['drop_percent']:g} % | {r['profile']} | {r.get('auth', '-')} | {r['steps']} | "
                     f"{r['steps_per_s']:.0f} | "
                     f"{lat['p50']:.1f} / {lat['p99']:.0f} / {lat['max']:.0f} | "
                     f"{r['dropped_packets']} | {r['features_cdr_bytes_per_step']:.0f} | "
                     f"{r['features_wire_bytes_per_step']:.0f} | {r['reliability_bytes_per_step']:.0f} | "
                     f"{r['features_sent']} / {r['features_relayed']} / {r['features_received']} / "
                     f"{r['features_recorded']} |")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="dfc-two-hosts", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--episodes", type=int, default=3)
    ap.add_argument("--static-bits", type=int, default=3, help="codebook the observer sends every step")
    ap.add_argument("--drop-percent", default="5", help="packets dropped each way on the link; a comma list sweeps")
    ap.add_argument("--profiles", default="default",
                    help=f"comma list of Fast DDS set-ups: default, fast-repair ({LOSSY_LINK_PROFILE.name}: "
                         "20 ms heartbeats on the dfc topics)")
    ap.add_argument("--delay-ms", type=float, default=3.0, help="relay delay observer -> robot")
    ap.add_argument("--jitter-ms", type=float, default=2.0)
    ap.add_argument("--domain-id", type=int, default=42)
    ap.add_argument("--timeout-s", type=float, default=240.0, help="give up a run whose sim has not finished by then")
    ap.add_argument("--no-auth", action="store_true", help="no run key: messages go untagged (for comparison)")
    ap.add_argument("--json", type=Path, default=None, help="write every run's whole result here")
    ap.add_argument("--table-from", type=Path, default=None, metavar="JSON",
                    help="run nothing: print the sweep table of an earlier --json file")
    a = ap.parse_args(argv)
    if a.table_from is not None:
        try:
            print(sweep_table([sweep_row(r) for r in json.loads(a.table_from.read_text())["runs"]]))
        except (OSError, ValueError, KeyError) as e:
            print(f"dfc-two-hosts: error: {a.table_from}: not a two-hosts result ({e})", file=sys.stderr)
            return 2
        return 0
    try:
        drops = [float(d) for d in a.drop_percent.split(",")]
    except ValueError:
        ap.error(f"--drop-percent: not a comma list of numbers: {a.drop_percent!r}")
    if not all(0 <= d < 100 for d in drops):
        ap.error("--drop-percent must be in [0, 100)")
    profiles = a.profiles.split(",")
    if not set(profiles) <= {"default", "fast-repair"}:
        ap.error(f"--profiles: each one of default, fast-repair (got {a.profiles!r})")
    if a.episodes < 1 or a.timeout_s <= 0:
        ap.error("--episodes must be >= 1 and --timeout-s > 0")
    results = []
    try:
        for drop in drops:
            for profile in profiles:
                with two_hosts() as hosts, tempfile.TemporaryDirectory(prefix="dfc_two_hosts_") as tmp:
                    result = run(hosts, Path(tmp), a.episodes, static_bits=a.static_bits, drop_percent=drop,
                                 delay_ms=a.delay_ms, jitter_ms=a.jitter_ms, domain_id=a.domain_id,
                                 timeout_s=a.timeout_s, auth=not a.no_auth,
                                 dds_profile=LOSSY_LINK_PROFILE if profile == "fast-repair" else None)
                results.append(result)
                print(f"drop {drop:g} % / {profile}: {result['nodes']['sim']['steps']} steps in "
                      f"{result['wall_s']:.1f} s; dropped packets {result['dropped_packets']}", flush=True)
    except HostsUnavailable as e:
        print(f"dfc-two-hosts: error: {e}", file=sys.stderr)
        return 2
    except RuntimeError as e:  # a run that did not complete: its node log's tail says why
        print(f"dfc-two-hosts: error: {str(e).splitlines()[0]} (log tail: {' | '.join(str(e).splitlines()[-3:])})",
              file=sys.stderr)
        return 1
    if len(results) == 1:
        print(summary_table(results[0]))
    rows = [sweep_row(r) for r in results]
    print(sweep_table(rows))
    if a.json:
        out = {"config": {k: (str(v) if isinstance(v, Path) else v) for k, v in vars(a).items()},
               "rows": rows, "runs": results}
        a.json.write_text(json.dumps(out, indent=2, default=str) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
