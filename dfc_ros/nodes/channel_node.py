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

Authentication (``key_file``, see ``nodes/auth.py``): the relay holds the run key because a
lockstep erasure is a new message (bits 0, no payload) that must carry the run's tag. It
checks each message's tag first; only a message of this run can be erased (and only those
take an erasure draw, so a spoofer on the input topic changes nothing of the erasure
pattern); one without a valid tag is forwarded unchanged and untouched (counted in
``unauthenticated``), for the robot to reject: the relay never tags what it did not check.

Messages that do not deserialize are forwarded unchanged (the robot rejects and counts them:
the relay is the network, not a filter). Jitter can reorder messages in real time; the
robot rejects the stale ones. Start-up gate as every dfc node: the input subscription is
created once the nodes named in ``output_subscribers`` have matched the output topic.
"""

from __future__ import annotations

# Network safety first: sets ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST before rclpy loads.
from dfc_ros.nodes.common import ShutdownRequest  # isort: skip

import heapq
import time
from collections import Counter
from collections.abc import Sequence
from typing import Any

from dfc_msgs.msg import Features
from rclpy.serialization import deserialize_message, serialize_message
from rclpy.subscription import Subscription
from rclpy.timer import Timer

from dfc_ros.bag.traffic import TrafficCounter
from dfc_ros.nodes.auth import Kind
from dfc_ros.nodes.cores import ChannelCore
from dfc_ros.nodes.process import SampleWindow, percentiles
from dfc_ros.nodes.qos import TOPIC_FEATURES, TOPIC_FEATURES_RX, qos_profile
from dfc_ros.nodes.runtime import (
    CHANNEL,
    LINK_PARAMETERS,
    RECORDER,
    ROBOT,
    DfcNode,
    PeerNeed,
    peer_names,
    run_node_main,
    wait_acked,
)


class ChannelNode(DfcNode):
    """Thin ROS shell over :class:`ChannelCore` (see the module doc)."""

    NAME = CHANNEL
    PROG = "dfc-channel"
    SUMMARY = ("dfc channel relay: /dfc/features -> erasures, delay and jitter -> /dfc/features_rx\n"
               "(what the robot receives).")
    PARAMETERS = {
        "mode": ("lockstep", "lockstep | realtime (what an erasure becomes: a bits-0 message | silence)"),
        "loss": (0.0, "probability that a message with a payload is erased"),
        "delay_ms": (0.0, "fixed one-way delay added to every message"),
        "jitter_ms": (0.0, "extra delay drawn uniformly from [0, jitter_ms] per message"),
        "seed": (0, "seed of the erasure and jitter draws"),
        "input_topic": (TOPIC_FEATURES, "Features topic the observer publishes"),
        "output_topic": (TOPIC_FEATURES_RX, "Features topic the robot subscribes"),
        "output_subscribers": (f"{ROBOT},{RECORDER}", "node names whose output-topic subscriptions to wait for"),
        **LINK_PARAMETERS,
    }

    def __init__(self, parameter_overrides: list[Any] | None = None, stop: ShutdownRequest | None = None) -> None:
        super().__init__(parameter_overrides, stop)
        p = self.params
        self.core = ChannelCore(float(p["loss"]), float(p["delay_ms"]), float(p["jitter_ms"]),
                                int(p["seed"]), lockstep=self.mode == "lockstep")
        self.settings = {k: p[k] for k in ("loss", "delay_ms", "jitter_ms", "seed")}
        self.input_topic, self.output_topic = str(p["input_topic"]), str(p["output_topic"])
        self.received = TrafficCounter(feature_topics=(self.input_topic,))
        self.sent = TrafficCounter(feature_topics=(self.output_topic,))
        self.unparsed = 0
        self.unauthenticated: Counter[str] = Counter()  # forwarded unchanged, by reason
        self.held_s = SampleWindow()  # receipt -> republish, measured
        self._queue: list[tuple[float, int, bytes, float]] = []  # (due, seq, cdr, received_at)
        self._seq = 0
        self._qos = qos_profile()
        self.pub = self.create_publisher(Features, self.output_topic, self._qos)
        self.sub: Subscription | None = None
        self._release_timer: Timer | None = None
        peers = peer_names(p["output_subscribers"])
        self.get_logger().info(
            f"{self.mode} mode, loss {self.core.loss:g}, delay {p['delay_ms']:g} ms + U(0, {p['jitter_ms']:g}) ms; "
            f"waiting for {', '.join(peers)} on {self.output_topic}")
        self.wait_for_peers([PeerNeed(self.pub, peers)], f"{self.output_topic} subscribers", self._listen)

    def _listen(self) -> None:
        if self.core.delay_s > 0 or self.core.jitter_s > 0:
            self._release_timer = self.create_timer(0.0005, self._release)
        self.sub = self.create_subscription(Features, self.input_topic, self._on_features, self._qos, raw=True)
        self.get_logger().info(f"relaying {self.input_topic} -> {self.output_topic}")

    def _on_features(self, data: bytes) -> None:
        now = time.monotonic()
        self.received.add_cdr(self.input_topic, data)
        why = self.auth.check(Kind.FEATURES, data)
        msg = None
        if why is not None:
            self.unauthenticated[why[0]] += 1  # not ours to erase or tag: forwarded as it is
        else:
            try:
                msg = deserialize_message(data, Features)
            except Exception:  # noqa: BLE001 - malformed CDR: the network delivers it anyway
                self.unparsed += 1
        if msg is not None and self.core.erase(int(msg.episode), int(msg.step), int(msg.codebook_bits)):
            if not self.core.lockstep:
                return  # silence
            msg.codebook_bits = 0
            msg.payload = []
            data = self.auth.sign(Kind.FEATURES, serialize_message(msg))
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

    def finalize(self) -> bool | None:
        """Wait until the last messages reached every subscriber (see ``ack_timeout_s``)."""
        return wait_acked(self.pub, self.ack_timeout_s)

    def stats(self) -> dict[str, Any]:
        return {
            **super().stats(),
            "channel": self.settings,
            "erased": self.core.erased,
            "passed": self.core.passed,
            "unparsed": self.unparsed,
            "auth": self.rejection_stats()["auth"],
            "unauthenticated": dict(self.unauthenticated),
            "still_queued": len(self._queue),
            "held_ms": percentiles(1e3 * self.held_s.values()),
            "sent": self.sent.as_dict(),
            "received": self.received.as_dict(),
        }


def main(argv: Sequence[str] | None = None) -> int:
    """Console script ``dfc-channel``."""
    return run_node_main(ChannelNode, argv)


if __name__ == "__main__":
    raise SystemExit(main())
