"""How far the state a scene-decoder VQ-VAE draws is from the true one: the current frame's cart x
and pole angle (``SceneDecoder.params``) against the true state, per codebook and unquantized, on
held-out random-policy frame pairs (``collect_random``; seed 1001 = the held-out set of a VQ-VAE
trained with ``data_seed`` 1). Written to a results JSON.

    python bench/vqvae_state_error.py --vqvae results/vqvae_candidate/vqvae \
        [--pairs 2000] [--seed 1001] [--out results/vqvae_candidate/state_error.json]
"""

from __future__ import annotations

import argparse
import json
import shlex
import sys
from pathlib import Path

import numpy as np
import torch

from dfc_ros.codec.scene import SceneDecoder
from dfc_ros.codec.vqvae import LEVELS, load_vqvae
from dfc_ros.envs.remote_pomdp import FeatureLink
from dfc_ros.sim.episodes import collect_random


def errors(x: np.ndarray, theta: np.ndarray, true_x: np.ndarray, true_theta: np.ndarray) -> dict[str, float]:
    dx, dt = np.abs(x - true_x) * 1e3, np.abs(theta - true_theta) * 1e3  # mm, mrad
    return {"x_rmse_mm": float(np.sqrt((dx ** 2).mean())), "x_median_abs_mm": float(np.median(dx)),
            "x_p90_abs_mm": float(np.percentile(dx, 90)), "theta_rmse_mrad": float(np.sqrt((dt ** 2).mean())),
            "theta_median_abs_mrad": float(np.median(dt)), "theta_p90_abs_mrad": float(np.percentile(dt, 90))}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--vqvae", required=True, help="VQ-VAE checkpoint with the scene decoder")
    ap.add_argument("--pairs", type=int, default=2000, help="held-out frame pairs")
    ap.add_argument("--seed", type=int, default=1001, help="collect_random seed of the pairs")
    ap.add_argument("--out", default="", help="results JSON (default: beside the checkpoint, state_error.json)")
    a = ap.parse_args()
    torch.set_num_threads(1)
    vq = load_vqvae(a.vqvae).eval()
    if not isinstance(vq.decoder, SceneDecoder):
        sys.exit(f"{a.vqvae}: its decoder is {vq.decoder_kind!r}; only the scene decoder draws a state")
    data = collect_random(a.pairs, a.seed)
    link = FeatureLink(vq)
    cam = link.vqvae_camera
    true_x, true_theta = data.state[:, 0], data.state[:, 2]
    by: dict[str, dict[str, float]] = {}
    with torch.no_grad():
        z = torch.cat([link.encode_frames(cam.render_batch(data.prev_state[i:i + 256]),
                                          cam.render_batch(data.state[i:i + 256])) for i in range(0, a.pairs, 256)])
        for name, zq in [("unquantized", z), *((f"{b}bit", vq.quantize(z, b)[1]) for b in LEVELS)]:
            cur = vq.decoder.params(zq)[:, 1].numpy()  # the current frame's x, theta, softnesses
            by[name] = errors(cur[:, 0], cur[:, 1], true_x, true_theta)
    out = Path(a.out or Path(a.vqvae).parent / "state_error.json")
    out.write_text(json.dumps({
        "what": f"current frame's cart x and pole angle as {a.vqvae}'s scene decoder draws them, against the true "
                f"state, on {a.pairs} held-out pairs (collect_random({a.pairs}, {a.seed}))",
        "command": "python " + shlex.join(["bench/vqvae_state_error.py", *sys.argv[1:]]),
        "by_codebook": by}, indent=1) + "\n")
    for name, e in by.items():
        print(f"{name:>12s}: x median {e['x_median_abs_mm']:.1f} mm (p90 {e['x_p90_abs_mm']:.1f}), "
              f"theta median {e['theta_median_abs_mrad']:.1f} mrad (p90 {e['theta_p90_abs_mrad']:.1f})")
    print(f"-> {out}")


if __name__ == "__main__":
    main()
