"""The QoS profiles every dfc node uses, and (re-exported from ``dfc_ros.topics``) the topic
and type names.

Importing this module does not import rclpy; the QoS profiles are built on first use.
"""

from __future__ import annotations

from functools import lru_cache
from typing import TYPE_CHECKING

from dfc_ros.topics import (  # noqa: F401  (re-exported: `from dfc_ros.nodes.qos import TOPIC_X`)
    IMAGE_TOPICS,
    TOPIC_ACTION,
    TOPIC_CAMERA,
    TOPIC_FEATURES,
    TOPIC_FEATURES_RX,
    TOPIC_RECONSTRUCTION,
    TOPIC_SIM_STATE,
    TOPIC_TYPES,
    TYPE_ACTION,
    TYPE_FEATURES,
    TYPE_IMAGE,
    TYPE_SIM_STATE,
)

if TYPE_CHECKING:  # pragma: no cover - typing only
    from rclpy.qos import QoSProfile

# Depth 1000: lockstep runs as fast as the slowest node, so a deep queue never fills in
# practice, and a burst (recorder busy flushing a chunk) must not drop messages.
QOS_DEPTH: int = 1000


@lru_cache(maxsize=1)
def _qos() -> QoSProfile:
    from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy

    return QoSProfile(
        history=HistoryPolicy.KEEP_LAST,
        depth=QOS_DEPTH,
        reliability=ReliabilityPolicy.RELIABLE,
        durability=DurabilityPolicy.VOLATILE,
    )


def qos_profile() -> QoSProfile:
    """The shared QoS: reliable, volatile, keep_last(1000)."""
    return _qos()


@lru_cache(maxsize=1)
def recorder_qos_profile() -> QoSProfile:
    """The recorder's subscriptions: reliable, volatile, KEEP_ALL.

    History is not part of QoS matching, so this matches every dfc publisher. A keep_last
    reader drops the oldest samples silently when a burst outruns its callback (they were
    already acknowledged to the writer: measured, 3000 back-to-back messages per topic kept
    only ~1360 with depth 1000); a keep_all reader stores them all (up to DDS resource limits)
    or withholds the acknowledgement, so the writer's reliability protocol resends.
    """
    from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy

    return QoSProfile(
        history=HistoryPolicy.KEEP_ALL,
        depth=QOS_DEPTH,  # ignored for KEEP_ALL
        reliability=ReliabilityPolicy.RELIABLE,
        durability=DurabilityPolicy.VOLATILE,
    )


def __getattr__(name: str) -> object:
    # `from dfc_ros.nodes.qos import QOS` works too, still without importing rclpy eagerly.
    if name == "QOS":
        return _qos()
    raise AttributeError(name)
