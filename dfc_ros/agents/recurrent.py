"""The recurrent actor-critic and regressor of the paper's Table "Recurrent architectures".

LSTM(in -> 64) + ReLU -> Linear(64 -> 128) + ReLU -> heads. The actor-critic has a policy head
(softmax over the actions) and a value head; the regressor has one linear output per target.
"""

from __future__ import annotations

from typing import cast

import torch
from torch import nn

LSTMState = tuple[torch.Tensor, torch.Tensor]


def _init(layer: nn.Linear, gain: float) -> nn.Linear:
    nn.init.orthogonal_(layer.weight, gain)
    nn.init.zeros_(layer.bias)
    return layer


class RecurrentTrunk(nn.Module):
    in_mean: torch.Tensor  # (in_dim,) buffers, registered in __init__
    in_std: torch.Tensor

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
        """``x (T, N, in)``; memory is zeroed where ``starts (T, N)`` is 1 (an episode began).

        The same as ``step`` T times with the memory zeroed at the starts, but ``nn.LSTM`` runs
        whole spans of time at once: between two steps where some episode begins nothing is
        reset, so each span is one call (its time loop and backward in C++), not one per step."""
        h, c = state
        x = (x - self.in_mean) / self.in_std
        cuts = torch.nonzero(starts.any(1)).flatten().tolist()  # steps where some episode begins
        bounds = sorted({0, *cuts, x.shape[0]})
        outs = []
        for a, b in zip(bounds, bounds[1:]):
            if cuts and a == cuts[0]:
                cuts.pop(0)
                keep = (1.0 - starts[a]).view(1, -1, 1)
                h, c = h * keep, c * keep
            out, (h, c) = self.lstm(x[a:b], (h, c))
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


class FusedStep:
    """``RecurrentActorCritic.step`` for inference with the weights pre-arranged: the input
    standardisation folded into the LSTM's input weights, the four gates as one matmul over
    ``[x, h]``, the two heads as one. The same function up to float rounding (tests), ~3x
    faster at batch 1, where ``nn.LSTM``'s per-call overhead dominates (the nodes' case)."""

    def __init__(self, net: RecurrentActorCritic):
        trunk = net.trunk
        lstm = dict(trunk.lstm.named_parameters())
        with torch.no_grad():
            w_ih = lstm["weight_ih_l0"] / trunk.in_std  # (x - m) / s @ W^T = x @ (W / s)^T - (m / s) @ W^T
            b = lstm["bias_ih_l0"] + lstm["bias_hh_l0"] - (trunk.in_mean / trunk.in_std) @ lstm["weight_ih_l0"].t()
            self.w_gates = torch.cat([w_ih, lstm["weight_hh_l0"]], 1).t().contiguous()  # (in + H, 4H)
            self.b_gates = b.reshape(1, -1).contiguous()
            fc = cast(nn.Linear, trunk.fc[0])
            self.w_fc, self.b_fc = fc.weight.t().contiguous(), fc.bias.reshape(1, -1).clone()
            self.w_heads = torch.cat([net.policy.weight, net.value.weight]).t().contiguous()  # (head, A + 1)
            self.b_heads = torch.cat([net.policy.bias, net.value.bias]).reshape(1, -1).contiguous()

    def __call__(self, x: torch.Tensor, state: LSTMState) -> tuple[torch.Tensor, torch.Tensor, LSTMState]:
        h, c = state[0][0], state[1][0]
        i, f, g, o = torch.addmm(self.b_gates, torch.cat([x, h], 1), self.w_gates).chunk(4, 1)  # PyTorch's gate order
        c = torch.sigmoid(f) * c + torch.sigmoid(i) * torch.tanh(g)
        h = torch.sigmoid(o) * torch.tanh(c)
        out = torch.addmm(self.b_heads, torch.relu(torch.addmm(self.b_fc, torch.relu(h), self.w_fc)), self.w_heads)
        return out[:, :-1], out[:, -1], (h.unsqueeze(0), c.unsqueeze(0))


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
