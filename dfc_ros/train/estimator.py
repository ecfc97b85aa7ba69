"""Train the Level B estimator: supervised LSTM regression from robot-side messages to the state.

Data: episodes of the remote POMDP with the robust robot acting (sampled, for state
diversity) and the robust robot's random training channel (coarse and skipped messages), so
the estimator sees every codebook and every age of information. Loss: MSE in raw state units.
"""

from __future__ import annotations

import time
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import torch
from tqdm import tqdm

from dfc_ros import checkpoint
from dfc_ros.agents.estimator import Estimator, EstimatorSpec
from dfc_ros.agents.robot import Robot
from dfc_ros.codec.vqvae import VQVAE
from dfc_ros.envs.remote_pomdp import FeatureLink
from dfc_ros.envs.system import RemoteSystem
from dfc_ros.train.robot import Channel


@dataclass
class EstimatorConfig:
    hidden: int = 64  # LSTM size
    seed: int = 0  # data / torch seed
    num_envs: int = 32  # parallel episodes while collecting
    chunk_steps: int = 128  # steps per training sequence
    chunks: int = 40  # sequences of num_envs episodes collected (40 x 32 x 128 = 164k steps)
    test_chunks: int = 4  # held-out sequences
    epochs: int = 30  # passes over the collected data
    lr: float = 1e-3  # Adam learning rate (cosine-decayed)
    max_skip: float = 0.7  # channel: per-episode skip probability ~ U(0, max_skip)
    threads: int = 2  # torch threads
    vqvae: str = str(checkpoint.MODELS_DIR / "vqvae")  # VQ-VAE checkpoint
    robot_path: str = str(checkpoint.MODELS_DIR / "robot_robust")  # robot that drives the episodes
    out: str = str(checkpoint.MODELS_DIR / "estimator")  # checkpoint path


@torch.no_grad()
def collect(cfg: EstimatorConfig, vq: VQVAE, robot: Robot, chunks: int, seed: int):
    system = RemoteSystem(cfg.num_envs, seed, vq, robot, robot_greedy=False)
    rng = np.random.default_rng(seed)
    channel = Channel("robust", cfg.num_envs, cfg.max_skip, rng)
    xs, ys, starts = [], [], []
    first = np.ones(cfg.num_envs, bool)
    for _ in tqdm(range(chunks), desc="estimator data", mininterval=10):
        cx, cy, cs = [], [], []
        for _ in range(cfg.chunk_steps):
            system.observe()
            res = system.transmit(channel.bits(first).numpy())
            cx.append(system.robot.receiver.features(True).clone())
            cy.append(torch.as_tensor(res.state, dtype=torch.float32))
            cs.append(torch.as_tensor(first, dtype=torch.float32))
            channel.reset(res.done)
            first = res.done
        cs[0] = torch.ones(cfg.num_envs)  # every sequence starts from a zero memory
        xs.append(torch.stack(cx))
        ys.append(torch.stack(cy))
        starts.append(torch.stack(cs))
    return torch.stack(xs), torch.stack(ys), torch.stack(starts)  # (C, T, N, ...)


def mse_on(est: Estimator, x, y, s) -> float:
    with torch.no_grad():
        total = 0.0
        for c in range(len(x)):
            pred, _ = est.sequence(x[c], est.net.initial_state(x.shape[2]), s[c])
            total += float((pred - y[c]).pow(2).mean())
    return total / len(x)


def train(cfg: EstimatorConfig) -> dict:
    checkpoint.set_threads(cfg.threads)
    torch.manual_seed(cfg.seed)
    vq = VQVAE()
    checkpoint.load(vq, Path(cfg.vqvae))
    robot = Robot.load(Path(cfg.robot_path))
    t0 = time.perf_counter()
    x, y, s = collect(cfg, vq, robot, cfg.chunks, cfg.seed)
    tx, ty, ts = collect(cfg, vq, robot, cfg.test_chunks, cfg.seed + 1000)
    est = Estimator(EstimatorSpec(cfg.hidden))
    est.net.trunk.set_input_norm(*FeatureLink(vq).feature_stats(seed=cfg.seed))
    opt = torch.optim.Adam(est.parameters(), lr=cfg.lr)
    sched = torch.optim.lr_scheduler.CosineAnnealingLR(opt, cfg.epochs * len(x))
    log = []
    for epoch in tqdm(range(cfg.epochs), desc="estimator", mininterval=10):
        for c in torch.randperm(len(x)).tolist():
            pred, _ = est.sequence(x[c], est.net.initial_state(x.shape[2]), s[c])
            loss = (pred - y[c]).pow(2).mean()
            opt.zero_grad(set_to_none=True)
            loss.backward()
            torch.nn.utils.clip_grad_norm_(est.parameters(), 1.0)
            opt.step()
            sched.step()
        log.append({"epoch": epoch, "train_mse": float(loss.detach()), "test_mse": mse_on(est, tx, ty, ts)})
    metrics = {"test_state_mse": log[-1]["test_mse"], "train_seconds": time.perf_counter() - t0}
    checkpoint.save(est, Path(cfg.out), asdict(cfg), metrics, log=log)
    return metrics
