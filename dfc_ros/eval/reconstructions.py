"""The reconstructions figure: a few frames (upright, tilted, at both track ends) and what a VQ-VAE
makes of them at every codebook (1..6 bits per feature), side by side.

Each row is one observation (previous and current frame rendered from ``FRAMES``' states, the
previous one ``PREV_DX`` m to the left, as a cart moving right); the columns are the current frame
and its reconstructions, each titled with the observation's PSNR (both frames) at that codebook.
"""

from __future__ import annotations

import json
from collections.abc import Mapping
from pathlib import Path

import numpy as np
import torch

from dfc_ros.codec.vqvae import LEVELS, load_vqvae, psnr
from dfc_ros.sim.render import DEFAULT_CAMERA, stack_observation

# (name, x m, theta rad) of the figure's rows
FRAMES = (("upright", 0.0, 0.0), ("tilted", 0.4, 0.15), ("left end", -2.2, -0.08), ("right end", 2.2, 0.1))
PREV_DX = 0.02  # m between the previous and the current frame's cart
CROP_ROWS = (40, 150)  # the rows shown (cart and pole; above and below is background)


def observations(frames=FRAMES) -> torch.Tensor:
    """``(len(frames), 2, H, W)`` observations of ``frames``."""
    cur = np.array([[x, 0.0, th, 0.0] for _, x, th in frames])
    prev = cur.copy()
    prev[:, 0] -= PREV_DX
    return torch.from_numpy(stack_observation(DEFAULT_CAMERA.render_batch(prev), DEFAULT_CAMERA.render_batch(cur)))


@torch.no_grad()
def reconstruct(path: str | Path, obs: torch.Tensor) -> tuple[dict[int, torch.Tensor], dict[int, list[float]]]:
    """Per codebook: reconstructions ``(N, 2, H, W)`` and their PSNR (dB) per observation."""
    vq = load_vqvae(path).eval()
    z = vq.encode(obs)
    recs, ps = {}, {}
    for b in LEVELS:
        rec = vq.decode(vq.quantize(z, b)[1])
        recs[b], ps[b] = rec, psnr(rec, obs).tolist()
    return recs, ps


def figure(checkpoints: Mapping[str, str | Path], out_dir: str | Path, name: str = "reconstructions",
           frames=FRAMES) -> dict:
    """One PNG with a block of rows (``frames``) per checkpoint, and a JSON of the PSNRs; returns their paths."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    obs = observations(frames)
    r0, r1 = CROP_ROWS
    n_rows = len(checkpoints) * len(frames)
    fig, axs = plt.subplots(n_rows, 1 + len(LEVELS), figsize=(2.3 * (1 + len(LEVELS)), 0.95 * n_rows + 0.6),
                            squeeze=False)
    table: dict[str, dict] = {}
    for k, (label, path) in enumerate(checkpoints.items()):
        recs, ps = reconstruct(path, obs)
        table[label] = {"checkpoint": str(path),
                        "psnr_db": {f"{b}bit": dict(zip([f[0] for f in frames], ps[b])) for b in LEVELS}}
        for i, (fname, _, _) in enumerate(frames):
            row = axs[k * len(frames) + i]
            row[0].imshow(obs[i, 1, r0:r1].numpy(), cmap="gray", vmin=0, vmax=1)
            row[0].set_title(f"{label}: {fname}", fontsize=7)
            for j, b in enumerate(LEVELS, 1):
                row[j].imshow(recs[b][i, 1, r0:r1].numpy(), cmap="gray", vmin=0, vmax=1)
                row[j].set_title(f"{b} bit: {ps[b][i]:.1f} dB", fontsize=7)
    for ax in axs.flat:
        ax.set_xticks([])
        ax.set_yticks([])
    fig.suptitle("Current frame (left) and its reconstruction at each codebook; PSNR of the observation "
                 "(both frames)", fontsize=9)
    fig.tight_layout()
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    png, js = out_dir / f"{name}.png", out_dir / f"{name}.json"
    fig.savefig(png, dpi=100)
    plt.close(fig)
    rows = [{"name": n, "x": x, "theta": th, "prev_x": x - PREV_DX} for n, x, th in frames]
    js.write_text(json.dumps({"title": "VQ-VAE reconstructions", "frames": rows, "models": table}, indent=1) + "\n")
    return {"png": str(png), "json": str(js)}
