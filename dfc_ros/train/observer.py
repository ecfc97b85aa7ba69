"""Train an observer (codebook-selection policy) for one level and beta with recurrent PPO.

The robot (greedy, frozen), the VQ-VAE and, for Level B, the estimator are fixed; every step
the observer picks 0..6 bits per feature and is rewarded (``envs/system.py: level_reward``, which
the Gymnasium environment ``envs/gym_env.py`` pays too)
  A: PSNR(robot-side reconstruction, observation) [dB]      - beta * bits
  B: -MSE(robot-side state estimate, true state) + survival  - beta * bits
  C: the robot's control reward                              - beta * bits
(``beta`` is charged per payload byte, ``StepResult.payload_bytes``: a VQ message of v bits per
feature is v bytes, so over the VQ link this is the paper's beta x v.) With the dynamic-JPEG
robot (``robot="jpeg_dynamic"``) the same observer picks skip or a JPEG setting per step over
``envs/system.py: ImageRemoteSystem`` (levels A and C; the bytes are the real JPEG sizes).
Level B's ``survival`` (``DEFAULT_SURVIVAL``, 0.1 per step) plays the part of the control
reward's survival offset: without it every Level B reward is negative, so ending the episode
early pays: the beta 0.003 and 0.01 observers learn to send nothing until the pole falls (11-step
episodes at 0.2-0.3 bits, their few easy steps' state MSE below static 6-bit's;
``results/level_b_survival.json``). 0.1 is above a step's MSE + beta x bits of the observers that keep the
pole up (<= 0.06), so every step the episode goes on adds to the return.
The optimiser sees the reward divided by a running std of the return (``ppo.RewardNormalizer``),
which brings the three levels' units to one scale without changing the optimal policy.

Warm start (``imitate_steps > 0``): for the first ``imitate_steps`` the rollouts are driven by
a rule and the policy is fitted to it by cross-entropy; then PPO on the level's reward takes
over. Replica observers imitate the value-of-information rule on the replica's predictions
(the cheapest level within ``imitate_threshold`` of the 6-bit P(right); ``agents/observer.py:
VoIObserver``); from scratch, PPO settles on "1 bit every step" and never finds silence.
Observers with distortion inputs imitate ``distortion_choice`` (latent PSNR - lambda x bits,
lambda = ``imitate_lambda`` or beta): from scratch, the Level A observers' bit rates landed
far from run to run for the same beta (beta 0.3: 2.1 and 3.8 bits). Observers with estimate
inputs (Level B) imitate ``estimate_choice`` (the distance of the robot side's estimate to the
observer's reference estimate + lambda x bits, under the replica's VoI constraint when it has
one: with no constraint the rule let the pole fall).

Erasures (``loss_min`` / ``loss_max``): each episode of training and validation loses each
message with its own probability drawn in that range; the memory and side inputs follow what
the robot reports it received (``agents/observer.py``: feedback), so the policy sees a loss one
step later and can resend.

Checkpoint selection (``select_every``): every ``select_every`` updates, at the end of the
warm start and at the end, the greedy policy (what ``dfc eval`` runs) plays ``select_episodes``
validation episodes (their own seed stream, ``VALIDATION_SEED + seed``: neither training's nor
the tests'), scored by the level's objective (``validation_score``); the best is what is saved.
The stochastic training policy and its greedy argmax can differ a lot: a replica observer whose
training rollouts lasted 489 steps at 1.18 bits went 419 steps at 0.50 bits greedily, worse by
its own objective than the warm start it began from.
"""

from __future__ import annotations

import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np
import torch
from tqdm import tqdm

from dfc_ros import checkpoint, models_registry
from dfc_ros.agents.estimator import Estimator
from dfc_ros.agents.observer import (
    LOSS_DIM,
    EstimateCopy,
    Observer,
    ObserverMemory,
    ObserverRuntime,
    ObserverSpec,
    SideInputs,
    observe_step,
)
from dfc_ros.agents.robot import Robot
from dfc_ros.codec.vqvae import VQVAE, load_vqvae
from dfc_ros.envs.system import DEFAULT_SURVIVAL, level_reward, make_system
from dfc_ros.eval.evaluate import VALIDATION_SEED, EpisodeSums, run_episodes
from dfc_ros.train import ppo

DEFAULT_GAMMA = {"A": 0.9, "B": 0.9, "C": 0.98}


@dataclass
class ObserverConfig:
    level: str = "C"  # A (PSNR), B (state MSE) or C (control reward)
    beta: float = 0.05  # cost per payload byte (VQ: per bit per feature)
    robot: str = "robust"  # robot the observer works with: models/robot_<robot> ("jpeg_dynamic": the JPEG link)
    hidden: int = 64  # LSTM size
    replica: bool = False  # observer input includes a robot replica's what-if predictions (ours)
    distortion: bool = False  # observer input includes the what-if latent distortion of each message (ours)
    # observer input includes the what-if Level B estimate distance of each message and the rule's pick (ours)
    estimate: bool = False
    # first env steps imitate a rule: VoI (replica), distortion_ or estimate_choice (0 = PPO from scratch)
    imitate_steps: int = 0
    # the VoI rule's threshold on |P(right | v) - P(right | 6 bits)| (estimate_choice's too)
    imitate_threshold: float = 0.2
    # distortion_ / estimate_choice's cost per bit, latent dB / squared state units (0 = beta)
    imitate_lambda: float = 0.0
    seed: int = 0  # env / torch seed
    total_steps: int = 300_000  # environment steps in all
    gamma: float = 0.0  # 0 = the level's default (DEFAULT_GAMMA)
    survival: float = -1.0  # reward per step the episode goes on (-1 = the level's default, DEFAULT_SURVIVAL)
    threads: int = 2  # torch intra-op threads
    vqvae: str = str(models_registry.vqvae_path())  # VQ-VAE checkpoint
    robot_path: str = ""  # robot checkpoint; default models/robot_<robot>
    estimator: str = str(models_registry.estimator_path())  # Level B estimator checkpoint
    # estimate inputs: the observer's own reference estimator
    reference_estimator: str = str(models_registry.model_path(models_registry.adapted_estimator_name(static_bits=6)))
    out: str = ""  # checkpoint path; default models/observer_<level>_beta<beta>_<robot>
    # start from this observer checkpoint's weights (fine-tuning; same inputs and size, or without loss_estimate)
    init: str = ""
    # validate the greedy policy every this many updates, keep the best (0 = keep the last); 16 keeps what 8
    # kept within 1 % at half the validations (results/observer_selection_every.json)
    select_every: int = 16
    select_episodes: int = 32  # validation episodes per validation
    # erasures: each training and validation episode's probability drawn in [loss_min, loss_max] (envs/erasure.py)
    loss_min: float = 0.0
    loss_max: float = 0.0  # the top of that range (0: a lossless link)
    loss_estimate: bool = False  # observer input includes the estimated erasure probability, from the feedback (ours)
    ppo: ppo.PPOConfig = field(default_factory=ppo.PPOConfig)


def default_path(level: str, beta: float, robot: str, replica: bool = False, distortion: bool = False,
                 estimate: bool = False) -> Path:
    return models_registry.model_path(models_registry.observer_name(level, beta, robot, replica, distortion, estimate))


def survival_reward(cfg: ObserverConfig) -> float:
    return DEFAULT_SURVIVAL[cfg.level] if cfg.survival < 0 else cfg.survival


def validation_score(level: str, beta: float, run: EpisodeSums, survival: float = 0.0) -> float:
    """The level's objective of greedy validation episodes. With a survival reward (Level B by
    default) or for Level C: the mean episode return (``level_reward`` summed over the episode,
    so a fall costs the steps it cuts off); otherwise (Level A) the mean per step of
    ``level_reward`` (what it is judged by)."""
    s = run.sums
    quality = s["reward"] if level == "C" else s["psnr"] if level == "A" else -s["mse"]
    total = quality + survival * run.steps - beta * s["bytes"]
    return total / (len(run.length) if level == "C" or survival > 0 else run.steps)


def estimate_copy(cfg: ObserverConfig, est: Estimator | None, link, n: int) -> EstimateCopy | None:
    """With ``cfg.estimate``: the observer's copy of the robot side's estimator ``est`` and its reference."""
    if not cfg.estimate:
        return None
    if est is None:
        raise ValueError("estimate inputs are Level B's (they read the Level B estimator)")
    return EstimateCopy(est, Estimator.load(Path(cfg.reference_estimator)), link, n)


def validate(cfg: ObserverConfig, observer: Observer, robot: Robot, vq: VQVAE, est: Estimator | None) -> dict:
    """``observer``'s greedy policy on ``cfg.select_episodes`` validation episodes (the same ones
    every call): its ``validation_score``, mean episode length and bits per feature."""
    n = cfg.select_episodes
    system = make_system(n, VALIDATION_SEED + cfg.seed, vq, robot, est, reconstruct=cfg.level == "A",
                         loss=(cfg.loss_min, cfg.loss_max))
    chooser = ObserverRuntime.greedy_with(observer, robot, system.link, n, estimate_copy(cfg, est, system.link, n))
    run = run_episodes(system, chooser, n)
    return {"score": validation_score(cfg.level, cfg.beta, run, survival_reward(cfg)),
            "mean_len": float(run.length.mean()), "avg_bits": run.sums["bytes"] / run.steps}


def init_weights(start: Observer, observer: Observer, name: str) -> dict[str, torch.Tensor]:
    """``start``'s weights for ``observer`` (fine-tuning): the same inputs and LSTM size, or
    ``start`` without the loss estimate input ``observer`` has: that input then starts with zero
    weights, so the fine-tuning begins from exactly ``start``'s policy (a clean link reads 0)."""
    weights = start.net.state_dict()
    grow = observer.spec.loss_estimate and not start.spec.loss_estimate
    if start.spec.hidden != observer.spec.hidden or \
            start.net.trunk.in_dim + grow * LOSS_DIM != observer.net.trunk.in_dim:
        raise ValueError(f"init {name}: its inputs / LSTM size differ from this observer's")
    if grow:
        w = weights["trunk.lstm.weight_ih_l0"]
        weights["trunk.lstm.weight_ih_l0"] = torch.cat([w, w.new_zeros(len(w), LOSS_DIM)], 1)
        weights["trunk.in_mean"] = torch.cat([weights["trunk.in_mean"], torch.zeros(LOSS_DIM)])
        weights["trunk.in_std"] = torch.cat([weights["trunk.in_std"], torch.ones(LOSS_DIM)])
    return weights


def train(cfg: ObserverConfig) -> dict:
    checkpoint.set_threads(cfg.threads)
    torch.manual_seed(cfg.seed)
    rng = np.random.default_rng(cfg.seed)
    p = cfg.ppo
    p.gamma = cfg.gamma or DEFAULT_GAMMA[cfg.level]
    survival = survival_reward(cfg)
    lam = cfg.imitate_lambda or cfg.beta
    out = Path(cfg.out or default_path(cfg.level, cfg.beta, cfg.robot, cfg.replica, cfg.distortion, cfg.estimate))
    vq = load_vqvae(Path(cfg.vqvae))
    robot = Robot.load(Path(cfg.robot_path or models_registry.model_path(models_registry.robot_name(cfg.robot))))
    est = Estimator.load(Path(cfg.estimator)) if cfg.level == "B" else None
    system = make_system(p.num_envs, cfg.seed + 100, vq, robot, est, reconstruct=cfg.level == "A",
                         loss=(cfg.loss_min, cfg.loss_max))
    observer = Observer(ObserverSpec(cfg.level, cfg.beta, cfg.robot, cfg.hidden, cfg.replica, cfg.distortion,
                                     cfg.estimate, rule_lambda=lam, rule_threshold=cfg.imitate_threshold,
                                     loss_estimate=cfg.loss_estimate))
    side = SideInputs.for_spec(observer.spec, robot, system.link, p.num_envs,
                               estimate=estimate_copy(cfg, est, system.link, p.num_envs))
    if cfg.imitate_steps and not side.parts:
        raise ValueError("imitate_steps needs replica, distortion or estimate inputs (the rule it imitates reads them)")
    expert = torch.zeros(p.num_envs, dtype=torch.long)

    def observation(z: torch.Tensor) -> torch.Tensor:
        what_if, pick = side.what_if(z, rule=True)
        if pick is not None:
            expert.copy_(pick)  # the rule's message, imitated during the warm start
        return memory.features(z, what_if)

    net = observer.net
    net.trunk.set_input_norm(*system.link.feature_stats(seed=cfg.seed))
    if cfg.init:
        net.load_state_dict(init_weights(Observer.load(Path(cfg.init)), observer, cfg.init))
    opt = torch.optim.Adam(net.parameters(), lr=p.lr, eps=1e-5)
    memory = ObserverMemory(p.num_envs, cfg.loss_estimate)
    gen = torch.Generator().manual_seed(cfg.seed)
    state = net.initial_state(p.num_envs)
    first = np.ones(p.num_envs, bool)
    buf = ppo.Rollout(p.num_steps, p.num_envs, net.trunk.in_dim)
    n_updates = cfg.total_steps // (p.num_envs * p.num_steps)
    normalize = ppo.RewardNormalizer(p.num_envs, p.gamma)
    ep_len = np.zeros(p.num_envs, np.int64)
    finished: list[int] = []
    log = []
    best = ppo.BestCheckpoint()
    t0 = time.perf_counter()
    bar = tqdm(range(n_updates), desc=f"observer {cfg.level} beta={cfg.beta:g}", mininterval=10)
    for update in bar:
        for g in opt.param_groups:
            g["lr"] = p.lr * (1 - update / n_updates)
        state0 = (state[0].clone(), state[1].clone())
        bits_sum = reward_sum = 0.0
        imitate = update * p.num_envs * p.num_steps < cfg.imitate_steps
        for t in range(p.num_steps):
            x = observation(system.observe())
            action, logprob, value, state = ppo.act(net, x, state, gen)
            if imitate:
                action = expert.clone()
            res = system.transmit(action.numpy())
            observe_step(memory, side, action, res.action, res.delivered_bits)
            reward = level_reward(cfg.level, res, cfg.beta, survival)
            reward_sum += float(reward.mean())
            buf.x[t], buf.actions[t], buf.logprobs[t], buf.values[t] = x, action, logprob, value
            buf.rewards[t] = torch.as_tensor(normalize(reward, res.done), dtype=torch.float32)
            buf.starts[t] = torch.as_tensor(first, dtype=torch.float32)
            bits_sum += float(res.bits.mean())
            done = res.done
            ep_len += 1
            if done.any():
                finished.extend(ep_len[done].tolist())
                ep_len[done] = 0
                mask = torch.as_tensor(done)
                memory.reset(mask)
                side.reset(mask)
                keep = (~mask).float().view(1, -1, 1)
                state = (state[0] * keep, state[1] * keep)
            first = done
        with torch.no_grad():
            _, next_value, _ = net.step(observation(system.observe()), state)
        adv, ret = ppo.advantages(buf, next_value, torch.as_tensor(first, dtype=torch.float32), p)
        stats = ppo.update(net, opt, buf, state0, adv, ret, p, rng, imitate=imitate)
        recent = finished[-100:]
        mean_len = float(np.mean(recent)) if recent else float(ep_len.mean())
        log.append({"update": update, "imitate": imitate, "mean_len": mean_len, "avg_bits": bits_sum / p.num_steps,
                    "mean_reward": reward_sum / p.num_steps, **stats})
        imitating_next = (update + 1) * p.num_envs * p.num_steps < cfg.imitate_steps
        if cfg.select_every and not imitating_next and (
                imitate or (update + 1) % cfg.select_every == 0 or update == n_updates - 1):
            log[-1]["validation"] = v = validate(cfg, observer, robot, vq, est)
            best.offer(update, net, v, v["score"])
        bar.set_postfix(len=f"{mean_len:.0f}", bits=f"{log[-1]['avg_bits']:.2f}", r=f"{log[-1]['mean_reward']:.3f}")
    metrics = {"train_seconds": time.perf_counter() - t0,
               **{k: log[-1][k] for k in ("mean_len", "avg_bits", "mean_reward")}}
    metrics.update(best.restore(net))
    cfg_dict = {**asdict(cfg), "out": str(out), "gamma": p.gamma, "survival": survival}
    checkpoint.save(observer, out, cfg_dict, metrics, log=log)
    return metrics
