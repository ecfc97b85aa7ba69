"""The robot: a recurrent actor-critic acting on the codewords it receives and its memory.

Robot-side memory between messages (``Receiver``): the last received quantized features
(64 numbers = 8 features x 8 dims) and the age of information (steps since that message).
On "no transmission" the previous features are fed again, as in the authors' code.

Variants:
- ``paper``: input = the held 64 features only; trained with 6-bit messages every step.
- ``robust`` (ours): input = held features + one-hot of this step's codebook bits (0 = none)
  + AoI/10 (clipped at 1); trained on random coarse and skipped messages, so an observer can
  save bits without confusing it.
- ``action_input`` (ours, with any VQ variant): the input also has the one-hot of the robot's
  own previous action (none / left / right), so between messages it can carry the state forward
  by what it did (in training the sampled action, which the LSTM cannot read from its own state).
- ``jpeg`` (the digital-compression baseline, ``envs/image_link.py``): input = the frozen
  VQ-VAE encoder's 64 unquantized features of the two last decoded JPEG frames + the JPEG
  setting (``codec/jpeg.py: JpegSetting.descriptor``); trained on the decoded frames of random
  grid settings.

Action space: {0: push left, 1: push right}. The robot never sees the true state.

``ActionReceiver`` is the robot side of the action baselines (``agents/observer.py:
ActionObserver``): no network, it applies the action it receives and repeats it on silence.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from torch import nn

from dfc_ros import checkpoint
from dfc_ros.agents.recurrent import FusedStep, LSTMState, RecurrentActorCritic
from dfc_ros.codec.vqvae import EMBED_DIM, MAX_BITS, N_FEATURES

FEATURE_DIM = N_FEATURES * EMBED_DIM
N_LEVELS = MAX_BITS + 1  # 0 (no transmission) .. 6 bits per feature
AOI_SCALE = 10.0
VARIANTS = ("paper", "robust", "jpeg")
JPEG_SETTING_DIM = 3  # codec/jpeg.py: JpegSetting.descriptor()


class Receiver:
    """Batched robot-side memory of what has been received."""

    def __init__(self, n: int):
        self.held = torch.zeros(n, FEATURE_DIM)
        self.bits = torch.zeros(n, dtype=torch.long)  # bits of this step's message (0 = none)
        self.aoi = torch.zeros(n)
        self.last_action = torch.zeros(n, dtype=torch.long)  # 0 = none yet, 1 = left, 2 = right

    def receive(self, zq: torch.Tensor, bits: torch.Tensor) -> None:
        """``zq (N, 64)`` is used where ``bits > 0``; elsewhere the held features stay."""
        got = bits > 0
        self.held = torch.where(got.unsqueeze(1), zq, self.held)
        self.aoi = torch.where(got, torch.zeros_like(self.aoi), self.aoi + 1)
        self.bits = bits.clone()

    def reset(self, mask: torch.Tensor) -> None:
        self.held[mask] = 0.0
        self.bits[mask] = 0
        self.aoi[mask] = 0.0
        self.last_action[mask] = 0

    def acted(self, action: torch.Tensor | np.ndarray) -> None:
        """The action (0 / 1) the robot applied this step: the next step's ``last_action``."""
        self.last_action = torch.as_tensor(action).long() + 1

    def features(self, with_level: bool, with_action: bool = False) -> torch.Tensor:
        if not with_level and not with_action:
            return self.held
        parts = [self.held]
        if with_level:
            parts += [torch.nn.functional.one_hot(self.bits, N_LEVELS).float(),
                      (self.aoi / AOI_SCALE).clamp(max=1.0).unsqueeze(1)]
        if with_action:
            parts.append(torch.nn.functional.one_hot(self.last_action, ACTION_CODES).float())
        return torch.cat(parts, 1)


ACTION_CODES = 3  # the previous action input: none yet / left / right


def input_dim(variant: str, action_input: bool = False) -> int:
    extra = {"paper": 0, "robust": N_LEVELS + 1, "jpeg": JPEG_SETTING_DIM}
    return FEATURE_DIM + extra[variant] + ACTION_CODES * action_input


@dataclass
class RobotSpec:
    variant: str = "robust"  # "paper" (6-bit trained, features only), "robust" or "jpeg"
    hidden: int = 64  # LSTM size
    action_input: bool = False  # the input has the robot's previous action (the module doc)

    @property
    def with_level(self) -> bool:
        return self.variant == "robust"


class Robot(nn.Module):
    def __init__(self, spec: RobotSpec):
        super().__init__()
        if spec.variant not in VARIANTS:
            raise ValueError(f"robot variant must be one of {VARIANTS}, got {spec.variant!r}")
        if spec.action_input and spec.variant == "jpeg":
            raise ValueError("action_input is for the VQ robots (paper, robust), not the JPEG one")
        self.spec = spec
        self.net = RecurrentActorCritic(input_dim(spec.variant, spec.action_input), 2, spec.hidden)

    @classmethod
    def load(cls, path: Path) -> Robot:
        meta = checkpoint.load_meta(path)
        cfg = meta.get("config", {})
        robot = cls(RobotSpec(variant=cfg.get("variant", "robust"), hidden=cfg.get("hidden", 64),
                              action_input=bool(cfg.get("action_input", False))))
        checkpoint.load(robot, path)
        return robot.eval()


def pick_actions(logits: torch.Tensor, greedy: bool, gen: torch.Generator) -> tuple[torch.Tensor, torch.Tensor]:
    """The robot's actions from its logits (argmax, or sampled with ``gen``) and P(actions)."""
    probs = torch.softmax(logits, -1)
    if greedy:
        return probs.argmax(-1), probs
    return torch.multinomial(probs, 1, generator=gen).squeeze(1), probs


class RobotRuntime:
    """A robot acting step by step for ``n`` parallel episodes (n = 1 in the robot node)."""

    def __init__(self, robot: Robot, n: int = 1, greedy: bool = True, seed: int = 0, fused: bool = False):
        """``fused``: step with ``FusedStep`` (inference only: the nodes' batch-1 case)."""
        self.robot = robot
        self.n = n
        self.greedy = greedy
        self.step = FusedStep(robot.net) if fused else robot.net.step
        self.receiver = Receiver(n)
        self.state: LSTMState = robot.net.initial_state(n)
        self.gen = torch.Generator().manual_seed(seed)

    def reset(self, mask: torch.Tensor | None = None) -> None:
        mask = torch.ones(self.n, dtype=torch.bool) if mask is None else mask
        self.receiver.reset(mask)
        keep = (~mask).float().view(1, -1, 1)
        self.state = (self.state[0] * keep, self.state[1] * keep)

    @torch.no_grad()
    def act(self, zq: torch.Tensor, bits: torch.Tensor) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Receive this step's message (``bits == 0``: none) and act.

        Returns (actions, P(right), values) as numpy arrays of length ``n``.
        """
        spec = self.robot.spec
        self.receiver.receive(zq, bits)
        logits, value, self.state = self.step(self.receiver.features(spec.with_level, spec.action_input), self.state)
        action, probs = pick_actions(logits, self.greedy, self.gen)
        if spec.action_input:
            self.receiver.acted(action)
        return action.numpy(), probs[:, 1].numpy(), value.numpy()


class ActionReceiver:
    """The robot side of the action baselines for ``n`` episodes: it applies the action it
    receives and, on a step without one (silence, or a message the channel lost), repeats the
    last one it received; before the first of an episode it pushes left (0), as the sim's
    deadline fallback does (``nodes/sim_node.py``)."""

    def __init__(self, n: int):
        self.last = np.zeros(n, np.int64)

    def act(self, received: np.ndarray, action: np.ndarray) -> np.ndarray:
        """``received (n,)`` bool: an action arrived this step; ``action (n,)``: what it carries
        (read only where received). Returns the actions applied."""
        self.last = np.where(np.asarray(received, bool), np.asarray(action, np.int64), self.last)
        return self.last.copy()

    def reset(self, mask: np.ndarray | torch.Tensor) -> None:
        self.last[np.asarray(mask, bool)] = 0
