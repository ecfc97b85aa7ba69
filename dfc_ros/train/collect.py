"""Training data: the episodes of ``sim/episodes.py`` (random-policy, optionally mixed with
near-upright ones) as bags.

Episodes are stored as MCAP bags in the project's own format (``dfc collect``); frames are
not stored, they are re-rendered from the states by the one renderer.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from dfc_ros.sim import cartpole
from dfc_ros.sim.episodes import Transitions, collect_random, collect_training, from_episodes

__all__ = ["Transitions", "collect_random", "collect_training", "from_episodes", "read_bag", "write_bag"]


def write_bag(data: Transitions, path: Path, tau_ns: int = 20_000_000) -> int:
    """Store transitions as the sim would publish them: one SimState per step on
    /dfc/sim_state (with the action that led to it), stamped at the sim's 50 Hz clock."""
    from dfc_ros.bag.writer import BagWriter
    from dfc_ros.topics import TOPIC_SIM_STATE, TYPE_SIM_STATE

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
                "action_codebook_bits": 255,  # no observer: a random policy's episodes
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
    from dfc_ros.topics import TOPIC_SIM_STATE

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
