"""Per-topic traffic accounting: messages, serialized (CDR) bytes, and the paper's payload bits.

Nodes count what they publish or receive, the recorder counts what crossed DDS; all use this
class so the numbers printed at the end of a run mean the same everywhere. "bytes" is the
serialized message size as DDS carries it (CDR incl. its 4-byte encapsulation header; no
RTPS/UDP overhead). "payload_bits" is the paper's cost: 8 features x v bits per Features
message (0 for "no transmission"). The authentication tag every message ends with
(``nodes/auth.py``, 8 bytes) is link overhead: in "bytes", never in "payload_bits".
"""

from __future__ import annotations

import struct
import threading
from collections.abc import Iterable
from dataclasses import dataclass

from dfc_ros.topics import TOPIC_FEATURES, TOPIC_FEATURES_RX

N_FEATURES: int = 8  # features per message (the VQ-VAE's 2x4 grid); payload bits = 8 * v


@dataclass
class TopicTraffic:
    """Counters of one topic."""

    messages: int = 0
    bytes: int = 0
    payload_bits: int = 0


def wire_size(serialized: bytes) -> int:
    """Bytes a serialized message occupies on DDS: rclpy's CDR (4-byte encapsulation header
    included) padded to a multiple of 4, as the DDS writer sends it (and the recorder's raw
    subscription receives it)."""
    n = len(serialized)
    return n + (-n % 4)


def _align(offset: int, n: int) -> int:
    # CDR aligns relative to the end of the 4-byte encapsulation header.
    rel = offset - 4
    return 4 + ((rel + n - 1) // n) * n


def features_codebook_bits(cdr: bytes) -> int:
    """``codebook_bits`` of a serialized dfc_msgs/Features, read without deserializing.

    Layout after the encapsulation header: Header{stamp{int32 sec, uint32 nanosec}, string
    frame_id}, uint32 episode, uint32 step, uint8 codebook_bits, uint8[] payload, uint8[8] tag.
    """
    if len(cdr) < 4 + 12 + 9:
        raise ValueError(f"Features CDR too short ({len(cdr)} bytes)")
    endian = "<" if cdr[1] & 1 else ">"  # encapsulation 0x0001 = CDR_LE, 0x0000 = CDR_BE
    (frame_id_len,) = struct.unpack_from(endian + "I", cdr, 12)
    pos = _align(16 + frame_id_len, 4)  # episode
    bits_pos = pos + 8
    if bits_pos >= len(cdr):
        raise ValueError("Features CDR truncated before codebook_bits")
    return cdr[bits_pos]


class TrafficCounter:
    """Messages / bytes (/ payload bits on feature topics) per topic; thread safe."""

    def __init__(self, feature_topics: Iterable[str] = (TOPIC_FEATURES, TOPIC_FEATURES_RX)) -> None:
        self.feature_topics: frozenset[str] = frozenset(feature_topics)
        self._topics: dict[str, TopicTraffic] = {}
        self._lock = threading.Lock()

    def add(self, topic: str, nbytes: int, payload_bits: int = 0) -> None:
        """Count one message of ``nbytes`` serialized bytes."""
        with self._lock:
            entry = self._topics.get(topic)
            if entry is None:
                entry = self._topics[topic] = TopicTraffic()
            entry.messages += 1
            entry.bytes += nbytes
            entry.payload_bits += payload_bits

    def add_cdr(self, topic: str, cdr: bytes) -> None:
        """Count one serialized message; on a feature topic also its payload bits."""
        bits = 0
        if topic in self.feature_topics:
            try:
                bits = N_FEATURES * features_codebook_bits(cdr)
            except (ValueError, struct.error):
                bits = 0  # malformed: counted as bytes, carries no valid payload
        self.add(topic, len(cdr), bits)

    def add_features(self, topic: str, nbytes: int, codebook_bits: int) -> None:
        """Count one Features message whose codebook bits the caller already knows."""
        self.add(topic, nbytes, N_FEATURES * int(codebook_bits))

    def declare(self, topic: str) -> None:
        """Make ``topic`` appear (with zeros) even if nothing is counted on it."""
        with self._lock:
            self._topics.setdefault(topic, TopicTraffic())

    def get(self, topic: str) -> TopicTraffic:
        """A copy of one topic's counters (zeros if unseen)."""
        with self._lock:
            entry = self._topics.get(topic, TopicTraffic())
            return TopicTraffic(entry.messages, entry.bytes, entry.payload_bits)

    @property
    def topics(self) -> list[str]:
        """Topics seen or declared, sorted."""
        with self._lock:
            return sorted(self._topics)

    def total_messages(self) -> int:
        """Messages over all topics."""
        with self._lock:
            return sum(t.messages for t in self._topics.values())

    def total_bytes(self) -> int:
        """Serialized bytes over all topics."""
        with self._lock:
            return sum(t.bytes for t in self._topics.values())

    def as_dict(self) -> dict[str, dict[str, int]]:
        """``{topic: {"messages": n, "bytes": b}}`` (+ ``"payload_bits"`` on feature topics)."""
        with self._lock:
            out: dict[str, dict[str, int]] = {}
            for topic in sorted(self._topics):
                t = self._topics[topic]
                out[topic] = {"messages": t.messages, "bytes": t.bytes}
                if topic in self.feature_topics:
                    out[topic]["payload_bits"] = t.payload_bits
            return out

    def merge(self, other: TrafficCounter) -> None:
        """Add another counter's numbers into this one."""
        for topic, values in other.as_dict().items():
            with self._lock:
                entry = self._topics.setdefault(topic, TopicTraffic())
                entry.messages += values["messages"]
                entry.bytes += values["bytes"]
                entry.payload_bits += values.get("payload_bits", 0)

    def format_lines(self) -> list[str]:
        """Plain-text lines, one per topic, for logs and end-of-run summaries."""
        lines = []
        for topic, v in self.as_dict().items():
            extra = f", {v['payload_bits']} payload bits" if "payload_bits" in v else ""
            lines.append(f"{topic}: {v['messages']} messages, {v['bytes']} bytes{extra}")
        return lines
