"""ROS 2 MCAP bag writer: profile ros2, ros2msg schemas, cdr messages, chunked + compressed.

Two ways in:

- :meth:`BagWriter.write_raw`: CDR bytes exactly as received from an rclpy ``raw=True``
  subscription (what the recorder stores: what crossed DDS, byte for byte);
- :meth:`BagWriter.write_msg`: a dict / object serialized with ``mcap_ros2`` (for offline
  tools that must not need rclpy, e.g. data collection).

Crash safety: a chunk is closed (compressed, written, flushed to the OS) when it reaches
``chunk_size`` bytes or when it has been open ``flush_interval_s`` seconds, so a crashed
process loses at most the last chunk; ``close()`` writes the summary and index. Files
without a summary are still readable with :func:`dfc_ros.bag.reader.read_messages`.
"""

from __future__ import annotations

import functools
import os
import time
from collections.abc import Mapping
from pathlib import Path
from types import TracebackType
from typing import IO, Any

from mcap.well_known import MessageEncoding, Profile, SchemaEncoding
from mcap.writer import CompressionType, IndexType
from mcap.writer import Writer as McapWriter

from dfc_ros.bag.schema import normalize_type, schema_text
from dfc_ros.bag.traffic import TrafficCounter

LIBRARY: str = "dfc_ros"
DEFAULT_CHUNK_SIZE: int = 256 * 1024
DEFAULT_FLUSH_INTERVAL_S: float = 1.0

_COMPRESSION: dict[str, CompressionType] = {
    "zstd": CompressionType.ZSTD,
    "lz4": CompressionType.LZ4,
    "none": CompressionType.NONE,
}

# rosbag2 stores each channel's offered QoS as YAML in the channel metadata; `ros2 bag play`
# and rosbags read it. This is dfc's QoS (dfc_ros.nodes.qos): keep_last(1000), reliable,
# volatile, automatic liveliness, infinite deadline/lifespan/lease (rosbag2 Jazzy spelling).
_INFINITE = "{sec: 9223372036, nsec: 854775807}"
OFFERED_QOS_YAML: str = (
    "- history: 1\n"
    "  depth: 1000\n"
    "  reliability: 1\n"
    "  durability: 2\n"
    f"  deadline: {_INFINITE}\n"
    f"  lifespan: {_INFINITE}\n"
    "  liveliness: 1\n"
    f"  liveliness_lease_duration: {_INFINITE}\n"
    "  avoid_ros_namespace_conventions: false\n"
)


class BagWriter:
    """Write a ROS 2 MCAP file. Use as a context manager or call :meth:`close`."""

    def __init__(
        self,
        path: str | os.PathLike[str],
        *,
        chunk_size: int = DEFAULT_CHUNK_SIZE,
        compression: str = "zstd",
        flush_interval_s: float | None = DEFAULT_FLUSH_INTERVAL_S,
        metadata: Mapping[str, Mapping[str, str]] | None = None,
    ) -> None:
        self.path: Path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        if compression not in _COMPRESSION:
            raise ValueError(f"compression must be one of {sorted(_COMPRESSION)}")
        self._file: IO[bytes] = open(self.path, "wb")  # noqa: SIM115 - closed in close()
        self._mcap = McapWriter(
            self._file,
            chunk_size=chunk_size,
            compression=_COMPRESSION[compression],
            index_types=IndexType.ALL,
            use_chunking=True,
            use_statistics=True,
            use_summary_offsets=True,
            enable_crcs=True,
        )
        self._mcap.start(profile=Profile.ROS2, library=LIBRARY)
        self._schema_ids: dict[str, int] = {}
        self._channels: dict[str, int] = {}
        self._topic_types: dict[str, str] = {}
        self._encoders: dict[str, Any] = {}
        self._flush_interval_s = flush_interval_s
        self._chunk_opened_at: float | None = None  # monotonic time of the first unflushed msg
        self.traffic: TrafficCounter = TrafficCounter()
        self.closed: bool = False
        for name, data in (metadata or {}).items():
            self.add_metadata(name, data)

    # -- set-up -----------------------------------------------------------------------------

    def add_topic(self, topic: str, msgtype: str, schema: str | None = None) -> int:
        """Register ``topic`` with ROS 2 type ``msgtype`` (``pkg/msg/Type``); returns its id.

        ``schema`` overrides the generated ros2msg text (for foreign types). Registering the
        same topic again with the same type is a no-op.
        """
        full = normalize_type(msgtype)
        if topic in self._channels:
            if self._topic_types[topic] != full:
                raise ValueError(f"{topic} already registered as {self._topic_types[topic]}")
            return self._channels[topic]
        if full not in self._schema_ids:
            text = schema if schema is not None else schema_text(full)
            self._schema_ids[full] = self._mcap.register_schema(
                name=full, encoding=SchemaEncoding.ROS2, data=text.encode("utf-8")
            )
        channel_id = self._mcap.register_channel(
            topic=topic,
            message_encoding=MessageEncoding.CDR,
            schema_id=self._schema_ids[full],
            metadata={"offered_qos_profiles": OFFERED_QOS_YAML},
        )
        self._channels[topic] = channel_id
        self._topic_types[topic] = full
        self.traffic.declare(topic)
        return channel_id

    def add_metadata(self, name: str, data: Mapping[str, str]) -> None:
        """Write an MCAP metadata record (e.g. run parameters)."""
        self._mcap.add_metadata(name, {str(k): str(v) for k, v in data.items()})

    @property
    def topics(self) -> dict[str, str]:
        """``{topic: msgtype}`` registered so far."""
        return dict(self._topic_types)

    # -- writing ----------------------------------------------------------------------------

    def write_raw(
        self,
        topic: str,
        cdr_bytes: bytes,
        log_time_ns: int,
        publish_time_ns: int | None = None,
        sequence: int = 0,
    ) -> None:
        """Append one serialized message (CDR incl. encapsulation header) to ``topic``."""
        if self.closed:
            raise ValueError("write to a closed BagWriter")
        channel_id = self._channels.get(topic)
        if channel_id is None:
            raise KeyError(f"topic {topic} not registered (call add_topic first)")
        data = bytes(cdr_bytes)
        self._mcap.add_message(
            channel_id=channel_id,
            log_time=int(log_time_ns),
            data=data,
            publish_time=int(log_time_ns if publish_time_ns is None else publish_time_ns),
            sequence=int(sequence) & 0xFFFFFFFF,
        )
        self.traffic.add_cdr(topic, data)
        if self._flush_interval_s is not None:
            now = time.monotonic()
            if self._chunk_opened_at is None:
                self._chunk_opened_at = now
            elif now - self._chunk_opened_at >= self._flush_interval_s:
                self.flush()

    def serialize(self, msgtype: str, msg: Any) -> bytes:
        """CDR bytes of a dict / object for ``msgtype`` (mcap_ros2's encoder; no rclpy)."""
        full = normalize_type(msgtype)
        encoder = self._encoders.get(full)
        if encoder is None:
            encoder = _encoder_for(full)
            self._encoders[full] = encoder
        return bytes(encoder(msg))

    def write_msg(
        self,
        topic: str,
        msg: Any,
        time_ns: int,
        publish_time_ns: int | None = None,
        msgtype: str | None = None,
    ) -> bytes:
        """Serialize ``msg`` (dict or object with the fields) and append it; returns the CDR.

        ``msgtype`` registers the topic on first use; otherwise it must be registered.
        """
        if topic not in self._channels:
            if msgtype is None:
                raise KeyError(f"topic {topic} not registered (call add_topic or pass msgtype)")
            self.add_topic(topic, msgtype)
        data = self.serialize(self._topic_types[topic], msg)
        self.write_raw(topic, data, time_ns, publish_time_ns)
        return data

    def maybe_flush(self) -> bool:
        """Close the open chunk if it is older than ``flush_interval_s`` (call from a timer,
        so an idle recorder's last messages reach the disk too); True if it flushed."""
        if (
            self._flush_interval_s is not None
            and self._chunk_opened_at is not None
            and time.monotonic() - self._chunk_opened_at >= self._flush_interval_s
        ):
            self.flush()
            return True
        return False

    def flush(self) -> None:
        """Close the open chunk and hand everything written so far to the OS."""
        if self.closed:
            return
        self._mcap.flush()
        self._chunk_opened_at = None

    def close(self) -> None:
        """Write the last chunk, the summary (schemas, channels, statistics, indexes), footer."""
        if self.closed:
            return
        try:
            self._mcap.finish()
            self._file.flush()
            os.fsync(self._file.fileno())
        finally:
            self._file.close()
            self.closed = True

    def __enter__(self) -> BagWriter:
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.close()


def serialize(msgtype: str, msg: Any) -> bytes:
    """CDR bytes (encapsulation header included) of a dict / object for ``msgtype``, without a
    writer: ``BagWriter.serialize``'s encoder (mcap_ros2's; no rclpy)."""
    return bytes(_shared_encoder(normalize_type(msgtype))(msg))


@functools.cache
def _shared_encoder(full_type: str) -> Any:
    return _encoder_for(full_type)


def _encoder_for(full_type: str) -> Any:
    """mcap_ros2's dynamic CDR encoder of one type, from our generated schema text."""
    from mcap_ros2._dynamic import serialize_dynamic  # no public API for bare encoding

    encoders = serialize_dynamic(full_type, schema_text(full_type))
    if full_type not in encoders:
        raise KeyError(f"mcap_ros2 could not build an encoder for {full_type}")
    return encoders[full_type]


def default_bag_path(directory: str | os.PathLike[str] = "bags") -> Path:
    """``bags/run-YYYYmmdd-HHMMSS.mcap``, with a suffix if that name is taken."""
    stamp = time.strftime("%Y%m%d-%H%M%S")
    base = Path(directory) / f"run-{stamp}.mcap"
    path, n = base, 1
    while path.exists():
        path = base.with_name(f"run-{stamp}-{n}.mcap")
        n += 1
    return path
