"""dfc sim node: Gymnasium's CartPole-v1 physics, published as dfc_msgs/SimState.

Publishes ``/dfc/sim_state``, subscribes ``/dfc/action`` (raw, so received bytes are counted).

Episodes: ``CartPoleEnv`` (unwrapped) reset with ``seed + episode``; the 500-step cap
(``cartpole.MAX_STEPS``) truncates; reward = ``cartpole.control_reward`` of the new state
(0 on the step that fails, as in ``envs.remote_pomdp``). SimState step k is the state after
k actions; an episode of length T publishes states 0..T, the last one with terminated or
truncated set, immediately followed by step 0 of the next episode.

Modes:
- ``lockstep``: publish state (e, t), wait for the Action (e, t), step, publish (e, t+1).
  As fast as the three processes go. Actions for other (e, t) are ignored and counted.
- ``realtime``: a 50 Hz timer (tau = 0.02 s). State t is published at a tick; the action
  for step t must arrive before the next tick, and the last one for step t that arrived by
  then is applied (the robot may revise a provisional action: see ``robot_node``; an action
  for step t + 1 that arrives before state t + 1 is published, when this timer runs late, is
  kept for it). If none has, that is a **deadline miss**:
  the fallback repeats the previously applied action of the episode (push left before its
  first action, so an episode does not depend on the one before), the resulting SimState has ``deadline_missed = true`` and the miss is counted. An
  action that arrives after its tick is discarded (counted as late).

Start-up (no fixed sleeps): the sim does not publish until ``/dfc/sim_state`` has matched
the nodes named in ``state_subscribers`` (observer, recorder) and ``/dfc/action`` those in
``action_publishers`` (robot): peers by name, so a bystander (a monitor, a second recorder)
cannot stand in for one that has not matched yet (``runtime.PeerNeed``). Together with the
observer's and robot's own gates (see ``observer_node`` / ``robot_node``) this means the
whole chain is matched before step 0: the robot subscribes to features only once its action
publisher has matched the sim, the observer and the recorder; the observer subscribes to
sim states only once its features publisher has matched the robot and the recorder. If the
peers do not match within ``match_timeout_s`` the node exits with code 3 and says which
are missing.

Unanswered steps (lockstep): an action that has not arrived ``action_timeout_s`` after its
state was published (the robot or the observer died, or never heard the state: step 0
included) ends the episode in progress as
**interrupted**: instead of a final state it gets a marker, a repeat of its last state with
``interrupted = true`` (action -1, reward 0; the observer answers none), so the bag says so
too; it is not counted among the completed episodes (nor in their lengths) and is listed
under ``interrupted`` in the stats JSON and the run summary; the next episode
(next episode id, reset with ``seed + id``) starts at once, so a restarted robot picks up at
its step 0. 0 = wait forever.

``episodes`` > 0: stop after that many completed episodes, wait until the subscribers acknowledged
every state, write ``--stats-json`` and exit 0 (0 = run until SIGINT/SIGTERM).

Episodes in flight (lockstep, ``parallel_episodes`` K > 1): K lanes, each its own CartPole;
lane j runs episodes j, j + K, j + 2K, ... one after the other, so the states of K episodes
are in the pipeline at once and sim, observer and robot work at the same time instead of
taking turns. Each episode is the same as with K = 1 (reset with ``seed + episode``, and the
observer and the robot keep one memory per lane, ``episode % K``); the run stops once
``episodes`` are completed (ids 0 .. ``episodes`` - 1, plus one more id per interrupted
episode); lengths and returns are listed by episode id.
"""



from __future__ import annotations

# Network safety first: sets ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST before rclpy loads.
from dfc_ros.nodes.common import ShutdownRequest  # isort: skip

import time
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
from gymnasium.envs.classic_control.cartpole import CartPoleEnv
from rclpy.serialization import deserialize_message, serialize_message

from dfc_msgs.msg import Action, SimState
from dfc_ros.bag.traffic import TrafficCounter
from dfc_ros.nodes.process import SampleWindow, percentiles, wire_size
from dfc_ros.nodes.qos import TOPIC_ACTION, TOPIC_SIM_STATE, qos_profile
from dfc_ros.nodes.runtime import (
    ACK_TIMEOUT_PARAMETER,
    MATCH_TIMEOUT_PARAMETER,
    OBSERVER,
    PARALLEL_EPISODES_PARAMETER,
    RECORDER,
    ROBOT,
    SIM,
    DfcNode,
    PeerNeed,
    peer_names,
    run_node_main,
    wait_acked,
)
from dfc_ros.sim import cartpole

# Lockstep: an unanswered step ends its episode after this long (the robot or observer died, or
# a start-up race left the first state unheard); far above a step's time even on a loaded CPU.
ACTION_TIMEOUT_S: float = 10.0

@dataclass
class Lane:
    """One CartPole and the episode it is running (see "Episodes in flight")."""

    env: Any  # gymnasium CartPoleEnv (unwrapped)
    next_episode: int  # the id it runs next (lane j: j, j + K, ...)
    episode: int = -1
    step_idx: int = 0
    ep_return: float = 0.0
    pending_action: int | None = None  # the action applied (lockstep) / to apply (realtime) this step
    early_action: int | None = None  # realtime: an action for the next step, received before its state
    publish_t: float = 0.0  # perf_counter when its current state was published
    last_action: int = 0  # realtime fallback: the episode's last applied action (0 before its first)


class SimNode(DfcNode):
    """CartPole-v1 stepped by the robot's actions (see the module doc)."""

    NAME = SIM
    PROG = "dfc-sim"
    SUMMARY = ("dfc sim: Gymnasium's CartPole-v1 physics, published as SimState on /dfc/sim_state and\n"
               "stepped by the Action messages on /dfc/action, in lockstep or at 50 Hz (realtime).")
    PARAMETERS: dict[str, tuple[Any, str]] = {
        "mode": ("lockstep", "lockstep | realtime"),
        "episodes": (0, "stop after this many episodes (0 = run until stopped)"),
        "seed": (0, "episode e is reset with seed + e"),
        "max_steps": (cartpole.MAX_STEPS, "truncate episodes at this many steps"),
        "rate_hz": (1.0 / cartpole.TAU, "realtime mode: step rate (50 Hz = tau 0.02 s)"),
        "state_subscribers": (f"{OBSERVER},{RECORDER}", "node names whose /dfc/sim_state subscriptions to wait for"),
        "action_publishers": (ROBOT, "node names whose /dfc/action publishers to wait for"),
        "match_timeout_s": MATCH_TIMEOUT_PARAMETER,
        "action_timeout_s": (ACTION_TIMEOUT_S, "lockstep: end the episode as interrupted when its action has not "
                                               "arrived after this many seconds (0 = wait forever)"),
        "parallel_episodes": PARALLEL_EPISODES_PARAMETER,
        "ack_timeout_s": ACK_TIMEOUT_PARAMETER,
        "stats_json": ("", "write run statistics as JSON here on exit"),
    }

    def __init__(self, parameter_overrides: list[Any] | None = None, stop: ShutdownRequest | None = None) -> None:
        super().__init__(parameter_overrides, stop)
        p = self.params
        self.episodes_wanted = int(p["episodes"])
        self.seed = int(p["seed"])
        self.max_steps = int(p["max_steps"])
        self.period_s = 1.0 / float(p["rate_hz"])
        self.action_timeout_s = float(p["action_timeout_s"])
        self.interrupted: list[dict[str, int]] = []  # {"episode", "step"} of each interrupted one
        self._watchdog = None
        self.lanes = [Lane(CartPoleEnv(), j) for j in range(self.parallel_episodes)]
        self._lane_of: dict[int, Lane] = {}  # episode id -> its lane while it runs (a retired lane has none)
        self.lengths_by_episode: dict[int, int] = {}
        self.returns_by_episode: dict[int, float] = {}
        self.total_steps = 0
        self.deadline_misses = 0
        self.late_actions = 0
        self.revised_actions = 0  # realtime: a later action for the same step replaced the first
        self.early_actions = 0  # realtime: an action for the next step before its state
        self.ignored_actions = 0
        self.faults_by_episode: dict[int, dict[str, int]] = {}  # realtime: misses and late actions per episode
        self.latencies_s = SampleWindow()
        self.t_start: float | None = None
        self.t_end: float | None = None
        self.done = False
        self.traffic = TrafficCounter()
        self.received = TrafficCounter()
        self._msg = SimState()
        qos = qos_profile()
        self.state_pub = self.create_publisher(SimState, TOPIC_SIM_STATE, qos)
        self.action_sub = self.create_subscription(Action, TOPIC_ACTION, self._on_action, qos, raw=True)
        self._tick_timer = None
        subs, pubs = peer_names(p["state_subscribers"]), peer_names(p["action_publishers"])
        in_flight = f", {self.parallel_episodes} in flight" if self.parallel_episodes > 1 else ""
        self.get_logger().info(
            f"{self.mode} mode, {self.episodes_wanted or 'unlimited'} episodes{in_flight}, seed {self.seed}; "
            f"waiting for {', '.join(subs)} on {TOPIC_SIM_STATE} and {', '.join(pubs)} on {TOPIC_ACTION}")
        self.wait_for_peers([PeerNeed(self.state_pub, subs), PeerNeed(self.action_sub, pubs)], "peers", self._start)

    @property
    def lengths(self) -> list[int]:
        """Completed episodes' lengths, by episode id."""
        return [self.lengths_by_episode[e] for e in sorted(self.lengths_by_episode)]

    @property
    def returns(self) -> list[float]:
        return [self.returns_by_episode[e] for e in sorted(self.returns_by_episode)]

    def _start(self) -> None:
        self.t_start = time.perf_counter()
        for lane in self.lanes:
            self._begin_episode(lane)
        if self.mode == "realtime":
            self._tick_timer = self.create_timer(self.period_s, self._tick)
        elif self.action_timeout_s > 0:
            self._watchdog = self.create_timer(min(0.05, self.action_timeout_s / 4),
                                               self._check_action_timeout)

    def _check_action_timeout(self) -> None:
        """Lockstep: the robot has not answered a lane's current state in time: interrupt."""
        now = time.perf_counter()
        for lane in self.lanes:
            if self.done or lane.episode not in self._lane_of or now - lane.publish_t < self.action_timeout_s:
                continue
            self.interrupted.append({"episode": lane.episode, "step": lane.step_idx})
            self.get_logger().warning(
                f"no action for episode {lane.episode} step {lane.step_idx} within "
                f"{self.action_timeout_s:g} s: episode interrupted; starting the next one"
            )
            self._publish_state(lane, -1, 0.0, False, False, False, interrupted=True)
            self._next_episode(lane)

    def _begin_episode(self, lane: Lane) -> None:
        """Reset ``lane`` for its next episode and publish its state 0, or retire the lane
        if the run needs no episode of that id: the run uses ids below ``episodes`` plus
        one more per interrupted episode (so that ``episodes`` complete, as with K = 1)."""
        self._lane_of.pop(lane.episode, None)
        episode = lane.next_episode
        if self.episodes_wanted and episode >= self.episodes_wanted + len(self.interrupted):
            return
        lane.episode, lane.next_episode = episode, episode + self.parallel_episodes
        lane.step_idx, lane.ep_return, lane.pending_action, lane.last_action = 0, 0.0, None, 0
        lane.early_action = None
        lane.env.reset(seed=self.seed + episode)
        self._lane_of[episode] = lane
        self._publish_state(lane, -1, 0.0, False, False, False)

    def _next_episode(self, lane: Lane) -> None:
        """The lane's episode is over: its next one (an interruption may also give a retired
        lane one more), or finish when every lane is done."""
        self._begin_episode(lane)
        for other in self.lanes:
            if other.episode not in self._lane_of:
                self._begin_episode(other)
        if not self._lane_of:
            self._finish()

    # -- stepping -------------------------------------------------------------------
    def _publish_state(self, lane: Lane, action: int, reward: float, terminated: bool, truncated: bool,
                       missed: bool, interrupted: bool = False) -> None:
        m = self._msg
        now = time.time_ns()
        m.header.stamp.sec, m.header.stamp.nanosec = divmod(now, 1_000_000_000)
        m.episode = lane.episode
        m.step = lane.step_idx
        x, x_dot, theta, theta_dot = (float(v) for v in lane.env.state)
        m.x, m.x_dot, m.theta, m.theta_dot = x, x_dot, theta, theta_dot
        m.action = int(action)
        m.reward = float(reward)
        m.terminated = terminated
        m.truncated = truncated
        m.deadline_missed = missed
        m.interrupted = interrupted
        data = serialize_message(m)
        self.state_pub.publish(data)
        lane.publish_t = time.perf_counter()
        self.traffic.add(TOPIC_SIM_STATE, wire_size(data))

    def _advance(self, lane: Lane, action: int, missed: bool = False) -> None:
        """Apply ``action`` to the lane's current step, publish the new state; next episode if done."""
        lane.env.step(int(action))
        lane.step_idx += 1
        self.total_steps += 1
        lane.last_action = int(action)
        state = np.asarray(lane.env.state, dtype=np.float64)
        terminated = bool(cartpole.terminated(state[None])[0])
        truncated = not terminated and lane.step_idx >= self.max_steps
        reward = 0.0 if terminated else float(cartpole.control_reward(state[None])[0])
        lane.ep_return += reward
        self._publish_state(lane, action, reward, terminated, truncated, missed)
        if not (terminated or truncated):
            lane.pending_action, lane.early_action = lane.early_action, None
            return
        self.lengths_by_episode[lane.episode] = lane.step_idx
        self.returns_by_episode[lane.episode] = lane.ep_return
        self._next_episode(lane)

    def _finish(self) -> None:
        self.t_end = time.perf_counter()
        self.done = True
        for timer in (self._tick_timer, self._watchdog):
            if timer is not None:
                timer.cancel()
        self.get_logger().info(
            f"{len(self.lengths)} episodes done, mean length {np.mean(self.lengths):.1f}, "
            f"{self.total_steps} steps in {self.t_end - (self.t_start or self.t_end):.2f} s"
        )

    def _on_action(self, data: bytes) -> None:
        t_recv = time.perf_counter()
        self.received.add(TOPIC_ACTION, wire_size(data))
        if self.done or self.t_start is None:
            self.ignored_actions += 1
            return
        msg = deserialize_message(data, Action)
        lane = self._lane_of.get(msg.episode)
        if self.mode == "realtime":
            self._on_realtime_action(msg, t_recv)
            return
        if lane is None or msg.step != lane.step_idx or lane.pending_action is not None:
            self.ignored_actions += 1  # another step's, or a duplicate for this one
            return
        self.latencies_s.append(t_recv - lane.publish_t)
        lane.pending_action = int(msg.action)
        self._advance(lane, int(msg.action))

    def _on_realtime_action(self, msg: Any, t_recv: float) -> None:
        """The last action for the current step before the tick wins (see the module doc)."""
        lane = self.lanes[0]  # real time runs one lane
        key, current = (int(msg.episode), int(msg.step)), (lane.episode, lane.step_idx)
        if key < current:
            self.late_actions += 1
            self._fault(key[0], "late_actions")
        elif key == current:
            if lane.pending_action is None:
                self.latencies_s.append(t_recv - lane.publish_t)
            else:
                self.revised_actions += 1
            lane.pending_action = int(msg.action)
        elif key == (lane.episode, lane.step_idx + 1):
            lane.early_action = int(msg.action)
            self.early_actions += 1
        else:
            self.ignored_actions += 1

    def _fault(self, episode: int, kind: str) -> None:
        """Count a real-time timing fault against its episode (the stats list them per episode)."""
        counts = self.faults_by_episode.setdefault(episode, {"deadline_misses": 0, "late_actions": 0})
        counts[kind] += 1

    def _tick(self) -> None:
        lane = self.lanes[0]  # real time runs one lane
        if self.done:
            return
        if lane.pending_action is None:
            self.deadline_misses += 1
            self._fault(lane.episode, "deadline_misses")
            self._advance(lane, lane.last_action, missed=True)
        else:
            self._advance(lane, lane.pending_action)

    # -- the node contract (runtime.run_node_main) ----------------------------------------
    def finished(self) -> bool:
        return self.done

    def finalize(self) -> bool | None:
        """Wait until the last messages reached every subscriber (see ``ack_timeout_s``)."""
        return wait_acked(self.state_pub, self.ack_timeout_s)

    def stats(self) -> dict[str, Any]:
        end = self.t_end or time.perf_counter()
        wall = end - self.t_start if self.t_start is not None else 0.0
        lat_ms = 1e3 * self.latencies_s.values()
        return {
            **super().stats(),
            "seed": self.seed,
            "parallel_episodes": self.parallel_episodes,
            "episodes": len(self.lengths),
            "lengths": self.lengths,
            "returns": self.returns,
            "mean_episode_length": float(np.mean(self.lengths)) if self.lengths else 0.0,
            "steps": self.total_steps,
            "wall_s": wall,
            "steps_per_second": self.total_steps / wall if wall > 0 else 0.0,
            "deadline_misses": self.deadline_misses,
            "late_actions": self.late_actions,
            "revised_actions": self.revised_actions,
            "early_actions": self.early_actions,
            "ignored_actions": self.ignored_actions,
            "timing_faults_by_episode": {str(e): c for e, c in sorted(self.faults_by_episode.items())},
            "interrupted_episodes": len(self.interrupted),
            "interrupted": self.interrupted,
            "latency_ms": percentiles(lat_ms),
            "completed": self.done,
            "sent": self.traffic.as_dict(),
            "received": self.received.as_dict(),
        }



def main(argv: Sequence[str] | None = None) -> int:
    """Console script ``dfc-sim``."""
    return run_node_main(SimNode, argv)


if __name__ == "__main__":
    raise SystemExit(main())
