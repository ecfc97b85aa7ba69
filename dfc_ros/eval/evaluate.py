"""Greedy evaluation of an observer (or a static codebook) with a robot on fresh episodes.

Runs ``episodes`` episodes as parallel slots of one ``RemoteSystem`` (each slot runs one
episode and then idles), and reports:
- ``mean_episode_length`` (steps, max 500) and its standard error;
- ``avg_bits_per_step``: the payload bits sent per step over all steps (0 on skipped steps),
  ``avg_bits_per_feature`` = that / 8; ``bytes_per_step``: the payload bytes (a VQ message of v
  bits per feature is v bytes); over the JPEG link (a ``jpeg`` robot: ``envs/system.py:
  ImageRemoteSystem``) the real JPEG bytes, and bits per feature = bytes, the image codecs'
  convention (``eval/image_codecs.py``); the action baselines (``send_action``) send 1 bit
  (= 0.125 bits per feature) in one byte per message;
- ``cdr_bytes_per_step`` / ``cdr_bytes_per_step_lockstep``: the serialized Features messages'
  bytes on DDS per step, silence sending nothing / an empty message (``eval/message_bytes.py``;
  None over the JPEG link, which has no ROS message);
- ``psnr_db`` of the robot-side reconstruction vs the observation, per step (Level A);
- ``state_mse`` of the robot-side Level B estimate vs the true state, per step;
- ``rmsd_angle`` / ``rmsd_position``: true RMS deviation of theta / x from the centre over
  all steps (the authors' "RMS position" was (sum x)^2; this is sqrt(mean x^2));
- ``level_histogram``: fraction of steps at each codebook level 0..6 (None for the action
  baselines); ``sent_fraction``: of the steps, the fraction that sent a message;
- ``delivered_fraction``: of the messages sent, the fraction the channel delivered (``loss``).
"""

from __future__ import annotations

import time
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Protocol

import numpy as np
import torch

from dfc_ros import checkpoint, models_registry
from dfc_ros.agents.estimator import Estimator
from dfc_ros.agents.observer import (
    ActionObserver,
    DistortionRule,
    EstimateCopy,
    EstimateRule,
    Observer,
    ObserverRuntime,
    StaticObserver,
    VoIObserver,
)
from dfc_ros.agents.robot import Robot
from dfc_ros.codec.vqvae import MAX_BITS, N_FEATURES, load_vqvae
from dfc_ros.envs.erasure import uniform
from dfc_ros.envs.system import ImageRemoteSystem, RemoteSystem, StepResult, make_system
from dfc_ros.eval import message_bytes

# Checkpoint selection in training (train/observer.py, train/robot.py) plays its validation
# episodes from the seed stream VALIDATION_SEED + the config's seed: apart from training's
# (seeds < 1000) and from the test episodes' (EvalConfig.seed).
VALIDATION_SEED = 5000
# ``EvalConfig.send_action`` -> the scheme's name in the results (agents/observer.py: ActionObserver).
ACTION_SCHEMES = {"every-step": "action", "on-change": "action-on-change"}


@dataclass
class EvalConfig:
    episodes: int = 100  # test episodes
    seed: int = 10_000  # episode seed (training uses seeds < 1000)
    observer: str = ""  # observer checkpoint; empty with static_bits >= 0 for a static codebook
    static_bits: int = -1  # fixed codebook 0..6 (a static baseline) instead of an observer
    voi_threshold: float = -1.0  # >= 0: the value-of-information baseline (agents/observer.py: VoIObserver)
    distortion_lambda: float = -1.0  # >= 0: the distortion-rule baseline (agents/observer.py: DistortionRule)
    estimate_lambda: float = -1.0  # >= 0: the Level B estimate-rule baseline (agents/observer.py: EstimateRule)
    estimate_threshold: float = 0.3  # the estimate rule's VoI threshold on the robot replica's P(right)
    # the action baselines (agents/observer.py: ActionObserver): "every-step" or "on-change" ("" = none)
    send_action: str = ""
    # the estimate rule's reference
    reference_estimator: str = str(models_registry.model_path(models_registry.adapted_estimator_name(static_bits=6)))
    robot: str = str(models_registry.robot_path("robust"))  # robot checkpoint
    vqvae: str = str(models_registry.vqvae_path())  # VQ-VAE checkpoint
    estimator: str = str(models_registry.estimator_path())  # Level B estimator ("" = skip MSE)
    psnr: bool = True  # measure the robot-side reconstruction PSNR (costs a decode per message)
    # PSNR on a random 1/psnr_every of the steps (decodes only for those; psnr_sem_db is its standard error)
    psnr_every: int = 1
    loss: float = 0.0  # channel erasure probability per sent message (see envs/system.py)
    # observers' copies of the robot side follow what the robot reports it received (False: open loop)
    feedback: bool = True
    threads: int = 2  # torch threads


class StepProbe(Protocol):
    """Extra per-step measurements taken inside ``evaluate`` (e.g. ``eval/aoi_entropy.py``)."""

    def attach(self, system: RemoteSystem) -> None: ...  # once, before the first step

    def step(self, z: torch.Tensor, res: StepResult, active: np.ndarray) -> None: ...  # after each step

    def reset(self, done: np.ndarray) -> None: ...  # episodes that just ended


def evaluate(cfg: EvalConfig, probe: StepProbe | None = None) -> dict:
    checkpoint.set_threads(cfg.threads)
    torch.manual_seed(cfg.seed)
    vq = load_vqvae(Path(cfg.vqvae))
    robot = Robot.load(Path(cfg.robot))
    n = cfg.episodes
    image_link = robot.spec.variant == "jpeg"  # the JPEG link: no estimator, no VoI (its replica reads VQ)
    if cfg.send_action and cfg.send_action not in ACTION_SCHEMES:
        raise ValueError(f"send_action must be one of {', '.join(ACTION_SCHEMES)}, got {cfg.send_action!r}")
    if image_link and (cfg.voi_threshold >= 0 or cfg.distortion_lambda >= 0 or cfg.estimate_lambda >= 0
                       or cfg.send_action):
        raise ValueError("over the JPEG link there is no VoI, distortion-, estimate-rule or action baseline")
    # The action baselines send no features: no robot-side image, no Level B estimate.
    est = (Estimator.load(Path(cfg.estimator))
           if cfg.estimator and checkpoint.exists(cfg.estimator) and not image_link and not cfg.send_action else None)
    system = make_system(n, cfg.seed, vq, robot, est, reconstruct=cfg.psnr and not cfg.send_action, loss=cfg.loss)
    chooser: Chooser
    if cfg.send_action:
        assert isinstance(system, RemoteSystem)
        chooser = ActionObserver(robot, system.link, n, on_change=cfg.send_action == "on-change")
    elif cfg.voi_threshold >= 0:
        chooser = VoIObserver(robot, system.link, n, cfg.voi_threshold)
    elif cfg.distortion_lambda >= 0:
        chooser = DistortionRule(vq, n, cfg.distortion_lambda)
    elif cfg.estimate_lambda >= 0:
        if est is None:
            raise ValueError("the estimate rule needs the Level B estimator (--estimator)")
        copy = EstimateCopy(est, Estimator.load(Path(cfg.reference_estimator)), system.link, n)
        chooser = EstimateRule(copy, robot, system.link, n, cfg.estimate_lambda, cfg.estimate_threshold)
    elif cfg.static_bits >= 0:
        chooser = StaticObserver(cfg.static_bits, n)
    else:
        chooser = ObserverRuntime.greedy_with(Observer.load(Path(cfg.observer)), robot, system.link, n)
    if probe is not None:
        if not isinstance(system, RemoteSystem):
            raise ValueError("step probes read the VQ-VAE link: not over the JPEG link")
        probe.attach(system)
    t0 = time.perf_counter()
    run = run_episodes(system, chooser, n, probe, feedback=cfg.feedback, psnr_every=cfg.psnr_every,
                       psnr_seed=cfg.seed)
    psnr_db, psnr_sem = run.psnr_mean_sem() if run.with_psnr else (None, None)
    steps, sums, length = run.steps, run.sums, run.length
    hist = run.hist / run.hist.sum()
    sent_fraction = 1.0 - float(hist[0])
    if isinstance(chooser, ActionObserver):
        cdr: dict[str, float | None] = {**message_bytes.action_cdr_bytes_per_step(sent_fraction)}
    elif isinstance(system, RemoteSystem):
        cdr = {**message_bytes.cdr_bytes_per_step(hist.tolist())}
    else:
        cdr = {"realtime": None, "lockstep": None}
    out = {
        "episodes": n,
        "seed": cfg.seed,
        "mean_episode_length": float(length.mean()),
        "sem_episode_length": float(length.std(ddof=1) / np.sqrt(n)) if n > 1 else 0.0,
        "avg_bits_per_feature": sums["bits"] / N_FEATURES / steps,
        "avg_bits_per_step": sums["bits"] / steps,
        "bytes_per_step": sums["bytes"] / steps,
        "cdr_bytes_per_step": cdr["realtime"],
        "cdr_bytes_per_step_lockstep": cdr["lockstep"],
        "psnr_db": psnr_db,
        "psnr_sem_db": psnr_sem,
        "psnr_every": cfg.psnr_every,
        "psnr_steps": int(run.psnr_steps.sum()) if run.with_psnr else None,
        "state_mse": sums["mse"] / steps if est is not None else None,
        "rmsd_angle": float(np.sqrt(sums["th2"] / steps)),
        "rmsd_position": float(np.sqrt(sums["x2"] / steps)),
        "level_histogram": None if isinstance(chooser, ActionObserver) else hist.tolist(),
        "sent_fraction": sent_fraction,
        "loss": cfg.loss,
        "delivered_fraction": sums["delivered"] / sums["sent"] if sums["sent"] else 1.0,
        "eval_seconds": time.perf_counter() - t0,
        "config": asdict(cfg),
    }
    return out


@dataclass
class EpisodeSums:
    """What ``run_episodes`` adds up over every step of every episode."""

    length: np.ndarray  # (n,) steps per episode
    steps: int  # all steps of all episodes
    sums: dict[str, float]  # bits, bytes, reward, psnr, mse, x2, th2 (squared x, theta), sent, delivered
    hist: np.ndarray  # (MAX_BITS + 1,) steps at each codebook level 0..6 (action baselines: 0 none, 1 sent)
    with_psnr: bool  # whether the system measured PSNR
    # per episode: the PSNR summed over its measured steps, and how many (all its steps at psnr_every 1)
    psnr_sum: np.ndarray
    psnr_steps: np.ndarray

    def psnr_mean_sem(self) -> tuple[float, float]:
        """The mean PSNR per measured step and its standard error over episodes (the ratio
        estimator's, episodes as clusters: it counts the episode-to-episode spread and, with
        ``psnr_every`` > 1, the sampling of steps)."""
        n_steps = self.psnr_steps.astype(np.float64)
        if n_steps.sum() == 0:  # a sample too sparse for these episodes
            return float("nan"), float("nan")
        mean = self.sums["psnr"] / float(n_steps.sum())  # summed step by step, as before the sample existed
        e = len(n_steps)
        if e < 2:
            return mean, 0.0
        resid = self.psnr_sum - mean * n_steps
        return mean, float(np.sqrt((resid ** 2).sum() / (e * (e - 1))) / n_steps.mean())


Chooser = ObserverRuntime | StaticObserver | VoIObserver | DistortionRule | EstimateRule | ActionObserver


_PSNR_STREAM = 0x5053_4E52  # "PSNR": the PSNR sample's hash stream, apart from the erasures' (same seed)


def psnr_sample(seed: int, episode: np.ndarray, step: np.ndarray, every: int) -> np.ndarray:
    """Whether the PSNR of (episode, step) is measured: a random ``1 / every`` of the steps,
    drawn per step from a hash of (seed, episode, step) (``envs/erasure.uniform``, a stream of
    its own), so the sample does not depend on what the observer sends (unbiased even for a
    periodic sender, which every-k-th-step sampling is not)."""
    if every <= 1:
        return np.ones(np.shape(episode), bool)
    return uniform(seed ^ _PSNR_STREAM, episode, step) < 1.0 / every


def run_episodes(system: RemoteSystem | ImageRemoteSystem, chooser: Chooser, n: int,
                 probe: StepProbe | None = None, feedback: bool = True, psnr_every: int = 1,
                 psnr_seed: int = 0) -> EpisodeSums:
    """One episode in each of the ``n`` slots of a fresh ``system`` (a slot idles once its
    episode ends), ``chooser`` picking the codebook each step (an ``ActionObserver``: the action
    message, ``RemoteSystem.transmit_action``) and told the robot's action and (``feedback``)
    what it received; the sums of what evaluation reports. ``psnr_every`` > 1: the PSNR of a
    random ``1 / psnr_every`` of the steps (``psnr_sample`` with ``psnr_seed``; slot k runs
    episode k), which saves the decodes of the others.
    Also the observers' and robots' validation during training (train/observer.py, train/robot.py)."""
    active = np.ones(n, bool)
    length = np.zeros(n, np.int64)
    sums = {"bits": 0.0, "bytes": 0.0, "reward": 0.0, "psnr": 0.0, "mse": 0.0, "x2": 0.0, "th2": 0.0,
            "sent": 0, "delivered": 0}
    hist = np.zeros(MAX_BITS + 1)
    steps = 0
    with_psnr = False
    psnr_sum, psnr_steps = np.zeros(n), np.zeros(n, np.int64)
    slots = np.arange(n)
    while active.any():
        z = system.observe()
        if isinstance(chooser, ActionObserver):
            if not isinstance(system, RemoteSystem):
                raise ValueError("the action baselines run over the VQ-VAE link's system")
            res = system.transmit_action(*chooser.command(z))
        else:
            res = system.transmit(chooser.choose(z),
                                  measured=active & psnr_sample(psnr_seed, slots, length, psnr_every))
        chooser.robot_acted(res.action, res.delivered_bits if feedback else None)
        a = active
        if probe is not None:
            probe.step(z, res, a)
        steps += int(a.sum())
        length[a] += 1
        sums["bits"] += float(res.message_bits[a].sum())
        sums["bytes"] += float(res.payload_bytes[a].sum())
        sums["reward"] += float(res.reward[a].sum())
        hist += np.bincount(res.bits[a], minlength=MAX_BITS + 1)
        sums["sent"] += int((res.bits[a] > 0).sum())
        sums["delivered"] += int((res.delivered_bits[a] > 0).sum())
        sums["x2"] += float((res.state[a, 0] ** 2).sum())
        sums["th2"] += float((res.state[a, 2] ** 2).sum())
        with_psnr = res.psnr_db is not None
        if res.psnr_db is not None:
            m = a & ~np.isnan(res.psnr_db)
            psnr_sum[m] += res.psnr_db[m]
            psnr_steps[m] += 1
            sums["psnr"] += float(res.psnr_db[m].sum())
        if res.state_mse is not None:
            sums["mse"] += float(res.state_mse[a].sum())
        done = res.done
        if done.any():
            chooser.reset(torch.as_tensor(done))
            if probe is not None:
                probe.reset(done)
        active = active & ~done
    return EpisodeSums(length, steps, sums, hist, with_psnr, psnr_sum, psnr_steps)
