"""Recurrent PPO (CleanRL's ppo_atari_lstm, on plain feature vectors), shared by the robot and
observer trainers. With ``update_epochs=1, num_minibatches=1, clip_coef=inf`` the same update
is the paper's A2C (one policy-gradient step per rollout with a learned baseline).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
from torch import nn

from dfc_ros.agents.recurrent import LSTMState, RecurrentActorCritic


@dataclass
class PPOConfig:
    num_envs: int = 64  # parallel episodes per rollout (wide batches: the encoder dominates a step)
    num_steps: int = 64  # steps per episode per rollout (the update loops over these in Python)
    lr: float = 5e-4  # Adam learning rate, linearly annealed to 0
    gamma: float = 0.99  # discount factor
    gae_lambda: float = 0.95  # GAE lambda
    update_epochs: int = 4  # passes over each rollout
    num_minibatches: int = 8  # minibatches per pass (split by episode slot, sequences kept whole)
    clip_coef: float = 0.2  # PPO ratio clip
    ent_coef: float = 0.01  # entropy bonus
    vf_coef: float = 0.5  # value loss weight
    max_grad_norm: float = 0.5  # gradient clip


class RewardNormalizer:
    """Divides rewards by a running std of the discounted return (as Gymnasium's
    NormalizeReward does), so the value loss stays O(1) whatever the reward's units (dB, MSE,
    control reward): with a shared LSTM trunk a large value loss would otherwise dominate the
    clipped gradient and starve the policy."""

    def __init__(self, n: int, gamma: float, eps: float = 1e-8):
        self.ret = np.zeros(n)
        self.gamma = gamma
        self.eps = eps
        self.count, self.mean, self.var = 1e-4, 0.0, 1.0

    def __call__(self, reward: np.ndarray, done: np.ndarray) -> np.ndarray:
        self.ret = self.ret * self.gamma + reward
        b_mean, b_var, b_n = self.ret.mean(), self.ret.var(), len(self.ret)
        delta, total = b_mean - self.mean, self.count + b_n
        self.mean += delta * b_n / total
        self.var = (self.var * self.count + b_var * b_n + delta**2 * self.count * b_n / total) / total
        self.count = total
        self.ret[done] = 0.0
        return reward / np.sqrt(self.var + self.eps)


class Rollout:
    """Per-step storage of one rollout: ``(T, N, ...)`` tensors."""

    def __init__(self, t: int, n: int, in_dim: int):
        self.x = torch.zeros(t, n, in_dim)
        self.actions = torch.zeros(t, n, dtype=torch.long)
        self.logprobs = torch.zeros(t, n)
        self.rewards = torch.zeros(t, n)
        self.starts = torch.zeros(t, n)  # 1 where this step is the first of an episode
        self.values = torch.zeros(t, n)


def act(net: RecurrentActorCritic, x: torch.Tensor, state: LSTMState, gen: torch.Generator | None = None):
    with torch.no_grad():
        logits, value, state = net.step(x, state)
        probs = torch.softmax(logits, -1)
        action = torch.multinomial(probs, 1, generator=gen).squeeze(1)
        logprob = torch.log(probs.gather(1, action[:, None]).squeeze(1) + 1e-12)
    return action, logprob, value, state


def advantages(buf: Rollout, next_value: torch.Tensor, next_start: torch.Tensor, cfg: PPOConfig):
    """GAE; the trace is cut where the next step starts a new episode. A 500-step truncation is
    cut like a failure (no bootstrap): the agents do not see the step count, and the bias is
    gamma**500-small in the values that matter."""
    t_len = buf.rewards.shape[0]
    adv = torch.zeros_like(buf.rewards)
    last = torch.zeros_like(next_value)
    for t in reversed(range(t_len)):
        if t == t_len - 1:
            nonterminal = 1.0 - next_start
            nxt = next_value
        else:
            nonterminal = 1.0 - buf.starts[t + 1]
            nxt = buf.values[t + 1]
        delta = buf.rewards[t] + cfg.gamma * nxt * nonterminal - buf.values[t]
        last = delta + cfg.gamma * cfg.gae_lambda * nonterminal * last
        adv[t] = last
    return adv, adv + buf.values


def update(net: RecurrentActorCritic, opt: torch.optim.Optimizer, buf: Rollout, state0: LSTMState,
           adv: torch.Tensor, returns: torch.Tensor, cfg: PPOConfig, rng: np.random.Generator,
           imitate: bool = False) -> dict:
    """One PPO update. ``imitate``: the rollout's actions came from an expert, and the policy
    loss is their cross-entropy instead (behaviour cloning; the critic learns as usual)."""
    n = buf.x.shape[1]
    per_mb = max(1, n // cfg.num_minibatches)
    stats = {"pg_loss": 0.0, "v_loss": 0.0, "entropy": 0.0, "clipfrac": 0.0}
    count = 0
    for _ in range(cfg.update_epochs):
        envs = rng.permutation(n)
        for start in range(0, n, per_mb):
            mb = torch.as_tensor(envs[start : start + per_mb])
            logits, values, _ = net.sequence(buf.x[:, mb], (state0[0][:, mb], state0[1][:, mb]), buf.starts[:, mb])
            logp_all = torch.log_softmax(logits, -1)
            logp = logp_all.gather(2, buf.actions[:, mb].unsqueeze(-1)).squeeze(-1)
            entropy = -(logp_all.exp() * logp_all).sum(-1).mean()
            ratio = (logp - buf.logprobs[:, mb]).exp()
            a = adv[:, mb]
            a = (a - a.mean()) / (a.std() + 1e-8)
            if imitate:
                pg_loss = -logp.mean()
            else:
                pg_loss = torch.max(-a * ratio, -a * ratio.clamp(1 - cfg.clip_coef, 1 + cfg.clip_coef)).mean()
            v_loss = 0.5 * (values - returns[:, mb]).pow(2).mean()
            loss = pg_loss + cfg.vf_coef * v_loss - cfg.ent_coef * entropy
            opt.zero_grad(set_to_none=True)
            loss.backward()
            nn.utils.clip_grad_norm_(net.parameters(), cfg.max_grad_norm)
            opt.step()
            stats["pg_loss"] += float(pg_loss.detach())
            stats["v_loss"] += float(v_loss.detach())
            stats["entropy"] += float(entropy.detach())
            stats["clipfrac"] += float(((ratio - 1).abs() > cfg.clip_coef).float().mean())
            count += 1
    return {k: v / count for k, v in stats.items()}


class BestCheckpoint:
    """Checkpoint selection: the weights of the best-scoring validation seen so far (the
    earliest on ties), put back into the network at the end of training."""

    def __init__(self) -> None:
        self.update: int | None = None
        self.validation: dict = {}
        self.score = float("-inf")
        self.weights: dict[str, torch.Tensor] = {}

    def offer(self, update: int, net: torch.nn.Module, validation: dict, score: float) -> None:
        if self.update is None or score > self.score:
            self.update, self.validation, self.score = update, validation, score
            self.weights = {k: t.clone() for k, t in net.state_dict().items()}

    def restore(self, net: torch.nn.Module) -> dict:
        """Load the kept weights into ``net``; the metrics saying which they are (none if
        nothing was offered)."""
        if self.update is None:
            return {}
        net.load_state_dict(self.weights)
        return {"selected_update": self.update, **{f"validation_{k}": v for k, v in self.validation.items()}}
