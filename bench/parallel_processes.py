"""Whether ``dfc pipeline --workers 2`` pays on this machine: two jobs as two 1-thread processes
at once against the same two jobs one after the other in one 2-thread process each, for the
pipeline's two kinds of work, with the shipped models:

- ``observer``: training a Level C observer (recurrent PPO, 64 environments: small batches, much
  Python, which a second thread barely speeds up);
- ``eval``: evaluating the static 6-bit codebook with PSNR (100-frame batches through the
  decoder: big tensors, which two threads share well).

Each kind: sequential pair, then parallel pair, ``--repeat`` times alternating (the machine's
speed drifts); prints and optionally writes the medians and their ratio (parallel wall / sequential).

    .venv/bin/python bench/parallel_processes.py [--observer-steps 40960] [--episodes 40] [--repeat 1] [--json F]
"""

from __future__ import annotations

import argparse
import json
import platform
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

JOB = """
import sys
from dfc_ros.eval.evaluate import EvalConfig, evaluate
from dfc_ros.train import observer
kind, threads, seed, size, out = sys.argv[1], int(sys.argv[2]), int(sys.argv[3]), int(sys.argv[4]), sys.argv[5]
if kind == "eval":
    evaluate(EvalConfig(episodes=size, seed=seed, static_bits=6, threads=threads))
else:
    observer.train(observer.ObserverConfig(level="C", beta=0.1, seed=seed, total_steps=size, threads=threads,
                                           select_every=0, out=out))
"""


def _jobs(kind: str, threads: int, size: int, seeds: list[int], tmp: Path, parallel: bool) -> float:
    """Wall seconds of one job per seed, all at once (``parallel``) or one after the other."""
    cmds = [[sys.executable, "-c", JOB, kind, str(threads), str(s), str(size), str(tmp / f"obs{s}")] for s in seeds]
    t = time.perf_counter()
    if parallel:
        procs = [subprocess.Popen(c, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL) for c in cmds]
        codes = [p.wait() for p in procs]
    else:
        codes = [subprocess.run(c, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL).returncode for c in cmds]
    if any(codes):
        raise SystemExit(f"a {kind} job failed (exit codes {codes})")
    return time.perf_counter() - t


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--observer-steps", type=int, default=40_960, help="environment steps of each observer training")
    ap.add_argument("--episodes", type=int, default=40, help="episodes of each evaluation")
    ap.add_argument("--repeat", type=int, default=1, help="alternating repeats of each pair")
    ap.add_argument("--json", type=Path, help="write the figures here")
    args = ap.parse_args(argv)
    if min(args.observer_steps, args.episodes, args.repeat) < 1:
        ap.error("--observer-steps, --episodes and --repeat must be >= 1")
    out: dict = {"machine": platform.platform(), "config": vars(args) | {"json": str(args.json)}}
    with tempfile.TemporaryDirectory() as tmp:
        for kind, size in (("observer", args.observer_steps), ("eval", args.episodes)):
            seq, par = [], []
            for _ in range(args.repeat):
                seq.append(_jobs(kind, 2, size, [1, 2], Path(tmp), parallel=False))
                par.append(_jobs(kind, 1, size, [1, 2], Path(tmp), parallel=True))
            s, p = statistics.median(seq), statistics.median(par)
            out[kind] = {"sequential_2_threads_s": seq, "parallel_1_thread_s": par, "ratio": p / s}
            print(f"{kind:9s} two jobs: one after the other, 2 threads {s:6.1f} s | at once, 1 thread each "
                  f"{p:6.1f} s | ratio {p / s:.2f}")
    if args.json:
        args.json.write_text(json.dumps(out, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
