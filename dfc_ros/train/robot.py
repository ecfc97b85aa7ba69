"""Train the robot (recurrent actor-critic) on the frozen VQ-VAE's messages with recurrent PPO.

``paper``: every step carries a 6-bit message (the paper's robot; ``paper_bits`` another
codebook, for the paper's static baseline with a robot retrained per codebook). ``robust``: each episode
draws a skip probability ``p ~ U(0, d * max_skip)``; every step is skipped with probability
p, otherwise sent with a codebook drawn uniformly from 1..6 bits with probability d (else 6
bits), so the robot learns to act on the coarse and stale information a bit-saving observer
will give it. The difficulty d rises linearly from 0 to 1 over the first ``curriculum``
fraction of training: control is learnt first on clean messages, which is much faster.

``jpeg`` (the image-codec baselines): every step carries the current frame as a JPEG with a
per-episode setting drawn uniformly from ``codec/jpeg.py: GRID`` or, with ``neural_codecs``,
coded by one of those trained neural codecs (``codec/neural.py``); the robot perceives the
decoded frames through the frozen VQ-VAE encoder (``envs/image_link.py``). ``init`` starts from
a trained robot of the same variant (the neural-codec robot is the JPEG one, fine-tuned on the
neural codecs' reconstructions: a neural decode costs ~20 ms a frame on this CPU, so training
from scratch would take hours). With ``image_schedule="step"`` (the dynamic-JPEG robot, for the
observer that picks a JPEG setting or silence per step): each step draws its setting from
``codec/jpeg.py: DYNAMIC_PALETTE`` and is skipped with an episode's probability
``p ~ U(0, d * max_skip)``, the robust robot's schedule over JPEG frames.

Checkpoint selection (VQ variants, ``select_every``): once the curriculum is over, every
``select_every`` updates and at the end the greedy robot plays ``select_episodes`` validation
episodes (seed stream ``eval/evaluate.py: VALIDATION_SEED + seed``) with every message at
``select_bits`` bits (default: 1 for ``robust``, the coarsest codebook, which the bit-saving
observers lean on; ``paper_bits`` for ``paper``), each erased with probability ``select_loss``;
the longest-lasting is what is saved (``stop_at_cap``: training ends at a validation where every
episode lasts ``MAX_STEPS``, which no later one can beat). The training figure does not tell
robots apart there: two robust robots of the same recipe, both at ~340 steps on the training
channel, lasted 430 and 252 steps on 1-bit messages.

``action_input`` (VQ variants): the robot's input also has its own previous action
(``agents/robot.py``); in training that is the sampled action.
"""

from __future__ import annotations

import time
from collections.abc import Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np
import torch
from tqdm import tqdm

from dfc_ros import checkpoint, models_registry
from dfc_ros.agents.observer import StaticObserver
from dfc_ros.agents.robot import ACTION_CODES, JPEG_SETTING_DIM, Receiver, Robot, RobotSpec
from dfc_ros.codec import jpeg
from dfc_ros.codec.neural import NeuralSetting
from dfc_ros.codec.vqvae import MAX_BITS, VQVAE, load_vqvae
from dfc_ros.envs.image_link import ImageLink, ImageSetting
from dfc_ros.envs.remote_pomdp import CameraCartPole, FeatureLink
from dfc_ros.envs.system import RemoteSystem
from dfc_ros.eval.evaluate import VALIDATION_SEED, run_episodes
from dfc_ros.sim.cartpole import MAX_STEPS
from dfc_ros.train import ppo


@dataclass
class RobotConfig:
    variant: str = "robust"  # "paper" (6-bit only), "robust" (random coarse/skipped) or "jpeg"
    hidden: int = 64  # LSTM size
    seed: int = 0  # env / torch seed
    total_steps: int = 1_000_000  # environment steps in all
    paper_bits: int = MAX_BITS  # paper: the codebook of every message (the paper retrains one robot per codebook)
    max_skip: float = 0.7  # robust, jpeg per step: per-episode skip probability drawn from U(0, max_skip)
    curriculum: float = 0.4  # robust: fraction of training over which the channel gets harder
    threads: int = 2  # torch intra-op threads
    vqvae: str = str(models_registry.vqvae_path())  # VQ-VAE checkpoint
    neural_codecs: str = ""  # jpeg variant: comma-separated neural codec checkpoints instead of the JPEG grid
    # jpeg variant: "episode" (one GRID setting each) or "step" (palette or skip each step)
    image_schedule: str = "episode"
    init: str = ""  # start from this robot checkpoint (same variant) instead of random weights
    out: str = ""  # checkpoint path; default models/robot_<variant>
    # VQ variants: after the curriculum, validate every this many updates, keep the best (0 = the last)
    select_every: int = 10
    select_episodes: int = 32  # validation episodes per validation
    select_bits: int = 0  # codebook of the validation messages; 0 = 1 for robust, paper_bits for paper
    select_loss: float = 0.0  # erasure probability of the validation messages (envs/system.py; 0 = none)
    # stop at a validation where every episode lasts the full MAX_STEPS: no later one could be kept over it
    stop_at_cap: bool = True
    # VQ variants: the input also has the robot's own previous action (agents/robot.py; ours)
    action_input: bool = False
    ppo: ppo.PPOConfig = field(default_factory=ppo.PPOConfig)


IMAGE_SCHEDULES = ("episode", "step")


def default_path(variant: str, paper_bits: int = MAX_BITS, image_schedule: str = "episode") -> Path:
    """``robot_<variant>``; a paper robot of another codebook than 6 bits: ``robot_paper<v>bit``;
    the dynamic-JPEG robot (``image_schedule="step"``): ``robot_jpeg_dynamic``."""
    return models_registry.model_path(models_registry.robot_name(variant, paper_bits, image_schedule))


class Channel:
    """The training-time message schedule: which codebook (0 = none) each episode gets."""

    def __init__(self, variant: str, n: int, max_skip: float, rng: np.random.Generator, difficulty: float = 1.0,
                 paper_bits: int = MAX_BITS):
        if not 1 <= paper_bits <= MAX_BITS:
            raise ValueError(f"paper_bits must be in 1..{MAX_BITS}, got {paper_bits}")
        self.variant, self.n, self.max_skip, self.rng = variant, n, max_skip, rng
        self.paper_bits = paper_bits
        self.difficulty = difficulty
        self.p_skip = rng.uniform(0, max_skip * difficulty, n)

    def reset(self, done: np.ndarray) -> None:
        self.p_skip[done] = self.rng.uniform(0, self.max_skip * self.difficulty, int(done.sum()))

    def bits(self, first: np.ndarray) -> torch.Tensor:
        if self.variant == "paper":
            return torch.full((self.n,), self.paper_bits, dtype=torch.long)
        coarse = self.rng.random(self.n) < self.difficulty
        b = np.where(coarse, self.rng.integers(1, MAX_BITS + 1, self.n), MAX_BITS)
        skip = (self.rng.random(self.n) < self.p_skip) & ~first  # the first step always informs
        return torch.as_tensor(np.where(skip, 0, b))


class VQMessages:
    """What the robot gets each step over the VQ-VAE link, under the training ``Channel``."""

    def __init__(self, link: FeatureLink, channel: Channel, n: int, with_level: bool, with_action: bool = False):
        self.link, self.channel, self.with_level, self.with_action = link, channel, with_level, with_action
        self.receiver = Receiver(n)

    def step(self, env: CameraCartPole, first: np.ndarray, commit: bool = True) -> torch.Tensor:
        z = self.link.encode_frames(env.prev_frame, env.frame)
        bits = self.channel.bits(first)
        _, zq = self.link.quantize(z, bits)
        receiver = self.receiver
        if not commit:  # look ahead without advancing the real receiver
            receiver = Receiver(len(z))
            receiver.held, receiver.aoi = self.receiver.held.clone(), self.receiver.aoi.clone()
            receiver.last_action = self.receiver.last_action.clone()
        receiver.receive(zq, bits)
        return receiver.features(self.with_level, self.with_action)

    def acted(self, action: torch.Tensor) -> None:
        """The actions taken (sampled) this step: an ``action_input`` robot's next input."""
        if self.with_action:
            self.receiver.acted(action)

    def reset(self, done: np.ndarray) -> None:
        self.receiver.reset(torch.as_tensor(done))
        self.channel.reset(done)

    def set_difficulty(self, d: float) -> None:
        self.channel.difficulty = d


class ImageMessages:
    """What the robot gets each step over an image-codec link: one setting per episode or,
    with ``per_step``, a setting drawn each step and skips (the dynamic-JPEG robot)."""

    def __init__(self, link: ImageLink, n: int, rng: np.random.Generator, grid: Sequence[ImageSetting] = jpeg.GRID,
                 per_step: bool = False, max_skip: float = 0.0):
        self.link, self.rng, self.grid, self.n = link, rng, grid, n
        self.per_step, self.max_skip, self.difficulty = per_step, max_skip, 0.0
        self.choice = rng.integers(len(grid), size=n)
        self.p_skip = np.zeros(n)

    def step(self, env: CameraCartPole, first: np.ndarray, commit: bool = True) -> torch.Tensor:
        settings: list[ImageSetting | None] = [self.grid[i] for i in self.choice]
        if self.per_step:
            pick = self.rng.integers(len(self.grid), size=self.n)
            skip = (self.rng.random(self.n) < self.p_skip) & ~first  # the first step always informs
            settings = [None if s else self.grid[i] for i, s in zip(pick, skip)]
        return self.link.receive(env.frame, first, settings, commit)

    def reset(self, done: np.ndarray) -> None:
        self.choice[done] = self.rng.integers(len(self.grid), size=int(done.sum()))
        self.p_skip[done] = self.rng.uniform(0, self.max_skip * self.difficulty, int(done.sum()))

    def set_difficulty(self, d: float) -> None:
        self.difficulty = d if self.per_step else 0.0  # one setting per episode: every setting from the start


def validate(cfg: RobotConfig, robot: Robot, vq: VQVAE) -> dict:
    """The greedy ``robot`` on ``cfg.select_episodes`` validation episodes (the same ones every
    call), every message at the validation codebook and erased with ``select_loss``: its mean
    episode length."""
    n, bits = cfg.select_episodes, cfg.select_bits or (1 if cfg.variant == "robust" else cfg.paper_bits)
    system = RemoteSystem(n, VALIDATION_SEED + cfg.seed, vq, robot, loss=cfg.select_loss)
    run = run_episodes(system, StaticObserver(bits, n), n)
    return {"mean_len": float(run.length.mean()), "bits": bits, "loss": cfg.select_loss}


def train(cfg: RobotConfig) -> dict:
    checkpoint.set_threads(cfg.threads)
    torch.manual_seed(cfg.seed)
    rng = np.random.default_rng(cfg.seed)
    if cfg.image_schedule not in IMAGE_SCHEDULES:
        raise ValueError(f"image_schedule must be one of {IMAGE_SCHEDULES}, got {cfg.image_schedule!r}")
    per_step = cfg.image_schedule == "step"
    if per_step and (cfg.variant != "jpeg" or cfg.neural_codecs):
        raise ValueError("image_schedule='step' is the JPEG robot's (variant 'jpeg', no neural_codecs)")
    out = Path(cfg.out or default_path(cfg.variant, cfg.paper_bits, cfg.image_schedule))
    vq = load_vqvae(Path(cfg.vqvae))
    link = FeatureLink(vq)
    p = cfg.ppo
    if cfg.neural_codecs and cfg.variant != "jpeg":
        raise ValueError("neural_codecs needs the 'jpeg' (image-link) robot variant")
    robot = Robot(RobotSpec(cfg.variant, cfg.hidden, cfg.action_input))
    if cfg.init:
        init = Robot.load(Path(cfg.init))
        if init.spec != robot.spec:
            raise ValueError(f"{cfg.init} is a {init.spec}, not a {robot.spec}")
        robot = init.train()
    net = robot.net
    mean, std = link.feature_stats(seed=cfg.seed)
    env = CameraCartPole(p.num_envs, cfg.seed)
    messages: ImageMessages | VQMessages
    if cfg.variant == "jpeg":
        # The setting descriptor is already in [0, 1]: no standardisation for it.
        mean = torch.cat([mean, torch.zeros(JPEG_SETTING_DIM)])
        std = torch.cat([std, torch.ones(JPEG_SETTING_DIM)])
        grid = [NeuralSetting.load(c) for c in cfg.neural_codecs.split(",")] if cfg.neural_codecs else jpeg.GRID
        messages = ImageMessages(ImageLink(vq, p.num_envs, env.camera.height, env.camera.width), p.num_envs, rng,
                                 jpeg.DYNAMIC_PALETTE if per_step else grid, per_step, cfg.max_skip)
    else:
        channel = Channel(cfg.variant, p.num_envs, cfg.max_skip, rng, difficulty=0.0, paper_bits=cfg.paper_bits)
        messages = VQMessages(link, channel, p.num_envs, robot.spec.with_level, cfg.action_input)
        if cfg.action_input:  # a one-hot: no standardisation for it
            mean, std = torch.cat([mean, torch.zeros(ACTION_CODES)]), torch.cat([std, torch.ones(ACTION_CODES)])
    if not cfg.init:  # a warm start keeps the normalisation it was trained with
        net.trunk.set_input_norm(mean, std)
    opt = torch.optim.Adam(net.parameters(), lr=p.lr, eps=1e-5)
    gen = torch.Generator().manual_seed(cfg.seed)
    state = net.initial_state(p.num_envs)
    first = np.ones(p.num_envs, bool)
    n_updates = cfg.total_steps // (p.num_envs * p.num_steps)
    buf = ppo.Rollout(p.num_steps, p.num_envs, net.trunk.in_dim)
    normalize = ppo.RewardNormalizer(p.num_envs, p.gamma)
    ep_len = np.zeros(p.num_envs, np.int64)
    finished: list[int] = []
    log = []
    best = ppo.BestCheckpoint()
    select = cfg.select_every > 0 and cfg.variant != "jpeg"
    t0 = time.perf_counter()
    bar = tqdm(range(n_updates), desc=f"robot {cfg.variant}", mininterval=10)
    for update in bar:
        for g in opt.param_groups:
            g["lr"] = p.lr * (1 - update / n_updates)
        difficulty = min(1.0, update / max(1.0, cfg.curriculum * n_updates))
        messages.set_difficulty(difficulty)
        state0 = (state[0].clone(), state[1].clone())
        for t in range(p.num_steps):
            x = messages.step(env, first)
            action, logprob, value, state = ppo.act(net, x, state, gen)
            reward, term, trunc = env.step(action.numpy())
            done = term | trunc
            if isinstance(messages, VQMessages):
                messages.acted(action)
            buf.x[t], buf.actions[t], buf.logprobs[t], buf.values[t] = x, action, logprob, value
            buf.rewards[t] = torch.as_tensor(normalize(reward, done), dtype=torch.float32)
            buf.starts[t] = torch.as_tensor(first, dtype=torch.float32)
            ep_len += 1
            if done.any():
                finished.extend(ep_len[done].tolist())
                ep_len[done] = 0
                messages.reset(done)
                keep = torch.as_tensor(~done).float().view(1, -1, 1)
                state = (state[0] * keep, state[1] * keep)
            first = done
        with torch.no_grad():
            _, next_value, _ = net.step(messages.step(env, first, commit=False), state)
        adv, ret = ppo.advantages(buf, next_value, torch.as_tensor(first, dtype=torch.float32), p)
        stats = ppo.update(net, opt, buf, state0, adv, ret, p, rng)
        recent = finished[-100:]
        mean_len = float(np.mean(recent)) if recent else 0.0
        log.append({"update": update, "steps": (update + 1) * p.num_envs * p.num_steps, "mean_len": mean_len,
                    "difficulty": difficulty, **stats})
        if select and difficulty >= 1.0 and ((update + 1) % cfg.select_every == 0 or update == n_updates - 1):
            log[-1]["validation"] = v = validate(cfg, robot, vq)
            best.offer(update, net, v, v["mean_len"])
            if cfg.stop_at_cap and v["mean_len"] >= MAX_STEPS:
                break  # ties keep the earliest: the weights saved are those of a full training
        bar.set_postfix(len=f"{mean_len:.0f}", ent=f"{stats['entropy']:.2f}")
    bar.close()
    metrics = {"train_seconds": time.perf_counter() - t0, "train_mean_episode_length_last100": log[-1]["mean_len"],
               "updates": len(log), "planned_updates": n_updates}
    metrics.update(best.restore(net))
    checkpoint.save(robot, out, {**asdict(cfg), "out": str(out)}, metrics, log=log)
    return metrics
