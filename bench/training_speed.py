"""What training and evaluation's batched loop costs, the faster paths against the plain ones,
side by side in one run (alternating repeats, so machine-speed drift hits both alike):

- the encoder: dense ``VQVAE.encode`` on the stacked float observation against
  ``codec/fast_encoder.py`` on the uint8 frames (frames of camera episodes under random
  actions; both must give the same codeword indices at every level, which the script counts);
- the batched remote POMDP's step (``envs/system.py``: observe + transmit with the robust
  robot, random codebooks), the loop every robot and observer is trained and evaluated in,
  with either encoder;
- the decoder of evaluation's PSNR and the Level A reward: ``VQVAE.decode`` (the last transposed
  conv as ``conv_transpose_by_blocks``) against the plain ``nn.ConvTranspose2d`` stack, on
  random 6-bit messages, with the largest pixel difference;
- the PPO update's recurrent pass (forward + backward over a minibatch of 64-step sequences):
  ``RecurrentTrunk.sequence`` (nn.LSTM over whole spans between episode starts) against
  stepping nn.LSTM one step at a time with the memory zeroed at each start, as before;
- the VQ-VAE's joint training step (``train/vqvae.py: step_loss`` + backward + Adam, a batch of
  frame pairs of random-policy episodes): the convs in PyTorch's default (contiguous) layout
  against channels-last (``VQVAEConfig.channels_last``), each on its own copy of a fresh model.

    .venv/bin/python bench/training_speed.py [--batches 1,64,256] [--repeat 15] [--decode-batch 100] [--vqvae-batch 64]
        [--json results/training_speed.json]
"""

from __future__ import annotations

import argparse
import json
import platform
import time
from pathlib import Path

import numpy as np
import torch


def _batches(text: str) -> list[int]:
    try:
        sizes = [int(v) for v in text.split(",")]
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected comma-separated batch sizes, got {text!r}") from None
    if not sizes or min(sizes) < 1:
        raise argparse.ArgumentTypeError(f"batch sizes must be >= 1, got {text!r}")
    return sizes


def vqvae_train_step(batch: int, repeat: int, seed: int) -> dict:
    """Median ms of the VQ-VAE's joint training step in either memory layout (alternating)."""
    import copy

    from dfc_ros.codec.vqvae import VQVAE
    from dfc_ros.sim.episodes import collect_random
    from dfc_ros.train import vqvae as vqvae_train

    torch.manual_seed(seed)
    data = collect_random(4 * batch, seed)
    cfg = vqvae_train.VQVAEConfig()
    obs = vqvae_train.observations(data, np.arange(batch))
    target = torch.as_tensor(data.state[:batch], dtype=torch.float32)
    base, head = VQVAE(), vqvae_train.StateHead()
    runs = {}
    for name, channels_last in (("contiguous", False), ("channels-last", True)):
        model, state_head = copy.deepcopy(base), copy.deepcopy(head)
        layout = vqvae_train.set_layout(model, channels_last)
        params = [*model.encoder.parameters(), *model.decoder.parameters(), *state_head.parameters()]
        runs[name] = (model, state_head, torch.optim.Adam(params, lr=cfg.lr), obs.contiguous(memory_format=layout))
    times: dict[str, list[float]] = {name: [] for name in runs}
    for rep in range(repeat + 1):
        for name in (list(runs) if rep % 2 else list(reversed(runs))):
            model, state_head, opt, x = runs[name]
            t0 = time.perf_counter()
            loss = vqvae_train.step_loss(model, state_head, x, target, cfg, warmup=False)[0]
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
            if rep:  # the first step of each warms up
                times[name].append(time.perf_counter() - t0)
    row = {name: 1000 * float(np.median(v)) for name, v in times.items()}
    row.update({"speed-up": row["contiguous"] / row["channels-last"], "batch": batch})
    return row


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--batches", type=_batches, default=[1, 64, 256], help="batch sizes to time the encoders at")
    ap.add_argument("--repeat", type=int, default=15, help="timed calls per encoder and batch size")
    ap.add_argument("--system-envs", type=int, default=64, help="episodes in the remote POMDP step (training's 64)")
    ap.add_argument("--system-steps", type=int, default=150, help="timed steps of the remote POMDP per encoder")
    ap.add_argument("--decode-batch", type=int, default=100,
                    help="messages per decoder call (evaluation's 100 episodes)")
    ap.add_argument("--vqvae-batch", type=int, default=64, help="frame pairs per VQ-VAE training step (training's 64)")
    ap.add_argument("--threads", type=int, default=2, help="torch threads (training uses 2)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--json", type=Path, default=None, help="also write the numbers here")
    args = ap.parse_args()
    if (args.repeat < 3 or args.system_steps < 10 or args.system_envs < 1 or args.decode_batch < 1
            or args.vqvae_batch < 1):
        ap.error("--repeat must be >= 3, --system-steps >= 10, --system-envs >= 1, --decode-batch >= 1, "
                 "--vqvae-batch >= 1")

    from dfc_ros import checkpoint, models_registry
    from dfc_ros.agents.robot import Robot
    from dfc_ros.codec.vqvae import LEVELS, load_vqvae
    from dfc_ros.envs.remote_pomdp import CameraCartPole, FeatureLink
    from dfc_ros.envs.system import RemoteSystem

    checkpoint.set_threads(args.threads)
    vq = load_vqvae(models_registry.vqvae_path())
    vq.eval()
    links = {"dense": FeatureLink(vq, background_encoder=False), "background": FeatureLink(vq)}
    rng = np.random.default_rng(args.seed)
    result: dict = {"encoder_ms": {}, "index_mismatches": 0, "indices_compared": 0}
    for batch in args.batches:
        env = CameraCartPole(batch, args.seed)
        times: dict[str, list[float]] = {name: [] for name in links}
        for rep in range(args.repeat + 1):
            for _ in range(int(rng.integers(1, 8))):  # a new set of states each repeat
                env.step(rng.integers(0, 2, batch))
            z = {}
            for name, link in (links.items() if rep % 2 else reversed(links.items())):
                t0 = time.perf_counter()
                z[name] = link.encode_frames(env.prev_frame, env.frame)
                if rep:  # the first call of each warms up
                    times[name].append(time.perf_counter() - t0)
            for bits in LEVELS:
                book = vq.codebook(bits)
                result["index_mismatches"] += int((book.indices(z["dense"]) != book.indices(z["background"])).sum())
                result["indices_compared"] += z["dense"].shape[0] * z["dense"].shape[1]
        row = {name: 1000 * float(np.median(v)) for name, v in times.items()}
        row["speed-up"] = row["dense"] / row["background"]
        result["encoder_ms"][str(batch)] = row
        print(f"batch {batch:4d}: dense {row['dense']:7.2f} ms  background {row['background']:7.2f} ms  "
              f"x{row['speed-up']:.2f}")

    robot = Robot.load(models_registry.robot_path("robust"))
    systems = {name: RemoteSystem(args.system_envs, args.seed + 1, vq, robot) for name in links}
    for name, system in systems.items():
        system.link = links[name]
    step_times: dict[str, list[float]] = {name: [] for name in systems}
    block = 10
    for start in range(0, args.system_steps + block, block):  # the first block of each warms up
        for name, system in systems.items():
            t0 = time.perf_counter()
            for _ in range(block):
                system.observe()
                system.transmit(rng.integers(0, 7, args.system_envs))
            if start:
                step_times[name].append((time.perf_counter() - t0) / block)
    sys_row = {name: args.system_envs / float(np.median(v)) for name, v in step_times.items()}
    sys_row["speed-up"] = sys_row["background"] / sys_row["dense"]
    result["system_env_steps_per_second"] = sys_row
    print(f"remote POMDP, {args.system_envs} episodes: dense {sys_row['dense']:.0f} env steps/s  "
          f"background {sys_row['background']:.0f}  x{sys_row['speed-up']:.2f}")
    print(f"codeword indices that differ: {result['index_mismatches']} of {result['indices_compared']}")

    dec_times: dict[str, list[float]] = {"nn.ConvTranspose2d": [], "blocks": []}
    zq = vq.codebook(max(LEVELS)).lookup(torch.from_numpy(rng.integers(0, 2 ** max(LEVELS), (args.decode_batch, 8))))
    decoders = {"nn.ConvTranspose2d": lambda: torch.sigmoid(vq.decoder(zq)), "blocks": lambda: vq.decode(zq)}
    with torch.no_grad():
        for rep in range(args.repeat + 1):
            for name, f in (decoders.items() if rep % 2 else reversed(decoders.items())):
                t0 = time.perf_counter()
                f()
                if rep:
                    dec_times[name].append(time.perf_counter() - t0)
        diff = float((decoders["blocks"]() - decoders["nn.ConvTranspose2d"]()).abs().max())
    dec_row = {name: 1000 * float(np.median(v)) for name, v in dec_times.items()}
    dec_row.update({"speed-up": dec_row["nn.ConvTranspose2d"] / dec_row["blocks"], "batch": args.decode_batch,
                    "max_pixel_difference": diff})
    result["decoder_ms"] = dec_row
    print(f"decoder, batch {args.decode_batch}: nn.ConvTranspose2d {dec_row['nn.ConvTranspose2d']:.1f} ms  "
          f"blocks {dec_row['blocks']:.1f} ms  x{dec_row['speed-up']:.2f}  (largest pixel difference {diff:.1e})")

    from dfc_ros.agents.recurrent import RecurrentActorCritic

    torch.manual_seed(args.seed)
    net = RecurrentActorCritic(75, 7)  # an observer's input and actions
    t_len, envs = 64, 8  # one PPO minibatch (PPOConfig: 64 steps, 64 envs / 8 minibatches)
    x, state = torch.randn(t_len, envs, 75), net.initial_state(envs)

    def stepwise() -> None:
        h, c = state
        outs = []
        for t in range(t_len):
            keep = (1.0 - starts[t]).view(1, -1, 1)
            out, (h, c) = net.trunk.lstm(x[t:t + 1], (h * keep, c * keep))
            outs.append(out)
        f = net.trunk.fc(torch.relu(torch.cat(outs)))
        (net.policy(f).square().sum() + net.value(f).sum()).backward()

    def spans() -> None:
        logits, value, _ = net.sequence(x, state, starts)
        (logits.square().sum() + value.sum()).backward()

    result["sequence_ms"] = {}
    for episode_len in (30, 300):  # early training (short episodes) and later
        gen = torch.Generator().manual_seed(episode_len)
        starts = (torch.rand(t_len, envs, generator=gen) < 1 / episode_len).float()
        seq_times: dict[str, list[float]] = {"per step": [], "spans": []}
        for rep in range(args.repeat + 1):
            pair = (("per step", stepwise), ("spans", spans))
            for name, f in pair if rep % 2 else pair[::-1]:
                t0 = time.perf_counter()
                f()
                if rep:
                    seq_times[name].append(time.perf_counter() - t0)
        row = {name: 1000 * float(np.median(v)) for name, v in seq_times.items()}
        row.update({"speed-up": row["per step"] / row["spans"], "starts": int(starts.sum())})
        result["sequence_ms"][f"episodes ~{episode_len} steps"] = row
        print(f"PPO recurrent pass, {envs} x {t_len} steps, {row['starts']} episode starts: per step "
              f"{row['per step']:.1f} ms  spans {row['spans']:.1f} ms  x{row['speed-up']:.2f}")
    result["vqvae_train_step_ms"] = vqvae_train_step(args.vqvae_batch, args.repeat, args.seed)
    row = result["vqvae_train_step_ms"]
    print(f"VQ-VAE training step, batch {args.vqvae_batch}: contiguous {row['contiguous']:.0f} ms  "
          f"channels-last {row['channels-last']:.0f} ms  x{row['speed-up']:.2f}")
    result.update(machine=platform.machine(), torch_threads=torch.get_num_threads(),
                  command="bench/training_speed.py " + " ".join(
                      f"--{k.replace('_', '-')} {','.join(map(str, v)) if isinstance(v, list) else v}"
                      for k, v in vars(args).items() if k != "json"))
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(result, indent=2) + "\n")


if __name__ == "__main__":
    main()
