"""How much of the CartPole state a VQ-VAE's messages carry: a small MLP probe per codebook.

A robot can only balance the pole if the features it receives encode the pole angle and its rate.
PSNR does not show that (the pole is ~1 % of the frame), so this fits, for each codebook (and the
unquantized latents), an MLP from the 64 decoded feature numbers to the state (x, x_dot, theta,
theta_dot) on random-policy frame pairs, and prints the held-out R^2 per state variable.
``--data upright``: on near-upright episodes of a noisy balancing controller instead
(``sim/episodes.py: collect_upright``), the states a balancing robot sees, where the angle and the
velocities vary by a few percent of the random episodes' range.

    python bench/latent_probe.py [--vqvae dfc_ros/models/vqvae] [--data random|upright] [--train 8000] [--test 2000]
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np
import torch
from torch import nn

from dfc_ros.codec.vqvae import LEVELS, load_vqvae
from dfc_ros.models_registry import vqvae_path
from dfc_ros.sim.episodes import collect_random, collect_upright
from dfc_ros.train.vqvae import latents

STATE_NAMES = ("x", "x_dot", "theta", "theta_dot")


def probe_r2(train_x: torch.Tensor, train_y: torch.Tensor, test_x: torch.Tensor, test_y: torch.Tensor,
             seed: int = 0, epochs: int = 60) -> np.ndarray:
    """Fit a 64-256-256-4 MLP on standardised inputs/targets; R^2 per target on the test set."""
    torch.manual_seed(seed)
    mx, sx = train_x.mean(0), train_x.std(0) + 1e-6
    my, sy = train_y.mean(0), train_y.std(0)
    xs, ys = (train_x - mx) / sx, (train_y - my) / sy
    net = nn.Sequential(nn.Linear(xs.shape[1], 256), nn.ReLU(), nn.Linear(256, 256), nn.ReLU(), nn.Linear(256, 4))
    opt = torch.optim.Adam(net.parameters(), 1e-3)
    for _ in range(epochs):
        perm = torch.randperm(len(xs))
        for i in range(0, len(xs), 256):
            b = perm[i : i + 256]
            loss = (net(xs[b]) - ys[b]).pow(2).mean()
            opt.zero_grad()
            loss.backward()
            opt.step()
    with torch.no_grad():
        pred = net((test_x - mx) / sx) * sy + my
    resid = (pred - test_y).pow(2).mean(0)
    return (1 - resid / test_y.var(0)).numpy()


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--vqvae", default=str(vqvae_path()), help="VQ-VAE checkpoint (without suffix)")
    ap.add_argument("--train", type=int, default=8000, help="frame pairs to fit the probe on")
    ap.add_argument("--test", type=int, default=2000, help="held-out frame pairs")
    ap.add_argument("--seed", type=int, default=500, help="seed of the random-policy episodes")
    ap.add_argument("--data", choices=("random", "upright"), default="random",
                    help="frame pairs of random-policy episodes or of a noisy balancing controller")
    ap.add_argument("--json", type=Path, default=None, help="also write the table here")
    args = ap.parse_args()
    torch.set_num_threads(2)
    model = load_vqvae(Path(args.vqvae))
    model.eval()
    collect = collect_upright if args.data == "upright" else collect_random
    train_d, test_d = collect(args.train, args.seed), collect(args.test, args.seed + 1)
    z_train, z_test = latents(model, train_d, args.train), latents(model, test_d, args.test)
    y_train = torch.as_tensor(train_d.state, dtype=torch.float32)
    y_test = torch.as_tensor(test_d.state, dtype=torch.float32)
    rows = {}
    for bits in (0, *LEVELS):
        if bits == 0:
            name, f_train, f_test = "latent", z_train, z_test
        else:
            name = f"{bits}bit"
            f_train, f_test = (model.quantize(z, bits)[1] for z in (z_train, z_test))
        r2 = probe_r2(f_train.flatten(1), y_train, f_test.flatten(1), y_test)
        rows[name] = dict(zip(STATE_NAMES, map(float, r2)))
        print(f"{name:>7}  " + "  ".join(f"R2({n})={v:6.3f}" for n, v in rows[name].items()), flush=True)
    if args.json:
        args.json.write_text(json.dumps({"vqvae": args.vqvae, "data": args.data, "r2": rows}, indent=2) + "\n")


if __name__ == "__main__":
    main()
