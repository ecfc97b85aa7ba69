"""Train the Level B estimator: supervised LSTM regression from robot-side messages to the state.

``train`` (the general estimator): episodes of the remote POMDP with the robust robot acting
(sampled, for state diversity) and the robust robot's random training channel (coarse and
skipped messages), so the estimator sees every codebook and every age of information.

``adapt`` (ours, beyond the paper): the general estimator fine-tuned on one sender's traffic,
the receiver adapted to the sender it actually listens to: the episodes a given observer (or
static codebook) and the greedy robust robot make, as at evaluation (other seeds). The observer
itself is unchanged (it was trained against the general estimator, and never sees the
estimate). Each scheme gets its own adapted estimator, the static baselines included, so the
comparison stays fair.

Loss: MSE in raw state units.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import torch
from tqdm import tqdm

from dfc_ros import checkpoint, models_registry
from dfc_ros.agents.estimator import Estimator, EstimatorInput, EstimatorSpec
from dfc_ros.agents.observer import Observer, ObserverRuntime, StaticObserver
from dfc_ros.agents.robot import Robot
from dfc_ros.codec.vqvae import MAX_BITS, VQVAE, load_vqvae
from dfc_ros.envs.remote_pomdp import FeatureLink
from dfc_ros.envs.system import RemoteSystem, StepResult
from dfc_ros.train.robot import Channel

Data = tuple[torch.Tensor, torch.Tensor, torch.Tensor]  # robot-side features, states, episode starts: (C, T, N, ...)


@dataclass
class EstimatorConfig:
    hidden: int = 64  # LSTM size
    actions: bool = True  # input includes the robot's previous action (ours; the shipped estimators have none)
    seed: int = 0  # data / torch seed
    num_envs: int = 32  # parallel episodes while collecting
    chunk_steps: int = 128  # steps per training sequence
    chunks: int = 40  # sequences of num_envs episodes collected (40 x 32 x 128 = 164k steps)
    test_chunks: int = 4  # held-out sequences
    epochs: int = 30  # passes over the collected data
    lr: float = 1e-3  # Adam learning rate (cosine-decayed)
    max_skip: float = 0.7  # channel: per-episode skip probability ~ U(0, max_skip)
    threads: int = 2  # torch threads
    vqvae: str = str(models_registry.vqvae_path())  # VQ-VAE checkpoint
    robot_path: str = str(models_registry.robot_path("robust"))  # robot that drives the episodes
    out: str = str(models_registry.estimator_path())  # checkpoint path


@dataclass
class AdaptConfig:
    observer: str = ""  # observer checkpoint whose traffic to adapt to ("" = static_bits)
    static_bits: int = -1  # or this fixed codebook 1..6
    init: str = str(models_registry.estimator_path())  # the general estimator to start from
    seed: int = 2000  # data seed (evaluation uses 10000; the general estimator 0 and 1000)
    num_envs: int = 32  # parallel episodes while collecting
    chunk_steps: int = 128  # steps per training sequence
    # sequences collected (82k steps) and passes over them: half the traffic of 40 x 8, the same held-out
    # MSE within ~1 % at half the cost (collecting is ~90 % of it; results/adapt_budget.json)
    chunks: int = 20
    test_chunks: int = 4  # held-out sequences
    epochs: int = 16
    lr: float = 3e-4  # Adam learning rate (cosine-decayed)
    threads: int = 2  # torch threads
    vqvae: str = str(models_registry.vqvae_path())  # VQ-VAE checkpoint
    robot_path: str = str(models_registry.robot_path("robust"))  # robot that acts (greedy, as at evaluation)
    out: str = ""  # checkpoint path (default: adapted_path of the observer / codebook)


def adapted_path(observer: str | Path = "", static_bits: int = -1, models_dir: Path = checkpoint.MODELS_DIR) -> Path:
    """``estimator_for_<observer file name>`` or ``estimator_for_static<v>``."""
    return models_registry.model_path(models_registry.adapted_estimator_name(observer, static_bits), models_dir)


@torch.no_grad()
def rollouts(system: RemoteSystem, chunks: int, chunk_steps: int,
             choose: Callable[[torch.Tensor, np.ndarray], np.ndarray], after: Callable[[StepResult], None], desc: str,
             actions: bool) -> Data:
    """``chunks`` sequences of ``chunk_steps`` steps of ``system``'s episodes, each sequence
    starting from a zero memory; ``choose(z, first)`` gives the step's codebook bits,
    ``after(result)`` sees every step; ``actions``: the inputs include the previous action."""
    first = np.ones(system.n, bool)
    inputs = EstimatorInput(system.n, actions)
    xs, ys, starts = [], [], []
    for _ in tqdm(range(chunks), desc=desc, mininterval=10):
        cx, cy, cs = [], [], []
        for _ in range(chunk_steps):
            z = system.observe()
            res = system.transmit(choose(z, first))
            after(res)
            cx.append(inputs.features(system.robot.receiver).clone())
            inputs.acted(res.action, res.done)
            cy.append(torch.as_tensor(res.state, dtype=torch.float32))
            cs.append(torch.as_tensor(first, dtype=torch.float32))
            first = res.done
        cs[0] = torch.ones(system.n)
        xs.append(torch.stack(cx))
        ys.append(torch.stack(cy))
        starts.append(torch.stack(cs))
    return torch.stack(xs), torch.stack(ys), torch.stack(starts)


def collect(cfg: EstimatorConfig, vq: VQVAE, robot: Robot, chunks: int, seed: int) -> Data:
    """The general estimator's data: sampled robot, random training channel."""
    system = RemoteSystem(cfg.num_envs, seed, vq, robot, robot_greedy=False)
    channel = Channel("robust", cfg.num_envs, cfg.max_skip, np.random.default_rng(seed))
    return rollouts(system, chunks, cfg.chunk_steps, lambda z, first: channel.bits(first).numpy(),
                    lambda res: channel.reset(res.done), "estimator data", cfg.actions)


def collect_traffic(cfg: AdaptConfig, vq: VQVAE, robot: Robot, chunks: int, seed: int, actions: bool) -> Data:
    """One sender's traffic: its greedy choices with the greedy robot, as ``dfc eval`` runs them."""
    system = RemoteSystem(cfg.num_envs, seed, vq, robot, robot_greedy=True)
    if cfg.observer:
        sender: ObserverRuntime | StaticObserver = ObserverRuntime.greedy_with(
            Observer.load(Path(cfg.observer)), robot, system.link, cfg.num_envs)
    else:
        sender = StaticObserver(cfg.static_bits, cfg.num_envs)

    def after(res: StepResult) -> None:
        sender.robot_acted(res.action, res.delivered_bits)
        if res.done.any():
            sender.reset(torch.as_tensor(res.done))

    return rollouts(system, chunks, cfg.chunk_steps, lambda z, first: sender.choose(z), after, "sender traffic",
                    actions)


def mse_on(est: Estimator, x, y, s) -> float:
    with torch.no_grad():
        total = 0.0
        for c in range(len(x)):
            pred, _ = est.sequence(x[c], est.net.initial_state(x.shape[2]), s[c])
            total += float((pred - y[c]).pow(2).mean())
    return total / len(x)


def fit(est: Estimator, data: Data, test: Data, epochs: int, lr: float, desc: str) -> list[dict]:
    """Adam with a cosine-decayed rate over ``epochs`` passes; the test MSE after each."""
    x, y, s = data
    opt = torch.optim.Adam(est.parameters(), lr=lr)
    sched = torch.optim.lr_scheduler.CosineAnnealingLR(opt, epochs * len(x))
    log = []
    est.train()
    for epoch in tqdm(range(epochs), desc=desc, mininterval=10):
        for c in torch.randperm(len(x)).tolist():
            pred, _ = est.sequence(x[c], est.net.initial_state(x.shape[2]), s[c])
            loss = (pred - y[c]).pow(2).mean()
            opt.zero_grad(set_to_none=True)
            loss.backward()
            torch.nn.utils.clip_grad_norm_(est.parameters(), 1.0)
            opt.step()
            sched.step()
        log.append({"epoch": epoch, "train_mse": float(loss.detach()), "test_mse": mse_on(est, *test)})
    est.eval()
    return log


def _models(vqvae: str, robot_path: str) -> tuple[VQVAE, Robot]:
    vq = load_vqvae(Path(vqvae))
    return vq, Robot.load(Path(robot_path))


def train(cfg: EstimatorConfig) -> dict:
    checkpoint.set_threads(cfg.threads)
    torch.manual_seed(cfg.seed)
    vq, robot = _models(cfg.vqvae, cfg.robot_path)
    t0 = time.perf_counter()
    data = collect(cfg, vq, robot, cfg.chunks, cfg.seed)
    test = collect(cfg, vq, robot, cfg.test_chunks, cfg.seed + 1000)
    est = Estimator(EstimatorSpec(cfg.hidden, cfg.actions))
    est.net.trunk.set_input_norm(*FeatureLink(vq).feature_stats(seed=cfg.seed))
    log = fit(est, data, test, cfg.epochs, cfg.lr, "estimator")
    metrics = {"test_state_mse": log[-1]["test_mse"], "train_seconds": time.perf_counter() - t0}
    checkpoint.save(est, Path(cfg.out), asdict(cfg), metrics, log=log)
    return metrics


def adapt(cfg: AdaptConfig) -> dict:
    """Fine-tune ``cfg.init`` on the traffic of ``cfg.observer`` (or ``cfg.static_bits``)."""
    if bool(cfg.observer) == (cfg.static_bits >= 0):
        raise ValueError("give an observer or static_bits, not both or neither")
    if not cfg.observer and not 1 <= cfg.static_bits <= MAX_BITS:
        raise ValueError(f"static_bits must be in 1..{MAX_BITS}, got {cfg.static_bits}")
    checkpoint.set_threads(cfg.threads)
    torch.manual_seed(cfg.seed)
    out = Path(cfg.out) if cfg.out else adapted_path(cfg.observer, cfg.static_bits, Path(cfg.init).parent)
    vq, robot = _models(cfg.vqvae, cfg.robot_path)
    est = Estimator.load(Path(cfg.init))
    t0 = time.perf_counter()
    data = collect_traffic(cfg, vq, robot, cfg.chunks, cfg.seed, est.spec.actions)
    test = collect_traffic(cfg, vq, robot, cfg.test_chunks, cfg.seed + 1000, est.spec.actions)
    before = mse_on(est, *test)
    log = fit(est, data, test, cfg.epochs, cfg.lr, "adapt estimator")
    metrics = {"test_state_mse": log[-1]["test_mse"], "test_state_mse_before": before,
               "train_seconds": time.perf_counter() - t0}
    checkpoint.save(est, out, {**asdict(cfg), "hidden": est.spec.hidden, "actions": est.spec.actions, "out": str(out)},
                    metrics, log=log)
    return metrics
