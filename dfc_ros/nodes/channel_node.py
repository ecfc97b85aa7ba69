"""dfc channel node: a lossy, late link between the observer and the robot.

Subscribes ``/dfc/features`` (what the observer sent, raw CDR) and republishes each message on
``/dfc/features_rx`` (what the robot receives) after a delay of ``delay_ms`` plus a uniform
jitter in ``[0, jitter_ms]``, or erases it with probability ``loss``. Only messages that carry
a payload (``codebook_bits > 0``) can be erased; the lockstep "nothing sent" markers are
passed on (they carry no data; they are the lockstep clock).

What an erasure looks like to the robot:
- ``realtime``: silence. The robot's silence timer acts for the step with "no transmission";
  a message delayed past the robot's deadline is dropped there and counted as late.
- ``lockstep``: the sim waits for an action every step, so the robot must learn that the
  step passed: the relay forwards a ``codebook_bits = 0`` message for the same episode/step
  (as a link layer that detects a corrupted frame would). The robot then acts exactly as on a
  skipped step.

Messages that do not deserialize are forwarded unchanged (the robot rejects and counts them:
the relay is the network, not a filter). Jitter can reorder messages in real time; the
robot rejects the stale ones. Start-up gate as every dfc node: the input subscription is
created once ``output_subscribers`` readers of the output topic have matched.
"""

from __future__ import annotations

# Network safety first: sets ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST before rclpy loads.
from dfc_ros.nodes.common import ShutdownRequest  # isort: skip

import heapq
import time
from collections.abc import Sequence
from typing import Any

import numpy as np

from dfc_ros.nodes.launch import (
    ACK_TIMEOUT_PARAMETER,
    SampleWindow,
    declare_node_parameters,
    drain,
    percentiles,
    run_node_main,
    wire_size,
)
from dfc_ros.nodes.qos import TOPIC_FEATURES, TOPIC_FEATURES_RX, qos_profile

NODE_NAME = "dfc_channel"

PARAMETERS: dict[str, tuple[Any, str]] = {
    "mode": ("lockstep", "lockstep | realtime (what an erasure becomes: a bits-0 message | silence)"),
    "loss": (0.0, "probability that a message with a payload is erased"),
    "delay_ms": (0.0, "fixed one-way delay added to every message"),
    "jitter_ms": (0.0, "extra delay drawn uniformly from [0, jitter_ms] per message"),
    "seed": (0, "seed of the erasure and jitter draws"),
    "input_topic": (TOPIC_FEATURES, "Features topic the observer publishes"),
    "output_topic": (TOPIC_FEATURES_RX, "Features topic the robot subscribes"),
    "output_subscribers": (1, "wait for this many output subscribers (robot, + recorder)"),
    "match_timeout_s": (60.0, "give up (exit 3) if the subscribers have not matched by then"),
    "ack_timeout_s": ACK_TIMEOUT_PARAMETER,
    "stats_json": ("", "write statistics as JSON here on exit"),
}


def check_channel(loss: float, delay_ms: float, jitter_ms: float) -> None:
    """Raise ``ValueError`` with a one-line reason for impossible channel settings."""
    if not 0.0 <= loss <= 1.0:
        raise ValueError(f"channel loss must be in [0, 1], got {loss:g}")
    if delay_ms < 0 or jitter_ms < 0:
        raise ValueError(f"channel delay and jitter must be >= 0 ms, got {delay_ms:g} / {jitter_ms:g}")


class ChannelCore:
    """The relay's decisions, without ROS: erase or not, and when to deliver."""

    def __init__(self, loss: float, delay_ms: float, jitter_ms: float, seed: int, lockstep: bool):
        check_channel(loss, delay_ms, jitter_ms)
        self.loss, self.delay_s, self.jitter_s = loss, delay_ms / 1e3, jitter_ms / 1e3
        self.lockstep = lockstep
        self.rng = np.random.default_rng(seed)
        self.erased = 0
        self.passed = 0

    def erase(self, codebook_bits: int) -> bool:
        if codebook_bits > 0 and self.loss > 0 and self.rng.random() < self.loss:
            self.erased += 1
            return True
        self.passed += 1
        return False

    def delay(self) -> float:
        return self.delay_s + (self.rng.uniform(0.0, self.jitter_s) if self.jitter_s > 0 else 0.0)


def _make_node_class() -> type:
    from rclpy.node import Node
    from rclpy.serialization import deserialize_message, serialize_message

    from dfc_msgs.msg import Features
    from dfc_ros.bag.traffic import TrafficCounter

    class ChannelNode(Node):
        """Thin ROS shell over :class:`ChannelCore` (see the module doc)."""

        def __init__(self, parameter_overrides: list[Any] | None = None,
                     stop: ShutdownRequest | None = None) -> None:
            super().__init__(NODE_NAME, parameter_overrides=parameter_overrides or [],
                             start_parameter_services=False)
            p = declare_node_parameters(self, PARAMETERS)
            self.stop = stop or ShutdownRequest()
            self.exit_code = 0
            self.exit_reason: str | None = None
            self.core = ChannelCore(float(p["loss"]), float(p["delay_ms"]), float(p["jitter_ms"]),
                                    int(p["seed"]), lockstep=self.mode == "lockstep")
            self.settings = {k: p[k] for k in ("loss", "delay_ms", "jitter_ms", "seed")}
            self.input_topic, self.output_topic = str(p["input_topic"]), str(p["output_topic"])
            self.want_subs = int(p["output_subscribers"])
            self.match_timeout_s = float(p["match_timeout_s"])
            self.received = TrafficCounter(feature_topics=(self.input_topic,))
            self.sent = TrafficCounter(feature_topics=(self.output_topic,))
            self.unparsed = 0
            self.held_s = SampleWindow()  # receipt -> republish, measured
            self._queue: list[tuple[float, int, bytes, float]] = []  # (due, seq, cdr, received_at)
            self._seq = 0
            self._qos = qos_profile()
            self.pub = self.create_publisher(Features, self.output_topic, self._qos)
            self.sub = None
            self._release_timer = None
            self._created = time.monotonic()
            self.matched_after_s: float | None = None
            self._match_timer = self.create_timer(0.01, self._check_matched)
            self.get_logger().info(
                f"{self.mode} mode, loss {self.core.loss:g}, delay {p['delay_ms']:g} ms + U(0, {p['jitter_ms']:g}) ms; "
                f"waiting for {self.want_subs} {self.output_topic} subscribers")

        def _check_matched(self) -> None:
            subs = self.pub.get_subscription_count()
            if subs >= self.want_subs:
                self._match_timer.cancel()
                self.destroy_timer(self._match_timer)
                self.matched_after_s = time.monotonic() - self._created
                if self.core.delay_s > 0 or self.core.jitter_s > 0:
                    self._release_timer = self.create_timer(0.0005, self._release)
                self.sub = self.create_subscription(Features, self.input_topic, self._on_features, self._qos, raw=True)
                self.get_logger().info(f"{subs} subscribers matched; relaying {self.input_topic} -> {self.output_topic}")
            elif time.monotonic() - self._created > self.match_timeout_s:
                self._match_timer.cancel()
                self.exit_code = 3
                self.exit_reason = (f"{self.output_topic} subscribers did not match within "
                                    f"{self.match_timeout_s:g} s ({subs}/{self.want_subs})")
                self.get_logger().error(self.exit_reason)
                self.stop.set()

        def _on_features(self, data: bytes) -> None:
            now = time.monotonic()
            self.received.add_cdr(self.input_topic, data)
            try:
                msg = deserialize_message(data, Features)
            except Exception:  # noqa: BLE001 - malformed CDR: the network delivers it anyway
                self.unparsed += 1
                msg = None
            if msg is not None and self.core.erase(int(msg.codebook_bits)):
                if not self.core.lockstep:
                    return  # silence
                msg.codebook_bits = 0
                msg.payload = []
                data = serialize_message(msg)
            hold = self.core.delay()
            if hold <= 0:
                self._send(data, now)
            else:
                heapq.heappush(self._queue, (now + hold, self._seq, data, now))
                self._seq += 1

        def _release(self) -> None:
            now = time.monotonic()
            while self._queue and self._queue[0][0] <= now:
                _, _, data, received_at = heapq.heappop(self._queue)
                self._send(data, received_at)

        def _send(self, data: bytes, received_at: float) -> None:
            self.pub.publish(data)
            self.held_s.append(time.monotonic() - received_at)
            self.sent.add_cdr(self.output_topic, data)

        # -- process contract (launch.run_node_main) ------------------------------------
        def finished(self) -> bool:
            return False

        def finalize(self) -> bool | None:
            """Wait until the last messages reached every subscriber (see ``ack_timeout_s``)."""
            return drain(self.pub, self.ack_timeout_s)

        def stats(self) -> dict[str, Any]:
            return {
                "node": NODE_NAME,
                "mode": self.mode,
                "channel": self.settings,
                "erased": self.core.erased,
                "passed": self.core.passed,
                "unparsed": self.unparsed,
                "still_queued": len(self._queue),
                "held_ms": percentiles(1e3 * self.held_s.values()),
                "matched_after_s": self.matched_after_s,
                "exit_reason": self.exit_reason,
                "sent": self.sent.as_dict(),
                "received": self.received.as_dict(),
            }

    return ChannelNode


def main(argv: Sequence[str] | None = None) -> int:
    """Console script ``dfc-channel``."""
    return run_node_main("dfc-channel", __doc__, PARAMETERS, argv, lambda o, s: _make_node_class()(o, s))


if __name__ == "__main__":
    raise SystemExit(main())
