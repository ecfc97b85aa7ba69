"""Greedy evaluation of the image-codec baselines: a robot of variant ``jpeg`` on the decoded
frames of one codec setting, on the same fresh episodes as ``evaluate.py``. The setting is a
JPEG one (``codec/jpeg.py``: scale, quality, gray levels; scheme ``jpeg``) or, with
``neural_codec``, a trained neural codec (``codec/neural.py``; scheme ``neural-codec``).

Reports the same control figures as ``evaluate.py`` (``mean_episode_length``, RMSDs) plus
``bytes_per_step`` (the real encoded sizes; one frame per step) and ``psnr_db`` of the decoded
frame vs the camera frame. ``avg_bits_per_step`` = 8 x bytes and ``avg_bits_per_feature`` =
bits per step / 8, the VQ schemes' scale (a VQ message is 8 features x bits), so the image
codecs sit on the same axes as they do in the table and the Pareto statements.
"""

from __future__ import annotations

import time
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import torch

from dfc_ros import checkpoint, models_registry
from dfc_ros.agents.robot import Robot
from dfc_ros.codec import jpeg
from dfc_ros.codec.neural import NeuralSetting
from dfc_ros.codec.vqvae import load_vqvae, psnr
from dfc_ros.envs.image_link import ImageLink, ImageSetting
from dfc_ros.envs.remote_pomdp import CameraCartPole


@dataclass
class ImageEvalConfig:
    scale: float = 0.25  # resize factor per side
    quality: int = 30  # JPEG quality 1..100
    gray_levels: int = 256  # gray levels kept before encoding
    neural_codec: str = ""  # neural codec checkpoint: evaluate it instead of the JPEG setting
    episodes: int = 100  # test episodes
    seed: int = 10_000  # episode seed (training uses seeds < 1000)
    # robot trained on decoded JPEG frames
    robot: str = str(models_registry.model_path(models_registry.robot_name("jpeg")))
    vqvae: str = str(models_registry.vqvae_path())  # its (frozen) perception encoder
    threads: int = 2  # torch threads


def _unit(frames: np.ndarray) -> torch.Tensor:
    return torch.from_numpy(frames).float().mul_(1.0 / 255.0)


def evaluate_image_codec(cfg: ImageEvalConfig) -> dict:
    checkpoint.set_threads(cfg.threads)
    setting: ImageSetting = (NeuralSetting.load(cfg.neural_codec) if cfg.neural_codec
                             else jpeg.JpegSetting(cfg.scale, cfg.quality, cfg.gray_levels))
    torch.manual_seed(cfg.seed)
    vq = load_vqvae(Path(cfg.vqvae))
    robot = Robot.load(Path(cfg.robot))
    if robot.spec.variant != "jpeg":
        raise ValueError(f"{cfg.robot} is a {robot.spec.variant!r} robot; an image-codec baseline needs a 'jpeg' one")
    n = cfg.episodes
    env = CameraCartPole(n, cfg.seed)
    link = ImageLink(vq, n, env.camera.height, env.camera.width)
    settings = [setting] * n
    state = robot.net.initial_state(n)
    first = np.ones(n, bool)
    active = np.ones(n, bool)
    length = np.zeros(n, np.int64)
    sums = {"bytes": 0.0, "psnr": 0.0, "x2": 0.0, "th2": 0.0}
    steps = 0
    t0 = time.perf_counter()
    with torch.no_grad():
        while active.any():
            frame = env.frame  # used before env.step, which draws the next frame over an old one
            x = link.receive(frame, first, settings)
            logits, _value, state = robot.net.step(x, state)
            action = logits.argmax(-1).numpy()
            a = active
            sums["psnr"] += float(psnr(_unit(link.last[a]), _unit(frame[a])).sum())
            sums["bytes"] += float(link.sizes[a].sum())
            sums["x2"] += float((env.state[a, 0] ** 2).sum())
            sums["th2"] += float((env.state[a, 2] ** 2).sum())
            steps += int(a.sum())
            length[a] += 1
            _reward, term, trunc = env.step(action)
            done = term | trunc
            keep = torch.as_tensor(~done).float().view(1, -1, 1)
            state = (state[0] * keep, state[1] * keep)
            first = done
            active = active & ~done
    bytes_per_step = sums["bytes"] / steps
    return {
        "scheme": "neural-codec" if cfg.neural_codec else "jpeg",
        "setting": setting.name,
        "episodes": n,
        "seed": cfg.seed,
        "mean_episode_length": float(length.mean()),
        "sem_episode_length": float(length.std(ddof=1) / np.sqrt(n)) if n > 1 else 0.0,
        "bytes_per_step": bytes_per_step,
        "avg_bits_per_step": 8 * bytes_per_step,
        "avg_bits_per_feature": bytes_per_step,  # bits per step / 8: the VQ schemes' scale
        "psnr_db": sums["psnr"] / steps,
        "rmsd_angle": float(np.sqrt(sums["th2"] / steps)),
        "rmsd_position": float(np.sqrt(sums["x2"] / steps)),
        "eval_seconds": time.perf_counter() - t0,
        "config": asdict(cfg),
    }
