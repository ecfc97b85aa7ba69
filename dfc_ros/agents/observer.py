"""The observer's codebook-selection policy: a recurrent actor-critic over 7 actions.

Action ``v`` in 0..6: 0 = no transmission, v >= 1 = quantize the 8 features with the
``2**v``-word codebook and send 8 v bits.
Input per step: the unquantized encoder output (64), a one-hot of the robot's last action
(none / left / right: the robot's actions are fed back), a one-hot of the level the robot
received last step, and the age of information at the robot / 10 (clipped at 1). Its LSTM is
the memory of what the robot has been told.

Feedback closes the loop on a lossy channel: every robot Action reports the ``codebook_bits``
of the message it was computed from (0 = none received), and the observer gets it before its
next choice (``robot_acted(action, received)``). Its memory and every copy of the robot side
(replica, held copy, estimate copy) first advance with what was sent (``commit``), then take
the step again with what the robot received where that differs (``received``): a lost message
is known one step later at no channel cost. On a lossless link the two are the same.

With ``loss_estimate`` (ours): the input also gains the observer's estimate of the channel's
erasure probability, from that feedback (``ObserverMemory``: the fraction of this episode's
messages lost, recent ones weighted more), so one policy can be frugal on a clean link and
resend on a lossy one instead of hedging between them.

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

With ``estimate`` (ours; Level B): the observer runs a copy of the robot side's Level B
estimator (``EstimateCopy``: it knows that estimator and what it has sent) and its own
reference estimate of the state (an estimator fed the 6-bit message every step), and its input
gains how far each possible message would leave the robot side's estimate from the reference
one (the mean squared distance over the 4 state variables) and what the rule
``estimate_choice`` picks on them (the cheapest message by distance + lambda x bits among those
that leave the replica's action within a VoI threshold; its knobs are the spec's ``rule_lambda``
and ``rule_threshold``): the rule is its warm start and, as ``EstimateRule``, a baseline. With
the distances alone the warm start did not take (its greedy policy sent nothing). A message can steer
the robot side's estimate towards the reference, so the rule's estimate can be better than the
6-bit one's with the same estimator (results/level_b_estimate.json).

Rewards (``envs/system.py: level_reward``, what training pays): Level A = PSNR of the robot-side
reconstruction, Level B = -state MSE of the robot-side estimator plus a survival reward per step
(0.1: without it ending the episode early paid), Level C = the robot's control reward; each minus
``beta * v``.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Protocol

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from dfc_ros import checkpoint
from dfc_ros.agents.estimator import Estimator, EstimatorInput
from dfc_ros.agents.recurrent import FusedStep, LSTMState, RecurrentActorCritic
from dfc_ros.agents.robot import ACTION_CODES, AOI_SCALE, FEATURE_DIM, N_LEVELS, Receiver, Robot, RobotRuntime

if TYPE_CHECKING:  # pragma: no cover - typing only
    from dfc_ros.codec.vqvae import VQVAE
    from dfc_ros.envs.remote_pomdp import FeatureLink

INPUT_DIM = FEATURE_DIM + 3 + N_LEVELS + 1
REPLICA_DIM = N_LEVELS  # what-if features of the robot replica
DISTORTION_DIM = N_LEVELS  # what-if latent distortion of each message
ESTIMATE_DIM = 2 * N_LEVELS  # what-if state-estimate distance of each message, the estimate rule's pick
LOSS_DIM = 1  # the estimated erasure probability (loss_estimate)
# Loss estimate: each message's weight 1 / (messages so far + 2) (two delivered ones assumed at the
# start, so one early loss does not read as a dead link), never below this (~the last 20 messages).
LOSS_WEIGHT_MIN = 0.05
LEVEL_NAMES = ("A", "B", "C")


def input_dim(replica: bool, distortion: bool = False, estimate: bool = False, loss_estimate: bool = False) -> int:
    return (INPUT_DIM + (REPLICA_DIM if replica else 0) + (DISTORTION_DIM if distortion else 0)
            + (ESTIMATE_DIM if estimate else 0) + (LOSS_DIM if loss_estimate else 0))


@dataclass
class ObserverSpec:
    level: str = "C"  # which reward it was trained for: A (PSNR), B (state MSE), C (control)
    beta: float = 0.1  # cost per bit per feature in its reward
    robot: str = "robust"  # robot variant it was trained with
    hidden: int = 64  # LSTM size
    replica: bool = False  # input includes its robot replica's what-if predictions (ours)
    distortion: bool = False  # input includes the what-if latent distortion of each message (ours)
    estimate: bool = False  # input includes the what-if state-estimate distance of each message, the rule's pick (ours)
    rule_lambda: float = 0.0  # estimate: the rule's cost per bit (squared state units)
    rule_threshold: float = 1.0  # estimate: the rule's VoI threshold (with a replica)
    loss_estimate: bool = False  # input includes the estimated erasure probability, from the feedback (ours)


class Observer(nn.Module):
    def __init__(self, spec: ObserverSpec):
        super().__init__()
        if spec.level not in LEVEL_NAMES:
            raise ValueError(f"observer level must be one of {LEVEL_NAMES}, got {spec.level!r}")
        self.spec = spec
        dim = input_dim(spec.replica, spec.distortion, spec.estimate, spec.loss_estimate)
        self.net = RecurrentActorCritic(dim, N_LEVELS, spec.hidden)
        self.path: Path | None = None  # the checkpoint it was loaded from

    @classmethod
    def load(cls, path: Path) -> Observer:
        cfg = checkpoint.load_meta(path).get("config", {})
        spec = ObserverSpec(
            level=cfg.get("level", "C"), beta=cfg.get("beta", 0.0), robot=cfg.get("robot", "robust"),
            hidden=cfg.get("hidden", 64), replica=bool(cfg.get("replica", False)),
            distortion=bool(cfg.get("distortion", False)), estimate=bool(cfg.get("estimate", False)),
            rule_lambda=float(cfg.get("imitate_lambda") or cfg.get("beta", 0.0)),
            rule_threshold=float(cfg.get("imitate_threshold", 1.0)),
            loss_estimate=bool(cfg.get("loss_estimate", False)),
        )
        obs = cls(spec)
        checkpoint.load(obs, path)
        obs.path = Path(path)
        return obs.eval()


class ObserverMemory:
    """What the observer tracks besides its LSTM: the robot's last action, last sent level, AoI,
    and (``loss_estimate``: an input too) the estimated erasure probability of the channel."""

    def __init__(self, n: int, loss_estimate: bool = False):
        self.last_action = torch.zeros(n, dtype=torch.long)  # 0 = none yet, 1 = left, 2 = right
        self.last_bits = torch.zeros(n, dtype=torch.long)
        self.aoi = torch.zeros(n)
        self._aoi_before = self.aoi  # the AoI before the last message (received() recomputes it)
        self._sent = torch.zeros(n, dtype=torch.long)  # the last level sent
        self.loss_estimate = loss_estimate
        self.loss = torch.zeros(n)  # estimated erasure probability (see LOSS_WEIGHT_MIN)
        self.messages = torch.zeros(n)  # messages of this episode whose fate the robot reported

    def features(self, z: torch.Tensor, what_if: torch.Tensor | None = None) -> torch.Tensor:
        parts = [
            z.reshape(len(z), -1),
            F.one_hot(self.last_action, 3).float(),
            F.one_hot(self.last_bits, N_LEVELS).float(),
            (self.aoi / AOI_SCALE).clamp(max=1.0).unsqueeze(1),
        ]
        if what_if is not None:
            parts.append(what_if)
        if self.loss_estimate:
            parts.append(self.loss.unsqueeze(1))
        return torch.cat(parts, 1)

    def sent(self, bits: torch.Tensor) -> None:
        self._aoi_before = self.aoi
        self.last_bits = self._sent = bits.clone()  # received() rebinds last_bits: _sent stays what was sent
        self.aoi = torch.where(bits > 0, torch.zeros_like(self.aoi), self.aoi + 1)

    def received(self, bits: torch.Tensor) -> None:
        """The robot's report of what it received of the last message sent (``bits``, 0 = none):
        the last level and the AoI become the robot's, not what was sent; a message sent
        updates the loss estimate (lost = received other than sent)."""
        self.last_bits = bits.long().clone()
        self.aoi = torch.where(self.last_bits > 0, torch.zeros_like(self.aoi), self._aoi_before + 1)
        if not self.loss_estimate:
            return
        was_sent = self._sent > 0
        self.messages = self.messages + was_sent.float()
        weight = torch.where(was_sent, (1.0 / (self.messages + 2.0)).clamp(min=LOSS_WEIGHT_MIN),
                             torch.zeros_like(self.loss))
        self.loss = self.loss + weight * ((self.last_bits != self._sent).float() - self.loss)

    def robot_acted(self, action: torch.Tensor) -> None:
        self.last_action = action.long() + 1

    def reset(self, mask: torch.Tensor) -> None:
        self.last_action[mask] = 0
        self.last_bits[mask] = 0
        self.aoi[mask] = 0.0
        self._sent[mask] = 0
        self.loss[mask] = 0.0
        self.messages[mask] = 0.0


def what_if_receiver(receiver: Receiver, link: FeatureLink, z: torch.Tensor, levels: torch.Tensor) -> Receiver:
    """``receiver`` after each of ``levels`` as this step's message for encoder output ``z``:
    a new ``Receiver`` of ``len(levels) x N`` rows, level-major (row ``l * N + i``)."""
    n, k = len(z), len(levels)
    rows_levels = levels.repeat_interleave(n)
    _, zq_all = link.vqvae.quantize_all(z)  # every codebook once, not once per what-if row
    options = torch.cat([torch.zeros(n, 1, FEATURE_DIM), zq_all.reshape(n, N_LEVELS - 1, FEATURE_DIM)], 1)
    zq = options[:, levels].transpose(0, 1).reshape(k * n, FEATURE_DIM)  # level 0: unused (nothing received)
    what_if = Receiver(k * n)
    what_if.held = receiver.held.repeat(k, 1)
    what_if.aoi = receiver.aoi.repeat(k)
    what_if.last_action = receiver.last_action.repeat(k)
    what_if.receive(zq, rows_levels)
    return what_if


# The what-if rows of one episode (RobotReplica._what_if_one): levels 0..6, their one-hot codes,
# and the AoI of levels 1..6 (a message was received).
_LEVELS = torch.arange(N_LEVELS)
_LEVELS_ONE_HOT = F.one_hot(_LEVELS, N_LEVELS).float()
_ZEROS_6 = torch.zeros(N_LEVELS - 1)


class RobotReplica:
    """The observer's copy of the robot (greedy, the same weights), fed what was sent.

    ``predict(z)`` gives the robot's P(right) after each possible message of this step
    (level 0 = none .. 6 bits), ``(7, N)``, without advancing the copy; ``commit(bits)`` then
    advances it with the message actually sent, and ``received(bits)`` re-advances it with what
    the robot reports it received (its Action's ``codebook_bits``), so on a lossy channel the
    copy follows the real robot one step later instead of drifting from it.
    """

    def __init__(self, robot: Robot, link: FeatureLink, n: int, fused: bool = False):
        """``fused``: step the copy with ``FusedStep`` (inference only: the observer node's case)."""
        self.runtime = RobotRuntime(robot, n, greedy=True, fused=fused)
        self.link = link
        self.n = n
        self.fused = fused
        self._pending: tuple[Receiver, LSTMState] | None = None
        self._last: tuple[Receiver, LSTMState, torch.Tensor] | None = None  # the last commit's what-ifs and bits

    def spawn(self) -> RobotReplica:
        """A new replica of the same robot, with its own memory."""
        return RobotReplica(self.runtime.robot, self.link, self.n, self.fused)

    def reset(self, mask: torch.Tensor | None = None) -> None:
        self.runtime.reset(mask)
        self._pending = self._last = None

    @torch.no_grad()
    def predict(self, z: torch.Tensor) -> torch.Tensor:
        n, rt = len(z), self.runtime
        if n == 1:  # the observer node: the same values with a handful of ops
            what_if, x = self._what_if_one(z)
        else:
            what_if = what_if_receiver(rt.receiver, self.link, z, torch.arange(N_LEVELS))
            x = what_if.features(rt.robot.spec.with_level, rt.robot.spec.action_input)
        state = (rt.state[0].repeat(1, N_LEVELS, 1), rt.state[1].repeat(1, N_LEVELS, 1))
        logits, _, new_state = rt.step(x, state)
        self._pending = (what_if, new_state)
        return torch.softmax(logits, -1)[:, 1].view(N_LEVELS, n)

    def _what_if_one(self, z: torch.Tensor) -> tuple[Receiver, torch.Tensor]:
        """``what_if_receiver`` for one episode and every level, and its robot input: row ``l``
        holds what the robot would hold after level ``l`` (row 0, nothing received, keeps what
        it held)."""
        rt = self.runtime
        _, zq_all = self.link.vqvae.quantize_all(z)
        what_if = Receiver(0)
        what_if.held = torch.cat([rt.receiver.held, zq_all.reshape(N_LEVELS - 1, FEATURE_DIM)])
        what_if.aoi = torch.cat([rt.receiver.aoi + 1, _ZEROS_6])
        what_if.bits = _LEVELS
        spec = rt.robot.spec
        parts = [what_if.held]
        if spec.with_level:
            parts += [_LEVELS_ONE_HOT, (what_if.aoi / AOI_SCALE).clamp(max=1.0).unsqueeze(1)]
        if spec.action_input:
            parts.append(F.one_hot(rt.receiver.last_action, ACTION_CODES).float().expand(N_LEVELS, -1))
        return what_if, parts[0] if len(parts) == 1 else torch.cat(parts, 1)

    def commit(self, bits: torch.Tensor) -> None:
        assert self._pending is not None, "predict() first"
        what_if, new_state = self._pending
        self._apply(what_if, new_state, bits.long().clone())
        self._last, self._pending = (what_if, new_state, bits.long().clone()), None

    def _apply(self, what_if: Receiver, new_state: LSTMState, bits: torch.Tensor) -> None:
        rt = self.runtime
        rows = bits * self.n + torch.arange(self.n)
        rt.receiver.held, rt.receiver.aoi = what_if.held[rows], what_if.aoi[rows]
        rt.receiver.bits = bits
        rt.state = (new_state[0][:, rows], new_state[1][:, rows])

    def received(self, bits: torch.Tensor) -> None:
        """What the robot received of the last committed message (``(N,)``, 0 = nothing): where
        it differs from what was committed, the copy takes that step again with it."""
        if self._last is None:
            return
        what_if, new_state, committed = self._last
        bits = bits.long()
        if not torch.equal(bits, committed):
            self._apply(what_if, new_state, bits.clone())
            self._last = (what_if, new_state, bits.clone())

    def acted(self, action: torch.Tensor | np.ndarray) -> None:
        """The robot's action: an ``action_input`` robot reads it at its next step (the copy's
        own greedy pick is the same action wherever the copy holds what the robot holds)."""
        if self.runtime.robot.spec.action_input:
            self.runtime.receiver.acted(action)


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
    none: the held features); ``commit(bits)`` then updates the copy with the message sent and
    ``received(bits)`` with what the robot reports it received (as the replica)."""

    def __init__(self, vqvae: VQVAE, n: int):
        self.vqvae = vqvae
        self.n = n
        self.held = torch.zeros(n, FEATURE_DIM)
        self._pending: torch.Tensor | None = None
        self._last: torch.Tensor | None = None  # the last commit's options

    def spawn(self) -> HeldCopy:
        return HeldCopy(self.vqvae, self.n)

    def reset(self, mask: torch.Tensor | None = None) -> None:
        if mask is None:
            self.held.zero_()
        else:
            self.held[mask] = 0.0
        self._pending = self._last = None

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
        self._last, self._pending = self._pending, None

    def received(self, bits: torch.Tensor) -> None:
        """As ``RobotReplica.received``: the held features after what the robot received."""
        if self._last is not None:
            self.held = self._last[torch.arange(self.n), bits.long()].clone()

    def acted(self, action: torch.Tensor | np.ndarray) -> None:
        pass


def distortion_choice(latent_psnr: torch.Tensor, lam: float) -> torch.Tensor:
    """The rule on ``(7, N)`` latent PSNRs: per episode the level maximising latent PSNR -
    ``lam`` x bits (Level A's objective with the latent PSNR for the image's)."""
    return (latent_psnr - lam * torch.arange(N_LEVELS, dtype=latent_psnr.dtype).unsqueeze(1)).argmax(0)


def distortion_features(latent_psnr: torch.Tensor) -> torch.Tensor:
    """``(7, N)`` latent PSNRs -> the observer's ``(N, 7)`` input: each cheaper level's gain
    over the 6-bit one and the 6-bit one itself (scaled to ~1)."""
    return torch.cat([(latent_psnr[:-1] - latent_psnr[-1]) / 10.0, latent_psnr[-1:] / 30.0], 0).T


class EstimatorCopy:
    """A copy of a Level B estimator and its receiver for ``n`` episodes, fed what was sent:
    ``predict(z, levels)`` gives its state estimate after each of ``levels`` as this step's
    message, ``(L, N, 4)``, without advancing; ``commit(choice)`` advances it with
    ``levels[choice]`` per episode; ``acted`` tells it the robot's action (the estimator's input)."""

    def __init__(self, estimator: Estimator, link: FeatureLink, n: int):
        self.estimator = estimator
        self.link = link
        self.n = n
        self.receiver = Receiver(n)
        self.input = EstimatorInput(n, estimator.spec.actions)
        self.state: LSTMState = estimator.net.initial_state(n)
        self._pending: tuple[Receiver, LSTMState] | None = None
        self._last: tuple[Receiver, LSTMState, torch.Tensor, torch.Tensor] | None = None  # + levels, choice

    def reset(self, mask: torch.Tensor) -> None:
        self.receiver.reset(mask)
        self.input.last_action[mask] = 0
        keep = (~mask).float().view(1, -1, 1)
        self.state = (self.state[0] * keep, self.state[1] * keep)
        self._pending = self._last = None

    @torch.no_grad()
    def predict(self, z: torch.Tensor, levels: torch.Tensor) -> torch.Tensor:
        k = len(levels)
        what_if = what_if_receiver(self.receiver, self.link, z, levels)
        x = what_if.features(True)
        if self.input.actions:
            x = torch.cat([x, F.one_hot(self.input.last_action.repeat(k), 3).float()], 1)
        est, new_state = self.estimator.step(x, (self.state[0].repeat(1, k, 1), self.state[1].repeat(1, k, 1)))
        self._pending = (what_if, new_state)
        self._levels = levels
        return est.view(k, len(z), -1)

    def commit(self, choice: torch.Tensor) -> None:
        assert self._pending is not None, "predict() first"
        what_if, new_state = self._pending
        self._apply(what_if, new_state, choice.long())
        self._last, self._pending = (what_if, new_state, self._levels, choice.long().clone()), None

    def _apply(self, what_if: Receiver, new_state: LSTMState, choice: torch.Tensor) -> None:
        rows = choice * self.n + torch.arange(self.n)
        receiver = self.receiver
        receiver.held, receiver.aoi, receiver.bits = what_if.held[rows], what_if.aoi[rows], what_if.bits[rows]
        self.state = (new_state[0][:, rows], new_state[1][:, rows])

    def received(self, bits: torch.Tensor) -> None:
        """What the robot received of the last committed message (bits per feature, 0 = none):
        where it differs from the committed level, the copy takes that step again with it
        (level 0 must be among the predicted ones; it is for ``EstimateCopy``'s copy)."""
        if self._last is None:
            return
        what_if, new_state, levels, choice = self._last
        committed = levels[choice]
        bits = bits.long()
        if torch.equal(bits, committed):
            return
        position = torch.full((int(levels.max()) + 1,), -1, dtype=torch.long)
        position[levels] = torch.arange(len(levels))
        new_choice = position[bits]
        if (new_choice < 0).any():
            raise ValueError(f"received levels {bits.tolist()} were not among the predicted {levels.tolist()}")
        self._apply(what_if, new_state, new_choice)
        self._last = (what_if, new_state, levels, new_choice)

    def acted(self, action: torch.Tensor | np.ndarray) -> None:
        self.input.last_action = torch.as_tensor(action).long() + 1


class EstimateCopy:
    """The observer's view of the robot side's Level B estimate: a copy of its estimator
    (``receiver``) fed what was sent, and a ``reference`` estimator fed the 6-bit message every
    step, the observer's own estimate of the state. ``predict(z)`` gives the mean squared
    distance (raw units, over the 4 state variables) of the robot side's estimate after each
    possible message of this step (level 0 = none .. 6 bits) to the reference estimate,
    ``(7, N)``; ``commit(bits)`` then advances both, and ``received(bits)`` re-advances the
    robot side's copy with what the robot reports it received (as the replica)."""

    def __init__(self, receiver: Estimator, reference: Estimator, link: FeatureLink, n: int):
        self.copy = EstimatorCopy(receiver, link, n)
        self.reference = EstimatorCopy(reference, link, n)
        self.n = n
        self._levels = torch.arange(N_LEVELS)
        self._six = torch.tensor([N_LEVELS - 1])

    @classmethod
    def for_observer(cls, observer_path: Path, link: FeatureLink, n: int) -> EstimateCopy:
        """The copy an observer trained with ``estimate`` inputs was trained with: the estimator
        and reference of its config, found beside the observer (a shipped or moved run folder
        holds its own; the config's path may then name another run's) or else where the config
        says."""
        cfg = checkpoint.load_meta(observer_path).get("config", {})

        def find(key: str) -> Path:
            p = Path(cfg.get(key) or "")
            if checkpoint.exists(Path(observer_path).parent / p.name):
                p = Path(observer_path).parent / p.name
            if not checkpoint.exists(p):
                raise checkpoint.CheckpointError(f"{observer_path}: its {key} checkpoint {p} is missing")
            return p

        return cls(Estimator.load(find("estimator")), Estimator.load(find("reference_estimator")), link, n)

    def spawn(self) -> EstimateCopy:
        return EstimateCopy(self.copy.estimator, self.reference.estimator, self.copy.link, self.n)

    def reset(self, mask: torch.Tensor | None = None) -> None:
        mask = torch.ones(self.n, dtype=torch.bool) if mask is None else mask
        self.copy.reset(mask)
        self.reference.reset(mask)

    @torch.no_grad()
    def predict(self, z: torch.Tensor) -> torch.Tensor:
        target = self.reference.predict(z, self._six)[0]
        return (self.copy.predict(z, self._levels) - target).pow(2).mean(2)

    def commit(self, bits: torch.Tensor) -> None:
        self.copy.commit(bits)
        self.reference.commit(torch.zeros(self.n, dtype=torch.long))  # its one level, 6 bits

    def received(self, bits: torch.Tensor) -> None:
        self.copy.received(bits)  # the reference is the observer's own: it got the 6-bit message

    def acted(self, action: torch.Tensor | np.ndarray) -> None:
        self.copy.acted(action)
        self.reference.acted(action)


def estimate_choice(distance: torch.Tensor, lam: float, p_right: torch.Tensor | None = None,
                    threshold: float = 1.0) -> torch.Tensor:
    """The rule on ``(7, N)`` estimate distances: per episode the level minimising distance +
    ``lam`` x bits, among the levels whose replica P(right) (``p_right``, ``(7, N)``) is within
    ``threshold`` of the 6-bit one (6 bits always is): the message changes the estimate, not
    what the robot does."""
    cost = distance + lam * torch.arange(N_LEVELS, dtype=distance.dtype).unsqueeze(1)
    if p_right is not None:
        cost = cost.masked_fill((p_right - p_right[-1]).abs() > threshold, float("inf"))
    return cost.argmin(0)


def estimate_features(distance: torch.Tensor, pick: torch.Tensor) -> torch.Tensor:
    """``(7, N)`` estimate distances and the rule's ``(N,)`` pick -> the observer's ``(N, 14)``
    input: the distances log-scaled to ~[-1, 1] (1e-6 -> -1, 1e-2 -> 1), a one-hot of the pick."""
    return torch.cat([((torch.log10(distance + 1e-6) + 4.0) / 2.0).T, F.one_hot(pick, N_LEVELS).float()], 1)


class SideInput(Protocol):
    """One of the observer's copies of the robot side (``RobotReplica``, ``HeldCopy``,
    ``EstimateCopy``), fed what was sent: ``predict(z)`` gives its ``(7, N)`` what-if figures
    for each possible message of this step without advancing; ``commit(bits)`` then advances it
    with the message sent; ``received(bits)`` corrects that step with what the robot reports it
    received (before the next ``predict``); ``acted`` tells it the robot's action; ``spawn``
    makes a fresh copy."""

    def predict(self, z: torch.Tensor) -> torch.Tensor: ...

    def commit(self, bits: torch.Tensor) -> None: ...

    def received(self, bits: torch.Tensor) -> None: ...

    def reset(self, mask: torch.Tensor | None = None) -> None: ...

    def acted(self, action: torch.Tensor | np.ndarray) -> None: ...

    def spawn(self) -> SideInput: ...


@dataclass
class SideInputs:
    """The side inputs of one observer, the runtime's and training's alike: its robot
    ``replica``, ``held`` copy and ``estimate`` copy (each optional), and the knobs of the rules
    on them (the observer spec's ``rule_lambda`` / ``rule_threshold``)."""

    replica: RobotReplica | None = None
    held: HeldCopy | None = None
    estimate: EstimateCopy | None = None
    rule_lambda: float = 0.0
    rule_threshold: float = 1.0

    @classmethod
    def for_spec(cls, spec: ObserverSpec, robot: Robot | None, link: FeatureLink | None, n: int,
                 replica: RobotReplica | None = None, held: HeldCopy | None = None,
                 estimate: EstimateCopy | None = None) -> SideInputs:
        """The side inputs ``spec`` was trained with: the given ones, or made here (a replica of
        ``robot`` over ``link``, a held copy of ``link``'s VQ-VAE); an estimate copy must be given
        (it needs the estimators). Copies the spec does not read are dropped."""
        if spec.replica and replica is None:
            if robot is None or link is None:
                raise ValueError("this observer was trained with a robot replica: pass replica=RobotReplica(...)")
            replica = RobotReplica(robot, link, n)
        if spec.distortion and held is None:
            if link is None:
                raise ValueError("this observer was trained with distortion inputs: pass held=HeldCopy(...)")
            held = HeldCopy(link.vqvae, n)
        if spec.estimate and estimate is None:
            raise ValueError("this observer was trained with estimate inputs: pass estimate=EstimateCopy(...)")
        return cls(replica if spec.replica else None, held if spec.distortion else None,
                   estimate if spec.estimate else None, spec.rule_lambda, spec.rule_threshold)

    @property
    def parts(self) -> list[SideInput]:
        return [p for p in (self.replica, self.held, self.estimate) if p is not None]

    def what_if(self, z: torch.Tensor, rule: bool = False) -> tuple[torch.Tensor | None, torch.Tensor | None]:
        """The observer's extra input for encoder output ``z`` (``(N, k)``, None with no side
        inputs) and, with ``rule`` (or estimate inputs, whose features include it), the rule's
        pick: the last of VoI (replica), distortion (held copy), estimate (estimate copy, under
        the replica's VoI constraint when there is one), the one a warm start imitates."""
        parts, p_right, pick = [], None, None
        if self.replica is not None:
            p_right = self.replica.predict(z)
            parts.append(what_if_features(p_right))
            if rule:
                pick = voi_choice(p_right, self.rule_threshold)
        if self.held is not None:
            latent_psnr = self.held.predict(z)
            parts.append(distortion_features(latent_psnr))
            if rule:
                pick = distortion_choice(latent_psnr, self.rule_lambda)
        if self.estimate is not None:
            distance = self.estimate.predict(z)
            pick = estimate_choice(distance, self.rule_lambda, p_right, self.rule_threshold)
            parts.append(estimate_features(distance, pick))
        return (torch.cat(parts, 1) if parts else None), pick

    def commit(self, bits: torch.Tensor) -> None:
        for p in self.parts:
            p.commit(bits)

    def received(self, bits: torch.Tensor) -> None:
        for p in self.parts:
            p.received(bits)

    def reset(self, mask: torch.Tensor | None = None) -> None:
        for p in self.parts:
            p.reset(mask)

    def acted(self, action: torch.Tensor | np.ndarray) -> None:
        for p in self.parts:
            p.acted(action)

    def spawn(self) -> SideInputs:
        return SideInputs(None if self.replica is None else self.replica.spawn(),
                          None if self.held is None else self.held.spawn(),
                          None if self.estimate is None else self.estimate.spawn(),
                          self.rule_lambda, self.rule_threshold)


def observe_step(memory: ObserverMemory, side: SideInputs, sent: torch.Tensor, action: np.ndarray,
                 received: np.ndarray) -> None:
    """What an observer learns from one step (training and the Gymnasium environment; the
    runtime does the same in ``choose`` and ``robot_acted``): it sent ``sent``, the robot took
    ``action`` and reports it received ``received`` (0 where the channel erased the message)."""
    got = torch.as_tensor(received).long()
    memory.sent(sent)
    side.commit(sent)
    memory.received(got)
    side.received(got)
    side.acted(action)
    memory.robot_acted(torch.as_tensor(action))


class ObserverRuntime:
    """An observer choosing codebooks step by step for ``n`` parallel episodes, with the side
    inputs it was trained with (``SideInputs``: e.g. a ``RobotReplica`` of the robot it drives)."""

    def __init__(self, observer: Observer, n: int = 1, greedy: bool = True, seed: int = 0,
                 replica: RobotReplica | None = None, fused: bool = False, held: HeldCopy | None = None,
                 estimate: EstimateCopy | None = None, side: SideInputs | None = None):
        """``fused``: step with ``FusedStep`` (inference only: the nodes' batch-1 case). The side
        inputs: ``side``, or the ``replica`` / ``held`` / ``estimate`` copies given one by one."""
        self.observer = observer
        self.n = n
        self.greedy = greedy
        self.seed = seed
        self.fused = fused
        self.side = side or SideInputs.for_spec(observer.spec, None, None, n, replica, held, estimate)
        self.memory = ObserverMemory(n, observer.spec.loss_estimate)
        self.state: LSTMState = observer.net.initial_state(n)
        self.gen = torch.Generator().manual_seed(seed)
        self.step = FusedStep(observer.net) if fused else observer.net.step

    @classmethod
    def greedy_with(cls, observer: Observer, robot: Robot, link: FeatureLink, n: int,
                    estimate: EstimateCopy | None = None) -> ObserverRuntime:
        """The greedy runtime that drives ``robot`` over ``link`` (with its replica or held copy
        where the observer was trained with one), as evaluation runs it. An observer with
        estimate inputs gets ``estimate`` or, loaded from a checkpoint, the estimators it was
        trained with (``EstimateCopy.for_observer``)."""
        if observer.spec.estimate and estimate is None and observer.path is not None:
            estimate = EstimateCopy.for_observer(observer.path, link, n)
        return cls(observer, n, greedy=True, side=SideInputs.for_spec(observer.spec, robot, link, n, estimate=estimate))

    @property
    def replica(self) -> RobotReplica | None:
        return self.side.replica

    @property
    def held(self) -> HeldCopy | None:
        return self.side.held

    @property
    def estimate(self) -> EstimateCopy | None:
        return self.side.estimate

    def spawn(self, seed: int) -> ObserverRuntime:
        """A new runtime of the same observer (and new side inputs), with its own memory."""
        return ObserverRuntime(self.observer, self.n, self.greedy, seed, fused=self.fused, side=self.side.spawn())

    def reset(self, mask: torch.Tensor | None = None) -> None:
        mask = torch.ones(self.n, dtype=torch.bool) if mask is None else mask
        self.memory.reset(mask)
        self.side.reset(mask)
        keep = (~mask).float().view(1, -1, 1)
        self.state = (self.state[0] * keep, self.state[1] * keep)

    def what_if(self, z: torch.Tensor) -> torch.Tensor | None:
        """The extra input of an observer trained with a replica, distortion and/or estimate inputs."""
        return self.side.what_if(z)[0]

    @torch.no_grad()
    def choose(self, z: torch.Tensor) -> np.ndarray:
        """Encoder output ``z (N, 8, 8)`` -> codebook bits per env (0 = no transmission)."""
        logits, _, self.state = self.step(self.memory.features(z, self.what_if(z)), self.state)
        if self.greedy:
            bits = logits.argmax(-1)
        else:
            bits = torch.multinomial(torch.softmax(logits, -1), 1, generator=self.gen).squeeze(1)
        self.memory.sent(bits)
        self.side.commit(bits)
        return bits.numpy()

    def robot_acted(self, action: np.ndarray, received: np.ndarray | None = None) -> None:
        """The robot's feedback on the last step: its ``action`` and, where known, the bits per
        feature it received of the message sent (0 = none: erased; None = as sent)."""
        if received is not None:
            got = torch.as_tensor(received).long()
            self.memory.received(got)
            self.side.received(got)
        self.memory.robot_acted(torch.as_tensor(action))
        self.side.acted(action)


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

    def robot_acted(self, action: np.ndarray, received: np.ndarray | None = None) -> None:
        pass


class VoIObserver:
    """Baseline without learning: message length follows the value of information.

    The paper remarks that the learnt policies send long messages when the information changes
    what the robot does. This observer does exactly that by construction: it runs a replica of
    the robot (the observer knows the robot's policy and what it has sent it) and, each step,
    predicts the robot's P(right) after each possible message (0 = none .. 6 bits). It sends the
    cheapest level whose predicted P(right) is within ``threshold`` of the 6-bit one, so nothing
    is sent when silence leaves the robot's action distribution (nearly) unchanged. One knob:
    ``threshold`` in [0, 1]. On a lossy channel the replica follows what the robot reports it
    received (``robot_acted``'s ``received``), so a lost message is resent when it still matters.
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

    def robot_acted(self, action: np.ndarray, received: np.ndarray | None = None) -> None:
        if received is not None:
            self.replica.received(torch.as_tensor(received))


class ActionObserver:
    """Baseline for Level C, the lower bound of remote control: the observer sends the action
    itself, not features. It runs a replica of the robot (greedy, the same weights) fed this
    step's 6-bit message every step, i.e. the robot's policy on the 6-bit features, and sends
    the action the replica takes: 1 bit (``codec/wire.py: ACTION_BITS``) = 1/8 bit per feature.
    The robot side applies it (``agents/robot.py: ActionReceiver``), so on a lossless channel
    the episode is the static 6-bit codebook's with the same robot, action for action.

    ``on_change``: send only where the action differs from what the robot will do on silence
    (the first step of an episode always sends); the robot repeats its last action on silence.
    With feedback (``robot_acted(action, received)``) that is the robot's own last action, so a
    lost change is sent again the next step; without it (``dfc eval --no-feedback``) the last
    action sent, and after a lost change the robot keeps the stale action until the next change.
    """

    def __init__(self, robot: Robot, link: FeatureLink, n: int, on_change: bool = False):
        self.replica = RobotRuntime(robot, n, greedy=True)
        self.link = link
        self.n = n
        self.on_change = on_change
        self.last_sent = np.full(n, -1, np.int64)  # -1: nothing sent yet in the episode
        self._six = torch.full((n,), N_LEVELS - 1, dtype=torch.long)

    @property
    def scheme(self) -> str:
        return "action-on-change" if self.on_change else "action"

    def reset(self, mask: torch.Tensor | None = None) -> None:
        mask = torch.ones(self.n, dtype=torch.bool) if mask is None else mask
        self.replica.reset(mask)
        self.last_sent[mask.numpy()] = -1

    @torch.no_grad()
    def command(self, z: torch.Tensor) -> tuple[np.ndarray, np.ndarray]:
        """Encoder output ``z (N, 8, 8)`` -> (send ``(N,)`` bool, the replica's action ``(N,)``)."""
        _, zq = self.link.quantize(z, self._six)
        action, _, _ = self.replica.act(zq, self._six)
        send = action != self.last_sent if self.on_change else np.ones(self.n, bool)
        self.last_sent = np.where(send, action, self.last_sent)
        return send, action

    def robot_acted(self, action: np.ndarray, received: np.ndarray | None = None) -> None:
        if received is not None:  # what the robot repeats on silence: the action it just took
            self.last_sent = np.asarray(action, np.int64).copy()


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

    def robot_acted(self, action: np.ndarray, received: np.ndarray | None = None) -> None:
        if received is not None:
            self.held.received(torch.as_tensor(received))


class EstimateRule:
    """Baseline without learning for Level B: each step ``estimate_choice`` on an
    ``EstimateCopy`` (the message that brings the robot side's estimate closest to the reference
    estimate, + ``lam`` x bits), among the messages that leave a robot replica's P(right)
    within ``threshold`` of the 6-bit one. Knobs: ``lam`` >= 0 (squared state units per bit per
    feature) and ``threshold`` in [0, 1] (1 = no control constraint)."""

    def __init__(self, estimate: EstimateCopy, robot: Robot, link: FeatureLink, n: int, lam: float, threshold: float):
        if lam < 0:
            raise ValueError(f"estimate rule lambda must be >= 0, got {lam}")
        if not 0.0 <= threshold <= 1.0:
            raise ValueError(f"estimate rule threshold must be in [0, 1], got {threshold}")
        self.estimate = estimate
        self.replica = RobotReplica(robot, link, n)
        self.n = n
        self.lam = lam
        self.threshold = threshold

    def reset(self, mask: torch.Tensor | None = None) -> None:
        self.estimate.reset(mask)
        self.replica.reset(mask)

    @torch.no_grad()
    def choose(self, z: torch.Tensor) -> np.ndarray:
        bits = estimate_choice(self.estimate.predict(z), self.lam, self.replica.predict(z), self.threshold)
        self.estimate.commit(bits)
        self.replica.commit(bits)
        return bits.numpy()

    def robot_acted(self, action: np.ndarray, received: np.ndarray | None = None) -> None:
        if received is not None:
            self.estimate.received(torch.as_tensor(received))
            self.replica.received(torch.as_tensor(received))
        self.estimate.acted(action)
