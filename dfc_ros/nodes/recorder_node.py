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

# Network safety first: this import sets ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST before
# anything can create a ROS context.
from dfc_ros.nodes.common import (  # isort: skip
    ShutdownRequest,
    drain,
    init_ros,
    install_signal_handlers,
    ros_env_defaults,
    shutdown_ros,
    spin_until_shutdown,
)

import argparse
import json
import os
import signal
import sys
import time
from collections.abc import Sequence
from functools import partial
from pathlib import Path
from typing import Any

from dfc_ros.bag.traffic import TrafficCounter
from dfc_ros.bag.writer import BagWriter
from dfc_ros.nodes.qos import (
    TOPIC_ACTION,
    TOPIC_FEATURES,
    TOPIC_SIM_STATE,
    TYPE_ACTION,
    TYPE_FEATURES,
    TYPE_SIM_STATE,
    recorder_qos_profile,
)

NODE_NAME: str = "dfc_recorder"

# ROS parameter name -> (default, CLI flag help)
PARAMETERS: dict[str, tuple[Any, str]] = {
    "sim_state_topic": (TOPIC_SIM_STATE, "SimState topic to record"),
    "features_topic": (TOPIC_FEATURES, "Features topic to record"),
    "action_topic": (TOPIC_ACTION, "Action topic to record"),
    "received_features_topic": ("", "also record this Features topic (the robot side of a channel relay)"),
    "bag_path": ("", "output .mcap (default bags/run-<timestamp>.mcap)"),
    "stats_json": ("", "write per-topic counts as JSON here on exit"),
    "flush_interval_s": (1.0, "close the open chunk after this many seconds"),
    "chunk_size": (256 * 1024, "close the open chunk at this many bytes"),
    "compression": ("zstd", "chunk compression: zstd, lz4 or none"),
}


def default_bag_path(directory: str | os.PathLike[str] = "bags") -> Path:
    """``bags/run-YYYYmmdd-HHMMSS.mcap``, with a suffix if that name is taken."""
    stamp = time.strftime("%Y%m%d-%H%M%S")
    base = Path(directory) / f"run-{stamp}.mcap"
    path, n = base, 1
    while path.exists():
        path = base.with_name(f"run-{stamp}-{n}.mcap")
        n += 1
    return path


def _make_node_class() -> type:
    # Built lazily so importing this module (e.g. for PARAMETERS or default_bag_path) does
    # not import rclpy.
    from dfc_msgs.msg import Action, Features, SimState
    from rclpy.node import Node

    msg_classes = {TYPE_SIM_STATE: SimState, TYPE_FEATURES: Features, TYPE_ACTION: Action}

    class RecorderNode(Node):
        """Raw subscriptions on the three dfc topics, each message appended to a bag."""

        def __init__(self, parameter_overrides: list[Any] | None = None) -> None:
            super().__init__(NODE_NAME, parameter_overrides=parameter_overrides or [])
            for name, (default, _help) in PARAMETERS.items():
                self.declare_parameter(name, default)
            p = {name: self.get_parameter(name).value for name in PARAMETERS}
            self.bag_path: Path = Path(p["bag_path"]) if p["bag_path"] else default_bag_path()
            self.stats_json: Path | None = Path(p["stats_json"]) if p["stats_json"] else None
            self.writer = BagWriter(
                self.bag_path,
                chunk_size=int(p["chunk_size"]),
                compression=str(p["compression"]),
                flush_interval_s=float(p["flush_interval_s"]),
                metadata={"dfc_recorder": {"node": NODE_NAME, "pid": str(os.getpid())}},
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
            qos = recorder_qos_profile()
            for topic, msgtype in self.topics.items():
                self.writer.add_topic(topic, msgtype)
                self.create_subscription(
                    msg_classes[msgtype], topic, partial(self._on_message, topic), qos,
                    raw=True,
                )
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

        def stats(self) -> dict[str, Any]:
            """Counts for the stats JSON and the end-of-run summary."""
            return {
                "bag": str(self.bag_path),
                "topics": self.traffic.as_dict(),
                "messages": self.traffic.total_messages(),
                "bytes": self.traffic.total_bytes(),
                "started_ns": self.started_ns,
                "stopped_ns": time.time_ns(),
                "cpu_s": time.process_time(),  # as the other nodes report it (launch.run_node_main)
            }

        def close(self) -> dict[str, Any]:
            """Close the bag and write the stats JSON (atomically); returns the stats."""
            self.writer.close()
            stats = self.stats()
            if self.stats_json is not None:
                self.stats_json.parent.mkdir(parents=True, exist_ok=True)
                tmp = self.stats_json.with_name(self.stats_json.name + ".tmp")
                tmp.write_text(json.dumps(stats, indent=2) + "\n")
                tmp.replace(self.stats_json)
            return stats

    return RecorderNode


def parse_args(argv: Sequence[str] | None) -> tuple[argparse.Namespace, list[str]]:
    """CLI flags (each maps onto the ROS parameter of the same name) + leftover ROS args."""
    from dfc_ros.nodes.launch import parse_node_args

    return parse_node_args("dfc-recorder", __doc__, PARAMETERS, argv)


def main(argv: Sequence[str] | None = None) -> int:
    """Console script ``dfc-recorder``."""
    from dfc_ros.nodes.launch import TEARDOWN_LIMIT_S, ExitWatchdog, enable_stack_dumps

    args, ros_args = parse_args(argv)
    enable_stack_dumps()
    # A signal during start-up (imports, DDS discovery set-up) must still end in a closed
    # bag, not in Python's default SIGTERM death: catch it now, act on it once spinning.
    stop = ShutdownRequest()
    install_signal_handlers(stop)
    ros_env_defaults(args.domain_id)
    init_ros(args.domain_id, [sys.argv[0], *ros_args])

    from rclpy.parameter import Parameter

    overrides = [
        Parameter(name, value=getattr(args, name))
        for name in PARAMETERS
        if getattr(args, name) is not None
    ]
    node = None
    try:
        node = _make_node_class()(overrides)
        watchdog = ExitWatchdog("dfc-recorder")
        watchdog.watch_signals()
        # With raw (serialized) subscriptions rclpy's EventsExecutor failed in spin_once
        # ("SystemError: null argument to internal routine"): always the Python one here.
        spin_until_shutdown(node, stop=stop, executor="single")
        # A second Ctrl-C while closing must not leave a bag without its summary.
        for sig in (signal.SIGINT, signal.SIGTERM):
            signal.signal(sig, signal.SIG_IGN)
        # drain() takes at most 2 s; closing writes the last chunk and the summary.
        watchdog.arm(2.0 + 2 * TEARDOWN_LIMIT_S, "taking the last messages and closing the bag")
        drain(node, lambda: node.received)
        stats = node.close()
        for line in node.traffic.format_lines():
            node.get_logger().info(line)
        node.get_logger().info(f"bag closed: {stats['bag']} ({stats['messages']} messages)")
        watchdog.teardown(0)
        return 0
    finally:
        if node is not None and not node.writer.closed:
            node.writer.close()
        shutdown_ros(node)


if __name__ == "__main__":
    raise SystemExit(main())
