"""The observer's codebook-selection policy: a recurrent actor-critic over 7 actions.

Action ``v`` in 0..6: 0 = no transmission, v >= 1 = quantize the 8 features with the
``2**v``-word codebook and send 8 v bits.
Input per step: the unquantized encoder output (64), a one-hot of the robot's last action
(none / left / right: the robot's actions are fed back), a one-hot of the level it sent last
step, and the age of information at the robot / 10 (clipped at 1). Its LSTM is the memory of
what the robot has been told.

With ``replica`` (ours, beyond the paper): the observer also runs a copy of the robot
(``RobotReplica``: it knows the robot's policy and what it has sent it) and its input gains
what the replica predicts each possible message would do: |P(right | v) - P(right | 6 bits)|
for v = 0..5 and P(right | 6 bits). The policy can then learn when a message changes the
robot's action, the quantity the paper's analysis finds the learnt policies track.

With ``distortion`` (ours): the observer keeps a copy of the features the robot side holds
(``HeldCopy``: on a lossless channel it knows exactly what it sent) and its input gains how
far each possible message would leave the robot side from this step's encoder output: the
latent distortion of keeping the held features (v = 0) and of each codebook, as
-10 log10(MSE) ("latent PSNR"), what a Level A message buys. ``DistortionRule`` is the same
rule without learning (``distortion_choice``), a baseline as ``VoIObserver`` is for Level C.

Rewards (``train/observer.py: level_reward``): Level A = PSNR of the robot-side reconstruction, Level B =
-state MSE of the robot-side estimator plus a survival reward per step (0.1: without it ending
the episode early paid), Level C = the robot's control reward; each minus ``beta * v``.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from dfc_ros import checkpoint
from dfc_ros.agents.recurrent import FusedStep, LSTMState, RecurrentActorCritic
from dfc_ros.agents.robot import AOI_SCALE, FEATURE_DIM, N_LEVELS, Receiver, Robot, RobotRuntime

if TYPE_CHECKING:  # pragma: no cover - typing only
    from dfc_ros.codec.vqvae import VQVAE
    from dfc_ros.envs.remote_pomdp import FeatureLink

INPUT_DIM = FEATURE_DIM + 3 + N_LEVELS + 1
REPLICA_DIM = N_LEVELS  # what-if features of the robot replica
DISTORTION_DIM = N_LEVELS  # what-if latent distortion of each message
LEVEL_NAMES = ("A", "B", "C")


def input_dim(replica: bool, distortion: bool = False) -> int:
    return INPUT_DIM + (REPLICA_DIM if replica else 0) + (DISTORTION_DIM if distortion else 0)


@dataclass
class ObserverSpec:
    level: str = "C"  # which reward it was trained for: A (PSNR), B (state MSE), C (control)
    beta: float = 0.1  # cost per bit per feature in its reward
    robot: str = "robust"  # robot variant it was trained with
    hidden: int = 64  # LSTM size
    replica: bool = False  # input includes its robot replica's what-if predictions (ours)
    distortion: bool = False  # input includes the what-if latent distortion of each message (ours)


class Observer(nn.Module):
    def __init__(self, spec: ObserverSpec):
        super().__init__()
        if spec.level not in LEVEL_NAMES:
            raise ValueError(f"observer level must be one of {LEVEL_NAMES}, got {spec.level!r}")
        self.spec = spec
        self.net = RecurrentActorCritic(input_dim(spec.replica, spec.distortion), N_LEVELS, spec.hidden)

    @classmethod
    def load(cls, path: Path) -> "Observer":
        cfg = checkpoint.load_meta(path).get("config", {})
        spec = ObserverSpec(
            level=cfg.get("level", "C"), beta=cfg.get("beta", 0.0), robot=cfg.get("robot", "robust"),
            hidden=cfg.get("hidden", 64), replica=bool(cfg.get("replica", False)),
            distortion=bool(cfg.get("distortion", False)),
        )
        obs = cls(spec)
        checkpoint.load(obs, path)
        return obs.eval()


class ObserverMemory:
    """What the observer tracks besides its LSTM: the robot's last action, last sent level, AoI."""

    def __init__(self, n: int):
        self.last_action = torch.zeros(n, dtype=torch.long)  # 0 = none yet, 1 = left, 2 = right
        self.last_bits = torch.zeros(n, dtype=torch.long)
        self.aoi = torch.zeros(n)

    def features(self, z: torch.Tensor, what_if: torch.Tensor | None = None) -> torch.Tensor:
        parts = [
            z.reshape(len(z), -1),
            F.one_hot(self.last_action, 3).float(),
            F.one_hot(self.last_bits, N_LEVELS).float(),
            (self.aoi / AOI_SCALE).clamp(max=1.0).unsqueeze(1),
        ]
        if what_if is not None:
            parts.append(what_if)
        return torch.cat(parts, 1)

    def sent(self, bits: torch.Tensor) -> None:
        self.last_bits = bits.clone()
        self.aoi = torch.where(bits > 0, torch.zeros_like(self.aoi), self.aoi + 1)

    def robot_acted(self, action: torch.Tensor) -> None:
        self.last_action = action.long() + 1

    def reset(self, mask: torch.Tensor) -> None:
        self.last_action[mask] = 0
        self.last_bits[mask] = 0
        self.aoi[mask] = 0.0


class RobotReplica:
    """The observer's copy of the robot (greedy, the same weights), fed what was sent.

    ``predict(z)`` gives the robot's P(right) after each possible message of this step
    (level 0 = none .. 6 bits), ``(7, N)``, without advancing the copy; ``commit(bits)`` then
    advances it with the message actually sent. With no acknowledgements, on a lossy channel
    the copy can drift from the real robot, as any open-loop estimate would.
    """

    def __init__(self, robot: Robot, link: FeatureLink, n: int):
        self.runtime = RobotRuntime(robot, n, greedy=True)
        self.link = link
        self.n = n
        self._pending: tuple[Receiver, LSTMState] | None = None

    def spawn(self) -> RobotReplica:
        """A new replica of the same robot, with its own memory."""
        return RobotReplica(self.runtime.robot, self.link, self.n)

    def reset(self, mask: torch.Tensor | None = None) -> None:
        self.runtime.reset(mask)
        self._pending = None

    @torch.no_grad()
    def predict(self, z: torch.Tensor) -> torch.Tensor:
        n, rt = len(z), self.runtime
        levels = torch.arange(N_LEVELS).repeat_interleave(n)  # (7n,): level-major
        _, zq = self.link.quantize(z.repeat(N_LEVELS, 1, 1), levels)
        what_if = Receiver(N_LEVELS * n)
        what_if.held = rt.receiver.held.repeat(N_LEVELS, 1)
        what_if.aoi = rt.receiver.aoi.repeat(N_LEVELS)
        what_if.receive(zq, levels)
        state = (rt.state[0].repeat(1, N_LEVELS, 1), rt.state[1].repeat(1, N_LEVELS, 1))
        logits, _, new_state = rt.robot.net.step(what_if.features(rt.robot.spec.with_level), state)
        self._pending = (what_if, new_state)
        return torch.softmax(logits, -1)[:, 1].view(N_LEVELS, n)

    def commit(self, bits: torch.Tensor) -> None:
        assert self._pending is not None, "predict() first"
        what_if, new_state = self._pending
        rt = self.runtime
        rows = bits.long() * self.n + torch.arange(self.n)
        rt.receiver.held, rt.receiver.aoi = what_if.held[rows], what_if.aoi[rows]
        rt.receiver.bits = bits.long().clone()
        rt.state = (new_state[0][:, rows], new_state[1][:, rows])
        self._pending = None


def voi_choice(p_right: torch.Tensor, threshold: float) -> torch.Tensor:
    """The value-of-information rule on ``(7, N)`` replica predictions: per episode, the
    cheapest level whose P(right) is within ``threshold`` of the 6-bit one (which always
    qualifies)."""
    close = (p_right - p_right[-1]).abs() <= threshold
    return close.float().argmax(0)


def what_if_features(p_right: torch.Tensor) -> torch.Tensor:
    """``(7, N)`` replica predictions -> the observer's ``(N, 7)`` input: the gap of each
    cheaper level to the 6-bit prediction, and the 6-bit prediction itself."""
    gaps = (p_right[:-1] - p_right[-1]).abs()
    return torch.cat([gaps, p_right[-1:]], 0).T


class HeldCopy:
    """The observer's copy of the features the robot side holds (``Receiver.held``), fed what
    was sent. ``predict(z)`` gives the latent PSNR, -10 log10(MSE to ``z``) in dB, of what the
    robot side would hold after each possible message of this step, ``(7, N)`` (level 0 =
    none: the held features); ``commit(bits)`` then updates the copy with the message sent.
    As the replica, with no acknowledgements it drifts from the robot side on a lossy channel."""

    def __init__(self, vqvae: VQVAE, n: int):
        self.vqvae = vqvae
        self.n = n
        self.held = torch.zeros(n, FEATURE_DIM)
        self._pending: torch.Tensor | None = None

    def spawn(self) -> HeldCopy:
        return HeldCopy(self.vqvae, self.n)

    def reset(self, mask: torch.Tensor | None = None) -> None:
        if mask is None:
            self.held.zero_()
        else:
            self.held[mask] = 0.0
        self._pending = None

    @torch.no_grad()
    def predict(self, z: torch.Tensor) -> torch.Tensor:
        n = len(z)
        _, zq = self.vqvae.quantize_all(z)  # (N, 6, F, D)
        options = torch.cat([self.held.unsqueeze(1), zq.reshape(n, N_LEVELS - 1, FEATURE_DIM)], 1)  # (N, 7, 64)
        self._pending = options
        mse = (options - z.reshape(n, 1, FEATURE_DIM)).pow(2).mean(2)
        return (-10.0 * torch.log10(mse.clamp_min(1e-8))).T

    def commit(self, bits: torch.Tensor) -> None:
        assert self._pending is not None, "predict() first"
        self.held = self._pending[torch.arange(self.n), bits.long()].clone()
        self._pending = None


def distortion_choice(latent_psnr: torch.Tensor, lam: float) -> torch.Tensor:
    """The rule on ``(7, N)`` latent PSNRs: per episode the level maximising latent PSNR -
    ``lam`` x bits (Level A's objective with the latent PSNR for the image's)."""
    return (latent_psnr - lam * torch.arange(N_LEVELS, dtype=latent_psnr.dtype).unsqueeze(1)).argmax(0)


def distortion_features(latent_psnr: torch.Tensor) -> torch.Tensor:
    """``(7, N)`` latent PSNRs -> the observer's ``(N, 7)`` input: each cheaper level's gain
    over the 6-bit one and the 6-bit one itself (scaled to ~1)."""
    return torch.cat([(latent_psnr[:-1] - latent_psnr[-1]) / 10.0, latent_psnr[-1:] / 30.0], 0).T


class ObserverRuntime:
    """An observer choosing codebooks step by step for ``n`` parallel episodes. An observer
    trained with a replica needs one (``RobotReplica`` of the robot it drives)."""

    def __init__(self, observer: Observer, n: int = 1, greedy: bool = True, seed: int = 0,
                 replica: RobotReplica | None = None, fused: bool = False, held: HeldCopy | None = None):
        """``fused``: step with ``FusedStep`` (inference only: the nodes' batch-1 case)."""
        if observer.spec.replica and replica is None:
            raise ValueError("this observer was trained with a robot replica: pass replica=RobotReplica(...)")
        if observer.spec.distortion and held is None:
            raise ValueError("this observer was trained with distortion inputs: pass held=HeldCopy(...)")
        self.observer = observer
        self.n = n
        self.greedy = greedy
        self.seed = seed
        self.fused = fused
        self.replica = replica if observer.spec.replica else None
        self.held = held if observer.spec.distortion else None
        self.memory = ObserverMemory(n)
        self.state: LSTMState = observer.net.initial_state(n)
        self.gen = torch.Generator().manual_seed(seed)
        self.step = FusedStep(observer.net) if fused else observer.net.step

    @classmethod
    def greedy_with(cls, observer: Observer, robot: Robot, link: FeatureLink, n: int) -> ObserverRuntime:
        """The greedy runtime that drives ``robot`` over ``link`` (with its replica or held copy
        where the observer was trained with one), as evaluation runs it."""
        return cls(observer, n, greedy=True, replica=RobotReplica(robot, link, n) if observer.spec.replica else None,
                   held=HeldCopy(link.vqvae, n) if observer.spec.distortion else None)

    def spawn(self, seed: int) -> ObserverRuntime:
        """A new runtime of the same observer (and a new replica), with its own memory."""
        return ObserverRuntime(self.observer, self.n, self.greedy, seed,
                               self.replica.spawn() if self.replica is not None else None, self.fused,
                               self.held.spawn() if self.held is not None else None)

    def reset(self, mask: torch.Tensor | None = None) -> None:
        mask = torch.ones(self.n, dtype=torch.bool) if mask is None else mask
        self.memory.reset(mask)
        if self.replica is not None:
            self.replica.reset(mask)
        if self.held is not None:
            self.held.reset(mask)
        keep = (~mask).float().view(1, -1, 1)
        self.state = (self.state[0] * keep, self.state[1] * keep)

    def what_if(self, z: torch.Tensor) -> torch.Tensor | None:
        """The extra input of an observer trained with a replica and/or distortion inputs."""
        parts = []
        if self.replica is not None:
            parts.append(what_if_features(self.replica.predict(z)))
        if self.held is not None:
            parts.append(distortion_features(self.held.predict(z)))
        return torch.cat(parts, 1) if parts else None

    @torch.no_grad()
    def choose(self, z: torch.Tensor) -> np.ndarray:
        """Encoder output ``z (N, 8, 8)`` -> codebook bits per env (0 = no transmission)."""
        logits, _, self.state = self.step(self.memory.features(z, self.what_if(z)), self.state)
        if self.greedy:
            bits = logits.argmax(-1)
        else:
            bits = torch.multinomial(torch.softmax(logits, -1), 1, generator=self.gen).squeeze(1)
        self.memory.sent(bits)
        if self.replica is not None:
            self.replica.commit(bits)
        if self.held is not None:
            self.held.commit(bits)
        return bits.numpy()

    def robot_acted(self, action: np.ndarray) -> None:
        self.memory.robot_acted(torch.as_tensor(action))


class StaticObserver:
    """Baseline: the same codebook every step."""

    def __init__(self, bits: int, n: int = 1):
        if not 0 <= bits <= N_LEVELS - 1:
            raise ValueError(f"static codebook bits must be in 0..{N_LEVELS - 1}, got {bits}")
        self.bits = bits
        self.n = n

    def spawn(self, seed: int) -> StaticObserver:
        return StaticObserver(self.bits, self.n)

    def reset(self, mask: torch.Tensor | None = None) -> None:
        pass

    def choose(self, z: torch.Tensor) -> np.ndarray:
        return np.full(len(z), self.bits, dtype=np.int64)

    def robot_acted(self, action: np.ndarray) -> None:
        pass


class VoIObserver:
    """Baseline without learning: message length follows the value of information.

    The paper remarks that the learnt policies send long messages when the information changes
    what the robot does. This observer does exactly that by construction: it runs a replica of
    the robot (the observer knows the robot's policy and what it has sent it) and, each step,
    predicts the robot's P(right) after each possible message (0 = none .. 6 bits). It sends the
    cheapest level whose predicted P(right) is within ``threshold`` of the 6-bit one, so nothing
    is sent when silence leaves the robot's action distribution (nearly) unchanged. One knob:
    ``threshold`` in [0, 1]. On a lossy channel the replica can drift from the real robot (no
    acknowledgements), as any open-loop estimate would.
    """

    def __init__(self, robot: Robot, link: FeatureLink, n: int, threshold: float):
        if not 0.0 <= threshold <= 1.0:
            raise ValueError(f"VoI threshold must be in [0, 1], got {threshold}")
        self.replica = RobotReplica(robot, link, n)
        self.n = n
        self.threshold = threshold

    def reset(self, mask: torch.Tensor | None = None) -> None:
        self.replica.reset(mask)

    @torch.no_grad()
    def choose(self, z: torch.Tensor) -> np.ndarray:
        bits = voi_choice(self.replica.predict(z), self.threshold)
        self.replica.commit(bits)
        return bits.numpy()

    def robot_acted(self, action: np.ndarray) -> None:
        pass


class DistortionRule:
    """Baseline without learning for Levels A and B: each step the level maximising latent PSNR
    - ``lam`` x bits (``distortion_choice`` on a ``HeldCopy``): nothing is sent while the
    features the robot holds are still close to what the camera shows. One knob, ``lam`` >= 0
    (dB per bit per feature)."""

    def __init__(self, vqvae: VQVAE, n: int, lam: float):
        if lam < 0:
            raise ValueError(f"distortion rule lambda must be >= 0, got {lam}")
        self.held = HeldCopy(vqvae, n)
        self.n = n
        self.lam = lam

    def reset(self, mask: torch.Tensor | None = None) -> None:
        self.held.reset(mask)

    @torch.no_grad()
    def choose(self, z: torch.Tensor) -> np.ndarray:
        bits = distortion_choice(self.held.predict(z), self.lam)
        self.held.commit(bits)
        return bits.numpy()

    def robot_acted(self, action: np.ndarray) -> None:
        pass
