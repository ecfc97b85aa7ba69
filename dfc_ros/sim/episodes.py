"""Random-policy CartPole episodes from random resets (as the paper collects its training data).

Each episode starts from ``random_states`` (x ~ U(+-1.2), x_dot ~ U(+-2), theta ~ U(+-0.2075),
theta_dot ~ U(+-3)), a uniformly random action is taken every step, and the episode ends at
the usual CartPole limits (or after ``max_len`` steps). A transition is (previous state,
action, state); the observation for it is the frame pair rendered from the two states (at
step 0 the previous state is the state itself, as a reset duplicates the first frame).

Here in ``sim/`` (not ``train/``) because the feature link's input statistics
(``envs/remote_pomdp.py``) are computed on the same episodes; ``train/collect.py`` stores them
as bags.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from dfc_ros.sim import cartpole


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


def collect_random(n_transitions: int, seed: int, max_len: int = 100) -> Transitions:
    """Run random-policy episodes from random resets until ``n_transitions`` steps exist."""
    rng = np.random.default_rng(seed)
    eps, steps, prevs, states, actions = [], [], [], [], []
    total, episode = 0, 0
    while total < n_transitions:
        s = cartpole.random_states(rng, 1)
        prev = s
        for t in range(max_len):
            done = bool(cartpole.terminated(s)[0]) or t == max_len - 1 or total + 1 >= n_transitions
            a = -1 if done else int(rng.integers(2))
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


def from_episodes(episode: np.ndarray, step: np.ndarray, state: np.ndarray, action: np.ndarray) -> Transitions:
    """Rebuild transitions from per-step records (as read back from a bag)."""
    order = np.lexsort((step, episode))
    episode, step, state, action = episode[order], step[order], state[order], action[order]
    prev = np.roll(state, 1, axis=0)
    first = np.ones(len(step), bool)
    first[1:] = episode[1:] != episode[:-1]
    prev[first] = state[first]
    return Transitions(episode=episode, step=step, prev_state=prev, state=state, action=action)
