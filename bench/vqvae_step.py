"""The shipped VQ-VAE recipe's training step (scene decoder, channels-last), plain against fast,
in alternating blocks of one run (machine-speed drift hits both alike).

- plain: the batch stacked as ``(N, 2, H, W)`` and then converted to channels-last (a copy), and
  the scene loss's background term summed after ``flatten`` (another copy of a channels-last batch);
- fast (``train/vqvae.py: observations(..., layout)``, ``codec/scene.py: window_mse``): the batch
  stacked channels-last directly, the background term summed in place over its dimensions.

The same values (batches equal; the scene MSE to float rounding, checked). Each step: a batch of the
recipe's size drawn from collected transitions, rendered, ``step_loss`` (joint, all codebooks),
backward and Adam, on one model.

    .venv/bin/python bench/vqvae_step.py [--blocks 8] [--block-steps 10] [--threads 2] [--json results/vqvae_step.json]
"""

from __future__ import annotations

import argparse
import json
import math
import time
from pathlib import Path

import numpy as np
import torch

from dfc_ros import models_registry
from dfc_ros.codec import scene
from dfc_ros.codec.vqvae import VQVAE
from dfc_ros.train import vqvae as train_vqvae


def plain_window_mse(geo: scene.Geometry, win: torch.Tensor, col0: torch.Tensor, obs: torch.Tensor) -> torch.Tensor:
    """``scene.window_mse`` with the background term summed after ``flatten``."""
    r0, r1 = scene.WINDOW_ROWS
    bg = scene.background(geo).to(obs)
    outside = (obs - bg).square().flatten(1).sum(1)
    idx = (col0.unsqueeze(-1) + torch.arange(scene.WINDOW_COLS)).unsqueeze(-2).expand_as(win)
    target = obs[:, :, r0:r1].gather(3, idx)
    bg_win = bg[r0:r1].expand(*win.shape[:2], -1, -1).gather(3, idx)
    inside = (win - target).square().flatten(1).sum(1) - (bg_win - target).square().flatten(1).sum(1)
    return (outside + inside) / math.prod(obs.shape[1:])


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--blocks", type=int, default=8, help="blocks per path (alternating)")
    ap.add_argument("--block-steps", type=int, default=10, help="training steps per block")
    ap.add_argument("--threads", type=int, default=2, help="torch threads (the pipeline's VQ-VAE stage: 2)")
    ap.add_argument("--transitions", type=int, default=3000, help="transitions collected to draw batches from")
    ap.add_argument("--json", type=Path, default=None, help="write the timings here")
    args = ap.parse_args()
    if min(args.blocks, args.block_steps, args.threads, args.transitions) < 1:
        ap.error("--blocks, --block-steps, --threads and --transitions must be >= 1")
    torch.set_num_threads(args.threads)
    recipe = json.loads(models_registry.vqvae_path().with_suffix(".json").read_text())["config"]
    cfg = train_vqvae.VQVAEConfig(**{**recipe, "n_transitions": args.transitions})
    data = train_vqvae.collect_training(args.transitions, cfg.data_seed, cfg.upright_share)
    model = VQVAE(cfg.decoder)
    layout = train_vqvae.set_layout(model, cfg.channels_last)
    head = train_vqvae.StateHead(control=cfg.control_weight > 0)
    opt = torch.optim.Adam([*model.encoder.parameters(), *model.decoder.parameters(), *head.parameters()],
                           lr=cfg.lr)
    mean = torch.as_tensor(data.state.mean(0), dtype=torch.float32)
    std = torch.as_tensor(data.state.std(0), dtype=torch.float32)
    rng = np.random.default_rng(0)
    fast_window_mse = train_vqvae.window_mse

    def batch_of(fast: bool, b: np.ndarray) -> torch.Tensor:
        if fast:
            return train_vqvae.observations(data, b, layout)
        return train_vqvae.observations(data, b).contiguous(memory_format=layout)

    def step(fast: bool) -> float:
        b = rng.integers(0, len(data), cfg.batch_size)
        obs = batch_of(fast, b)
        train_vqvae.window_mse = fast_window_mse if fast else plain_window_mse  # what scene_loss calls
        target = (torch.as_tensor(data.state[b], dtype=torch.float32) - mean) / std
        if cfg.control_weight > 0:
            push = torch.as_tensor(train_vqvae.upright_action(data.state[b]), dtype=torch.float32)
            target = torch.cat([target, push[:, None]], 1)
        st = torch.as_tensor(np.stack([data.prev_state[b], data.state[b]], 1)[..., [0, 2]], dtype=torch.float32)
        loss = train_vqvae.step_loss(model, head, obs, target, cfg, False, st)[0]
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        return float(loss.detach())

    # The two paths compute the same: equal batches, the loss to float rounding (same weights).
    b = np.arange(cfg.batch_size)
    assert torch.equal(batch_of(True, b), batch_of(False, b))
    with torch.no_grad():  # (step_loss itself draws the codebook levels at random: compare the scene MSE)
        obs = batch_of(True, b)
        decoder = model.decoder
        assert isinstance(decoder, scene.SceneDecoder), "the shipped recipe's decoder is the scene decoder"
        win, col0 = decoder.windows(decoder.params(torch.randn(len(b), 8, 8)))
        mse_gap = float((fast_window_mse(decoder.geo, win, col0, obs)
                         - plain_window_mse(decoder.geo, win, col0, obs)).abs().max())
    assert mse_gap < 1e-6, mse_gap
    step(True)  # warm-up (first-call allocations)
    times: dict[str, list[float]] = {"plain": [], "fast": []}
    for _ in range(args.blocks):
        for name, fast in (("plain", False), ("fast", True)):
            t = time.perf_counter()
            for _ in range(args.block_steps):
                step(fast)
            times[name].append((time.perf_counter() - t) / args.block_steps * 1e3)
    train_vqvae.window_mse = fast_window_mse
    med = {k: float(np.median(v)) for k, v in times.items()}
    print(f"VQ-VAE training step (shipped recipe, batch {cfg.batch_size}, {args.threads} threads), median of "
          f"{args.blocks} blocks of {args.block_steps}: plain {med['plain']:.1f} ms, fast {med['fast']:.1f} ms "
          f"(x{med['plain'] / med['fast']:.2f})")
    if args.json:
        args.json.write_text(json.dumps({
            "what": "the shipped VQ-VAE recipe's training step: batch converted to channels-last + flatten (plain) "
                    "vs stacked channels-last + in-place sum (fast)",
            "command": f"bench/vqvae_step.py --blocks {args.blocks} --block-steps {args.block_steps} "
                       f"--threads {args.threads} --transitions {args.transitions}",
            "batch": cfg.batch_size, "threads": args.threads, "median_ms": med, "speed_up": med["plain"] / med["fast"],
            "blocks_ms": times, "window_mse_max_difference": mse_gap}, indent=2) + "\n")
        print(f"wrote {args.json}")


if __name__ == "__main__":
    main()
