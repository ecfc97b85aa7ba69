"""dfc recorder: stores every message that crosses DDS on the dfc topics into an MCAP bag.

Raw subscriptions (``raw=True``) hand over the serialized CDR bytes exactly as DDS delivered
them, so the bag holds what went over the wire, not a re-serialization. Each message is
logged at receipt time (wall clock, ns) with the publisher's source timestamp as publish
time and its DDS publication sequence number as MCAP sequence (gaps reveal losses).
Subscriptions are reliable KEEP_ALL (see ``qos.recorder_qos_profile``): a keep_last reader
silently drops the oldest samples when a burst outruns the callback.

Run alone: ``dfc-recorder [--bag-path P] [--stats-json J] [--domain-id D]`` or with ROS
arguments (``--ros-args -p bag_path:=P``). SIGINT / SIGTERM: take what DDS already
delivered, close the bag (summary + index), write the stats JSON, exit 0.
"""

from __future__ import annotations

# Network safety first: sets ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST before rclpy loads.
from dfc_ros.nodes.common import ShutdownRequest, WithMessageInfo, spin_until_idle  # isort: skip

import os
import time
from collections.abc import Sequence
from functools import partial
from pathlib import Path
from typing import Any

from dfc_msgs.msg import Action, Features, SimState
from sensor_msgs.msg import Image

from dfc_ros.bag.traffic import TrafficCounter
from dfc_ros.bag.writer import BagWriter, default_bag_path
from dfc_ros.nodes.process import TEARDOWN_LIMIT_S
from dfc_ros.nodes.qos import (
    TOPIC_ACTION,
    TOPIC_FEATURES,
    TOPIC_SIM_STATE,
    TYPE_ACTION,
    TYPE_FEATURES,
    TYPE_IMAGE,
    TYPE_SIM_STATE,
    recorder_qos_profile,
)
from dfc_ros.nodes.runtime import RECORDER, DfcNode, run_node_main

MSG_CLASSES: dict[str, Any] = {TYPE_SIM_STATE: SimState, TYPE_FEATURES: Features, TYPE_ACTION: Action,
                               TYPE_IMAGE: Image}


class RecorderNode(DfcNode):
    """Raw subscriptions on the dfc topics, each message appended to a bag (see the module doc)."""

    NAME = RECORDER
    PROG = "dfc-recorder"
    SUMMARY = ("dfc recorder: every message on the dfc topics, as the CDR bytes DDS delivered, into an\n"
               "MCAP bag; SIGINT/SIGTERM close the bag (summary + index).")
    PARAMETERS = {
        "sim_state_topic": (TOPIC_SIM_STATE, "SimState topic to record"),
        "features_topic": (TOPIC_FEATURES, "Features topic to record"),
        "action_topic": (TOPIC_ACTION, "Action topic to record"),
        "received_features_topic": ("", "also record this Features topic (the robot side of a channel relay)"),
        "image_topics": ("", "also record these comma-separated sensor_msgs/Image topics (dfc run --images)"),
        "bag_path": ("", "output .mcap (default bags/run-<timestamp>.mcap)"),
        "stats_json": ("", "write per-topic counts as JSON here on exit"),
        "flush_interval_s": (1.0, "close the open chunk after this many seconds"),
        "chunk_size": (256 * 1024, "close the open chunk at this many bytes"),
        "compression": ("zstd", "chunk compression: zstd, lz4 or none"),
    }

    def __init__(self, parameter_overrides: list[Any] | None = None, stop: ShutdownRequest | None = None) -> None:
        super().__init__(parameter_overrides, stop)
        p = self.params
        self.bag_path: Path = Path(p["bag_path"]) if p["bag_path"] else default_bag_path()
        self.writer = BagWriter(
            self.bag_path,
            chunk_size=int(p["chunk_size"]),
            compression=str(p["compression"]),
            flush_interval_s=float(p["flush_interval_s"]),
            metadata={"dfc_recorder": {"node": self.NAME, "pid": str(os.getpid())}},
        )
        self.traffic: TrafficCounter = self.writer.traffic  # what the bag holds
        self.received: int = 0
        self.started_ns: int = time.time_ns()
        self.topics: dict[str, str] = {
            str(p["sim_state_topic"]): TYPE_SIM_STATE,
            str(p["features_topic"]): TYPE_FEATURES,
            str(p["action_topic"]): TYPE_ACTION,
        }
        if p["received_features_topic"]:
            self.topics[str(p["received_features_topic"])] = TYPE_FEATURES
        for topic in (t.strip() for t in str(p["image_topics"]).split(",")):
            if topic:
                self.topics[topic] = TYPE_IMAGE
        qos = recorder_qos_profile()
        for topic, msgtype in self.topics.items():
            self.writer.add_topic(topic, msgtype)
            # The callback takes the message info (source stamp, sequence number): WithMessageInfo
            # makes that work under the EventsExecutor too.
            self.create_subscription(MSG_CLASSES[msgtype], topic, WithMessageInfo(partial(self._on_message, topic)),
                                     qos, raw=True)
        # Idle periods must not keep received messages in an unflushed chunk.
        self.create_timer(max(0.1, float(p["flush_interval_s"]) / 2), self.writer.maybe_flush)
        self.get_logger().info(f"recording {sorted(self.topics)} to {self.bag_path}")

    def _on_message(self, topic: str, data: bytes, info: dict[str, Any]) -> None:
        # info: source_timestamp / received_timestamp (ns), publication_sequence_number.
        self.writer.write_raw(
            topic,
            data,
            log_time_ns=time.time_ns(),
            publish_time_ns=int(info.get("source_timestamp") or 0) or None,
            sequence=int(info.get("publication_sequence_number") or 0),
        )
        self.received += 1

    def finalize_limit_s(self) -> float:
        return 2.0 + TEARDOWN_LIMIT_S  # spin_until_idle takes at most 2 s; then the last chunk and the summary

    def finalize(self) -> bool | None:
        """Take what DDS already delivered (a SIGTERM can arrive while acknowledged samples
        still sit in the reader's queue), then close the bag."""
        spin_until_idle(self, lambda: self.received)
        self.close()
        for line in self.traffic.format_lines():
            self.get_logger().info(line)
        self.get_logger().info(f"bag closed: {self.bag_path} ({self.traffic.total_messages()} messages)")
        return None

    def close(self) -> None:
        """Close the bag (idempotent)."""
        if not self.writer.closed:
            self.writer.close()

    def destroy_node(self) -> None:
        self.close()  # whatever happened before: never leave a bag without its summary
        super().destroy_node()

    def stats(self) -> dict[str, Any]:
        """Counts for the stats JSON and the end-of-run summary."""
        return {
            **super().stats(),
            "bag": str(self.bag_path),
            "topics": self.traffic.as_dict(),
            "messages": self.traffic.total_messages(),
            "bytes": self.traffic.total_bytes(),
            "started_ns": self.started_ns,
            "stopped_ns": time.time_ns(),
        }


def main(argv: Sequence[str] | None = None) -> int:
    """Console script ``dfc-recorder``."""
    return run_node_main(RecorderNode, argv)


if __name__ == "__main__":
    raise SystemExit(main())
