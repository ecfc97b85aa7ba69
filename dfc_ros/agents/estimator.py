"""Level B estimator: an LSTM from the robot-side messages to the physical state.

Input per step: the same robot-side features as the robust robot (held codewords, one-hot of
this step's codebook bits, AoI) and, with ``actions`` (ours), a one-hot of the robot's own
previous action (none / left / right): the robot side knows what it did, and without it a
skipped step leaves the push of the last action unknown (theta_dot moves ~0.3 rad/s a push, a
squared error of ~0.02 per skipped step averaged over the 4 states, more than the 6-bit
estimate's whole error). Output: ``(x, x_dot, theta, theta_dot)`` of the state the current
observation shows (not one step late, unlike the authors' test).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from dfc_ros import checkpoint
from dfc_ros.agents.recurrent import LSTMState, RecurrentRegressor
from dfc_ros.agents.robot import Receiver, input_dim

# Output scaling so the four targets train on comparable ranges; the loss and every reported
# MSE are in raw units (m, m/s, rad, rad/s).
STATE_SCALE = torch.tensor([2.4, 2.0, 0.21, 3.0])


@dataclass
class EstimatorSpec:
    hidden: int = 64  # LSTM size
    actions: bool = False  # input includes the robot's previous action (ours)


class Estimator(nn.Module):
    def __init__(self, spec: EstimatorSpec):
        super().__init__()
        self.spec = spec
        self.net = RecurrentRegressor(input_dim("robust") + (3 if spec.actions else 0), 4, spec.hidden)

    def step(self, x: torch.Tensor, state: LSTMState) -> tuple[torch.Tensor, LSTMState]:
        out, state = self.net.step(x, state)
        return out * STATE_SCALE, state

    def sequence(self, x: torch.Tensor, state: LSTMState, starts: torch.Tensor):
        out, state = self.net.sequence(x, state, starts)
        return out * STATE_SCALE, state

    @classmethod
    def load(cls, path: Path) -> Estimator:
        cfg = checkpoint.load_meta(path).get("config", {})
        est = cls(EstimatorSpec(hidden=cfg.get("hidden", 64), actions=bool(cfg.get("actions", False))))
        checkpoint.load(est, path)
        return est.eval()


class EstimatorInput:
    """An estimator's input per step for ``n`` episodes: the receiver's features and, with
    ``actions``, the robot's previous action (``acted`` after each step)."""

    def __init__(self, n: int, actions: bool):
        self.actions = actions
        self.last_action = torch.zeros(n, dtype=torch.long)  # 0 = none yet, 1 = left, 2 = right

    def features(self, receiver: Receiver) -> torch.Tensor:
        x = receiver.features(True)
        return torch.cat([x, F.one_hot(self.last_action, 3).float()], 1) if self.actions else x

    def acted(self, action: torch.Tensor | np.ndarray, done: torch.Tensor | np.ndarray) -> None:
        self.last_action = torch.where(torch.as_tensor(done), 0, torch.as_tensor(action).long() + 1)


class EstimatorRuntime:
    def __init__(self, estimator: Estimator, n: int):
        self.estimator = estimator
        self.n = n
        self.state = estimator.net.initial_state(n)
        self.input = EstimatorInput(n, estimator.spec.actions)

    def reset(self, mask: torch.Tensor) -> None:
        keep = (~mask).float().view(1, -1, 1)
        self.state = (self.state[0] * keep, self.state[1] * keep)

    @torch.no_grad()
    def estimate(self, receiver: Receiver) -> torch.Tensor:
        """The state of this step from what has been received, before the robot's action of
        this step is ``acted`` on."""
        est, self.state = self.estimator.step(self.input.features(receiver), self.state)
        return est

    def acted(self, action: torch.Tensor | np.ndarray, done: torch.Tensor | np.ndarray) -> None:
        self.input.acted(action, done)
