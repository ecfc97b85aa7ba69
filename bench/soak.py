"""Soak run: many episodes of the full system (lockstep, or real time at 50 Hz), sampling every
node's resident memory once a second, then checking the bag's counts against the sent counts.

    python bench/soak.py --episodes 200 [--mode realtime] [--json results/soak.json]

(Real time runs 10 s per 500-step episode: 180 episodes are 30 minutes.)

Prints per node: RSS half-way through the episodes (model loading and discovery are over), at their
end, the peak, and the growth rate over their second half (a least-squares slope, MB per 1000 steps;
start-up and shutdown left out); plus deadline misses, rejected messages and recorded-vs-sent counts
per topic.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from dfc_ros.nodes.launch import run_system  # noqa: E402
from dfc_ros.nodes.monitor import RssSampler, growth  # noqa: E402


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--episodes", type=int, default=200)
    ap.add_argument("--mode", default="lockstep", choices=("lockstep", "realtime"))
    ap.add_argument("--level", default="C")
    ap.add_argument("--beta", type=float, default=0.1)
    ap.add_argument("--static", type=int, default=-1, help="static codebook instead of the observer")
    ap.add_argument("--domain-id", type=int, default=77)
    ap.add_argument("--vqvae-path", default=None)
    ap.add_argument("--robot-path", default=None)
    ap.add_argument("--observer-path", default=None)
    ap.add_argument("--json", type=Path, default=None)
    a = ap.parse_args()
    if a.episodes < 1:
        ap.error("--episodes must be >= 1")
    load_before = os.getloadavg()  # other jobs on the machine (they matter for real time's misses)
    sampler = RssSampler(a.domain_id)
    sampler.start()
    with tempfile.TemporaryDirectory(prefix="dfc_soak_") as tmp:
        summary = run_system(episodes=a.episodes, level=a.level, beta=a.beta, mode=a.mode, bag=Path(tmp) / "soak.mcap",
                             static_bits=a.static, domain_id=a.domain_id, vqvae_path=a.vqvae_path,
                             robot_path=a.robot_path, observer_path=a.observer_path, workdir=Path(tmp) / "work",
                             print_summary=False)
    sampler.stop.set()
    sampler.join()
    window = sampler.window(summary)
    mem = {n: growth(s, summary["steps"], window) for n, s in sorted(sampler.samples.items())}
    counts = {t: {"sent": v["messages"], "recorded": summary["recorded"].get(t, {}).get("messages")}
              for t, v in summary["topics"].items()}
    result = {"episodes": summary["episodes"], "steps": summary["steps"], "mode": a.mode, "wall_s": summary["wall_s"],
              "mean_episode_length": summary["mean_episode_length"], "deadline_misses": summary["deadline_misses"],
              "rejected_messages": summary["rejected_messages"], "memory": mem, "counts": counts,
              "all_recorded": all(c["sent"] == c["recorded"] for c in counts.values()),
              "load_average_1min": {"before": load_before[0], "after": os.getloadavg()[0]},
              "config": vars(a) | {"json": str(a.json) if a.json else None}}
    print(f"{result['episodes']} episodes, {result['steps']} steps in {result['wall_s']:.0f} s ({a.mode}); "
          f"deadline misses {result['deadline_misses']}, rejected {result['rejected_messages']}")
    print(f"{'node':>9} {'RSS mid MB':>12} {'end MB':>8} {'peak MB':>8} {'MB/1000 steps (2nd half)':>26}")
    for n, m in mem.items():
        print(f"{n:>9} {m['rss_mid_mb']:12.1f} {m['rss_end_mb']:8.1f} {m['rss_peak_mb']:8.1f} "
              f"{m['mb_per_1000_steps']:26.3f}")
    for t, c in counts.items():
        print(f"{t:>20}: sent {c['sent']}, recorded {c['recorded']}")
    if a.json:
        a.json.parent.mkdir(parents=True, exist_ok=True)
        a.json.write_text(json.dumps(result, indent=2) + "\n")
    return 0 if result["all_recorded"] else 1


if __name__ == "__main__":
    raise SystemExit(main())
