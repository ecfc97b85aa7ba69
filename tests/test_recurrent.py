"""The recurrent actor-critic's training-time sequence pass equals stepping it."""

import torch

from dfc_ros.agents.recurrent import RecurrentActorCritic


def test_sequence_equals_steps_with_resets_and_gradients() -> None:
    """``sequence`` runs nn.LSTM over whole spans between episode starts; stepping one step at
    a time with the memory zeroed at each start gives the same logits, values, final memory
    and gradients: with starts at the first step, mid-way, on several episodes at once, at the
    last step, and none at all."""
    torch.manual_seed(0)
    net = RecurrentActorCritic(20, 7)
    t_len, n = 30, 6
    x = torch.randn(t_len, n, 20)
    state = (torch.randn(1, n, 64), torch.randn(1, n, 64))
    cases = [torch.zeros(t_len, n), (torch.rand(t_len, n) < 0.1).float()]
    cases[1][0, 2] = cases[1][t_len - 1, 4] = 1
    cases[1][11, :3] = 1
    for starts in cases:
        logits, value, (h, c) = net.sequence(x, state, starts)
        grads = torch.autograd.grad(logits.square().sum() + value.sum(), list(net.parameters()))
        s = state
        ref_logits, ref_value = [], []
        for t in range(t_len):
            keep = (1.0 - starts[t]).view(1, -1, 1)
            lg, v, s = net.step(x[t], (s[0] * keep, s[1] * keep))
            ref_logits.append(lg)
            ref_value.append(v)
        ref_logits, ref_value = torch.stack(ref_logits), torch.stack(ref_value)
        ref_grads = torch.autograd.grad(ref_logits.square().sum() + ref_value.sum(), list(net.parameters()))
        assert torch.allclose(logits, ref_logits, atol=1e-6) and torch.allclose(value, ref_value, atol=1e-6)
        assert torch.allclose(h, s[0], atol=1e-6) and torch.allclose(c, s[1], atol=1e-6)
        assert all(torch.allclose(g, r, atol=1e-5) for g, r in zip(grads, ref_grads))
