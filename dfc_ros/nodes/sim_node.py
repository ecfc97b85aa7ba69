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
  kept for it). If none has, that is a **deadline miss**: the fallback repeats the previously
  applied action of the episode (push left before its first action, so an episode does not
  depend on the one before), the resulting SimState has ``deadline_missed = true`` and the
  miss is counted. An action that arrives after its tick is discarded (counted as late).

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

Authentication (``key_file``, see ``nodes/auth.py``): every SimState carries the run's tag;
an Action is checked on its raw bytes before it is decoded or reaches the episodes (reasons
``undecodable``, ``no_tag``, ``bad_tag``: rejected, counted in ``rejected_by_reason``). A
replay of this run's own actions is a duplicate the rules above ignore: lockstep applies the
first action for the current step only; real time applies the last one for the step by its
robot stamp (which the tag covers), so a replayed provisional action cannot undo a revision.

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
from typing import Any

import numpy as np
from dfc_msgs.msg import Action, SimState
from rclpy.serialization import deserialize_message, serialize_message
from rclpy.timer import Timer

from dfc_ros.bag.traffic import TrafficCounter
from dfc_ros.nodes.auth import Kind
from dfc_ros.nodes.cores import Lane, SimCore
from dfc_ros.nodes.process import wire_size
from dfc_ros.nodes.qos import TOPIC_ACTION, TOPIC_SIM_STATE, qos_profile
from dfc_ros.nodes.runtime import (
    LINK_PARAMETERS,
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

class SimNode(DfcNode):
    """CartPole-v1 stepped by the robot's actions (see the module doc)."""

    NAME = SIM
    PROG = "dfc-sim"
    SUMMARY = ("dfc sim: Gymnasium's CartPole-v1 physics, published as SimState on /dfc/sim_state and\n"
               "stepped by the Action messages on /dfc/action, in lockstep or at 50 Hz (realtime).")
    PARAMETERS = {
        "mode": ("lockstep", "lockstep | realtime"),
        "episodes": (0, "stop after this many episodes (0 = run until stopped)"),
        "seed": (0, "episode e is reset with seed + e"),
        "max_steps": (cartpole.MAX_STEPS, "truncate episodes at this many steps"),
        "rate_hz": (1.0 / cartpole.TAU, "realtime mode: step rate (50 Hz = tau 0.02 s)"),
        "state_subscribers": (f"{OBSERVER},{RECORDER}", "node names whose /dfc/sim_state subscriptions to wait for"),
        "action_publishers": (ROBOT, "node names whose /dfc/action publishers to wait for"),
        "action_timeout_s": (ACTION_TIMEOUT_S, "lockstep: end the episode as interrupted when its action has not "
                                               "arrived after this many seconds (0 = wait forever)"),
        "parallel_episodes": PARALLEL_EPISODES_PARAMETER,
        **LINK_PARAMETERS,
    }

    def __init__(self, parameter_overrides: list[Any] | None = None, stop: ShutdownRequest | None = None) -> None:
        super().__init__(parameter_overrides, stop)
        p = self.params
        self.seed = int(p["seed"])
        self.period_s = 1.0 / float(p["rate_hz"])
        self.action_timeout_s = float(p["action_timeout_s"])
        self.core = SimCore(int(p["episodes"]), self.seed, int(p["max_steps"]), self.parallel_episodes,
                            self.mode == "realtime", self._publish_state, self._finish)
        self.t_start: float | None = None
        self.t_end: float | None = None
        self.unix_start: float | None = None  # time.time() at t_start / t_end: other processes' clock
        self.unix_end: float | None = None
        self.traffic = TrafficCounter()
        self.received = TrafficCounter()
        self._msg = SimState()
        qos = qos_profile()
        self.state_pub = self.create_publisher(SimState, TOPIC_SIM_STATE, qos)
        self.action_sub = self.create_subscription(Action, TOPIC_ACTION, self._on_action, qos, raw=True)
        self._timer: Timer | None = None  # realtime: the 50 Hz clock; lockstep: the unanswered-step check
        subs, pubs = peer_names(p["state_subscribers"]), peer_names(p["action_publishers"])
        in_flight = f", {self.parallel_episodes} in flight" if self.parallel_episodes > 1 else ""
        self.get_logger().info(
            f"{self.mode} mode, {int(p['episodes']) or 'unlimited'} episodes{in_flight}, seed {self.seed}; "
            f"waiting for {', '.join(subs)} on {TOPIC_SIM_STATE} and {', '.join(pubs)} on {TOPIC_ACTION}")
        self.wait_for_peers([PeerNeed(self.state_pub, subs), PeerNeed(self.action_sub, pubs)], "peers", self._start)

    def _start(self) -> None:
        self.t_start, self.unix_start = time.perf_counter(), time.time()
        self.core.start()
        if self.mode == "realtime":
            self._timer = self.create_timer(self.period_s, self.core.tick)
        elif self.action_timeout_s > 0:
            self._timer = self.create_timer(min(0.05, self.action_timeout_s / 4), self._check_action_timeout)

    def _check_action_timeout(self) -> None:
        for episode, step in self.core.interrupt_unanswered(time.perf_counter(), self.action_timeout_s):
            self.get_logger().warning(f"no action for episode {episode} step {step} within "
                                      f"{self.action_timeout_s:g} s: episode interrupted; starting the next one")

    def _publish_state(self, lane: Lane, action: int, bits: int, reward: float, terminated: bool, truncated: bool,
                       missed: bool, interrupted: bool) -> None:
        m = self._msg
        m.header.stamp.sec, m.header.stamp.nanosec = divmod(time.time_ns(), 1_000_000_000)
        m.episode, m.step = lane.episode, lane.step_idx
        m.x, m.x_dot, m.theta, m.theta_dot = (float(v) for v in lane.env.state)
        m.action, m.action_codebook_bits, m.reward = int(action), int(bits), float(reward)
        m.terminated, m.truncated, m.deadline_missed, m.interrupted = terminated, truncated, missed, interrupted
        data = self.auth.sign(Kind.SIM_STATE, serialize_message(m))
        self.state_pub.publish(data)
        lane.publish_t = time.perf_counter()
        self.traffic.add(TOPIC_SIM_STATE, wire_size(data))

    def _finish(self) -> None:
        self.t_end, self.unix_end = time.perf_counter(), time.time()
        if self._timer is not None:
            self._timer.cancel()
        lengths = self.core.lengths
        self.get_logger().info(
            f"{len(lengths)} episodes done, mean length {np.mean(lengths):.1f}, "
            f"{self.core.total_steps} steps in {self.t_end - (self.t_start or self.t_end):.2f} s")

    def _on_action(self, data: bytes) -> None:
        t_recv = time.perf_counter()
        self.received.add(TOPIC_ACTION, wire_size(data))
        why = self.auth.check(Kind.ACTION, data)
        if why is not None:
            self.reject(TOPIC_ACTION, *why, what="Action")
            return
        try:
            msg = deserialize_message(data, Action)
        except Exception as e:  # noqa: BLE001 - any undecodable CDR is a rejected message
            self.reject(TOPIC_ACTION, "undecodable", f"{type(e).__name__}: {e}", what="Action")
            return
        stamp_ns = msg.header.stamp.sec * 1_000_000_000 + msg.header.stamp.nanosec
        self.core.action(int(msg.episode), int(msg.step), int(msg.action), t_recv, stamp_ns, int(msg.codebook_bits))

    # -- the node contract (runtime.run_node_main) ----------------------------------------
    def finished(self) -> bool:
        return self.core.done

    def finalize(self) -> bool | None:
        """Wait until the last messages reached every subscriber (see ``ack_timeout_s``)."""
        return wait_acked(self.state_pub, self.ack_timeout_s)

    def stats(self) -> dict[str, Any]:
        end = self.t_end or time.perf_counter()
        wall = end - self.t_start if self.t_start is not None else 0.0
        steps = self.core.total_steps
        return {
            **super().stats(),
            "seed": self.seed,
            **self.core.stats(),
            **self.rejection_stats(),
            "wall_s": wall,
            "episodes_unix_s": [self.unix_start, self.unix_end],  # first state .. last episode done
            "steps_per_second": steps / wall if wall > 0 else 0.0,
            "completed": self.core.done,
            "sent": self.traffic.as_dict(),
            "received": self.received.as_dict(),
        }


def main(argv: Sequence[str] | None = None) -> int:
    """Console script ``dfc-sim``."""
    return run_node_main(SimNode, argv)


if __name__ == "__main__":
    raise SystemExit(main())
