"""The Level B estimator's adaptation to one sender: how much collected traffic it needs.

``train/estimator.py: adapt`` spends ~90 % of its time collecting the sender's traffic (camera
episodes, encoder, robot) and ~10 % fitting. This collects one sender's traffic once (static
codebooks, the shipped models), then fits the general estimator on all of it and on its first
half for a given number of epochs each, from the same start and seed, and reports the held-out
state MSE of each (the same held-out chunks for all).

    .venv/bin/python bench/adapt_budget.py --bits 1,3,6 --json results/adapt_budget.json
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import torch

from dfc_ros import checkpoint
from dfc_ros.train import estimator


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--bits", default="1,3,6", help="comma-separated static codebooks (senders) to adapt to")
    ap.add_argument("--chunks", type=int, default=40, help="chunks collected (the first half is the smaller set)")
    ap.add_argument("--setups", default="40x8,20x8,20x16", help="CHUNKSxEPOCHS fits to compare")
    ap.add_argument("--json", type=Path, default=None, help="write the results here")
    a = ap.parse_args(argv)
    try:
        bits = [int(v) for v in a.bits.split(",")]
        setups = [tuple(int(x) for x in s.split("x")) for s in a.setups.split(",")]
    except ValueError:
        ap.error("--bits: integers; --setups: CHUNKSxEPOCHS items")
    if any(c > a.chunks or c < 1 or e < 1 for c, e in setups) or not all(1 <= b <= 6 for b in bits):
        ap.error("setups need 1..--chunks chunks and >= 1 epoch; bits in 1..6")
    rows = []
    for b in bits:
        cfg = estimator.AdaptConfig(static_bits=b, threads=1, chunks=a.chunks)
        checkpoint.set_threads(cfg.threads)
        vq, robot = estimator._models(cfg.vqvae, cfg.robot_path)
        actions = estimator.Estimator.load(Path(cfg.init)).spec.actions
        t0 = time.process_time()
        data = estimator.collect_traffic(cfg, vq, robot, cfg.chunks, cfg.seed, actions)
        test = estimator.collect_traffic(cfg, vq, robot, cfg.test_chunks, cfg.seed + 1000, actions)
        collect_s = (time.process_time() - t0) * cfg.chunks / (cfg.chunks + cfg.test_chunks)
        row: dict = {"static_bits": b, "collect_cpu_s_per_chunk": collect_s / cfg.chunks, "fits": {}}
        for chunks, epochs in setups:
            torch.manual_seed(cfg.seed)
            est = estimator.Estimator.load(Path(cfg.init))
            t1 = time.process_time()
            log = estimator.fit(est, tuple(t[:chunks] for t in data), test, epochs, cfg.lr, "adapt")  # type: ignore[arg-type]
            row["fits"][f"{chunks}x{epochs}"] = {
                "test_state_mse": log[-1]["test_mse"], "fit_cpu_s": time.process_time() - t1,
                "collect_cpu_s": collect_s * chunks / cfg.chunks}
        rows.append(row)
        cells = [f"{k} MSE {v['test_state_mse']:.6f} ({v['collect_cpu_s'] + v['fit_cpu_s']:.0f} CPU-s)"
                 for k, v in row["fits"].items()]
        print(f"static {b}: " + ", ".join(cells), flush=True)
    if a.json:
        a.json.write_text(json.dumps({"rows": rows, "models": "shipped (dfc_ros/models)",
                                      "command": "python bench/adapt_budget.py " + " ".join(argv or sys.argv[1:])},
                                     indent=1) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
