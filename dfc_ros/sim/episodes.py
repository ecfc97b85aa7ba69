"""Random-policy CartPole episodes from random resets (as the paper collects its training data),
and near-upright episodes of a noisy balancing controller (the states a robot keeps the pole in).

Each episode starts from ``random_states`` (x ~ U(+-1.2), x_dot ~ U(+-2), theta ~ U(+-0.2075),
theta_dot ~ U(+-3)), a uniformly random action is taken every step, and the episode ends at
the usual CartPole limits (or after ``max_len`` steps). A transition is (previous state,
action, state); the observation for it is the frame pair rendered from the two states (at
step 0 the previous state is the state itself, as a reset duplicates the first frame).

Random episodes fall within a few dozen steps and spread over the whole state box; a balancing
robot spends its time near upright, where the pole angle and the velocities vary by a few
percent of that box. ``collect_training`` mixes in ``upright_share`` of :func:`collect_upright`
episodes (the bang-bang PD law :func:`upright_action`, each action flipped with an episode's
probability ``U(0, max_flip)``), so that a codec's coarsest words resolve the states control needs.

Here in ``sim/`` (not ``train/``) because the feature link's input statistics
(``envs/remote_pomdp.py``) are computed on the same episodes; ``train/collect.py`` stores them
as bags.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from dfc_ros.sim import cartpole

UPRIGHT_GAINS = (0.1, 0.5, 10.0, 2.0)  # PD weights on (x, x_dot, theta, theta_dot): push right when positive


def upright_action(state: np.ndarray) -> np.ndarray:
    """Bang-bang PD law on the true states ``(N, 4)``: 1 (push right) where the weighted sum is positive."""
    return (state @ np.asarray(UPRIGHT_GAINS) > 0).astype(np.int64)


@dataclass
class Transitions:
    """Flat arrays over all steps of all episodes."""

    episode: np.ndarray  # (M,) int
    step: np.ndarray  # (M,) int
    prev_state: np.ndarray  # (M, 4)
    state: np.ndarray  # (M, 4)
    action: np.ndarray  # (M,) int: action taken *after* observing `state` (-1 at episode end)

    def __len__(self) -> int:
        return len(self.step)


Policy = Callable[[np.ndarray], int]  # the action for a state ``(1, 4)``


def _collect(n_transitions: int, max_len: int, start: Callable[[], tuple[np.ndarray, Policy]]) -> Transitions:
    """Episodes until ``n_transitions`` steps exist; ``start()`` gives each one's first state and policy."""
    eps, steps, prevs, states, actions = [], [], [], [], []
    total, episode = 0, 0
    while total < n_transitions:
        s, policy = start()
        prev = s
        for t in range(max_len):
            done = bool(cartpole.terminated(s)[0]) or t == max_len - 1 or total + 1 >= n_transitions
            a = -1 if done else policy(s)
            eps.append(episode)
            steps.append(t)
            prevs.append(prev[0])
            states.append(s[0])
            actions.append(a)
            total += 1
            if done:
                break
            prev, s = s, cartpole.step_batch(s, np.array([a]))
        episode += 1
    return Transitions(
        episode=np.array(eps), step=np.array(steps), prev_state=np.array(prevs), state=np.array(states),
        action=np.array(actions),
    )


def collect_random(n_transitions: int, seed: int, max_len: int = 100) -> Transitions:
    """Run random-policy episodes from random resets until ``n_transitions`` steps exist."""
    rng = np.random.default_rng(seed)

    def start() -> tuple[np.ndarray, Policy]:
        return cartpole.random_states(rng, 1), lambda s: int(rng.integers(2))

    return _collect(n_transitions, max_len, start)


def collect_upright(n_transitions: int, seed: int, max_flip: float = 0.4,
                    max_len: int = cartpole.MAX_STEPS) -> Transitions:
    """Episodes of :func:`upright_action` from Gymnasium's resets (``cartpole.reset_states``), each
    action flipped with a per-episode probability ``U(0, max_flip)`` (from tight balancing to
    near falling), until ``n_transitions`` steps exist. Same layout as :func:`collect_random`."""
    rng = np.random.default_rng(seed)

    def start() -> tuple[np.ndarray, Policy]:
        s, flip = cartpole.reset_states(rng, 1), rng.uniform(0.0, max_flip)
        return s, lambda state: int(upright_action(state)[0]) ^ int(rng.random() < flip)

    return _collect(n_transitions, max_len, start)


def concat(a: Transitions, b: Transitions) -> Transitions:
    """``a`` then ``b``, ``b``'s episodes numbered after ``a``'s."""
    first = int(a.episode.max()) + 1 if len(a) else 0
    return Transitions(episode=np.concatenate([a.episode, b.episode + first]), step=np.concatenate([a.step, b.step]),
                       prev_state=np.concatenate([a.prev_state, b.prev_state]),
                       state=np.concatenate([a.state, b.state]), action=np.concatenate([a.action, b.action]))


def collect_training(n_transitions: int, seed: int, upright_share: float = 0.0) -> Transitions:
    """A codec's training set: random-policy episodes (seed ``seed``), with ``upright_share`` of
    the transitions from :func:`collect_upright` (seed ``seed + 500``); 0 = random only, the paper's."""
    if not 0.0 <= upright_share <= 1.0:
        raise ValueError(f"upright_share must be in [0, 1], got {upright_share}")
    n_up = round(n_transitions * upright_share)
    random_part = collect_random(n_transitions - n_up, seed)
    return concat(random_part, collect_upright(n_up, seed + 500)) if n_up else random_part


def from_episodes(episode: np.ndarray, step: np.ndarray, state: np.ndarray, action: np.ndarray) -> Transitions:
    """Rebuild transitions from per-step records (as read back from a bag)."""
    order = np.lexsort((step, episode))
    episode, step, state, action = episode[order], step[order], state[order], action[order]
    prev = np.roll(state, 1, axis=0)
    first = np.ones(len(step), bool)
    first[1:] = episode[1:] != episode[:-1]
    prev[first] = state[first]
    return Transitions(episode=episode, step=step, prev_state=prev, state=state, action=action)
