"""Read ROS 2 MCAP bags: raw records, decoded messages, per-topic stats, recovery.

A complete file (footer + trailing magic) is read with mcap's seeking reader through its
summary/index, in log-time order. A file without a valid end (a recorder that was killed)
is read sequentially, record by record, and iteration stops quietly at the first broken
record: every message of every complete chunk comes back, the cut chunk is lost. Decoding
uses mcap_ros2's dynamic CDR decoder from the schema stored in the bag (no rclpy).
"""

from __future__ import annotations

import os
from collections.abc import Iterable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from mcap.exceptions import McapError
from mcap.reader import make_reader
from mcap.records import Channel, Message, Schema
from mcap.stream_reader import StreamReader
from mcap_ros2.decoder import DecoderFactory

MCAP_MAGIC: bytes = b"\x89MCAP0\r\n"


@dataclass(frozen=True)
class RawMessage:
    """One message record with its channel's topic and type."""

    topic: str
    msgtype: str
    log_time_ns: int
    publish_time_ns: int
    sequence: int
    data: bytes
    schema: Schema | None


def is_complete(path: str | os.PathLike[str]) -> bool:
    """Whether the file ends with MCAP's closing magic (i.e. was closed properly)."""
    p = Path(path)
    size = p.stat().st_size
    if size < 2 * len(MCAP_MAGIC):
        return False
    with open(p, "rb") as f:
        f.seek(-len(MCAP_MAGIC), os.SEEK_END)
        return f.read(len(MCAP_MAGIC)) == MCAP_MAGIC


class BagReadError(ValueError, McapError):
    """A bag that cannot be read (a ValueError for callers, an McapError for mcap's)."""


def check_magic(path: str | os.PathLike[str]) -> None:
    """Raise ``ValueError`` unless the file starts with MCAP's magic (e.g. a bag from a
    recorder killed before its first write, or not a bag at all)."""
    with open(path, "rb") as f:
        head = f.read(len(MCAP_MAGIC))
    if head != MCAP_MAGIC:
        what = "empty file" if not head else "bad magic"
        raise ValueError(f"{path}: not an MCAP file ({what})")


def _topic_filter(topics: Iterable[str] | str | None) -> set[str] | None:
    if topics is None:
        return None
    return {topics} if isinstance(topics, str) else set(topics)


def _iter_complete(path: Path, wanted: set[str] | None) -> Iterator[RawMessage]:
    with open(path, "rb") as f:
        try:
            reader = make_reader(f, validate_crcs=True)
            for schema, channel, message in reader.iter_messages(
                topics=sorted(wanted) if wanted is not None else None, log_time_order=True
            ):
                yield _raw(schema, channel, message)
        except Exception as e:  # noqa: BLE001 - mcap, zstd, lz4, struct errors of a damaged file
            if isinstance(e, BagReadError):
                raise
            reason = " ".join(str(e).split()) or type(e).__name__
            raise BagReadError(f"{path}: damaged MCAP file ({type(e).__name__}: {reason})") from None


def _iter_tolerant(path: Path, wanted: set[str] | None) -> Iterator[RawMessage]:
    check_magic(path)
    schemas: dict[int, Schema] = {}
    channels: dict[int, Channel] = {}
    with open(path, "rb") as f:
        records = StreamReader(f, validate_crcs=True).records
        while True:
            try:
                record = next(records)
            except StopIteration:
                return
            except Exception:  # noqa: BLE001 - the cut tail: EndOfFile, zstd/CRC/struct errors
                return
            if isinstance(record, Schema):
                schemas[record.id] = record
            elif isinstance(record, Channel):
                channels[record.id] = record
            elif isinstance(record, Message):
                channel = channels.get(record.channel_id)
                if channel is None or (wanted is not None and channel.topic not in wanted):
                    continue
                yield _raw(schemas.get(channel.schema_id), channel, record)


def _raw(schema: Schema | None, channel: Channel, message: Message) -> RawMessage:
    return RawMessage(
        topic=channel.topic,
        msgtype=schema.name if schema is not None else "",
        log_time_ns=message.log_time,
        publish_time_ns=message.publish_time,
        sequence=message.sequence,
        data=bytes(message.data),
        schema=schema,
    )


def iter_raw(
    path: str | os.PathLike[str],
    topics: Iterable[str] | str | None = None,
    tolerant: bool = True,
) -> Iterator[RawMessage]:
    """Raw message records; a truncated file yields what its complete chunks hold.

    With ``tolerant=False`` a truncated file raises like mcap's own reader.
    """
    p = Path(path)
    wanted = _topic_filter(topics)
    if is_complete(p) or not tolerant:
        yield from _iter_complete(p, wanted)
    else:
        yield from _iter_tolerant(p, wanted)


class Decoders:
    """mcap_ros2's CDR decoder of each schema, made once: ``decode(raw)`` -> the message."""

    def __init__(self) -> None:
        self._factory = DecoderFactory()
        self._by_schema: dict[int, Any] = {}

    def decode(self, raw: RawMessage) -> Any:
        if raw.schema is None:
            raise ValueError(f"{raw.topic}: channel has no schema; cannot decode")
        decoder = self._by_schema.get(raw.schema.id)
        if decoder is None:
            decoder = self._factory.decoder_for("cdr", raw.schema)
            if decoder is None:
                raise ValueError(f"{raw.topic}: no decoder for schema {raw.schema.encoding}")
            self._by_schema[raw.schema.id] = decoder
        return decoder(raw.data)


def read_messages(
    path: str | os.PathLike[str],
    topics: Iterable[str] | str | None = None,
    tolerant: bool = True,
) -> Iterator[tuple[str, int, Any]]:
    """``(topic, log_time_ns, decoded message)`` for every message (mcap_ros2 decoder)."""
    decoders = Decoders()
    for raw in iter_raw(path, topics, tolerant):
        yield raw.topic, raw.log_time_ns, decoders.decode(raw)


def topic_stats(
    path: str | os.PathLike[str], tolerant: bool = True
) -> dict[str, dict[str, Any]]:
    """Per topic: type, messages, serialized bytes, first/last log time (ns)."""
    stats: dict[str, dict[str, Any]] = {}
    for raw in iter_raw(path, None, tolerant):
        s = stats.get(raw.topic)
        if s is None:
            s = stats[raw.topic] = {
                "type": raw.msgtype,
                "messages": 0,
                "bytes": 0,
                "first_ns": raw.log_time_ns,
                "last_ns": raw.log_time_ns,
            }
        s["messages"] += 1
        s["bytes"] += len(raw.data)
        s["first_ns"] = min(s["first_ns"], raw.log_time_ns)
        s["last_ns"] = max(s["last_ns"], raw.log_time_ns)
    return dict(sorted(stats.items()))


def recover(src: str | os.PathLike[str], dst: str | os.PathLike[str]) -> int:
    """Rewrite what is readable of ``src`` (e.g. a truncated bag) as a complete bag ``dst``.

    Reads sequentially, record by record (also for a file that has its end but a damaged
    chunk: everything before the first broken record is saved). Keeps each channel's stored
    schema text. Returns the number of messages saved. ``ValueError`` if ``src`` is not MCAP.
    """
    from dfc_ros.bag.writer import BagWriter

    src_p = Path(src)
    check_magic(src_p)
    if src_p.resolve() == Path(dst).resolve():
        raise ValueError(f"recover would overwrite its input {src_p}")
    count = 0
    with BagWriter(dst, flush_interval_s=None) as out:
        for raw in _iter_tolerant(src_p, None):
            if raw.topic not in out.topics:
                schema = raw.schema.data.decode("utf-8") if raw.schema is not None else None
                out.add_topic(raw.topic, raw.msgtype, schema=schema)
            out.write_raw(raw.topic, raw.data, raw.log_time_ns, raw.publish_time_ns,
                          raw.sequence)
            count += 1
    return count
