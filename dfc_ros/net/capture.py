"""Per-topic DDS wire traffic on one network interface, from a raw packet capture (Linux, root).

What crosses a link, by topic, is what a bandwidth-limited deployment pays for; the system's own
accounting (``bag.traffic``) counts serialized messages, not the RTPS/UDP/IP/Ethernet framing,
the retransmissions, the reliability traffic or discovery. This module opens an ``AF_PACKET``
socket on one interface (e.g. the veth of a network namespace: nothing else is seen), parses
each frame down to its RTPS submessages and attributes it:

- a packet carrying DATA / DATA_FRAG of a user writer goes to that writer's topic (the writer
  GUID -> topic map is learnt from the SEDP publication announcements seen on the same link);
- SPDP/SEDP (the built-in discovery writers) -> ``discovery``;
- anything else (HEARTBEAT, ACKNACK, GAP without data) -> ``reliability``.

IPv4 fragments (datagrams over the MTU: SEDP bursts, large samples) are reassembled first and
the datagram is charged all its frames; a datagram that never completes is counted under
``incomplete_datagrams``.

Per bucket and direction (``out`` = sent by this host, ``in`` = received): packets, frame
bytes (what the interface counts, Ethernet header included), DATA submessages and their
serialized-payload bytes, and the same for unique samples (writer GUID + sequence number), so
retransmissions show as the difference.

    python -m dfc_ros.net.capture --iface veth0 --json wire.json    # until SIGINT/SIGTERM
"""

from __future__ import annotations

import argparse
import json
import signal
import socket
import struct
import sys
import time
from collections import defaultdict
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

ETH_P_ALL = 0x0003
PACKET_OUTGOING = 4
DATA, DATA_FRAG, INFO_SRC = 0x15, 0x16, 0x0C
PID_SENTINEL, PID_TOPIC_NAME, PID_ENDPOINT_GUID = 0x0001, 0x0005, 0x005A
SEDP_PUBLICATIONS_WRITER = bytes.fromhex("000003c2")
MAX_PENDING_DATAGRAMS = 256
BUILTIN_KIND = 0xC0  # entity kinds 0xc0..0xc7 are the built-in (discovery) endpoints


@dataclass
class Bucket:
    packets: int = 0
    frame_bytes: int = 0
    data_submessages: int = 0
    payload_bytes: int = 0
    samples: dict = field(default_factory=dict)  # (writer GUID, sequence number) -> payload bytes

    def as_dict(self) -> dict[str, int]:
        return {"packets": self.packets, "frame_bytes": self.frame_bytes, "data_submessages": self.data_submessages,
                "payload_bytes": self.payload_bytes, "unique_samples": len(self.samples),
                "unique_payload_bytes": sum(self.samples.values())}


def ipv4_packet(frame: bytes) -> tuple[tuple[bytes, bytes, int, int], int, bool, int, bytes] | None:
    """An Ethernet/IPv4 frame -> (fragment key (src, dst, id, protocol), fragment offset in
    bytes, more-fragments flag, protocol, the IP payload it carries), else None."""
    if len(frame) < 34 or frame[12:14] != b"\x08\x00":
        return None
    ihl = (frame[14] & 0x0F) * 4
    total, ident, frag = struct.unpack_from("!HHH", frame, 16)
    proto = frame[23]
    key = (frame[26:30], frame[30:34], ident, proto)
    return key, (frag & 0x1FFF) * 8, bool(frag & 0x2000), proto, frame[14 + ihl : 14 + total]


def _udp_data(ip_payload: bytes) -> bytes | None:
    if len(ip_payload) < 8:
        return None
    (udp_len,) = struct.unpack_from("!H", ip_payload, 4)
    return ip_payload[8:udp_len]


def udp_payload(frame: bytes) -> bytes | None:
    """The UDP payload of an unfragmented Ethernet/IPv4 frame, else None."""
    ip = ipv4_packet(frame)
    if ip is None or ip[3] != 17 or ip[1] or ip[2]:
        return None
    return _udp_data(ip[4])


def _reassemble(parts: list[tuple[int, bool, bytes]]) -> bytes | None:
    """The whole IP payload once the fragments cover it without a hole, else None."""
    parts = sorted(parts)
    if parts[-1][1]:  # the last fragment (more-fragments clear) has not come yet
        return None
    out = bytearray()
    for offset, _more, data in parts:
        if offset > len(out):
            return None
        out[offset:] = data
    return bytes(out)


def submessages(rtps: bytes):
    """Yield ``(guid_prefix, submessage_id, flags, body)`` for each RTPS submessage."""
    if len(rtps) < 20 or rtps[:4] != b"RTPS":
        return
    prefix = rtps[8:20]
    pos = 20
    while pos + 4 <= len(rtps):
        sid, flags = rtps[pos], rtps[pos + 1]
        (length,) = struct.unpack_from("<H" if flags & 1 else ">H", rtps, pos + 2)
        body_start = pos + 4
        end = len(rtps) if length == 0 else body_start + length
        body = rtps[body_start:end]
        if sid == INFO_SRC and len(body) >= 20:
            prefix = body[8:20]
        yield prefix, sid, flags, body
        pos = end


def parameter_list(payload: bytes) -> dict[int, bytes]:
    """An encapsulated (PL_CDR_LE / PL_CDR_BE) parameter list -> {pid: value}."""
    if len(payload) < 4:
        return {}
    little = payload[1] in (0x03, 0x01)
    fmt = "<HH" if little else ">HH"
    out: dict[int, bytes] = {}
    pos = 4
    while pos + 4 <= len(payload):
        pid, plen = struct.unpack_from(fmt, payload, pos)
        pid &= 0x3FFF
        if pid == PID_SENTINEL:
            break
        out.setdefault(pid, payload[pos + 4 : pos + 4 + plen])
        pos += 4 + plen
    return out


def _cdr_string(value: bytes, little: bool) -> str:
    (n,) = struct.unpack_from("<I" if little else ">I", value, 0)
    return value[4 : 4 + n].rstrip(b"\x00").decode(errors="replace")


def data_fields(sid: int, flags: int, body: bytes) -> tuple[bytes, int, bytes] | None:
    """(writer entity id, sequence number, serialized payload) of a DATA / DATA_FRAG body."""
    if len(body) < 20:
        return None
    little = flags & 1
    (to_qos,) = struct.unpack_from("<H" if little else ">H", body, 2)
    writer_id = body[8:12]
    high, low = struct.unpack_from("<iI" if little else ">iI", body, 12)
    pos = 4 + to_qos
    if flags & 0x02:  # inline QoS: a parameter list up to its sentinel
        while pos + 4 <= len(body):
            pid, plen = struct.unpack_from("<HH" if little else ">HH", body, pos)
            pos += 4 + plen
            if pid == PID_SENTINEL:
                break
    if sid == DATA_FRAG:
        pos += 12  # fragmentStartingNum, fragmentsInSubmessage, fragmentSize, sampleSize
    return writer_id, (high << 32) | low, body[pos:]


class WireAccounting:
    """Feeds on raw frames; see the module doc for the buckets."""

    def __init__(self) -> None:
        self.topics: dict[bytes, str] = {}  # writer GUID (16 bytes) -> DDS topic name
        self.buckets: dict[tuple[str, str], Bucket] = defaultdict(Bucket)
        self.frames = 0
        self.sedp_without_guid = 0
        # IPv4 fragments waiting for the rest of their datagram: (key, outgoing) -> (parts, [frames, bytes])
        self.fragments: dict[tuple[Any, bool], tuple[list[tuple[int, bool, bytes]], list[int]]] = {}
        self.incomplete_datagrams = 0

    def feed(self, frame: bytes, outgoing: bool) -> None:
        self.frames += 1
        ip = ipv4_packet(frame)
        if ip is None:
            return
        key, offset, more, proto, data = ip
        n_frames, frame_bytes = 1, len(frame)
        # RTPS messages larger than the MTU (SEDP bursts, big samples) arrive as IP fragments:
        # put the datagram together as the kernel does, and charge it all of its frames.
        if offset or more:
            held = self.fragments.setdefault((key, outgoing), ([], [0, 0]))
            held[0].append((offset, more, data))
            held[1][0] += 1
            held[1][1] += len(frame)
            whole = _reassemble(held[0])
            if whole is None:
                if len(self.fragments) > MAX_PENDING_DATAGRAMS:  # lost fragments: forget the oldest
                    self.incomplete_datagrams += 1
                    del self.fragments[next(iter(self.fragments))]
                return
            del self.fragments[(key, outgoing)]
            data, (n_frames, frame_bytes) = whole, held[1]
        if proto != 17:
            return
        rtps = _udp_data(data)
        if rtps is None:
            return
        direction = "out" if outgoing else "in"
        owners: list[tuple[str, bytes, int, int]] = []  # (bucket, guid, sn, payload bytes)
        saw_rtps = False
        for prefix, sid, flags, body in submessages(rtps):
            saw_rtps = True
            if sid not in (DATA, DATA_FRAG):
                continue
            fields = data_fields(sid, flags, body)
            if fields is None:
                continue
            writer_id, sn, payload = fields
            guid = prefix + writer_id
            if writer_id[3] & 0xF0 == BUILTIN_KIND:
                if writer_id == SEDP_PUBLICATIONS_WRITER and payload:  # (no payload: a dispose)
                    self._learn(payload)
                owners.append(("discovery", guid, sn, len(payload)))
            else:
                owners.append((guid.hex(), guid, sn, len(payload)))
        if not saw_rtps:
            return
        name = next((o[0] for o in owners if o[0] != "discovery"), None) or (
            "discovery" if owners else "reliability")
        b = self.buckets[(name, direction)]
        b.packets += n_frames
        b.frame_bytes += frame_bytes
        for owner, guid, sn, nbytes in owners:
            ob = self.buckets[(owner, direction)]
            ob.data_submessages += 1
            ob.payload_bytes += nbytes
            ob.samples[(guid, sn)] = nbytes

    def _learn(self, payload: bytes) -> None:
        params = parameter_list(payload)
        little = bool(params.pop("little", True))  # type: ignore[call-overload]
        guid, topic = params.get(PID_ENDPOINT_GUID), params.get(PID_TOPIC_NAME)
        if guid is not None and topic is not None and len(guid) == 16:
            self.topics[bytes(guid)] = _cdr_string(topic, little)
        else:
            self.sedp_without_guid += 1

    def report(self) -> dict[str, Any]:
        """``{"by_topic": {topic: {direction: counts}}, "frames": n}``; unresolved writers by GUID."""
        out: dict[str, dict[str, dict[str, int]]] = {}
        for (name, direction), b in sorted(self.buckets.items()):
            topic = name
            if name not in ("discovery", "reliability"):
                topic = self.topics.get(bytes.fromhex(name), f"writer {name}")
            entry = out.setdefault(topic, {}).setdefault(direction, Bucket().as_dict())
            for k, v in b.as_dict().items():
                entry[k] += v
        return {"frames": self.frames, "by_topic": out, "writers": {g.hex(): t for g, t in sorted(self.topics.items())},
                "sedp_without_guid": self.sedp_without_guid,
                "incomplete_datagrams": self.incomplete_datagrams + len(self.fragments)}


def interface_counters(iface: str) -> dict[str, int]:
    base = Path("/sys/class/net") / iface / "statistics"
    return {k: int((base / k).read_text()) for k in ("tx_bytes", "rx_bytes", "tx_packets", "rx_packets")}


def capture(iface: str, stop: list[bool], ready: Path | None = None) -> dict[str, Any]:
    sock = socket.socket(socket.AF_PACKET, socket.SOCK_RAW, socket.htons(ETH_P_ALL))
    sock.bind((iface, 0))
    sock.settimeout(0.2)
    acct = WireAccounting()
    start = interface_counters(iface)
    if ready is not None:
        ready.write_text("capturing\n")
    t0 = time.monotonic()
    while not stop[0]:
        try:
            frame, addr = sock.recvfrom(65535)
        except TimeoutError:
            continue
        except InterruptedError:
            continue
        acct.feed(frame, outgoing=addr[2] == PACKET_OUTGOING)
    end = interface_counters(iface)
    sock.close()
    return {"iface": iface, "seconds": time.monotonic() - t0,
            "interface": {k: end[k] - start[k] for k in end}, **acct.report()}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="dfc-wire-capture", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--iface", required=True, help="network interface to capture on")
    ap.add_argument("--json", type=Path, required=True, help="write the per-topic report here on exit")
    ap.add_argument("--ready", type=Path, default=None, help="touch this file once the socket is open")
    a = ap.parse_args(argv)
    stop = [False]

    def _stop(_sig: int, _frame: Any) -> None:
        stop[0] = True

    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, _stop)
    try:
        result = capture(a.iface, stop, a.ready)
    except (PermissionError, OSError) as e:
        print(f"dfc-wire-capture: error: cannot capture on {a.iface}: {e}", file=sys.stderr)
        return 2
    a.json.write_text(json.dumps(result, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
