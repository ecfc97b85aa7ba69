"""Erasures on the observer -> robot link: one draw per message, keyed by (seed, episode, step).

A message is erased when ``u(seed, episode, step) < p(episode)``, with ``u`` a uniform in
[0, 1) from a counter-based hash (SplitMix64) of the three numbers. The draw depends on the
message's identity only, not on what else went over the link or in which order, so the
batched system (``envs/system.py``: its slots number their episodes 0, 1, ... as the sim
does) and the ROS relay (``nodes/channel_node.py``, which sees each Features message's
episode and step) erase the same messages of the same episodes: a policy can be checked to
make the same choices in both on the same erasure pattern.

``loss`` is one probability, or a range ``(lo, hi)``: each episode then draws its own
probability uniformly in it (a second hash of (seed, episode)), what the dynamic observers
are trained with so that they learn to resend what was lost.
"""

from __future__ import annotations

import numpy as np

_GOLDEN = np.uint64(0x9E3779B97F4A7C15)
_M1 = np.uint64(0xBF58476D1CE4E5B9)
_M2 = np.uint64(0x94D049BB133111EB)
_EPISODE_DRAW = 1 << 40  # the 'step' of an episode's probability draw (no message has a step this large)


def _mix(x: np.ndarray) -> np.ndarray:
    """SplitMix64's finaliser on uint64 arrays (wrapping arithmetic)."""
    x = x + _GOLDEN
    x = (x ^ (x >> np.uint64(30))) * _M1
    x = (x ^ (x >> np.uint64(27))) * _M2
    return x ^ (x >> np.uint64(31))


def uniform(seed: int, episode: np.ndarray | int, step: np.ndarray | int) -> np.ndarray:
    """``u(seed, episode, step)`` in [0, 1) for arrays of episodes and steps (broadcast)."""
    e = np.atleast_1d(np.asarray(episode)).astype(np.uint64)
    t = np.atleast_1d(np.asarray(step)).astype(np.uint64)
    h = _mix(_mix(_mix(np.full(1, seed & 0xFFFFFFFFFFFFFFFF, np.uint64)) ^ e) ^ t)
    return (h >> np.uint64(11)).astype(np.float64) * (1.0 / (1 << 53))


def check_loss(loss: float | tuple[float, float]) -> tuple[float, float]:
    """``loss`` as a range ``(lo, hi)``; ``ValueError`` with a one-line reason if impossible."""
    lo, hi = (loss, loss) if isinstance(loss, int | float) else (float(loss[0]), float(loss[1]))
    if not 0.0 <= lo <= hi <= 1.0:
        raise ValueError(f"channel loss probability must be in [0, 1] (a range: lo <= hi), got {loss}")
    return float(lo), float(hi)


class Erasures:
    """The erasure pattern of one link (see the module doc)."""

    def __init__(self, loss: float | tuple[float, float], seed: int):
        self.lo, self.hi = check_loss(loss)
        self.seed = seed

    @property
    def lossless(self) -> bool:
        return self.hi == 0.0

    def probability(self, episode: np.ndarray | int) -> np.ndarray:
        """Each episode's erasure probability."""
        if self.lo == self.hi:
            return np.full(np.shape(np.atleast_1d(episode)), self.lo)
        return self.lo + (self.hi - self.lo) * uniform(self.seed, episode, _EPISODE_DRAW)

    def erased(self, episode: np.ndarray | int, step: np.ndarray | int) -> np.ndarray:
        """Whether the message of (episode, step) is erased, for arrays of them."""
        if self.lossless:
            return np.zeros(np.broadcast(np.atleast_1d(episode), np.atleast_1d(step)).shape, bool)
        return uniform(self.seed, episode, step) < self.probability(episode)
