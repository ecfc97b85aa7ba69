"""Train the neural image codec (``codec/neural.py``) for one rate-distortion trade-off.

Data: camera frames rendered from the states of random-policy episodes (``sim/episodes.py``,
the VQ-VAE's data, read from its MCAP bag when one is given). The codec is fully
convolutional, so it trains on crops (``crop_height x crop_width``, placed around the cart and pole with
probability ``object_crops``, elsewhere otherwise) and codes whole frames: full 160x360
frames cost ~7x more per step on this CPU. Loss, as CompressAI's
``RateDistortionLoss``: ``lmbda * 255^2 * MSE + bits per pixel`` (rate from the learnt
density under additive uniform noise). Reports the real coded size (range coder) and PSNR
on held-out frames.
"""

from __future__ import annotations

import time
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import torch
from tqdm import tqdm

from dfc_ros import checkpoint, models_registry
from dfc_ros.codec.neural import NeuralCodec, NeuralCodecSpec
from dfc_ros.codec.vqvae import psnr
from dfc_ros.sim.episodes import Transitions, collect_random
from dfc_ros.sim.render import DEFAULT_CAMERA


@dataclass
class NeuralCodecConfig:
    lmbda: float = 0.004  # distortion weight: larger = more bytes, better images
    channels: int = 32  # N: hidden width
    latent: int = 32  # M: latent channels
    seed: int = 0  # torch / sampling seed
    data_seed: int = 1  # seed of the random-policy episodes (the VQ-VAE's)
    n_frames: int = 20_000  # training frames
    test_frames: int = 256  # held-out frames (data_seed + 1000)
    steps: int = 3_000  # optimizer steps
    batch_size: int = 16  # crops per step
    crop_height: int = 96  # training crop rows (a multiple of 16)
    crop_width: int = 128  # training crop columns (a multiple of 16)
    object_crops: float = 0.75  # fraction of crops placed over the cart and pole
    lr: float = 1e-3  # Adam learning rate, cosine-decayed to 5 %
    threads: int = 2  # torch intra-op threads
    out: str = ""  # checkpoint path; default models/neural_codec_lmbda<lmbda>


def default_path(lmbda: float) -> Path:
    return models_registry.model_path(models_registry.neural_codec_name(lmbda))


def frames(data: Transitions, idx: np.ndarray) -> np.ndarray:
    return DEFAULT_CAMERA.render_batch(data.state[idx])


def crops(data: Transitions, idx: np.ndarray, size: tuple[int, int], object_frac: float,
          rng: np.random.Generator) -> np.ndarray:
    """Crops of the rendered frames: most over the cart and pole (the only detail there is),
    some anywhere (the background and track must be coded too)."""
    cam = DEFAULT_CAMERA
    full = cam.render_batch(data.state[idx])
    ch, cw = size
    out = np.empty((len(idx), ch, cw), np.uint8)
    track_y = int(cam.track_row_frac * cam.height)
    for k, i in enumerate(idx):
        if rng.random() < object_frac:
            cx = data.state[i, 0] * cam.scale + cam.width / 2 + rng.uniform(-cw / 3, cw / 3)
            left = int(np.clip(cx - cw / 2, 0, cam.width - cw))
            top = int(np.clip(track_y + 16 - ch + rng.integers(-8, 9), 0, cam.height - ch))
        else:
            left, top = int(rng.integers(0, cam.width - cw + 1)), int(rng.integers(0, cam.height - ch + 1))
        out[k] = full[k, top : top + ch, left : left + cw]
    return out


def evaluate_codec(codec: NeuralCodec, test: np.ndarray) -> dict:
    codec.eval()
    decoded, sizes = codec.roundtrip_batch(test)
    recon, target = (torch.from_numpy(f).float().mul_(1.0 / 255.0) for f in (decoded, test))
    return {"bytes_per_frame": float(sizes.mean()), "psnr_db": float(psnr(recon, target).mean())}


def train(cfg: NeuralCodecConfig, data: Transitions | None = None, test: Transitions | None = None) -> dict:
    checkpoint.set_threads(cfg.threads)
    torch.manual_seed(cfg.seed)
    rng = np.random.default_rng(cfg.seed)
    out = Path(cfg.out or default_path(cfg.lmbda))
    data = data if data is not None else collect_random(cfg.n_frames, cfg.data_seed)
    test = test if test is not None else collect_random(cfg.test_frames, cfg.data_seed + 1000)
    test_frames = frames(test, np.arange(min(cfg.test_frames, len(test))))
    codec = NeuralCodec(NeuralCodecSpec(cfg.channels, cfg.latent))
    opt = torch.optim.Adam(codec.parameters(), lr=cfg.lr)
    sched = torch.optim.lr_scheduler.CosineAnnealingLR(opt, cfg.steps, eta_min=0.05 * cfg.lr)
    log = []
    t0 = time.perf_counter()
    bar = tqdm(range(cfg.steps), desc=f"neural codec lambda={cfg.lmbda:g}", mininterval=10)
    codec.train()
    for step in bar:
        idx = rng.integers(len(data), size=cfg.batch_size)
        x = torch.from_numpy(crops(data, idx, (cfg.crop_height, cfg.crop_width), cfg.object_crops, rng)).float()
        x = x.unsqueeze(1).mul_(1.0 / 255.0)
        recon, bpp = codec(x)
        mse = torch.mean((recon - x) ** 2)
        loss = cfg.lmbda * 255**2 * mse + bpp
        opt.zero_grad()
        loss.backward()
        torch.nn.utils.clip_grad_norm_(codec.parameters(), 1.0)
        opt.step()
        sched.step()
        if step % 50 == 0 or step == cfg.steps - 1:
            psnr = float(-10 * torch.log10(mse.detach().clamp_min(1e-10)))
            log.append({"step": step, "loss": loss.item(), "bpp": bpp.item(), "psnr_db": psnr})
            bar.set_postfix(bpp=f"{bpp.item():.4f}", psnr=f"{psnr:.1f}")
    metrics = {"train_seconds": time.perf_counter() - t0, **evaluate_codec(codec, test_frames)}
    checkpoint.save(codec, out, {**asdict(cfg), "out": str(out)}, metrics, log=log)
    return metrics

