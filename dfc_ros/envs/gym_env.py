"""The observer's decision problem as a Gymnasium environment: ``dfc_ros/RemoteCartPole-v0``.

## Description

A CartPole is balanced by a remote robot that never sees it: an observer films it, encodes the
frame pair with the shipped VQ-VAE into 8 features, and each step decides how many bits per
feature to send the robot (or to send nothing). The robot (a shipped, frozen recurrent policy)
acts on what it has received; physics steps. The agent of this environment is the observer:
it trades the level's reward (what the robot side does with the message) against the bits it
sends. The robot, the VQ-VAE and (Level B) the robot side's state estimator are inside the
environment, as in observer training (``train/observer.py``), whose per-step loop this is.

```python
import gymnasium as gym
import dfc_ros.envs  # registers dfc_ros/RemoteCartPole-v0
env = gym.make("dfc_ros/RemoteCartPole-v0", level="C", beta=0.1)
obs, info = env.reset(seed=0)
obs, reward, terminated, truncated, info = env.step(env.action_space.sample())
```

## Action Space

``Discrete(7)``: ``0`` = send nothing this step (the robot keeps what it holds), ``v`` in 1..6 =
quantize the 8 features with the ``2**v``-word codebook and send them (8 v bits).

## Observation Space

``Box(float32, (d,))``, the observer network's input (``agents/observer.py``:
``ObserverMemory.features``), in this order:

| slice      | what                                                                 | range     |
|------------|----------------------------------------------------------------------|-----------|
| 0:64       | the VQ-VAE encoder's output for this step's frame pair, unquantized  | unbounded |
| 64:67      | one-hot of the robot's last action: none yet / left / right         | {0, 1}    |
| 67:74      | one-hot of the level the robot received last step (0..6)            | {0, 1}    |
| 74         | age of the robot's information (steps since a message arrived) / 10, clipped at 1 | [0, 1] |

``d`` = 75, and with the optional side inputs (``agents/observer.py: SideInputs``) appended in
this order:

- ``replica=True`` (+7): the observer's copy of the robot predicts its P(right) after each
  possible message; |P(right | v) - P(right | 6 bits)| for v = 0..5, then P(right | 6 bits), in [0, 1].
- ``distortion=True`` (+7): the latent PSNR of what the robot side would hold after each message,
  each cheaper level's gain over 6 bits / 10 dB, then the 6-bit one / 30 dB; unbounded.
- ``estimate=True`` (+14, Level B only): the distance of the robot side's state estimate after
  each message to the observer's reference estimate, log-scaled ((log10(d + 1e-6) + 4) / 2,
  >= -1), then a one-hot of the estimate rule's pick.
- ``loss_estimate=True`` (+1): the estimated erasure probability of the channel, from the robot's
  feedback (the fraction of the episode's messages lost, recent ones weighted more), in [0, 1].

The environment keeps only the memory above; a policy that wants more keeps its own (the
shipped observers use an LSTM). The shipped observers standardise the 64 features with fixed
statistics (``FeatureLink.feature_stats``): their scale is ~0.2.

## Rewards

``envs/system.py: level_reward``, what observer training pays:

- Level A: the PSNR (dB) of the robot side's reconstruction of the camera frames;
- Level B: -the mean squared error of the robot side's state estimate (4 state variables),
  plus a survival reward of 0.1 per step (``survival``);
- Level C: the robot's control reward, 1 - |x| / 4.8 - |theta| / (2 pi / 15), 0 on the step
  that ends the episode by a fall;

each minus ``beta`` x v (v bits per feature sent, 0 for silence; paid also when the channel
erases the message).

## Starting State

CartPole-v1's: every state variable uniform in [-0.05, 0.05]; the robot side holds nothing
(zero features, as when the robot node starts).

## Episode End

Terminated when the robot lets the pole fall or the cart leave the track (|theta| > 12 deg or
|x| > 2.4); truncated after 500 steps. The observation returned on the last step is the
observer's input for the final state (the frames of the last two states).

## Arguments

``gym.make("dfc_ros/RemoteCartPole-v0", **options)`` with the fields of
``RemoteCartPoleConfig`` (level, beta, robot, replica, distortion, estimate, loss, survival,
rule_lambda, rule_threshold and model paths); seed with ``reset(seed=...)``. A ``reset`` right
after an episode ends goes on with the next episode of the same random stream; a ``reset`` with
a seed, or in the middle of an episode, starts a new system.

## Vector Environment

``gym.make_vec("dfc_ros/RemoteCartPole-v0", num_envs=n, **options)`` makes
``RemoteCartPoleVectorEnv``: the ``n`` sub-environments are the ``n`` episode slots of one
batched ``RemoteSystem`` (one encoder and robot call per step for all of them), not ``n``
copies of this environment. Autoreset mode ``SAME_STEP``: a finished slot starts its next
episode at once; the step returns the new episode's first observation, the final observation
in ``info["final_obs"]`` (an object array, set where ``info["_final_obs"]``) and that step's
info in ``info["final_info"]``. ``render`` is not supported on it.

## Version History

* v0: the shipped models, the observer input of ``agents/observer.py``.
"""

from __future__ import annotations

from dataclasses import dataclass, fields
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
import torch
from gymnasium.vector import AutoresetMode, VectorEnv
from gymnasium.vector.utils import batch_space

from dfc_ros import envs, models_registry
from dfc_ros.agents.estimator import Estimator
from dfc_ros.agents.observer import (
    DISTORTION_DIM,
    ESTIMATE_DIM,
    INPUT_DIM,
    LOSS_DIM,
    REPLICA_DIM,
    EstimateCopy,
    ObserverMemory,
    ObserverSpec,
    SideInputs,
    input_dim,
    observe_step,
)
from dfc_ros.agents.robot import FEATURE_DIM, N_LEVELS, Robot
from dfc_ros.codec.vqvae import VQVAE, load_vqvae
from dfc_ros.envs.erasure import check_loss
from dfc_ros.envs.system import DEFAULT_SURVIVAL, RemoteSystem, StepResult, level_reward
from dfc_ros.sim import cartpole

ENV_ID = envs.ENV_ID


@dataclass
class RemoteCartPoleConfig:
    level: str = "C"  # reward: A (robot-side PSNR, dB), B (-robot-side state MSE + survival), C (control reward)
    beta: float = 0.1  # cost per bit per feature sent, subtracted from the reward
    robot: str = "robust"  # shipped robot variant: paper or robust
    replica: bool = False  # observation gains the robot replica's what-if P(right) (+7)
    distortion: bool = False  # observation gains the what-if latent distortion of each message (+7)
    estimate: bool = False  # observation gains the what-if Level B estimate distances and the rule's pick (+14)
    loss_estimate: bool = False  # observation gains the estimated erasure probability, from the feedback (+1)
    loss: float = 0.0  # probability that the channel erases a message (the bits are paid all the same)
    survival: float = -1.0  # reward per step the episode goes on (-1 = the level's default: B 0.1, A and C 0)
    rule_lambda: float = 0.0  # estimate inputs: the estimate rule's cost per bit, squared state units (0 = beta)
    rule_threshold: float = 0.2  # estimate inputs with a replica: the rule's VoI threshold on P(right)
    vqvae: str = ""  # VQ-VAE checkpoint ("" = the shipped one)
    robot_path: str = ""  # robot checkpoint ("" = the shipped robot of `robot`)
    estimator: str = ""  # Level B: the robot side's estimator checkpoint ("" = the shipped one)
    reference_estimator: str = ""  # estimate inputs: the observer's reference estimator ("" = the shipped 6-bit one)

    @classmethod
    def from_options(cls, **options: Any) -> RemoteCartPoleConfig:
        known = {f.name for f in fields(cls)}
        unknown = sorted(set(options) - known)
        if unknown:
            raise ValueError(f"unknown RemoteCartPole option(s) {', '.join(unknown)} "
                             f"(known: {', '.join(sorted(known))})")
        cfg = cls(**options)
        cfg.check()
        return cfg

    @classmethod
    def given(cls, config: RemoteCartPoleConfig | None, options: dict[str, Any]) -> RemoteCartPoleConfig:
        """The environments' ``config`` or ``options`` (not both), checked."""
        if config is None:
            return cls.from_options(**options)
        if options:
            raise ValueError("pass either config or options, not both")
        config.check()
        return config

    def check(self) -> None:
        if self.level not in models_registry.LEVELS:
            raise ValueError(f"level must be one of {models_registry.LEVELS}, got {self.level!r}")
        if not self.beta >= 0:
            raise ValueError(f"beta must be >= 0, got {self.beta}")
        if self.robot not in models_registry.ROBOT_VARIANTS:
            raise ValueError(f"robot must be one of {models_registry.ROBOT_VARIANTS}, got {self.robot!r}")
        check_loss(self.loss)
        if self.estimate and self.level != "B":
            raise ValueError("estimate inputs are Level B's (they read the Level B estimator): use level='B'")
        if not 0.0 <= self.rule_threshold <= 1.0:
            raise ValueError(f"rule_threshold must be in [0, 1], got {self.rule_threshold}")

    @property
    def survival_reward(self) -> float:
        return DEFAULT_SURVIVAL[self.level] if self.survival < 0 else self.survival


@dataclass
class Models:
    """The frozen models inside the environment, loaded once per environment."""

    vqvae: VQVAE
    robot: Robot
    estimator: Estimator | None  # Level B: the robot side's
    reference: Estimator | None  # estimate inputs: the observer's reference

    @classmethod
    def load(cls, cfg: RemoteCartPoleConfig) -> Models:
        def path(given: str, default: Path, what: str) -> Path:
            return models_registry.require(Path(given) if given else default, what)

        vq = load_vqvae(path(cfg.vqvae, models_registry.vqvae_path(), "VQ-VAE"))
        robot = Robot.load(path(cfg.robot_path, models_registry.robot_path(cfg.robot), f"{cfg.robot} robot"))
        est = ref = None
        if cfg.level == "B":
            est = Estimator.load(path(cfg.estimator, models_registry.estimator_path(), "Level B estimator"))
        if cfg.estimate:
            default_ref = models_registry.model_path(models_registry.adapted_estimator_name(static_bits=6))
            ref = Estimator.load(path(cfg.reference_estimator, default_ref, "reference estimator"))
        return cls(vq.eval(), robot, est, ref)


def observation_space(cfg: RemoteCartPoleConfig) -> gym.spaces.Box:
    """The observer input's ``Box``, with the bounds of each part (see the module doc)."""
    low, high = [np.full(FEATURE_DIM, -np.inf)], [np.full(FEATURE_DIM, np.inf)]
    bounded = INPUT_DIM - FEATURE_DIM  # one-hots and AoI
    low.append(np.zeros(bounded))
    high.append(np.ones(bounded))
    if cfg.replica:
        low.append(np.zeros(REPLICA_DIM))
        high.append(np.ones(REPLICA_DIM))
    if cfg.distortion:
        low.append(np.full(DISTORTION_DIM, -np.inf))
        high.append(np.full(DISTORTION_DIM, np.inf))
    if cfg.estimate:
        low += [np.full(N_LEVELS, -1.0), np.zeros(N_LEVELS)]
        high += [np.full(N_LEVELS, np.inf), np.ones(N_LEVELS)]
    if cfg.loss_estimate:
        low.append(np.zeros(LOSS_DIM))
        high.append(np.ones(LOSS_DIM))
    lo, hi = np.concatenate(low).astype(np.float32), np.concatenate(high).astype(np.float32)
    assert len(lo) == input_dim(cfg.replica, cfg.distortion, cfg.estimate, cfg.loss_estimate)
    assert ESTIMATE_DIM == 2 * N_LEVELS
    return gym.spaces.Box(lo, hi, dtype=np.float32)


class ObserverProblem:
    """The observer's side of ``n`` episodes of a ``RemoteSystem``: the input it sees
    (``obs``, ``(n, d)``), and ``step(bits)``, which transmits, pays ``level_reward`` and keeps
    the observer's memory and side inputs as observer training does. Finished episodes restart
    at once (the system's autoreset); ``step`` then also gives their final observation."""

    def __init__(self, cfg: RemoteCartPoleConfig, models: Models, n: int, seed: int):
        self.cfg, self.n = cfg, n
        self.survival = cfg.survival_reward
        self.system = RemoteSystem(n, seed, models.vqvae, models.robot, models.estimator,
                                   reconstruct=cfg.level == "A", loss=cfg.loss)
        spec = ObserverSpec(cfg.level, cfg.beta, cfg.robot, replica=cfg.replica, distortion=cfg.distortion,
                            estimate=cfg.estimate, rule_lambda=cfg.rule_lambda or cfg.beta,
                            rule_threshold=cfg.rule_threshold, loss_estimate=cfg.loss_estimate)
        link = self.system.link
        estimate = None
        if cfg.estimate:
            assert models.estimator is not None and models.reference is not None
            estimate = EstimateCopy(models.estimator, models.reference, link, n)
        self.side = SideInputs.for_spec(spec, models.robot, link, n, estimate=estimate)
        self.memory = ObserverMemory(n, cfg.loss_estimate)
        self.obs = self._observe()

    def _features(self, z: torch.Tensor) -> np.ndarray:
        return self.memory.features(z, self.side.what_if(z)[0]).numpy()

    def _observe(self) -> np.ndarray:
        self._z = self.system.observe().clone()  # kept for the final observations of this step
        return self._features(self._z)

    def step(self, bits: np.ndarray) -> tuple[StepResult, np.ndarray, np.ndarray | None]:
        """Send ``bits (n,)``: the step's measurements, the reward ``(n,)`` and, when some
        episodes ended, their final observations ``(k, d)`` in slot order (``obs`` then holds
        their next episodes' first ones)."""
        bits_t = torch.as_tensor(bits, dtype=torch.long)
        res = self.system.transmit(bits_t.numpy())
        observe_step(self.memory, self.side, bits_t, res.action, res.delivered_bits)
        reward = level_reward(self.cfg.level, res, self.cfg.beta, self.survival)
        final = None
        done = res.done
        if done.any():
            final = self._final_observations(res, done)
            mask = torch.as_tensor(done)
            self.memory.reset(mask)
            self.side.reset(mask)
        self.obs = self._observe()
        return res, reward, final

    def _final_observations(self, res: StepResult, done: np.ndarray) -> np.ndarray:
        """The input the observer would see in the finished episodes' final states: the system
        has already drawn their next episodes, so the last frame pair is rendered again from
        the state the step showed and the state it led to (the same physics call)."""
        rows = np.flatnonzero(done)
        final_state = cartpole.step_batch(res.state[rows], res.action[rows])
        camera = self.system.env.camera
        z = self._z.clone()
        z[torch.as_tensor(rows)] = self.system.link.encode_frames(camera.render_batch(res.state[rows]),
                                                                  camera.render_batch(final_state))
        return self._features(z)[rows]  # side inputs predict for every slot; only the finished ones are kept


def step_info(res: StepResult, row: int | slice) -> dict[str, Any]:
    """What a step measured besides the reward, for one slot (``row`` an int) or all (a slice)."""
    def pick(a: np.ndarray) -> Any:
        v = a[row]
        return v.item() if isinstance(row, int) else v

    info = {"bits": pick(res.bits), "delivered_bits": pick(res.delivered_bits), "robot_action": pick(res.action),
            "control_reward": pick(res.reward), "state": res.state[row].copy()}
    if res.psnr_db is not None:
        info["psnr_db"] = pick(res.psnr_db)
    if res.state_mse is not None:
        info["state_mse"] = pick(res.state_mse)
    return info


class RemoteCartPoleEnv(gym.Env[np.ndarray, np.int64]):
    """One episode at a time of the observer's problem (see the module doc); ``gym.make`` makes it."""

    metadata = {"render_modes": ["rgb_array"], "render_fps": 50}

    def __init__(self, render_mode: str | None = None, config: RemoteCartPoleConfig | None = None, **options: Any):
        """``options``: ``RemoteCartPoleConfig``'s fields (or a whole ``config``)."""
        if render_mode is not None and render_mode not in self.metadata["render_modes"]:
            raise ValueError(f"render_mode must be one of {self.metadata['render_modes']} or None, got {render_mode!r}")
        self.config = RemoteCartPoleConfig.given(config, options)
        self.render_mode = render_mode
        self.models = Models.load(self.config)
        self.observation_space = observation_space(self.config)
        self.action_space = gym.spaces.Discrete(N_LEVELS)
        self._problem: ObserverProblem | None = None
        self._episode_over = True

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None
              ) -> tuple[np.ndarray, dict[str, Any]]:
        super().reset(seed=seed)
        if seed is not None or self._problem is None or not self._episode_over:
            # A new system (its episodes' stream from np_random); else the next episode, already begun.
            self._problem = ObserverProblem(self.config, self.models, 1, int(self.np_random.integers(2**31)))
        self._episode_over = False
        return self._problem.obs[0].copy(), {"state": self._problem.system.env.state[0].copy()}

    def step(self, action: Any) -> tuple[np.ndarray, float, bool, bool, dict[str, Any]]:
        if self._problem is None or self._episode_over:
            raise RuntimeError("call reset() before step() (and after an episode ends)")
        bits = int(action)
        if not 0 <= bits < N_LEVELS:
            raise ValueError(f"action must be in 0..{N_LEVELS - 1} (bits per feature), got {action!r}")
        res, reward, final = self._problem.step(np.array([bits], np.int64))
        terminated, truncated = bool(res.terminated[0]), bool(res.truncated[0])
        self._episode_over = terminated or truncated
        obs = final[0] if final is not None else self._problem.obs[0].copy()
        return obs, float(reward[0]), terminated, truncated, step_info(res, 0)

    def render(self) -> np.ndarray | None:
        """``rgb_array``: the camera's current frame (grey, as the observer sees it) as ``(H, W, 3)`` uint8."""
        if self.render_mode != "rgb_array" or self._problem is None:
            return None
        return np.repeat(self._problem.system.env.frame[0][..., None], 3, axis=2)


class RemoteCartPoleVectorEnv(VectorEnv):
    """``num_envs`` episodes of the observer's problem over one batched ``RemoteSystem``
    (autoreset ``SAME_STEP``; see the module doc); ``gym.make_vec`` makes it."""

    metadata = {"autoreset_mode": AutoresetMode.SAME_STEP, "render_modes": []}

    def __init__(self, num_envs: int = 16, config: RemoteCartPoleConfig | None = None, **options: Any):
        if num_envs < 1:
            raise ValueError(f"num_envs must be >= 1, got {num_envs}")
        self.config = RemoteCartPoleConfig.given(config, options)
        self.num_envs = num_envs
        self.models = Models.load(self.config)
        self.single_observation_space = observation_space(self.config)
        self.single_action_space = gym.spaces.Discrete(N_LEVELS)
        self.observation_space = batch_space(self.single_observation_space, num_envs)
        self.action_space = batch_space(self.single_action_space, num_envs)
        self._problem: ObserverProblem | None = None

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None
              ) -> tuple[np.ndarray, dict[str, Any]]:
        """Starts ``num_envs`` new episodes (a new system, its stream from ``seed``)."""
        if options and "reset_mask" in options:
            raise ValueError("partial resets (reset_mask) are not supported: finished episodes restart by themselves "
                             "(autoreset SAME_STEP)")
        super().reset(seed=seed)
        self._problem = ObserverProblem(self.config, self.models, self.num_envs, int(self.np_random.integers(2**31)))
        state = self._problem.system.env.state.copy()
        return self._problem.obs.copy(), {"state": state, "_state": np.ones(self.num_envs, bool)}

    def step(self, actions: Any) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, dict[str, Any]]:
        if self._problem is None:
            raise RuntimeError("call reset() before step()")
        bits = np.asarray(actions)
        if bits.shape != (self.num_envs,) or not np.issubdtype(bits.dtype, np.integer):
            raise ValueError(f"actions must be {self.num_envs} integers, got {bits.dtype} {bits.shape}")
        if bits.min() < 0 or bits.max() >= N_LEVELS:
            raise ValueError(f"actions must be in 0..{N_LEVELS - 1} (bits per feature), got {bits.tolist()}")
        res, reward, final = self._problem.step(bits.astype(np.int64))
        everyone = np.ones(self.num_envs, bool)
        step = step_info(res, slice(None))
        infos: dict[str, Any] = {**step, **{f"_{k}": everyone for k in step}}
        done = res.done
        if final is not None:
            rows = np.flatnonzero(done)
            final_obs = np.full(self.num_envs, None, dtype=object)
            for row, obs in zip(rows, final):
                final_obs[row] = obs
            infos["final_obs"], infos["_final_obs"] = final_obs, done.copy()
            infos["final_info"] = {**step, **{f"_{k}": done.copy() for k in step}}
            infos["_final_info"] = done.copy()
        return self._problem.obs.copy(), reward, res.terminated.copy(), res.truncated.copy(), infos
