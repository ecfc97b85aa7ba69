"""dfc robot node: features in, actions out. It never sees the true state.

Subscribes ONLY ``/dfc/features`` (raw: the received CDR bytes are counted); publishes
``/dfc/action``. The per-step logic is :class:`RobotCore`, a plain class (no ROS) that the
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
publisher has ``action_subscribers`` matched subscriptions (3: sim, observer feedback,
recorder). The observer waits for the robot's features subscription before it subscribes to
sim states, and the sim waits for that; so when the first state is published every link
downstream of it is matched.
"""

from __future__ import annotations

# Network safety first: sets ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST before rclpy loads.
from dfc_ros.nodes.common import ShutdownRequest  # isort: skip

import struct
import time
from collections import Counter
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch

from dfc_ros.agents.robot import FEATURE_DIM, Robot, RobotRuntime
from dfc_ros.codec import wire
from dfc_ros.codec.vqvae import MAX_BITS, VQVAE
from dfc_ros.nodes.launch import (
    ACK_TIMEOUT_PARAMETER,
    PARALLEL_EPISODES_PARAMETER,
    SampleWindow,
    declare_node_parameters,
    drain,
    percentiles,
    run_node_main,
    wire_size,
)
from dfc_ros.nodes.qos import TOPIC_ACTION, TOPIC_FEATURES, qos_profile
from dfc_ros.sim.cartpole import MAX_STEPS, TAU

NODE_NAME = "dfc_robot"

PARAMETERS: dict[str, tuple[Any, str]] = {
    "mode": ("lockstep", "lockstep | realtime"),
    "robot": ("robust", "robot variant (picks the default model: models/robot_<variant>)"),
    "robot_path": ("", "robot checkpoint (default: the shipped one of the variant)"),
    "vqvae_path": ("", "VQ-VAE checkpoint for the codebooks (default: the shipped one)"),
    "greedy": (True, "act greedily (deterministic); false = sample with the seed"),
    "seed": (0, "sampling seed (only when not greedy)"),
    "features_topic": (TOPIC_FEATURES, "Features topic to act on (/dfc/features_rx behind a channel relay)"),
    "action_subscribers": (3, "wait for this many /dfc/action subscribers (sim, observer, recorder)"),
    "match_timeout_s": (60.0, "give up (exit 3) if the subscribers have not matched by then"),
    "rate_hz": (1.0 / TAU, "realtime mode: the sim's step rate"),
    "silence_grace": (0.6, "realtime mode: act on silence this fraction of a step after the expected state time"),
    "parallel_episodes": PARALLEL_EPISODES_PARAMETER,
    "ack_timeout_s": ACK_TIMEOUT_PARAMETER,
    "stats_json": ("", "write statistics as JSON here on exit"),
}


def features_cdr_problem(data: bytes) -> str | None:
    """Why serialized Features bytes cannot be a Features message, or None (not a full
    check: the deserializer still decides). Catches a message too short for its header, or a
    frame_id / payload length pointing past its end, before the C deserializer sees it:
    that one prints an unthrottled line to stderr per such message, bypassing the logger.

    Layout (plain CDR, 4-byte encapsulation header, alignment from after it): stamp (8),
    frame_id (uint32 length L + L bytes), pad to 4, episode, step (uint32), codebook_bits
    (uint8), pad to 4, payload (uint32 length N + N bytes).
    """
    n = len(data)
    if n < 16:
        return f"{n} bytes: shorter than a Features header"
    if data[1] not in (0, 1):  # not plain CDR big/little endian: the deserializer decides
        return None
    order = "<" if data[1] == 1 else ">"
    body = n - 4
    (strlen,) = struct.unpack_from(order + "I", data, 12)
    pos = 12 + strlen
    if pos > body:
        return f"frame_id length {strlen} exceeds the {n}-byte message"
    pos += -pos % 4
    q = pos + 9
    q += -q % 4
    if q + 4 > body:
        return f"{n} bytes: too short for episode, step, bits and payload length"
    (plen,) = struct.unpack_from(order + "I", data, 4 + q)
    if q + 4 + plen > body:
        return f"payload length {plen} exceeds the {n}-byte message"
    return None


@dataclass(frozen=True)
class RobotStep:
    """One action of the robot."""

    episode: int
    step: int
    action: int
    prob_right: float
    value: float
    codebook_bits: int


class RobotCore:
    """Robot-side per-step logic: validate, unpack, look up, act. No ROS, no allocation-heavy
    work per step (codebooks are copied once; bit widths are preallocated tensors)."""

    def __init__(self, vqvae: VQVAE, robot: Robot, greedy: bool = True, seed: int = 0,
                 max_steps: int = MAX_STEPS, restart_gap_s: float = 2.0):
        self.restart_gap_s = restart_gap_s
        self.last_valid_t: float | None = None  # time.monotonic() of the last accepted message
        self.last_valid_stamp_ns = 0  # header stamp of the last accepted message
        self.restarts = 0  # sim restarts recognised (see reason())
        self.runtime = RobotRuntime(robot.eval(), 1, greedy=greedy, seed=seed, fused=True)
        # (2**v, D) codeword tables, index 0 unused (no transmission).
        self.tables: list[torch.Tensor | None] = [None] + [
            vqvae.codebook(v).embedding.detach().clone() for v in range(1, MAX_BITS + 1)
        ]
        self.bits_t = [torch.tensor([v], dtype=torch.long) for v in range(MAX_BITS + 1)]
        self.zero = torch.zeros(1, FEATURE_DIM)
        self.max_steps = max_steps
        self.episode: int | None = None
        self.last_step = -1  # the last step acted for (on a message or on silence)
        self.last_message_step = -1  # the last step acted for on a message
        # Memory after the last message (LSTM state, held features, bits, AoI): where a
        # message for a step already acted on in silence takes the robot back to.
        self._after_message: tuple[Any, ...] | None = None
        self.bridged_steps = 0  # "no transmission" steps inserted for gaps
        self.revised_steps = 0  # messages for steps already acted on in silence (real time)
        self.episodes_seen = 0

    def check_restart(self, episode: int, step: int, stamp_ns: int, now: float) -> bool:
        """A restarted sim numbers its episodes from 0 again. A message that would be stale or
        out of order is taken as the start of a new run (memory reset, counted in
        ``restarts``) when it is step 0 and either its stamp (the sim's wall clock) is later
        than that of the last accepted message -- a delayed or duplicated old message carries
        an older stamp -- or nothing was accepted for ``restart_gap_s`` (a sim whose clock is
        behind, e.g. a replayed bag)."""
        if (self.episode is None or step != 0 or self.last_valid_t is None
                or (episode, step) > (self.episode, self.last_message_step)):
            return False
        if stamp_ns <= self.last_valid_stamp_ns and now - self.last_valid_t < self.restart_gap_s:
            return False
        self.restarts += 1
        self.episode = None  # the next receive() begins the new run's episode
        self.last_step = self.last_message_step = -1
        return True

    def reason(self, episode: int, step: int, bits: int, payload_len: int) -> tuple[str, str] | None:
        """``(kind, message)`` if the message must be rejected, else None."""
        if not 0 <= bits <= MAX_BITS:
            return "bits_out_of_range", f"codebook_bits {bits} outside 0..{MAX_BITS}"
        if payload_len != bits:
            return "payload_length", f"payload has {payload_len} bytes, a {bits}-bit codebook needs {bits}"
        if step >= self.max_steps:
            return "step_out_of_range", f"step {step} beyond the {self.max_steps}-step cap"
        if self.episode is not None:
            if episode < self.episode:
                return "stale_episode", f"episode {episode} older than the current episode {self.episode}"
            if episode == self.episode and step <= self.last_message_step:
                return "out_of_order", (
                    f"step {step} of episode {episode} not after the last handled step {self.last_message_step}"
                )
        return None

    def _begin(self, episode: int, step: int, revising: bool = False) -> None:
        """New episode (reset memory) and/or bridge a step gap with no-transmission steps
        (``revising``: steps it had acted on in silence, not counted as bridged)."""
        if episode != self.episode:
            self.runtime.reset()
            self.episode = episode
            self.last_step = self.last_message_step = -1
            self._after_message = None
            self.episodes_seen += 1
        while self.last_step + 1 < step:
            self._act(self.zero, 0)
            self.last_step += 1
            self.bridged_steps += not revising

    def _save(self) -> None:
        rt = self.runtime
        self._after_message = (rt.state, rt.receiver.held, rt.receiver.bits, rt.receiver.aoi)

    def _restore(self) -> None:
        """Back to the memory after the last message (or the episode's start)."""
        rt = self.runtime
        if self._after_message is None:
            rt.reset()
        else:  # the tensors are never modified in place, so the saved ones are as they were
            rt.state, rt.receiver.held, rt.receiver.bits, rt.receiver.aoi = self._after_message
        self.last_step = self.last_message_step

    def _act(self, zq: torch.Tensor, bits: int) -> tuple[int, float, float]:
        action, prob, value = self.runtime.act(zq, self.bits_t[bits])
        return int(action[0]), float(prob[0]), float(value[0])

    @torch.inference_mode()
    def receive(self, episode: int, step: int, bits: int, payload: bytes) -> RobotStep:
        """Act on one validated message (call :meth:`reason` first). A message for a step
        the robot already acted on in silence (real time) revises it: see :meth:`catch_up`."""
        if bits:
            idx = torch.from_numpy(wire.unpack(payload, bits))
            zq = self.tables[bits][idx].reshape(1, FEATURE_DIM)
        else:
            zq = self.zero
        revising = episode == self.episode and step <= self.last_step
        if revising:
            self._restore()
            self.revised_steps += 1
        self._begin(episode, step, revising)
        a, p, v = self._act(zq, bits)
        self.last_step = self.last_message_step = step
        self._save()
        return RobotStep(episode, step, a, p, v, bits)

    @torch.inference_mode()
    def catch_up(self, step: int) -> RobotStep | None:
        """After a revising :meth:`receive`, act in silence again up to ``step`` (the last
        step acted for before it); the action for ``step``, or None if nothing was replayed."""
        if self.episode is None or step <= self.last_step:
            return None
        r = None
        while self.last_step < step:
            r = self.silence(self.episode, self.last_step + 1)
        return r

    @torch.inference_mode()
    def silence(self, episode: int, step: int) -> RobotStep:
        """Act for ``(episode, step)`` with no message ("no transmission")."""
        self._begin(episode, step)
        a, p, v = self._act(self.zero, 0)
        self.last_step = step
        return RobotStep(episode, step, a, p, v, 0)


def load_models(vqvae_path: str | Path | None, robot_path: str | Path | None,
                variant: str = "robust") -> tuple[VQVAE, Robot, dict[str, str]]:
    """Load the VQ-VAE (codebooks) and the robot; empty paths mean the shipped defaults."""
    from dfc_ros import checkpoint, models_registry

    vq_p = models_registry.require(vqvae_path or models_registry.vqvae_path(), "VQ-VAE")
    rb_p = models_registry.require(robot_path or models_registry.robot_path(variant), f"robot ({variant})")
    vq = VQVAE()
    checkpoint.load(vq, vq_p)
    robot = Robot.load(rb_p)
    if robot.spec.variant not in models_registry.ROBOT_VARIANTS:
        raise checkpoint.CheckpointError(f"{rb_p} is a {robot.spec.variant!r} robot (it acts on decoded images); "
                                         f"the robot node runs {' / '.join(models_registry.ROBOT_VARIANTS)} ones")
    return vq.eval(), robot, {"vqvae": str(vq_p), "robot": str(rb_p)}


def _make_node_class() -> type:
    from rclpy.node import Node
    from rclpy.serialization import deserialize_message, serialize_message

    from dfc_msgs.msg import Action, Features
    from dfc_ros.bag.traffic import TrafficCounter

    class RobotNode(Node):
        """Thin ROS shell over :class:`RobotCore` (see the module doc)."""

        def __init__(self, parameter_overrides: list[Any] | None = None,
                     stop: ShutdownRequest | None = None) -> None:
            super().__init__(NODE_NAME, parameter_overrides=parameter_overrides or [],
                             start_parameter_services=False)
            p = declare_node_parameters(self, PARAMETERS)
            self.stop = stop or ShutdownRequest()
            self.exit_code = 0
            self.exit_reason: str | None = None
            torch.set_num_threads(1)
            vq, robot, self.model_paths = load_models(p["vqvae_path"], p["robot_path"], str(p["robot"]))
            self.cores = [RobotCore(vq, robot, greedy=bool(p["greedy"]), seed=int(p["seed"]) + j)
                          for j in range(self.parallel_episodes)]
            self.period_ns = int(1e9 / float(p["rate_hz"]))
            self.grace_ns = int(float(p["silence_grace"]) * self.period_ns)
            self.want_subs = int(p["action_subscribers"])
            self.match_timeout_s = float(p["match_timeout_s"])
            self.features_topic = str(p["features_topic"])

            self.traffic = TrafficCounter()
            self.received = TrafficCounter(feature_topics=())  # bytes only: payloads may be malformed
            self.rejected: Counter[str] = Counter()
            self.silence_actions = 0
            self.core_s = SampleWindow()  # unpack + lookup + act
            self.callback_s = SampleWindow()  # the whole callback (deserialize .. publish)
            self._msg = Action()
            self._serialize = serialize_message
            self._deserialize = deserialize_message
            self._features_type = Features
            self._qos = qos_profile()
            # Realtime phase reference: stamp (ns) and step of the last received message.
            self._ref: tuple[int, int, int] | None = None  # (episode, step, stamp_ns)

            self.action_pub = self.create_publisher(Action, TOPIC_ACTION, self._qos)
            self.features_sub = None
            self._created = time.monotonic()
            self.matched_after_s: float | None = None
            self._match_timer = self.create_timer(0.01, self._check_matched)
            self._silence_timer = None
            self.get_logger().info(
                f"{self.mode} mode, robot {self.model_paths['robot']}; waiting for "
                f"{self.want_subs} action subscribers"
            )

        def _check_matched(self) -> None:
            subs = self.action_pub.get_subscription_count()
            if subs >= self.want_subs:
                self._match_timer.cancel()
                self.destroy_timer(self._match_timer)
                self.matched_after_s = time.monotonic() - self._created
                self.features_sub = self.create_subscription(
                    self._features_type, self.features_topic, self._on_features, self._qos, raw=True)
                if self.mode == "realtime":
                    self._silence_timer = self.create_timer(self.period_ns / 8e9, self._check_silence)
                self.get_logger().info(f"{subs} action subscribers matched; listening to {self.features_topic}")
            elif time.monotonic() - self._created > self.match_timeout_s:
                self._match_timer.cancel()
                self.exit_code = 3
                self.exit_reason = (f"/dfc/action subscribers did not match within "
                                    f"{self.match_timeout_s:g} s ({subs}/{self.want_subs})")
                self.get_logger().error(self.exit_reason)
                self.stop.set()

        def _reject(self, kind: str, text: str) -> None:
            self.rejected[kind] += 1
            self.get_logger().warning(
                f"rejected Features message ({kind}): {text} [{sum(self.rejected.values())} rejected so far]",
                throttle_duration_sec=1.0,
            )

        def _publish(self, r: RobotStep) -> None:
            m = self._msg
            now = time.time_ns()
            m.header.stamp.sec, m.header.stamp.nanosec = divmod(now, 1_000_000_000)
            m.episode, m.step, m.action = r.episode, r.step, r.action
            m.prob_right, m.value, m.codebook_bits = r.prob_right, r.value, r.codebook_bits
            data = self._serialize(m)
            self.action_pub.publish(data)
            self.traffic.add(TOPIC_ACTION, wire_size(data))

        def _on_features(self, data: bytes) -> None:
            t0 = time.perf_counter()
            self.received.add(self.features_topic, wire_size(data))
            problem = features_cdr_problem(data)
            if problem is not None:
                self._reject("undecodable", problem)
                return
            try:
                msg = self._deserialize(data, self._features_type)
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
                stamp = msg.header.stamp.sec * 1_000_000_000 + msg.header.stamp.nanosec
                self._ref = (episode, step, stamp)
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

        # -- process contract (launch.run_node_main) ------------------------------------
        def finished(self) -> bool:
            return False

        def finalize(self) -> bool | None:
            """Wait until the last messages reached every subscriber (see ``ack_timeout_s``)."""
            return drain(self.action_pub, self.ack_timeout_s)

        def stats(self) -> dict[str, Any]:
            return {
                "node": NODE_NAME,
                "mode": self.mode,
                "models": self.model_paths,
                "parallel_episodes": self.parallel_episodes,
                "episodes_seen": sum(c.episodes_seen for c in self.cores),
                "actions": self.traffic.get(TOPIC_ACTION).messages,
                "rejected_messages": sum(self.rejected.values()),
                "rejected_by_reason": dict(self.rejected),
                "revised_steps": sum(c.revised_steps for c in self.cores),
                "silence_actions": self.silence_actions,
                "bridged_steps": sum(c.bridged_steps for c in self.cores),
                "sim_restarts": max(c.restarts for c in self.cores),  # every lane sees each restart
                "compute_ms": percentiles(1e3 * self.core_s.values()),
                "callback_ms": percentiles(1e3 * self.callback_s.values()),
                "matched_after_s": self.matched_after_s,
                "exit_reason": self.exit_reason,
                "sent": self.traffic.as_dict(),
                "received": self.received.as_dict(),
            }

    return RobotNode


def main(argv: Sequence[str] | None = None) -> int:
    """Console script ``dfc-robot``."""
    return run_node_main("dfc-robot", __doc__, PARAMETERS, argv, lambda o, s: _make_node_class()(o, s))


if __name__ == "__main__":
    raise SystemExit(main())
