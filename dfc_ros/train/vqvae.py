"""Train the VQ-VAE ensemble: encoder + decoder + 6-bit codebook jointly, then the 5-, 4-, 3-,
2- and 1-bit codebooks on the frozen encoder (k-means on its latents); with ``joint_levels`` all
six codebooks are trained with the encoder and decoder.

Data: frame pairs rendered from the states of random-policy episodes (``sim/episodes.py``),
read from an MCAP bag written by ``dfc collect`` or generated from the same seed in memory.
"""

from __future__ import annotations

import json
import math
import time
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F
from tqdm import tqdm

from dfc_ros import checkpoint, models_registry
from dfc_ros.codec.scene import SceneDecoder, window_mse
from dfc_ros.codec.vqvae import DECODERS, EMBED_DIM, LEVELS, MAX_BITS, VQVAE, Codebook, fit_codebook, perplexity, psnr
from dfc_ros.sim.cartpole import POLE_HALF_LENGTH
from dfc_ros.sim.episodes import Transitions, collect_random, collect_training, upright_action
from dfc_ros.sim.render import DEFAULT_CAMERA, stack_observation


@dataclass
class VQVAEConfig:
    seed: int = 0  # torch / sampling seed
    data_seed: int = 1  # seed of the random-policy episodes (when no bag is given)
    # share of the training pairs from near-upright episodes of a noisy balancing controller
    # (sim/episodes.py: collect_upright), so the coarse words resolve the states control needs; 0 = the paper's data
    upright_share: float = 0.0
    n_transitions: int = 50_000  # frame pairs in the training set (the paper's D)
    test_transitions: int = 2_000  # held-out frame pairs (collected with data_seed + 1000)
    steps: int = 2_000  # optimizer steps in all (warm-up + joint 6-bit phase)
    warmup_steps: int = 300  # first steps train a plain autoencoder (no quantizer), then k-means init
    batch_size: int = 64  # frame pairs per step
    lr: float = 1e-3  # Adam learning rate (the paper's alpha_enc), cosine-decayed to 5 %
    commitment: float = 0.25  # commitment loss weight
    fg_weight: float = 0.0  # extra loss weight on cart/pole pixels (0 = the paper's plain loss)
    state_weight: float = 1.0  # weight of the auxiliary state regression from the quantized features (0 = paper)
    dead_threshold: float = 0.05  # codewords whose EMA usage per step falls below this are reset
    ema_decay: float = 0.99  # codebook EMA decay
    dead_reset_every: int = 100  # steps between dead-codeword resets
    kmeans_samples: int = 20_000  # frame pairs whose latents fit the 1..5-bit codebooks
    kmeans_iters: int = 60  # Lloyd iterations per codebook
    threads: int = 2  # torch intra-op threads
    decoder: str = "conv"  # "conv" (the paper's transposed convs) or "scene" (parameters + soft rasterizer)
    image_weight: float = 1.0  # scene decoder: weight of its image loss (the batch's mean log MSE)
    scene_weight: float = 1.0  # scene decoder: weight of its x/theta regression on the true states of both frames
    edge_start: float = 1.0  # scene decoder: edge softness floor (px) at the start, annealed geometrically ...
    edge_end: float = 0.05  # ... to this at the last step
    # after warm-up every codebook is EMA-trained and each pair decoded through a random one (all
    # levels' decodes are trained); the lower codebooks are then not re-fitted at the end.
    joint_levels: bool = False
    top_level_share: float = 0.5  # joint_levels: share of pairs decoded through the 6-bit codebook (others: 1..5)
    # joint_levels: the state regression reads every codebook's features (mean of the 6 losses), not
    # only the one each pair is decoded through, so the 1- and 2-bit words keep the velocities a robot needs.
    state_all_levels: bool = False
    # weight of a binary cross-entropy from the same features (every codebook's with state_all_levels)
    # to the balancing PD law's push on the true state (sim/episodes.py: upright_action): the sign a
    # controller needs, which a regression of the state over the random episodes' range hardly weighs
    # near upright (0 = none; a deviation: the paper has no state head)
    control_weight: float = 0.0
    # the PD-push cross-entropy reads the features of the codebooks up to this many bits only (the
    # 6-bit words carry the state anyway; the coarse ones are where a controller lacks the sign)
    control_max_bits: int = MAX_BITS
    time_budget_s: float = 0.0  # >0: training also ends when this much wall time is spent (schedules follow it)
    eval_every: int = 0  # steps between learning-curve points (held-out PSNR per codebook; 0 = none)
    eval_transitions: int = 500  # held-out frame pairs of each learning-curve point
    eval_kmeans_samples: int = 2_000  # frame pairs whose latents fit the lower codebooks at a curve point
    curve_out: str = ""  # learning-curve results JSON, rewritten at every point ("" = only the checkpoint's)
    # train the convs channels-last: oneDNN's faster layout here, another float rounding (docs/pipeline.md).
    channels_last: bool = True
    out: str = str(models_registry.vqvae_path())  # checkpoint path (without suffix)

    @property
    def state_head_trained(self) -> bool:
        """Whether the auxiliary state head has a loss (its regression or the PD push's)."""
        return self.state_weight > 0 or self.control_weight > 0


def observations(data: Transitions, idx: np.ndarray,
                 layout: torch.memory_format = torch.contiguous_format) -> torch.Tensor:
    """The frame pairs of transitions ``idx`` as ``(N, 2, H, W)`` in [0, 1], stored in ``layout``
    (channels-last is stacked so directly: the same values without a conversion copy)."""
    cam = DEFAULT_CAMERA
    prev, cur = cam.render_batch(data.prev_state[idx]), cam.render_batch(data.state[idx])
    if layout != torch.channels_last:
        return torch.from_numpy(stack_observation(prev, cur))
    pairs = np.stack([prev, cur], axis=-1).astype(np.float32)  # (N, H, W, 2)
    pairs *= 1.0 / 255.0  # as stack_observation scales
    return torch.from_numpy(pairs).permute(0, 3, 1, 2)


@torch.no_grad()
def latents(model: VQVAE, data: Transitions, n: int, batch: int = 256) -> torch.Tensor:
    out = []
    for start in range(0, min(n, len(data)), batch):
        idx = np.arange(start, min(start + batch, n, len(data)))
        out.append(model.encode(observations(data, idx)))
    return torch.cat(out)


def head(data: Transitions, n: int) -> Transitions:
    """The first ``n`` transitions."""
    return Transitions(episode=data.episode[:n], step=data.step[:n], prev_state=data.prev_state[:n],
                       state=data.state[:n], action=data.action[:n])


@torch.no_grad()
def evaluate(model: VQVAE, data: Transitions, batch: int = 256, books: Sequence[Codebook] | None = None) -> dict:
    """PSNR (dB) and perplexity of every codebook on ``data`` (the model's, or ``books`` for levels 1..6)."""
    books = books if books is not None else model.levels
    metrics: dict = {}
    sums = {b: 0.0 for b in LEVELS}
    idx_all: dict[int, list[torch.Tensor]] = {b: [] for b in LEVELS}
    for start in range(0, len(data), batch):
        idx = np.arange(start, min(start + batch, len(data)))
        obs = observations(data, idx)
        z = model.encode(obs)
        for b in LEVELS:
            cb = books[b - 1]
            ids = cb.indices(z)
            sums[b] += float(psnr(model.decode(cb.lookup(ids)), obs).sum())
            idx_all[b].append(ids)
    for b in LEVELS:
        metrics[f"psnr_db_{b}bit"] = sums[b] / len(data)
        metrics[f"perplexity_{b}bit"] = perplexity(torch.cat(idx_all[b]), 2**b)
    return metrics


class StateHead(torch.nn.Module):
    """Training aid only: regresses the standardised state from the 64 quantized feature numbers.

    Reconstruction alone, at the few epochs this CPU affords (the paper: 100 epochs of 50k
    pairs), leaves the pole angle out of the quantized code (bench/latent_probe.py: R^2 of theta
    ~0.2 at 6 bits), and a robot cannot balance on x alone. The gradient of this head pushes
    the angle and the velocities into the codewords; the head itself is not shipped.
    """

    def __init__(self, hidden: int = 128, control: bool = False):
        super().__init__()
        # with ``control``, a fifth output: the logit of the PD law's push (VQVAEConfig.control_weight)
        self.net = torch.nn.Sequential(torch.nn.Linear(64, hidden), torch.nn.ReLU(),
                                       torch.nn.Linear(hidden, 5 if control else 4))

    def forward(self, zq: torch.Tensor) -> torch.Tensor:
        return self.net(zq.flatten(1))


FOREGROUND_LEVEL = 0.3  # pixels above this are cart or pole (the track line is 60/255)


def reconstruction_loss(logits: torch.Tensor, obs: torch.Tensor, fg_weight: float = 0.0) -> torch.Tensor:
    """Binary cross-entropy on the [0, 1] pixels, cart and pole pixels weighted ``1 + fg_weight``.

    Plain MSE on these mostly-black frames stalls at predicting the background, and even BCE
    leaves the pole (~1 % of the pixels) out of the code: the decoder draws it upright whatever
    the angle. Weighting the pixels that are foreground in the target *or* in the reconstruction
    makes the angle worth encoding (weighting the target alone pays for painting every angle).
    """
    if fg_weight == 0.0:
        return F.binary_cross_entropy_with_logits(logits, obs)
    level = math.log(FOREGROUND_LEVEL / (1 - FOREGROUND_LEVEL))
    fg = (obs > FOREGROUND_LEVEL) | (logits.detach() > level)
    weight = 1.0 + fg_weight * fg.float()
    return F.binary_cross_entropy_with_logits(logits, obs, weight=weight) / weight.mean()


def set_layout(model: VQVAE, channels_last: bool) -> torch.memory_format:
    """Puts the encoder's and decoder's convs in the training layout (``VQVAEConfig.channels_last``)
    and returns it, for the batches too."""
    layout = torch.channels_last if channels_last else torch.contiguous_format
    # The same function, another float rounding. (Module.to takes memory_format; its typed overloads do not.)
    model.encoder.to(memory_format=layout)  # type: ignore[call-overload]
    model.decoder.to(memory_format=layout)  # type: ignore[call-overload]
    return layout


def scene_loss(decoder: SceneDecoder, zq: torch.Tensor, obs: torch.Tensor, scene_target: torch.Tensor,
               cfg: VQVAEConfig) -> tuple[torch.Tensor, torch.Tensor]:
    """The scene decoder's loss: mean over the batch of log MSE (what PSNR averages: every frame's
    error counts relative to its own) plus ``scene_weight`` x the regression of the drawn frames'
    cart and pole-tip x on the true ones (from the true x/theta ``(N, 2, 2)``), which places the
    cart while the image loss cannot see it (the drawn window misses it). Returns (loss, per-sample MSE)."""
    raw = decoder.raw(zq)
    p = decoder.from_raw(raw)
    win, col0 = decoder.windows(p)
    mse = window_mse(decoder.geo, win, col0, obs)
    loss = cfg.image_weight * torch.log(mse + 1e-6).mean()
    if cfg.scene_weight > 0:
        x, theta = scene_target[..., 0], scene_target[..., 1]
        target = torch.stack([x, x + 2 * POLE_HALF_LENGTH * torch.sin(theta)], -1)  # cart and pole tip x
        scale = decoder.scale[:2]
        loss = loss + cfg.scene_weight * F.mse_loss(raw[..., :2] / scale, target / scale)
    return loss, mse


def step_loss(model: VQVAE, state_head: torch.nn.Module, obs: torch.Tensor, state_target: torch.Tensor,
              cfg: VQVAEConfig, warmup: bool, scene_target: torch.Tensor | None = None
              ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor | None]:
    """One batch's loss (warm-up: a plain autoencoder; then through the 6-bit codebook with the
    straight-through estimator and commitment): (loss, reconstruction MSE, indices, latents, state
    loss). ``scene_target``: the frames' true (x, theta) ``(N, 2, 2)``, for the scene decoder.
    ``state_target``: the standardised state ``(N, 4)``, with ``control_weight`` and a fifth column,
    the PD law's push (0 / 1)."""
    state_head_input: torch.Tensor | None = None  # state_all_levels: every level's features
    row_bits: torch.Tensor | None = None  # the codebook bits of each state-head input row (None: 6 bits)
    if warmup:
        z = model.encode(obs)
        zq_st, commit, idx = z, torch.zeros(()), model.codebook(MAX_BITS).indices(z.detach())
    elif cfg.joint_levels:
        z = model.encoder(obs)
        idx_levels = torch.stack([cb.indices(z.detach()) for cb in model.levels], 1)  # (N, 6, F)
        lower = torch.randint(0, len(LEVELS) - 1, (len(z),))
        pick = torch.where(torch.rand(len(z)) < cfg.top_level_share, len(LEVELS) - 1, lower)
        table = torch.cat([cb.embedding for cb in model.levels])
        first = torch.tensor([0, *[cb.size for cb in model.levels]]).cumsum(0)[:-1]
        zq_all = table[idx_levels + first.view(1, -1, 1)]  # (N, 6, F, D): every level's features
        zq = zq_all[torch.arange(len(z)), pick]  # (N, F, D): the level each pair is decoded through
        commit = cfg.commitment * F.mse_loss(z, zq)
        zq_st = z + (zq - z).detach()
        idx = idx_levels  # every level's indices: each codebook's EMA update
        row_bits = pick + 1
        if cfg.state_all_levels and cfg.state_head_trained:
            # (N * 6, F, D), straight-through; the targets are repeated per level below
            state_head_input = (z.unsqueeze(1) + (zq_all - z.unsqueeze(1)).detach()).flatten(0, 1)
            row_bits = torch.arange(1, len(LEVELS) + 1).repeat(len(z))
    else:
        zq_st, commit, idx, z = model.forward_train(obs, MAX_BITS, cfg.commitment)
    if isinstance(model.decoder, SceneDecoder):
        if scene_target is None:
            raise ValueError("the scene decoder trains on the frames' true (x, theta): pass scene_target")
        loss, mse = scene_loss(model.decoder, zq_st, obs, scene_target, cfg)
        loss = loss + commit
        recon_mse = mse.detach().mean()
    else:
        logits = model.decoder(zq_st)
        loss = reconstruction_loss(logits, obs, cfg.fg_weight) + commit
        with torch.no_grad():
            recon_mse = F.mse_loss(torch.sigmoid(logits), obs)
    state_loss = None
    if cfg.state_head_trained:
        if state_head_input is None:
            pred, target = state_head(zq_st), state_target
        else:
            pred, target = state_head(state_head_input), state_target.repeat_interleave(len(LEVELS), 0)
        state_loss = F.mse_loss(pred[:, :4], target[:, :4])
        loss = loss + cfg.state_weight * state_loss
        if cfg.control_weight > 0:  # the mean over the rows of codebooks up to control_max_bits (0 if none)
            bits = row_bits if row_bits is not None else torch.full((len(pred),), MAX_BITS)
            use = (bits <= cfg.control_max_bits).float()
            bce = F.binary_cross_entropy_with_logits(pred[:, 4], target[:, 4], weight=use, reduction="sum")
            loss = loss + cfg.control_weight * bce / use.sum().clamp(min=1.0)
    return loss, recon_mse, idx, z, state_loss


@torch.no_grad()
def curve_point(model: VQVAE, data: Transitions, test: Transitions, cfg: VQVAEConfig, joint: bool) -> dict:
    """One learning-curve point: held-out PSNR and perplexity per codebook on the first
    ``eval_transitions`` test pairs. The lower codebooks (and, before the joint phase, the 6-bit
    one) are fitted by k-means on the latents of ``eval_kmeans_samples`` training pairs, as the
    end of training fits them on more; the model's own codebooks are left as they are."""
    was_training, rng = model.training, torch.get_rng_state()  # Codebook() draws: training's draws stay the same
    model.eval()
    z = latents(model, data, cfg.eval_kmeans_samples).reshape(-1, EMBED_DIM)
    books = [model.codebook(b) if joint and (b == MAX_BITS or cfg.joint_levels) else Codebook(b) for b in LEVELS]
    for b, cb in zip(LEVELS, books):
        if cb is not model.codebook(b):
            fit_codebook(cb, z, cfg.kmeans_iters, seed=cfg.seed + b)
    out = evaluate(model, head(test, cfg.eval_transitions), books=books)
    model.train(was_training)
    torch.set_rng_state(rng)
    return out


def write_curve(path: str, cfg: VQVAEConfig, curve: list[dict]) -> None:
    """The learning curve as a results JSON (``eval/learning_curve.py`` plots it)."""
    if not path:
        return
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    from dataclasses import asdict

    Path(path).write_text(json.dumps({"config": asdict(cfg), "curve": curve}, indent=2) + "\n")


def train(cfg: VQVAEConfig, data: Transitions | None = None, test: Transitions | None = None) -> dict:
    if cfg.decoder not in DECODERS:
        raise ValueError(f"decoder must be one of {', '.join(DECODERS)}, got {cfg.decoder!r}")
    if not 1 <= cfg.control_max_bits <= MAX_BITS:
        raise ValueError(f"control_max_bits must be in 1..{MAX_BITS}, got {cfg.control_max_bits}")
    checkpoint.set_threads(cfg.threads)
    torch.manual_seed(cfg.seed)
    rng = np.random.default_rng(cfg.seed)
    data = data if data is not None else collect_training(cfg.n_transitions, cfg.data_seed, cfg.upright_share)
    test = test if test is not None else collect_random(cfg.test_transitions, cfg.data_seed + 1000)
    model = VQVAE(cfg.decoder)
    layout = set_layout(model, cfg.channels_last)
    cb = model.codebook(MAX_BITS)
    cb.decay = cfg.ema_decay
    state_head = StateHead(control=cfg.control_weight > 0)
    state_mean = torch.as_tensor(data.state.mean(0), dtype=torch.float32)
    state_std = torch.as_tensor(data.state.std(0), dtype=torch.float32)
    params = [*model.encoder.parameters(), *model.decoder.parameters(), *state_head.parameters()]
    opt = torch.optim.Adam(params, lr=cfg.lr)
    t0 = time.perf_counter()
    eval_s = 0.0  # time spent on learning-curve points, not counted in the curve's wall time

    def progress(step: int) -> float:
        """Fraction of training done: of the steps, or of the time budget when that runs out first."""
        done = step / cfg.steps
        if cfg.time_budget_s > 0:
            done = max(done, (time.perf_counter() - t0 - eval_s) / cfg.time_budget_s)
        return min(done, 1.0)

    sched = torch.optim.lr_scheduler.LambdaLR(  # cosine to 5 %
        opt, lambda s: 0.05 + 0.95 * 0.5 * (1 + math.cos(math.pi * progress(s))))
    bar = tqdm(range(cfg.steps), desc="vqvae 6-bit", mininterval=5)
    log: list[dict] = []
    curve: list[dict] = []
    steps_done = cfg.steps

    def add_point(done: int) -> None:
        nonlocal eval_s
        t = time.perf_counter()
        train_s = t - t0 - eval_s
        point = curve_point(model, data, test, cfg, joint=done > cfg.warmup_steps)
        dt = time.perf_counter() - t
        eval_s += dt
        curve.append({"step": done, "train_seconds": train_s, "eval_seconds": dt, **point})
        write_curve(cfg.curve_out, cfg, curve)
        bar.write(f"step {done}: " + " ".join(f"{b}b {point[f'psnr_db_{b}bit']:.2f}" for b in LEVELS))

    for step in bar:
        if cfg.eval_every and step % cfg.eval_every == 0:
            add_point(step)
        if step > 0 and progress(step) >= 1.0:  # the time budget is spent
            steps_done = step
            break
        batch = rng.integers(0, len(data), cfg.batch_size)
        obs = observations(data, batch, layout)
        if step == cfg.warmup_steps:
            # Codewords start on the k-means centres of the warmed-up latents: a VQ trained from
            # scratch on these sparse frames collapses onto two codewords.
            model.eval()
            warm = latents(model, data, 4_000).reshape(-1, 8)
            for b in LEVELS if cfg.joint_levels else (MAX_BITS,):
                fit_codebook(model.codebook(b), warm, 30, seed=cfg.seed + (b != MAX_BITS) * b)
                model.codebook(b).decay = cfg.ema_decay
            model.train()
        target = (torch.as_tensor(data.state[batch], dtype=torch.float32) - state_mean) / state_std
        if cfg.control_weight > 0:
            push = torch.as_tensor(upright_action(data.state[batch]), dtype=torch.float32)
            target = torch.cat([target, push[:, None]], 1)
        scene_target = torch.as_tensor(np.stack([data.prev_state[batch], data.state[batch]], 1)[..., [0, 2]],
                                       dtype=torch.float32)
        if isinstance(model.decoder, SceneDecoder):
            model.decoder.edge.fill_(cfg.edge_start * (cfg.edge_end / cfg.edge_start) ** progress(step + 1))
        loss, recon_mse, idx, z, state_loss = step_loss(model, state_head, obs, target, cfg,
                                                        step < cfg.warmup_steps, scene_target)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        sched.step()
        if step >= cfg.warmup_steps:
            updates = zip(model.levels, idx.unbind(1)) if cfg.joint_levels else [(cb, idx)]
            for book, ids in updates:
                book.ema_update(z.detach(), ids)
                if (step + 1) % cfg.dead_reset_every == 0:
                    book.reset_dead(z.detach(), cfg.dead_threshold)
            if cfg.joint_levels:
                idx = idx[:, -1]  # the 6-bit indices, for the log
        if step % 50 == 0:
            p = float(-10 * torch.log10(recon_mse))
            sl = float(state_loss.detach()) if state_loss is not None else None
            log.append({"step": step, "loss": float(loss.detach()), "psnr_db": p,
                        "perplexity": perplexity(idx, cb.size), "state_loss": sl})
            bar.set_postfix(psnr=f"{p:.2f}", perp=f"{log[-1]['perplexity']:.1f}", state=f"{sl or 0:.3f}")
    if isinstance(model.decoder, SceneDecoder):
        model.decoder.edge.fill_(cfg.edge_end)
    if cfg.eval_every:
        add_point(steps_done)
    joint_s = time.perf_counter() - t0 - eval_s
    model.to(memory_format=torch.contiguous_format)  # type: ignore[call-overload]  # what the checkpoint's users expect
    model.eval()
    if not cfg.joint_levels:
        z = latents(model, data, cfg.kmeans_samples).reshape(-1, 8)
        for b in LEVELS[:-1]:
            fit_codebook(model.codebook(b), z, cfg.kmeans_iters, seed=cfg.seed + b)
    metrics = evaluate(model, test)
    metrics.update(train_seconds=time.perf_counter() - t0 - eval_s, joint_seconds=joint_s, steps_done=steps_done)
    extra = {"curve": curve} if curve else {}
    checkpoint.save(model, Path(cfg.out), cfg, metrics, log=log, **extra)
    return metrics
