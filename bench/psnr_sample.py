"""PSNR measured on a random sample of the steps against every step, on the shipped set.

For the static codebooks and every shipped Level A observer, ``dfc eval`` twice on the same
test episodes: ``psnr_every=1`` (every step, what ``results/eval.json`` holds) and
``psnr_every=N`` (a random 1/N of the steps, ``eval/evaluate.psnr_sample``; only those are
decoded). Per scheme: both PSNRs, the sample's standard error, their difference in units of it,
the evaluation seconds of each, and the shipped record's PSNR (which the every-step run must
reproduce). The two runs send the same messages (checked: bits and lengths equal).

    .venv/bin/python bench/psnr_sample.py [--every 4] [--episodes 100] [--json results/psnr_sample.json]
"""

from __future__ import annotations

import argparse
import json
from dataclasses import replace
from pathlib import Path

import torch

from dfc_ros import models_registry
from dfc_ros.eval.evaluate import EvalConfig, evaluate

ROOT = Path(__file__).resolve().parents[1]


def shipped_psnr(record: dict, cfg: EvalConfig) -> float | None:
    """The PSNR of ``cfg``'s scheme in the shipped evaluation record (None if absent)."""
    for row in record.get("results", []):
        c = row.get("config", {})
        same = (Path(c.get("observer") or ".").name == Path(cfg.observer or ".").name
                and c.get("static_bits", -1) == cfg.static_bits and c.get("loss", 0.0) == 0.0
                and c.get("voi_threshold", -1.0) < 0 and c.get("distortion_lambda", -1.0) < 0
                and c.get("estimate_lambda", -1.0) < 0 and not c.get("send_action")
                and Path(c.get("robot", "")).name == "robot_robust")
        if same and row.get("episodes") == cfg.episodes and row.get("seed") == cfg.seed:
            return row.get("psnr_db")
    return None


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--every", type=int, default=4, help="the sample: PSNR on a random 1/EVERY of the steps")
    ap.add_argument("--episodes", type=int, default=100, help="test episodes per run")
    ap.add_argument("--seed", type=int, default=10_000, help="test seed (results/eval.json's)")
    ap.add_argument("--statics", default="1,2,6", help="static codebooks to include (comma-separated bits)")
    ap.add_argument("--record", type=Path, default=ROOT / "results" / "eval.json", help="shipped evaluation record")
    ap.add_argument("--json", type=Path, default=None, help="write the rows here")
    args = ap.parse_args()
    if args.every < 2:
        ap.error("--every must be >= 2 (1 is the every-step run it is compared with)")
    torch.set_num_threads(2)
    record = json.loads(args.record.read_text()) if args.record.exists() else {}
    schemes = [EvalConfig(static_bits=int(b)) for b in args.statics.split(",") if b]
    schemes += [EvalConfig(observer=str(p.with_suffix("")))
                for p in sorted(models_registry.MODELS_DIR.glob("observer_A_*.json"))]
    rows = []
    print(f"{'scheme':40s} {'every step':>10s} {'1/' + str(args.every):>8s} {'sem':>6s} {'diff/sem':>8s} "
          f"{'s full':>7s} {'s part':>7s} {'shipped':>8s}")
    for cfg in schemes:
        cfg.episodes, cfg.seed, cfg.estimator = args.episodes, args.seed, ""
        full = evaluate(cfg)
        cfg.psnr_every = args.every
        part = evaluate(cfg)
        for key in ("mean_episode_length", "avg_bits_per_feature", "level_histogram"):
            if part[key] != full[key]:
                raise SystemExit(f"{key} differs between the two runs: the sample changed the run")
        name = Path(cfg.observer).name if cfg.observer else f"static{cfg.static_bits}"
        diff = part["psnr_db"] - full["psnr_db"]
        row = {"scheme": name, "psnr_every_step_db": full["psnr_db"], "psnr_sample_db": part["psnr_db"],
               "psnr_sample_sem_db": part["psnr_sem_db"], "psnr_every_step_sem_db": full["psnr_sem_db"],
               "difference_db": diff, "difference_in_sem": diff / part["psnr_sem_db"],
               "steps": full["psnr_steps"], "sampled_steps": part["psnr_steps"],
               "eval_seconds_every_step": full["eval_seconds"], "eval_seconds_sample": part["eval_seconds"],
               "shipped_psnr_db": shipped_psnr(record, replace(cfg, psnr_every=1)),
               "avg_bits_per_feature": full["avg_bits_per_feature"]}
        rows.append(row)
        shipped = row["shipped_psnr_db"]
        print(f"{name:40s} {full['psnr_db']:10.3f} {part['psnr_db']:8.3f} {part['psnr_sem_db']:6.3f} "
              f"{row['difference_in_sem']:+8.2f} {full['eval_seconds']:7.1f} {part['eval_seconds']:7.1f} "
              f"{'-' if shipped is None else f'{shipped:.3f}':>8s}")
    total_full = sum(r["eval_seconds_every_step"] for r in rows)
    total_part = sum(r["eval_seconds_sample"] for r in rows)
    print(f"evaluation seconds, all rows: every step {total_full:.1f}, 1/{args.every} of the steps {total_part:.1f}")
    if args.json:
        args.json.write_text(json.dumps({
            "what": f"PSNR on a random 1/{args.every} of the steps vs every step, shipped set",
            "command": f"bench/psnr_sample.py --every {args.every} --episodes {args.episodes} --seed {args.seed} "
                       f"--statics {args.statics}",
            "every": args.every, "episodes": args.episodes, "seed": args.seed, "rows": rows,
            "eval_seconds_every_step": total_full, "eval_seconds_sample": total_part}, indent=2) + "\n")
        print(f"wrote {args.json}")


if __name__ == "__main__":
    main()
