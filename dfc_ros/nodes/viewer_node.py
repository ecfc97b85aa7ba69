"""dfc viewer node: pictures of what the observer sees and of what the robot's features show.

Off the control path (``dfc run --images`` starts it; nothing waits on it once the run is
going): it subscribes ``/dfc/sim_state`` and the Features topic the robot acts on
(``/dfc/features``, or ``/dfc/features_rx`` behind a channel relay) and publishes two
``sensor_msgs/msg/Image`` (mono8, 360 x 160) topics:

- ``/dfc/camera``: for every non-final state, the observer's current camera frame, rendered
  from the state with the one camera renderer (``sim.render.DEFAULT_CAMERA``: the same pixels
  the observer encodes; its observation stacks this frame on the previous one);
- ``/dfc/reconstruction``: for every Features message, the VQ-VAE decoder's current frame
  from the received codewords (``codec.view.Reconstructor``); a message without payload shows
  the last picture received in the episode, black before the first.

Each image carries the header stamp of the state (camera) or Features message
(reconstruction) it belongs to; the observer stamps its Features with the state's stamp, so a
camera frame, its reconstruction and the Features message of one step share one stamp, and
the stamp finds their episode and step in a bag. ``frame_id`` is ``dfc_camera``. With a run key
only messages with this run's tag are shown (the others are counted, as the link nodes do).

Start-up gate: the inputs are subscribed once the image publishers have matched the nodes in
``image_subscribers`` (the recorder, the live bridge), and the launcher names this node among
the sim's and the observer's (or relay's) subscribers, so the pictures start at step 0.
"""

from __future__ import annotations

# Network safety first: sets ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST before rclpy loads.
from dfc_ros.nodes.common import ShutdownRequest, spin_until_idle  # isort: skip

import time
from collections.abc import Sequence
from typing import Any

import numpy as np
import torch
from dfc_msgs.msg import Features, SimState
from rclpy.serialization import deserialize_message, serialize_message
from sensor_msgs.msg import Image

from dfc_ros.bag.traffic import TrafficCounter
from dfc_ros.codec.view import Reconstructor
from dfc_ros.codec.vqvae import load_vqvae
from dfc_ros.nodes.auth import Kind
from dfc_ros.nodes.process import TEARDOWN_LIMIT_S, SampleWindow, percentiles, wire_size
from dfc_ros.nodes.qos import TOPIC_CAMERA, TOPIC_FEATURES, TOPIC_RECONSTRUCTION, TOPIC_SIM_STATE, qos_profile
from dfc_ros.nodes.runtime import (
    LINK_PARAMETERS,
    RECORDER,
    VIEWER,
    DfcNode,
    PeerNeed,
    peer_names,
    run_node_main,
    wait_acked,
)
from dfc_ros.sim.render import DEFAULT_CAMERA

FRAME_ID: str = "dfc_camera"
# On stop, keep drawing what already arrived for at most this long (the launcher's grace before
# SIGKILL is longer).
DRAIN_MAX_S: float = 8.0


class ViewerNode(DfcNode):
    """Renders the camera and decodes the received features into images (see the module doc)."""

    NAME = VIEWER
    PROG = "dfc-viewer"
    SUMMARY = ("dfc viewer: /dfc/camera (the observer's frame) and /dfc/reconstruction (decoded from the\n"
               "received codewords) as sensor_msgs/Image, stamped like the features they belong to.")
    PARAMETERS = {
        "vqvae_path": ("", "VQ-VAE checkpoint whose decoder draws the reconstruction (default: the shipped one)"),
        "features_topic": (TOPIC_FEATURES, "Features topic the robot acts on (/dfc/features_rx behind a relay)"),
        "image_subscribers": (RECORDER, "node names whose image subscriptions to wait for (empty: none)"),
        **LINK_PARAMETERS,
    }

    def __init__(self, parameter_overrides: list[Any] | None = None, stop: ShutdownRequest | None = None) -> None:
        super().__init__(parameter_overrides, stop)
        from dfc_ros import models_registry

        p = self.params
        torch.set_num_threads(1)
        vq_p = models_registry.require(p["vqvae_path"] or models_registry.vqvae_path(), "VQ-VAE")
        vq = load_vqvae(vq_p)
        self.vqvae_path = str(vq_p)
        self.camera = DEFAULT_CAMERA
        self.reconstructor = Reconstructor(vq, self.camera.height, self.camera.width)
        self.reconstructor.decode(1, bytes(1))  # first-call allocations before step 0
        self.features_topic = str(p["features_topic"])
        self._state = np.zeros(4)
        self._frame = np.zeros((self.camera.height, self.camera.width), np.uint8)
        self._img = Image(height=self.camera.height, width=self.camera.width, encoding="mono8",
                          is_bigendian=0, step=self.camera.width)
        self._img.header.frame_id = FRAME_ID
        self.traffic = TrafficCounter(feature_topics=())
        self.received = TrafficCounter()
        self.render_s = SampleWindow()
        self.decode_s = SampleWindow()
        qos = qos_profile()
        self._qos = qos
        self.camera_pub = self.create_publisher(Image, TOPIC_CAMERA, qos)
        self.recon_pub = self.create_publisher(Image, TOPIC_RECONSTRUCTION, qos)
        peers = peer_names(p["image_subscribers"])
        if peers:
            self.get_logger().info(f"waiting for {', '.join(peers)} on the image topics")
            self.wait_for_peers([PeerNeed(self.camera_pub, peers), PeerNeed(self.recon_pub, peers)],
                                "image subscribers", self._listen)
        else:
            self._listen()

    def _listen(self) -> None:
        self.create_subscription(SimState, TOPIC_SIM_STATE, self._on_state, self._qos, raw=True)
        self.create_subscription(Features, self.features_topic, self._on_features, self._qos, raw=True)
        self.get_logger().info(f"drawing {TOPIC_SIM_STATE} -> {TOPIC_CAMERA}, "
                               f"{self.features_topic} -> {TOPIC_RECONSTRUCTION}")

    def _decode(self, topic: str, kind: Kind, cls: type, data: bytes) -> Any:
        why = self.auth.check(kind, data)
        if why is not None:
            self.reject(topic, *why, what=cls.__name__)
            return None
        try:
            return deserialize_message(data, cls)
        except Exception as e:  # noqa: BLE001 - any undecodable CDR is a rejected message
            self.reject(topic, "undecodable", f"{type(e).__name__}: {e}", what=cls.__name__)
            return None

    def _publish(self, pub: Any, topic: str, stamp: Any, frame: np.ndarray) -> None:
        m = self._img
        m.header.stamp = stamp
        m.data = frame.tobytes()
        data = serialize_message(m)
        pub.publish(data)
        self.traffic.add(topic, wire_size(data))

    def _on_state(self, data: bytes) -> None:
        self.received.add(TOPIC_SIM_STATE, wire_size(data))
        s = self._decode(TOPIC_SIM_STATE, Kind.SIM_STATE, SimState, data)
        if s is None or s.terminated or s.truncated or s.interrupted:
            return  # final states get no features, so no picture either
        t0 = time.perf_counter()
        self._state[0], self._state[2] = s.x, s.theta
        self.camera.render(self._state, self._frame)
        self.render_s.append(time.perf_counter() - t0)
        self._publish(self.camera_pub, TOPIC_CAMERA, s.header.stamp, self._frame)

    def _on_features(self, data: bytes) -> None:
        self.received.add(self.features_topic, wire_size(data))
        m = self._decode(self.features_topic, Kind.FEATURES, Features, data)
        if m is None:
            return
        t0 = time.perf_counter()
        try:
            frame, _ = self.reconstructor.frame(int(m.episode), int(m.step), int(m.codebook_bits), bytes(m.payload))
        except ValueError as e:  # wire.PayloadError: bits outside 0..6 or a payload of the wrong length
            self.reject(self.features_topic, "bad_payload", str(e), what="Features")
            return
        self.decode_s.append(time.perf_counter() - t0)
        self._publish(self.recon_pub, TOPIC_RECONSTRUCTION, m.header.stamp, frame)

    def finalize_limit_s(self) -> float:
        return DRAIN_MAX_S + self.ack_timeout_s + TEARDOWN_LIMIT_S

    def finalize(self) -> bool | None:
        """Draw what DDS already delivered (the launcher stops this node after the sim, and the
        pictures may lag the run), then wait until the last images reached every subscriber."""
        spin_until_idle(self, lambda: self.received.total_messages(), idle_s=0.3, max_s=DRAIN_MAX_S)
        acked = [wait_acked(pub, self.ack_timeout_s) for pub in (self.camera_pub, self.recon_pub)]
        return None if None in acked else all(acked)

    def stats(self) -> dict[str, Any]:
        return {
            **super().stats(),
            "vqvae": self.vqvae_path,
            **self.rejection_stats(),
            "render_ms": percentiles(1e3 * self.render_s.values()),
            "decode_ms": percentiles(1e3 * self.decode_s.values()),
            "sent": self.traffic.as_dict(),
            "received": self.received.as_dict(),
        }


def main(argv: Sequence[str] | None = None) -> int:
    """Console script ``dfc-viewer``."""
    return run_node_main(ViewerNode, argv)


if __name__ == "__main__":
    raise SystemExit(main())
