"""Every shipped Level C observer in real time (50 Hz) against lockstep on the same seeds.

For each observer in ``dfc_ros/models/`` (plain and replica), ``dfc run`` without a bag, first in
lockstep, then in real time, one after the other; a row per observer with both runs' episode
lengths, the real-time run's deadline misses, interrupted episodes, state -> action latency and
observer compute. Run it with no other job on the machine (real time shares the CPU with it).

    .venv/bin/python bench/realtime_observers.py --episodes 10 --json results/realtime_c_observers.json
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
from pathlib import Path

from dfc_ros import checkpoint, models_registry

DFC = str(Path(sys.executable).with_name("dfc"))


def observer_args(path: Path) -> tuple[str, list[str]]:
    """A name for the Level C observer checkpoint at ``path`` and the ``dfc run`` flags that load it."""
    spec = checkpoint.load_meta(path)["config"]
    replica = bool(spec.get("replica"))
    return (f"Level C beta {spec['beta']:g}{' replica' if replica else ''}",
            ["--level", "C", "--beta", f"{spec['beta']:g}", *(["--replica"] if replica else [])])


def run(args: list[str], json_path: Path) -> dict:
    subprocess.run([DFC, "run", *args, "--no-bag", "--json", str(json_path)], check=True,
                   stdout=subprocess.DEVNULL)
    return json.loads(json_path.read_text())


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--episodes", type=int, default=10, help="episodes per run")
    p.add_argument("--json", type=Path, required=True, help="write the rows here")
    a = p.parse_args(argv)
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        for path in models_registry.observers("C", "robust"):
            name, observer_flags = observer_args(path)
            flags = ["--episodes", str(a.episodes), *observer_flags]
            ls = run(flags, Path(tmp) / "ls.json")
            rt = run([*flags, "--mode", "realtime"], Path(tmp) / "rt.json")
            rows.append({"observer": name, "models": rt["models"],
                         "lockstep_command": " ".join(["dfc", "run", *flags, "--no-bag", "--json", "F"]),
                         "realtime_command": " ".join(["dfc", "run", *flags, "--mode", "realtime", "--no-bag",
                                                       "--json", "F"]),
                         "lockstep_episode_lengths": ls["episode_lengths"],
                         "realtime_episode_lengths": rt["episode_lengths"],
                         "realtime_deadline_misses": rt["deadline_misses"],
                         "realtime_interrupted_episodes": rt["interrupted_episodes"],
                         "realtime_observer_compute_ms": rt["observer_compute_ms"],
                         "realtime_latency_ms": rt["latency_ms"],
                         "lockstep_observer_compute_ms": ls["observer_compute_ms"]})
            write(a.json, rows, argv)  # after each observer: an interrupted run keeps what it measured
            r = rows[-1]
            same = r["lockstep_episode_lengths"] == r["realtime_episode_lengths"]
            print(f"{name:28s} same lengths {same}, misses {r['realtime_deadline_misses']}, "
                  f"compute p50 {r['realtime_observer_compute_ms']['p50']:.2f} ms, "
                  f"latency p50/p99 {r['realtime_latency_ms']['p50']:.1f}/{r['realtime_latency_ms']['p99']:.1f} ms")
    return 0


def write(path: Path, rows: list[dict], argv: list[str] | None) -> None:
    path.write_text(json.dumps({
        "what": "every shipped Level C observer in real time (50 Hz) and lockstep on the same seeds, one after "
                "the other (bench/realtime_observers.py)",
        "command": " ".join(["bench/realtime_observers.py", *(argv or sys.argv[1:])]), "rows": rows}, indent=2) + "\n")


if __name__ == "__main__":
    sys.exit(main())
