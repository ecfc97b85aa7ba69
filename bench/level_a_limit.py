"""The renderer-aware limit of Level A PSNR per bits/feature (``dfc_ros/eval/oracle.py``), written
to a results JSON that the report's Level A panel draws as "limit".

    python bench/level_a_limit.py [--episodes 20] [--seed 0] [--out results/level_a_limit.json]
"""

from __future__ import annotations

import argparse

from dfc_ros.eval.oracle import OracleConfig, compute


def main() -> None:
    d = OracleConfig()
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--episodes", type=int, default=d.episodes, help="upright-controller episodes")
    ap.add_argument("--seed", type=int, default=d.seed, help="seed of their resets")
    ap.add_argument("--out", default=d.out, help="results JSON")
    a = ap.parse_args()
    out = compute(OracleConfig(episodes=a.episodes, seed=a.seed, out=a.out))
    print(f"{out['steps']} steps, {out['seconds']:.1f} s -> {a.out}")
    for r in out["limit"]:
        print(f"{r['bits_per_feature']} bits/feature ({r['bits_per_value']} bits each for x, theta): "
              f"{r['psnr_db']:.2f} dB (10th percentile {r['psnr_db_p10']:.2f})")


if __name__ == "__main__":
    main()
