"""dfc robot node: features in, actions out. It never sees the true state.

Subscribes ONLY ``/dfc/features`` (raw: the received CDR bytes are counted); publishes
``/dfc/action``. The per-step logic is ``cores.RobotCore``, a plain class (no ROS) that the
offline ``dfc replay-robot`` uses too, so a greedy robot replayed on a bag reproduces the
recorded actions exactly.

Each Features message is validated before it touches the robot's memory:
``codebook_bits`` in 0..6, ``len(payload) == codebook_bits`` (8 indices x v bits = v bytes),
the episode not older than the current one, and within an episode the step strictly after
the last one handled (duplicates and out-of-order steps are rejected) and below the 500-step
cap. A rejected message is counted per reason, logged (rate-limited to one line per second)
and dropped; the node keeps running. A valid message is unpacked (``codec.wire``), looked up
in the codebook of its bit width, and fed to the recurrent actor-critic
(``RobotRuntime.act``); the Action carries (episode, step, action, P(right), value, bits).
A new episode id resets the robot's memory. A gap in the steps (a message for step t when
the last one was t-k-1) is bridged with k "no transmission" steps first, so the memory ticks
once per env step, as in training.

Authentication (``key_file``, see ``nodes/auth.py``): before any of the checks above, the
raw bytes must carry this run's tag (reasons ``undecodable``, ``no_tag``, ``bad_tag``), so a
message from anyone without the run key never reaches the decoder or the robot's memory; a
replay of this run's own messages fails the episode/step order. With a key, a step 0 is taken
as a restarted sim only when its (tagged) stamp is later than the last accepted message's,
never after a silent gap alone (that would let a replayed step 0 reset the memory). Actions
are tagged, and stamped in strictly increasing order (the sim keeps the latest revision).

Modes:
- ``lockstep``: the observer sends a message for every step (``codebook_bits = 0`` on
  skipped ones); the robot acts once per message, immediately.
- ``realtime``: a skip is silence. The robot acts immediately on each message it receives;
  it also keeps the sim's 50 Hz clock, phase-locked to the stamps (= sim state stamps) of the
  messages it received: if no message for step t has arrived ``silence_grace`` x tau after
  the expected state time of step t, it acts for step t with "no transmission" (bits 0) so
  that the sim still gets an action before its deadline. Such an action is provisional: the
  sim applies the last action for step t it has at its tick, and a message for step t (or
  an earlier step acted on that way) that arrives later is not dropped: the robot takes its
  memory back to the last message it had, acts on the new one at its step, replays the
  silent steps after it, and publishes the revised action (counted in ``revised_steps``).
  So the robot's memory is a function of the messages it received, whatever their timing,
  as in lockstep and as the observer's robot replica assumes; timing only decides which of
  the actions for a step the sim applied. Silence acting stops at the 500-step cap; a new
  episode is recognised from its first message (the observer always sends step 0).

Episodes in flight (``parallel_episodes`` K > 1, lockstep; see ``sim_node``): one
``RobotCore`` (memory and checks) per lane; a message of episode e goes to lane ``e % K``,
where episodes arrive in order as above.

Start-up gate (no fixed sleeps): the features subscription is only created once the action
publisher has matched the nodes named in ``action_subscribers`` (sim, recorder, and in real
time the observer, which reads its feedback there: ``runtime.action_readers``; a bystander does
not count: ``runtime.PeerNeed``). The observer waits for the
robot's features subscription before it subscribes to sim states, and the sim waits for that;
so when the first state is published every link downstream of it is matched.
"""

from __future__ import annotations

# Network safety first: sets ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST before rclpy loads.
from dfc_ros.nodes.common import ShutdownRequest  # isort: skip

import time
from collections.abc import Sequence
from typing import Any

import torch
from dfc_msgs.msg import Action, Features
from rclpy.serialization import deserialize_message, serialize_message
from rclpy.subscription import Subscription
from rclpy.timer import Timer

from dfc_ros.bag.traffic import TrafficCounter
from dfc_ros.codec.vqvae import MAX_BITS
from dfc_ros.nodes.auth import Kind
from dfc_ros.nodes.cores import RobotCore, RobotStep, features_cdr_problem, load_robot_models
from dfc_ros.nodes.process import SampleWindow, percentiles, wire_size
from dfc_ros.nodes.qos import TOPIC_ACTION, TOPIC_FEATURES, qos_profile
from dfc_ros.nodes.runtime import (
    LINK_PARAMETERS,
    PARALLEL_EPISODES_PARAMETER,
    RECORDER,
    ROBOT,
    DfcNode,
    PeerNeed,
    action_readers,
    peer_names,
    run_node_main,
    wait_acked,
)
from dfc_ros.sim.cartpole import TAU


class RobotNode(DfcNode):
    """Thin ROS shell over :class:`RobotCore` (see the module doc)."""

    NAME = ROBOT
    PROG = "dfc-robot"
    SUMMARY = ("dfc robot: Features on /dfc/features (validated, unpacked, looked up in the codebook) ->\n"
               "recurrent actor-critic -> Action on /dfc/action. It never sees the true state.")
    PARAMETERS = {
        "mode": ("lockstep", "lockstep | realtime"),
        "robot": ("robust", "robot variant (picks the default model: models/robot_<variant>)"),
        "robot_path": ("", "robot checkpoint (default: the shipped one of the variant)"),
        "vqvae_path": ("", "VQ-VAE checkpoint for the codebooks (default: the shipped one)"),
        "greedy": (True, "act greedily (deterministic); false = sample with the seed"),
        "seed": (0, "sampling seed (only when not greedy)"),
        "features_topic": (TOPIC_FEATURES, "Features topic to act on (/dfc/features_rx behind a channel relay)"),
        "action_subscribers": ("auto", "node names whose /dfc/action subscriptions to wait for; auto: the sim and "
                                       "the recorder, and in realtime mode the observer (its feedback)"),
        "rate_hz": (1.0 / TAU, "realtime mode: the sim's step rate"),
        "silence_grace": (0.6, "realtime mode: act on silence this fraction of a step after the expected state time"),
        "parallel_episodes": PARALLEL_EPISODES_PARAMETER,
        **LINK_PARAMETERS,
    }

    def __init__(self, parameter_overrides: list[Any] | None = None, stop: ShutdownRequest | None = None) -> None:
        super().__init__(parameter_overrides, stop)
        p = self.params
        torch.set_num_threads(1)
        vq, robot, self.model_paths = load_robot_models(p["vqvae_path"], p["robot_path"], str(p["robot"]))
        # With a key, only a later (tagged) stamp marks a restarted sim: see the module doc.
        gap = None if self.auth.enabled else 2.0
        self.cores = [RobotCore(vq, robot, greedy=bool(p["greedy"]), seed=int(p["seed"]) + j, restart_gap_s=gap)
                      for j in range(self.parallel_episodes)]
        for core in self.cores:
            core.warm_up()
        self.period_ns = int(1e9 / float(p["rate_hz"]))
        self.grace_ns = int(float(p["silence_grace"]) * self.period_ns)
        self.features_topic = str(p["features_topic"])
        self.traffic = TrafficCounter()
        self.received = TrafficCounter(feature_topics=())  # bytes only: payloads may be malformed
        self.silence_actions = 0
        self._last_stamp_ns = 0  # actions are stamped in strictly increasing order
        self.core_s = SampleWindow()  # unpack + lookup + act
        self.callback_s = SampleWindow()  # the whole callback (deserialize .. publish)
        self._msg = Action()
        self._qos = qos_profile()
        # Realtime phase reference: stamp (ns) and step of the last received message.
        self._ref: tuple[int, int, int] | None = None  # (episode, step, stamp_ns)
        self.action_pub = self.create_publisher(Action, TOPIC_ACTION, self._qos)
        self.features_sub: Subscription | None = None
        self._silence_timer: Timer | None = None
        names = str(p["action_subscribers"])
        peers = tuple(action_readers(self.mode, RECORDER)) if names == "auto" else peer_names(names)
        self.get_logger().info(f"{self.mode} mode, robot {self.model_paths['robot']}; waiting for "
                               f"{', '.join(peers)} on {TOPIC_ACTION}")
        self.wait_for_peers([PeerNeed(self.action_pub, peers)], "action subscribers", self._listen)

    def _listen(self) -> None:
        self.features_sub = self.create_subscription(
            Features, self.features_topic, self._on_features, self._qos, raw=True)
        if self.mode == "realtime":
            self._silence_timer = self.create_timer(self.period_ns / 8e9, self._check_silence)

    def _reject(self, kind: str, text: str) -> None:
        self.reject(self.features_topic, kind, text, what="Features message")

    def _publish(self, r: RobotStep) -> None:
        m = self._msg
        self._last_stamp_ns = max(time.time_ns(), self._last_stamp_ns + 1)
        m.header.stamp.sec, m.header.stamp.nanosec = divmod(self._last_stamp_ns, 1_000_000_000)
        m.episode, m.step, m.action = r.episode, r.step, r.action
        m.prob_right, m.value, m.codebook_bits = r.prob_right, r.value, r.codebook_bits
        data = self.auth.sign(Kind.ACTION, serialize_message(m))
        self.action_pub.publish(data)
        self.traffic.add(TOPIC_ACTION, wire_size(data))

    def _on_features(self, data: bytes) -> None:
        t0 = time.perf_counter()
        self.received.add(self.features_topic, wire_size(data))
        why = self.auth.check(Kind.FEATURES, data)
        if why is not None:
            self._reject(*why)
            return
        problem = features_cdr_problem(data)
        if problem is not None:
            self._reject("undecodable", problem)
            return
        try:
            msg = deserialize_message(data, Features)
        except Exception as e:  # noqa: BLE001 - any undecodable CDR is a rejected message
            self._reject("undecodable", f"{type(e).__name__}: {e}")
            return
        bits = int(msg.codebook_bits)
        episode, step = int(msg.episode), int(msg.step)
        payload = bytes(msg.payload)
        core = self.cores[episode % self.parallel_episodes]
        now = time.monotonic()
        stamp_ns = msg.header.stamp.sec * 1_000_000_000 + msg.header.stamp.nanosec
        if 0 <= bits <= MAX_BITS and len(payload) == bits:
            core.check_restart(episode, step, stamp_ns, now)
        why = core.reason(episode, step, bits, len(payload))
        if why is not None:
            self._reject(*why)
            return
        core.last_valid_t = now
        core.last_valid_stamp_ns = stamp_ns
        acted_until = core.last_step if core.episode == episode else -1
        t1 = time.perf_counter()
        r = core.receive(episode, step, bits, payload)
        later = core.catch_up(acted_until)  # a revision (real time): the steps after it again
        self.core_s.append(time.perf_counter() - t1)
        self._publish(r)
        if later is not None:
            self._publish(later)
        if self.mode == "realtime":
            self._ref = (episode, step, stamp_ns)
        self.callback_s.append(time.perf_counter() - t0)

    def _check_silence(self) -> None:
        if self._ref is None:
            return
        episode, ref_step, ref_stamp = self._ref
        core = self.cores[0]  # real time runs one episode at a time
        if core.episode != episode:
            return
        nxt = core.last_step + 1
        if nxt >= core.max_steps:
            return
        due = ref_stamp + (nxt - ref_step) * self.period_ns + self.grace_ns
        if time.time_ns() >= due:
            r = core.silence(episode, nxt)
            self.silence_actions += 1
            self._publish(r)

    def finalize(self) -> bool | None:
        """Wait until the last messages reached every subscriber (see ``ack_timeout_s``)."""
        return wait_acked(self.action_pub, self.ack_timeout_s)

    def stats(self) -> dict[str, Any]:
        return {
            **super().stats(),
            "models": self.model_paths,
            "parallel_episodes": self.parallel_episodes,
            "episodes_seen": sum(c.episodes_seen for c in self.cores),
            "actions": self.traffic.get(TOPIC_ACTION).messages,
            **self.rejection_stats(),
            "revised_steps": sum(c.revised_steps for c in self.cores),
            "silence_actions": self.silence_actions,
            "bridged_steps": sum(c.bridged_steps for c in self.cores),
            "sim_restarts": max(c.restarts for c in self.cores),  # every lane sees each restart
            "compute_ms": percentiles(1e3 * self.core_s.values()),
            "callback_ms": percentiles(1e3 * self.callback_s.values()),
            "sent": self.traffic.as_dict(),
            "received": self.received.as_dict(),
        }


def main(argv: Sequence[str] | None = None) -> int:
    """Console script ``dfc-robot``."""
    return run_node_main(RobotNode, argv)


if __name__ == "__main__":
    raise SystemExit(main())
