"""dfc live node: the running system's topics over the Foxglove WebSocket protocol.

``dfc run --live`` starts it. It runs a Foxglove WebSocket server (``foxglove-sdk``) on
``host:port`` (default ``127.0.0.1:8765``; a host that is not a loopback address is refused
unless ``allow_remote`` is set) with one channel per dfc topic, ``cdr`` messages under their
full ``ros2msg`` schema (``bag.schema``: the same text the bags carry), and forwards every
message of those topics as the CDR bytes DDS delivered (raw subscriptions), logged at its
receipt time. A Foxglove app connected to ``ws://127.0.0.1:8765`` then plots the states,
bits and actions, and shows ``/dfc/camera`` and ``/dfc/reconstruction`` when the run has
``--images``. A server with no client subscribed drops what it is given.

``wait_clients`` N > 0: the ROS subscriptions are made only once N WebSocket clients have
subscribed to a channel; the launcher names this node among every publisher's subscribers, so
the run starts when they have (and its nodes give up after their ``match_timeout_s``).
"""

from __future__ import annotations

# Network safety first: sets ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST before rclpy loads.
from dfc_ros.nodes.common import ShutdownRequest  # isort: skip

import threading
import time
from collections.abc import Sequence
from functools import partial
from typing import Any

from dfc_msgs.msg import Action, Features, SimState
from sensor_msgs.msg import Image

from dfc_ros.bag.schema import schema_text
from dfc_ros.bag.traffic import TrafficCounter
from dfc_ros.nodes.process import is_loopback
from dfc_ros.nodes.qos import (
    TOPIC_ACTION,
    TOPIC_FEATURES,
    TOPIC_SIM_STATE,
    TOPIC_TYPES,
    TYPE_ACTION,
    TYPE_FEATURES,
    TYPE_IMAGE,
    TYPE_SIM_STATE,
    qos_profile,
)
from dfc_ros.nodes.runtime import LIVE, MATCH_TIMEOUT_PARAMETER, DfcNode, run_node_main
from dfc_ros.topics import IMAGE_TOPICS

MSG_CLASSES: dict[str, Any] = {TYPE_SIM_STATE: SimState, TYPE_FEATURES: Features, TYPE_ACTION: Action,
                               TYPE_IMAGE: Image}
DEFAULT_PORT: int = 8765  # the Foxglove app's default for a WebSocket connection
DEFAULT_TOPICS: str = ",".join((TOPIC_SIM_STATE, TOPIC_FEATURES, TOPIC_ACTION))


class LiveNode(DfcNode):
    """ROS topics -> Foxglove WebSocket channels (see the module doc)."""

    NAME = LIVE
    PROG = "dfc-live"
    SUMMARY = ("dfc live: serves the dfc topics over the Foxglove WebSocket protocol (loopback by default),\n"
               "so a Foxglove app shows the running system's plots and images.")
    PARAMETERS = {
        "host": ("127.0.0.1", "address the WebSocket server binds to"),
        "port": (DEFAULT_PORT, "its TCP port (0: any free one, logged)"),
        "allow_remote": (False, "allow a host that is not a loopback address (the run's data leaves the machine)"),
        "topics": (DEFAULT_TOPICS, "comma-separated dfc topics to serve (link topics, /dfc/features_rx, "
                                   "/dfc/camera, /dfc/reconstruction)"),
        "wait_clients": (0, "subscribe to the ROS topics (and so let the run start) once this many WebSocket "
                            "clients have subscribed to a channel"),
        "match_timeout_s": MATCH_TIMEOUT_PARAMETER,
        "stats_json": ("", "write statistics as JSON here on exit"),
    }

    def __init__(self, parameter_overrides: list[Any] | None = None, stop: ShutdownRequest | None = None) -> None:
        super().__init__(parameter_overrides, stop)
        import foxglove
        from foxglove.websocket import ServerListener

        p = self.params
        host, port = str(p["host"]), int(p["port"])
        if not is_loopback(host) and not bool(p["allow_remote"]):
            raise ValueError(f"host {host!r} is not a loopback address (set allow_remote to serve beyond this "
                             "machine)")
        if not 0 <= port <= 65535:
            raise ValueError(f"port must be in 0..65535, got {port}")
        types = {**TOPIC_TYPES, **dict.fromkeys(IMAGE_TOPICS, TYPE_IMAGE)}
        self.topics: dict[str, str] = {}
        for topic in (t.strip() for t in str(p["topics"]).split(",")):
            if not topic:
                continue
            if topic not in types:
                raise ValueError(f"topics: {topic!r} is not a dfc topic ({', '.join(sorted(types))})")
            self.topics[topic] = types[topic]
        self.wait_clients = int(p["wait_clients"])
        self._ws_clients: set[int] = set()
        self._lock = threading.Lock()
        node = self

        class Listener(ServerListener):
            def on_subscribe(self, client: Any, channel: Any) -> None:
                with node._lock:
                    node._ws_clients.add(int(client.id))

        self.channels = {
            topic: foxglove.Channel(topic, message_encoding="cdr",
                                    schema=foxglove.Schema(name=msgtype, encoding="ros2msg",
                                                           data=schema_text(msgtype).encode("utf-8")))
            for topic, msgtype in self.topics.items()}
        self.server = foxglove.start_server(name="dfc_ros", host=host, port=port, server_listener=Listener())
        self.port = int(self.server.port)
        self.forwarded = TrafficCounter(feature_topics=())  # messages and bytes (payload bits: the link nodes)
        self._qos = qos_profile()
        self.get_logger().info(f"Foxglove WebSocket server on ws://{host}:{self.port} ({', '.join(self.topics)})")
        if self.wait_clients > 0:
            self.get_logger().info(f"waiting for {self.wait_clients} WebSocket client(s)")
            t0 = time.monotonic()
            timeout_s = float(p["match_timeout_s"])

            def poll() -> None:
                with self._lock:
                    n = len(self._ws_clients)
                if n >= self.wait_clients:
                    timer.cancel()
                    self.destroy_timer(timer)
                    self._listen()
                elif time.monotonic() - t0 > timeout_s:
                    timer.cancel()
                    self.fail(3, f"{n} of {self.wait_clients} WebSocket clients within {timeout_s:g} s")

            timer = self.create_timer(0.05, poll)
        else:
            self._listen()

    def _listen(self) -> None:
        for topic, msgtype in self.topics.items():
            self.create_subscription(MSG_CLASSES[msgtype], topic, partial(self._on_message, topic), self._qos,
                                     raw=True)
        self.get_logger().info("serving the ROS topics")

    def _on_message(self, topic: str, data: bytes) -> None:
        self.channels[topic].log(data, log_time=time.time_ns())
        self.forwarded.add(topic, len(data))

    def finalize(self) -> bool | None:
        self.server.stop()
        return None

    def stats(self) -> dict[str, Any]:
        with self._lock:
            clients = len(self._ws_clients)
        return {**super().stats(), "port": self.port, "clients": clients, "forwarded": self.forwarded.as_dict()}


def main(argv: Sequence[str] | None = None) -> int:
    """Console script ``dfc-live``."""
    return run_node_main(LiveNode, argv)


if __name__ == "__main__":
    raise SystemExit(main())
