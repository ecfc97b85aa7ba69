"""Level B estimator: an LSTM from the robot-side messages to the physical state.

Input per step: the same robot-side features as the robust robot (held codewords, one-hot of
this step's codebook bits, AoI). Output: ``(x, x_dot, theta, theta_dot)`` of the state the
current observation shows (not one step late, unlike the authors' test).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import torch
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


class Estimator(nn.Module):
    def __init__(self, spec: EstimatorSpec):
        super().__init__()
        self.spec = spec
        self.net = RecurrentRegressor(input_dim("robust"), 4, spec.hidden)

    def step(self, x: torch.Tensor, state: LSTMState) -> tuple[torch.Tensor, LSTMState]:
        out, state = self.net.step(x, state)
        return out * STATE_SCALE, state

    def sequence(self, x: torch.Tensor, state: LSTMState, starts: torch.Tensor):
        out, state = self.net.sequence(x, state, starts)
        return out * STATE_SCALE, state

    @classmethod
    def load(cls, path: Path) -> "Estimator":
        cfg = checkpoint.load_meta(path).get("config", {})
        est = cls(EstimatorSpec(hidden=cfg.get("hidden", 64)))
        checkpoint.load(est, path)
        return est.eval()


class EstimatorRuntime:
    def __init__(self, estimator: Estimator, n: int):
        self.estimator = estimator
        self.n = n
        self.state = estimator.net.initial_state(n)

    def reset(self, mask: torch.Tensor) -> None:
        keep = (~mask).float().view(1, -1, 1)
        self.state = (self.state[0] * keep, self.state[1] * keep)

    @torch.no_grad()
    def estimate(self, receiver: Receiver) -> torch.Tensor:
        est, self.state = self.estimator.step(receiver.features(True), self.state)
        return est
