"""What a robot can tell from the coarse messages near upright: for each VQ-VAE and codebook, the
best accuracy any receiver can reach at guessing the sign of theta, of theta_dot and the
balancing PD law's push (``sim/episodes.py: upright_action``) from one message, and from two
consecutive ones (the majority answer per distinct message, on the same steps; 0.5 = nothing).

Frame pairs of near-upright episodes of the noisy balancing controller (``collect_upright``), the
states a balancing robot sees. A codebook whose words keep the pole's lean and its rate scores
well above 0.5; R^2 (``bench/latent_probe.py``) can be high on the position alone.

    python bench/message_signs.py dfc_ros/models/vqvae results/vqvae_candidate/vqvae [--bits 1,2] [--json J]
"""

from __future__ import annotations

import argparse
import json
from collections import defaultdict
from pathlib import Path

import numpy as np
import torch

from dfc_ros.codec.vqvae import load_vqvae
from dfc_ros.sim.episodes import collect_upright, upright_action
from dfc_ros.train.vqvae import latents


def best_guess_accuracy(keys: list[bytes], truth: np.ndarray) -> float:
    """Accuracy of answering, for each distinct key, the majority of ``truth`` among its steps."""
    counts: dict[bytes, list[int]] = defaultdict(lambda: [0, 0])
    for k, t in zip(keys, truth):
        counts[k][int(t)] += 1
    return sum(max(c) for c in counts.values()) / len(truth)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("vqvae", nargs="+", help="VQ-VAE checkpoints (without suffix)")
    ap.add_argument("--bits", default="1,2", help="comma-separated codebooks")
    ap.add_argument("--transitions", type=int, default=20_000, help="frame pairs of near-upright episodes")
    ap.add_argument("--seed", type=int, default=11, help="seed of the episodes")
    ap.add_argument("--json", type=Path, default=None, help="also write the table here")
    args = ap.parse_args()
    torch.set_num_threads(2)
    data = collect_upright(args.transitions, args.seed)
    truths = {"theta>0": data.state[:, 2] > 0, "theta_dot>0": data.state[:, 3] > 0,
              "pd_push": upright_action(data.state).astype(bool)}
    same_episode = np.r_[False, data.episode[1:] == data.episode[:-1]]
    table: dict[str, dict] = {}
    for path in args.vqvae:
        model = load_vqvae(Path(path))
        model.eval()
        z = latents(model, data, len(data))
        for bits in (int(b) for b in args.bits.split(",")):
            idx = model.codebook(bits).indices(z).numpy().astype(np.uint8)
            one = [bytes(r) for r in idx]
            two = [(one[i - 1] if same_episode[i] else b"-") + one[i] for i in range(len(one))]
            acc = {name: {"one_message": best_guess_accuracy(one, t), "two_messages": best_guess_accuracy(two, t)}
                   for name, t in truths.items()}
            table[f"{path} {bits}bit"] = {**acc, "distinct_messages": len(set(one))}
            print(f"{path} {bits} bit: " + "  ".join(f"{n} {v['one_message']:.3f}/{v['two_messages']:.3f}"
                                                    for n, v in acc.items()) + f"  ({len(set(one))} distinct)",
                  flush=True)
    if args.json:
        args.json.write_text(json.dumps({"transitions": args.transitions, "seed": args.seed, "table": table},
                                        indent=2) + "\n")


if __name__ == "__main__":
    main()
