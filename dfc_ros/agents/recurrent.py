"""The recurrent actor-critic and regressor of the paper's Table "Recurrent architectures".

LSTM(in -> 64) + ReLU -> Linear(64 -> 128) + ReLU -> heads. The actor-critic has a policy head
(softmax over the actions) and a value head; the regressor has one linear output per target.
"""

from __future__ import annotations

import torch
from torch import nn

LSTMState = tuple[torch.Tensor, torch.Tensor]


def _init(layer: nn.Linear, gain: float) -> nn.Linear:
    nn.init.orthogonal_(layer.weight, gain)
    nn.init.zeros_(layer.bias)
    return layer


class RecurrentTrunk(nn.Module):
    def __init__(self, in_dim: int, hidden: int = 64, head: int = 128):
        super().__init__()
        self.in_dim = in_dim
        self.hidden = hidden
        self.lstm = nn.LSTM(in_dim, hidden)
        self.fc = nn.Sequential(_init(nn.Linear(hidden, head), 2**0.5), nn.ReLU())
        # Fixed input standardisation, set by the trainer from the codebook statistics and saved
        # with the weights: the VQ-VAE latents are ~0.2 in scale, too small for the LSTM gates.
        self.register_buffer("in_mean", torch.zeros(in_dim))
        self.register_buffer("in_std", torch.ones(in_dim))

    def set_input_norm(self, mean: torch.Tensor, std: torch.Tensor) -> None:
        """Standardise the first ``len(mean)`` input dims (the feature vector)."""
        self.in_mean[: len(mean)] = mean
        self.in_std[: len(std)] = std.clamp_min(1e-6)

    def initial_state(self, n: int) -> LSTMState:
        return torch.zeros(1, n, self.hidden), torch.zeros(1, n, self.hidden)

    def step(self, x: torch.Tensor, state: LSTMState) -> tuple[torch.Tensor, LSTMState]:
        """One step for a batch: ``x (N, in)`` -> features ``(N, head)``."""
        out, state = self.lstm(((x - self.in_mean) / self.in_std).unsqueeze(0), state)
        return self.fc(torch.relu(out[0])), state

    def sequence(self, x: torch.Tensor, state: LSTMState, starts: torch.Tensor) -> tuple[torch.Tensor, LSTMState]:
        """``x (T, N, in)``; memory is zeroed where ``starts (T, N)`` is 1 (an episode began)."""
        h, c = state
        x = (x - self.in_mean) / self.in_std
        outs = []
        for t in range(x.shape[0]):
            keep = (1.0 - starts[t]).view(1, -1, 1)
            out, (h, c) = self.lstm(x[t : t + 1], (h * keep, c * keep))
            outs.append(out)
        return self.fc(torch.relu(torch.cat(outs))), (h, c)


class RecurrentActorCritic(nn.Module):
    def __init__(self, in_dim: int, n_actions: int, hidden: int = 64, head: int = 128):
        super().__init__()
        self.trunk = RecurrentTrunk(in_dim, hidden, head)
        self.policy = _init(nn.Linear(head, n_actions), 0.01)
        self.value = _init(nn.Linear(head, 1), 1.0)

    def initial_state(self, n: int) -> LSTMState:
        return self.trunk.initial_state(n)

    def step(self, x: torch.Tensor, state: LSTMState) -> tuple[torch.Tensor, torch.Tensor, LSTMState]:
        """Returns (action logits ``(N, A)``, value ``(N,)``, new state)."""
        f, state = self.trunk.step(x, state)
        return self.policy(f), self.value(f).squeeze(-1), state

    def sequence(self, x: torch.Tensor, state: LSTMState, starts: torch.Tensor):
        f, state = self.trunk.sequence(x, state, starts)
        return self.policy(f), self.value(f).squeeze(-1), state


class RecurrentRegressor(nn.Module):
    def __init__(self, in_dim: int, out_dim: int, hidden: int = 64, head: int = 128):
        super().__init__()
        self.trunk = RecurrentTrunk(in_dim, hidden, head)
        self.out = nn.Linear(head, out_dim)

    def initial_state(self, n: int) -> LSTMState:
        return self.trunk.initial_state(n)

    def step(self, x: torch.Tensor, state: LSTMState) -> tuple[torch.Tensor, LSTMState]:
        f, state = self.trunk.step(x, state)
        return self.out(f), state

    def sequence(self, x: torch.Tensor, state: LSTMState, starts: torch.Tensor):
        f, state = self.trunk.sequence(x, state, starts)
        return self.out(f), state
