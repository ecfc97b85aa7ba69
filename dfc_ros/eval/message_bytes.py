"""What a scheme's messages weigh as ROS messages: the serialized ``dfc_msgs/Features`` the
observer node publishes, by payload, and the CDR bytes per step of an evaluation.

Sizes come from the real serializer (``bag/writer.py: serialize``, mcap_ros2's CDR encoder on the
shipped ``.msg`` schema; ``tests/test_baselines.py`` checks it against rclpy's
``serialize_message``) and are counted as the nodes' traffic counters count them
(``bag/traffic.py: wire_size``: CDR with its 4-byte encapsulation header, padded to 4 as DDS
sends it; the 8-byte authentication tag included, no RTPS/UDP overhead). A message's size
depends on its payload's length only (the frame_id is empty, every other field fixed-size):
a VQ message of v bits per feature carries v bytes (``codec/wire.py: pack``), an action message
one byte (``codec/wire.py: pack_action``).

Per step, two conventions (``nodes/observer_node.py``): ``realtime``, silence sends nothing;
``lockstep``, every silent step still sends an empty Features message (codebook_bits = 0).
"""

from __future__ import annotations

import functools
from collections.abc import Sequence

import numpy as np

from dfc_ros.bag.traffic import wire_size
from dfc_ros.bag.writer import serialize
from dfc_ros.codec import wire
from dfc_ros.codec.vqvae import MAX_BITS, N_FEATURES
from dfc_ros.topics import TYPE_FEATURES


def features_message(codebook_bits: int, payload: bytes) -> dict:
    """A Features message as the observer node fills it (the stamp, ids and tag are fixed-size:
    their values do not change the size)."""
    return {"header": {"stamp": {"sec": 1_766_000_000, "nanosec": 123_456_789}, "frame_id": ""},
            "episode": 7, "step": 120, "codebook_bits": codebook_bits, "payload": payload, "tag": bytes(8)}


@functools.cache
def features_bytes(bits: int) -> int:
    """Bytes on DDS of a Features message of ``bits`` per feature (0 = the empty one)."""
    return wire_size(serialize(TYPE_FEATURES, features_message(bits, wire.pack(np.zeros(N_FEATURES), bits))))


@functools.cache
def action_bytes() -> int:
    """Bytes on DDS of an action message: a Features message whose payload is the action's byte.
    Its codebook_bits field (any value: a uint8) would tell the robot side what the payload is."""
    return wire_size(serialize(TYPE_FEATURES, features_message(0, wire.pack_action(1))))


def cdr_bytes_per_step(level_histogram: Sequence[float]) -> dict[str, float]:
    """A VQ scheme's bytes per step from its fraction of steps at each level 0..6:
    ``{"realtime": .., "lockstep": ..}`` (see the module doc)."""
    hist = list(level_histogram)
    if len(hist) != MAX_BITS + 1:
        raise ValueError(f"a level histogram has {MAX_BITS + 1} entries, got {len(hist)}")
    sent = sum(h * features_bytes(v) for v, h in enumerate(hist) if v > 0)
    return {"realtime": sent, "lockstep": sent + hist[0] * features_bytes(0)}


def action_cdr_bytes_per_step(sent_fraction: float) -> dict[str, float]:
    """An action scheme's bytes per step from the fraction of steps that sent an action."""
    sent = sent_fraction * action_bytes()
    return {"realtime": sent, "lockstep": sent + (1.0 - sent_fraction) * features_bytes(0)}
