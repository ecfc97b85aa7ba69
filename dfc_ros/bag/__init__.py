"""MCAP bags (ROS 2 profile): writer, reader, info, schema text, traffic accounting.

Nothing here imports rclpy. Submodules are imported lazily so that a node importing only
``dfc_ros.bag.traffic`` does not pay for mcap's imports.
"""

from __future__ import annotations

from importlib import import_module
from typing import Any

_EXPORTS: dict[str, str] = {
    "BagWriter": "dfc_ros.bag.writer",
    "read_messages": "dfc_ros.bag.reader",
    "iter_raw": "dfc_ros.bag.reader",
    "topic_stats": "dfc_ros.bag.reader",
    "recover": "dfc_ros.bag.reader",
    "bag_info": "dfc_ros.bag.info",
    "print_bag_info": "dfc_ros.bag.info",
    "schema_text": "dfc_ros.bag.schema",
    "TrafficCounter": "dfc_ros.bag.traffic",
}

__all__ = sorted(_EXPORTS)


def __getattr__(name: str) -> Any:
    if name in _EXPORTS:
        return getattr(import_module(_EXPORTS[name]), name)
    raise AttributeError(f"module 'dfc_ros.bag' has no attribute {name!r}")
