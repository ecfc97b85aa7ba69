"""Training data: random-policy CartPole episodes from random resets (as the paper collects).

Each episode starts from ``random_states`` (x ~ U(+-1.2), x_dot ~ U(+-2), theta ~ U(+-0.2075),
theta_dot ~ U(+-3)), a uniformly random action is taken every step, and the episode ends at
the usual CartPole limits (or after ``max_len`` steps). A transition is (previous state,
action, state); the observation for it is the frame pair rendered from the two states (at
step 0 the previous state is the state itself, as a reset duplicates the first frame).

Episodes are stored as MCAP bags in the project's own format (``dfc collect``); frames are
not stored, they are re-rendered from the states by the one renderer.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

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


def write_bag(data: Transitions, path: Path, tau_ns: int = 20_000_000) -> int:
    """Store transitions as the sim would publish them: one SimState per step on
    /dfc/sim_state (with the action that led to it), stamped at the sim's 50 Hz clock."""
    from dfc_ros.bag.writer import BagWriter
    from dfc_ros.nodes.qos import TOPIC_SIM_STATE, TYPE_SIM_STATE

    with BagWriter(path) as bag:
        bag.add_topic(TOPIC_SIM_STATE, TYPE_SIM_STATE)
        prev_action = -1
        for i in range(len(data)):
            t_ns = i * tau_ns
            step = int(data.step[i])
            s = data.state[i]
            msg = {
                "header": {"stamp": {"sec": t_ns // 10**9, "nanosec": t_ns % 10**9}, "frame_id": ""},
                "episode": int(data.episode[i]), "step": step,
                "x": float(s[0]), "x_dot": float(s[1]), "theta": float(s[2]), "theta_dot": float(s[3]),
                "action": -1 if step == 0 else prev_action,
                "reward": 0.0 if step == 0 else float(cartpole.control_reward(s[None])[0]),
                "terminated": bool(cartpole.terminated(s[None])[0]),
                "truncated": False, "deadline_missed": False, "interrupted": False,
            }
            bag.write_msg(TOPIC_SIM_STATE, msg, t_ns)
            prev_action = int(data.action[i])
    return len(data)


def read_bag(path: Path) -> Transitions:
    """Transitions from every SimState in a bag (recorded runs or ``dfc collect`` output)."""
    from dfc_ros.bag.reader import read_messages
    from dfc_ros.nodes.qos import TOPIC_SIM_STATE

    eps, steps, states, actions = [], [], [], []
    for _, _, m in read_messages(path, [TOPIC_SIM_STATE]):
        if getattr(m, "interrupted", False):  # a repeat of the episode's last state (older bags lack the field)
            continue
        eps.append(m.episode)
        steps.append(m.step)
        states.append((m.x, m.x_dot, m.theta, m.theta_dot))
        actions.append(m.action)
    if not steps:
        raise ValueError(f"{path}: no {TOPIC_SIM_STATE} messages")
    # A SimState carries the action that *led* to it; a transition stores the action taken after.
    ep, st, sa, ac = np.array(eps), np.array(steps), np.array(states, dtype=np.float64), np.array(actions)
    data = from_episodes(ep, st, sa, np.full(len(st), -1))
    nxt = np.full(len(st), -1)
    same = data.episode[1:] == data.episode[:-1]
    order_actions = ac[np.lexsort((st, ep))]
    nxt[:-1][same] = order_actions[1:][same]
    data.action = nxt
    return data
