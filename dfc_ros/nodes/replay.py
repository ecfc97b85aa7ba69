"""Replaying recorded bags.

- :func:`replay_bag` (``dfc replay BAG [--rate R]``): republish every topic of a bag on DDS,
  the stored CDR bytes as they are (raw publish, nothing re-serialized), keeping the bag's
  timing (log times, scaled by ``1/rate``). Publishers first wait (up to ``match_timeout_s``)
  for ``wait_subscribers`` subscribers per topic, since samples published before a match are
  lost; at the end it waits until the subscribers acknowledged everything.
- :func:`replay_robot` (``dfc replay-robot BAG [--robot PATH]``): no ROS at all. Feed the
  recorded Features messages, in recorded order, to a robot model through the robot node's
  own per-step code (``robot_node.RobotCore``) and compare each action with the recorded
  Action of the same (episode, step). A greedy robot must reproduce them exactly. The replay
  follows the order in which the robot acted (its Action stamps); a recorded action without
  a Features message of the same (episode, step, bits) is a step the robot acted on silence
  (real-time mode) and is replayed as "no transmission". Each episode gets its own robot
  memory (the node resets it at every new episode), so bags of runs with episodes in flight
  (``dfc run --parallel K``, episodes interleaved) replay the same way.
"""

from __future__ import annotations

# Network safety first: sets ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST before rclpy loads.
from dfc_ros.nodes import common  # isort: skip  # noqa: F401

import importlib
import os
import time
from pathlib import Path
from typing import Any

from dfc_ros.nodes.qos import TOPIC_ACTION, TOPIC_FEATURES, TYPE_ACTION, TYPE_FEATURES, qos_profile

# replay_robot keeps this many episodes' robot memories at once (runs have at most
# ``parallel_episodes`` episodes open at a time).
_MAX_OPEN_EPISODES = 64


def _msg_class(type_name: str) -> Any:
    """``pkg/msg/Type`` -> the generated Python class."""
    parts = type_name.split("/")
    if len(parts) == 2:
        parts = [parts[0], "msg", parts[1]]
    if len(parts) != 3:
        raise ValueError(f"not a ROS 2 message type name: {type_name!r}")
    module = importlib.import_module(f"{parts[0]}.{parts[1]}")
    return getattr(module, parts[2])


def replay_bag(
    bag: str | os.PathLike[str],
    rate: float = 1.0,
    domain_id: int | None = None,
    topics: list[str] | None = None,
    wait_subscribers: int = 1,
    match_timeout_s: float = 5.0,
    log: Any = print,
) -> dict[str, Any]:
    """Republish ``bag``; returns ``{"topics": {topic: messages}, "duration_s", "rate"}``."""
    from dfc_ros.bag.reader import iter_raw

    if not rate > 0:
        raise ValueError(f"rate must be > 0, got {rate}")
    path = Path(bag)
    if not path.is_file():
        raise FileNotFoundError(f"bag not found: {path}")
    # First pass: which topics with which types (cheap: the bags are small).
    types: dict[str, str] = {}
    for raw in iter_raw(path, topics):
        types.setdefault(raw.topic, raw.msgtype)
    if not types:
        return {"topics": {}, "duration_s": 0.0, "rate": rate}

    import rclpy
    from rclpy.context import Context
    from rclpy.duration import Duration
    from rclpy.signals import SignalHandlerOptions

    common.ros_env_defaults(domain_id)
    ctx = Context()
    rclpy.init(context=ctx, signal_handler_options=SignalHandlerOptions.NO)
    counts = {t: 0 for t in types}
    try:
        node = rclpy.create_node("dfc_replay", context=ctx, start_parameter_services=False)
        pubs = {t: node.create_publisher(_msg_class(m), t, qos_profile()) for t, m in types.items()}
        deadline = time.monotonic() + match_timeout_s
        while wait_subscribers > 0 and time.monotonic() < deadline:
            if all(p.get_subscription_count() >= wait_subscribers for p in pubs.values()):
                break
            time.sleep(0.01)
        else:
            if wait_subscribers > 0:
                short = {t: p.get_subscription_count() for t, p in pubs.items()
                         if p.get_subscription_count() < wait_subscribers}
                log(f"replay: not every topic has {wait_subscribers} subscriber(s) after "
                    f"{match_timeout_s:g} s ({short}); replaying anyway")
        t_first: int | None = None
        start = time.monotonic()
        for raw in iter_raw(path, topics):
            if t_first is None:
                t_first = raw.log_time_ns
            due = start + (raw.log_time_ns - t_first) / 1e9 / rate
            delay = due - time.monotonic()
            if delay > 0:
                time.sleep(delay)
            pubs[raw.topic].publish(raw.data)
            counts[raw.topic] += 1
        duration = time.monotonic() - start
        for p in pubs.values():
            p.wait_for_all_acked(Duration(seconds=5.0))
        node.destroy_node()
    finally:
        ctx.try_shutdown()
    return {"topics": counts, "duration_s": duration, "rate": rate}


def replay_robot(
    bag: str | os.PathLike[str],
    robot_path: str | os.PathLike[str] | None = None,
    vqvae_path: str | os.PathLike[str] | None = None,
    variant: str = "robust",
    max_mismatches_listed: int = 10,
) -> dict[str, Any]:
    """Recorded features -> robot model -> actions, compared with the recorded actions."""
    import torch

    from dfc_ros.bag.reader import read_messages
    from dfc_ros.nodes.cores import RobotCore, load_robot_models

    path = Path(bag)
    if not path.is_file():
        raise FileNotFoundError(f"bag not found: {path}")
    vq, robot, models = load_robot_models(vqvae_path, robot_path, variant)
    features: dict[tuple[int, int], list[Any]] = {}
    actions: list[tuple[int, int, Any]] = []
    n_features = 0
    for topic, log_ns, m in read_messages(path, [TOPIC_FEATURES, TOPIC_ACTION]):
        key = (int(m.episode), int(m.step))
        if topic == TOPIC_FEATURES:
            n_features += 1
            features.setdefault(key, []).append(m)
        else:
            stamp = int(m.header.stamp.sec) * 1_000_000_000 + int(m.header.stamp.nanosec)
            actions.append((stamp, log_ns, m))
    # The robot's own stamps give the order in which it acted (one action per message it
    # accepted, or per silent step it acted on); the recorder's receipt order across two
    # writers (observer, robot) need not be that order.
    actions.sort(key=lambda x: (x[0], x[1]))

    threads = torch.get_num_threads()
    torch.set_num_threads(1)  # as in the node
    # Each recorded action is compared with its own replay: a step acted on in silence and then
    # revised (real time) has two actions, the provisional one and the revision.
    replayed = 0
    matched = 0
    mismatches: list[dict[str, Any]] = []
    max_dp = 0.0
    unreplayable = 0
    try:
        cores: dict[int, RobotCore] = {}  # per episode; the oldest dropped past _MAX_OPEN_EPISODES
        for _stamp, _log, a in actions:
            key = (int(a.episode), int(a.step))
            core = cores.get(key[0])
            if core is None:
                core = cores[key[0]] = RobotCore(vq, robot, greedy=True)
                if len(cores) > _MAX_OPEN_EPISODES:
                    del cores[min(cores)]
            # The message the robot acted on: the first well-formed one of this step with the
            # action's bit width (malformed ones and duplicates were rejected). None: the
            # robot acted on silence (real time: provisionally, or again after a revision).
            message = None
            for f in features.get(key, ()):
                fb, fp = int(f.codebook_bits), bytes(f.payload)
                if fb == int(a.codebook_bits) and 0 <= fb <= 6 and len(fp) == fb:
                    message = (fb, fp)
                    break
            if message is None or (core.episode == key[0] and key[1] <= core.last_message_step):
                if int(a.codebook_bits) != 0:
                    unreplayable += 1
                    continue
                r = core.silence(key[0], key[1])
            elif core.reason(key[0], key[1], message[0], len(message[1])) is not None:
                unreplayable += 1
                continue
            else:
                r = core.receive(key[0], key[1], *message)
            replayed += 1
            max_dp = max(max_dp, abs(float(a.prob_right) - r.prob_right))
            if int(a.action) == r.action:
                matched += 1
            else:
                mismatches.append({"episode": key[0], "step": key[1], "recorded": int(a.action),
                                   "replayed": r.action, "recorded_p": float(a.prob_right),
                                   "replayed_p": r.prob_right})
    finally:
        torch.set_num_threads(threads)

    acted = {(int(a.episode), int(a.step)) for _s, _l, a in actions}
    return {
        "bag": str(path),
        "models": models,
        "features_messages": n_features,
        "unanswered_features": sum(1 for k in features if k not in acted),
        "recorded_actions": len(actions),
        "replayed_actions": replayed,
        "matched": matched,
        "mismatched": len(mismatches),
        "unreplayable": unreplayable,
        "max_abs_prob_right_diff": max_dp,
        "exact": not mismatches and unreplayable == 0 and replayed == len(actions),
        "mismatches": mismatches[:max_mismatches_listed],
        "types": {"features": TYPE_FEATURES, "action": TYPE_ACTION},
    }
