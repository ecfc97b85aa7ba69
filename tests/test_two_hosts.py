"""Two hosts on one machine: network namespaces the test creates, joined by a veth link with
random packet drops both ways and a delaying relay; the observer on one side, sim + robot +
relay + recorder on the other. DDS discovery stays inside the two namespaces (see
``dfc_ros/net/two_hosts.py``). The run must complete with every count intact, and the
captured wire bytes per topic must match the system's own accounting. Every node on both
hosts shares one run key (authenticated links, ``nodes/auth.py``): nothing is rejected, and
each message carries its 8-byte tag on the wire."""

from __future__ import annotations

import struct
from pathlib import Path

import pytest
from conftest import next_domain_id
from node_procs import make_tiny_models
from rosbags.highlevel import AnyReader

from dfc_ros.net import capture, two_hosts
from dfc_ros.nodes.qos import TOPIC_ACTION, TOPIC_FEATURES, TOPIC_FEATURES_RX, TOPIC_SIM_STATE

WHY_NOT = two_hosts.missing_tools()


PREFIX = bytes(range(12))
WRITER = bytes.fromhex("00000703")


def _rtps_data(payload: bytes, sn: int = 7) -> tuple[bytes, bytes]:
    """(RTPS message with one DATA submessage of ``payload``, the submessage body)."""
    body = struct.pack("<HH", 0, 16) + b"\x00" * 4 + WRITER + struct.pack("<iI", 0, sn) + payload
    return b"RTPS\x02\x03\x01\x0f" + PREFIX + bytes([capture.DATA, 0x05]) + struct.pack("<H", len(body)) + body, body


def _ip_frames(rtps: bytes, ident: int = 1, mtu_payload: int | None = None) -> list[bytes]:
    """Ethernet/IPv4/UDP frames carrying ``rtps``: one, or IP fragments of ``mtu_payload`` bytes."""
    udp = struct.pack("!HHHH", 7411, 7413, 8 + len(rtps), 0) + rtps
    step = mtu_payload or len(udp)
    frames = []
    for off in range(0, len(udp), step):
        piece = udp[off : off + step]
        more = off + step < len(udp)
        ip = (bytes([0x45, 0]) + struct.pack("!HHH", 20 + len(piece), ident, (0x2000 if more else 0) | off // 8)
              + b"\x40" + bytes([17]) + b"\x00" * 10)
        frames.append(b"\x00" * 12 + b"\x08\x00" + ip + piece)
    return frames


def test_rtps_parsing_of_a_synthetic_frame():
    """A hand-built Ethernet/IPv4/UDP/RTPS frame with one DATA submessage parses to its parts."""
    prefix, writer = PREFIX, WRITER
    payload = b"\x00\x01\x00\x00" + b"abcd"
    rtps, body = _rtps_data(payload)
    (frame,) = _ip_frames(rtps)
    assert capture.udp_payload(frame) == rtps
    (got_prefix, sid, flags, got_body), = list(capture.submessages(rtps))
    assert got_prefix == prefix and sid == capture.DATA and got_body == body
    assert capture.data_fields(sid, flags, got_body) == (writer, 7, payload)
    acct = capture.WireAccounting()
    acct.feed(frame, outgoing=True)
    (name, counts), = acct.report()["by_topic"].items()
    assert name == f"writer {(prefix + writer).hex()}" and counts["out"]["unique_payload_bytes"] == 8


def test_ip_fragments_are_reassembled():
    """A datagram over the MTU comes as IP fragments (this is how SEDP bursts cross a veth):
    in any order they make one sample charged all their frames; a lone fragment makes none."""
    rtps, _ = _rtps_data(b"\x00\x01\x00\x00" + bytes(3000))
    frames = _ip_frames(rtps, ident=9, mtu_payload=1480)
    assert len(frames) == 3 and capture.udp_payload(frames[0]) is None
    acct = capture.WireAccounting()
    for f in (frames[2], frames[0], frames[1]):
        acct.feed(f, outgoing=False)
    lone = _ip_frames(_rtps_data(bytes(3000), sn=8)[0], ident=10, mtu_payload=1480)[0]
    acct.feed(lone, outgoing=False)
    (counts,) = acct.report()["by_topic"].values()
    assert counts["in"]["unique_samples"] == 1 and counts["in"]["unique_payload_bytes"] == 3004
    assert counts["in"]["packets"] == 3 and counts["in"]["frame_bytes"] == sum(map(len, frames))
    assert acct.report()["incomplete_datagrams"] == 1


def _bag_counts(bag: Path) -> dict[str, int]:
    with AnyReader([bag]) as reader:
        counts = {c.topic: 0 for c in reader.connections}
        for conn, _t, _raw in reader.messages():
            counts[conn.topic] += 1
    return counts


@pytest.mark.slow
@pytest.mark.skipif(WHY_NOT is not None, reason=f"two-host test: {WHY_NOT}")
@pytest.mark.parametrize("profile", [None, two_hosts.LOSSY_LINK_PROFILE], ids=["default", "fast-repair"])
def test_two_hosts_lossy_link(tmp_path: Path, profile: Path | None):
    models = make_tiny_models(tmp_path / "models")
    with two_hosts.two_hosts() as hosts:
        r = two_hosts.run(hosts, tmp_path / "work", episodes=2, seed=4, static_bits=3, drop_percent=8.0,
                          delay_ms=3.0, jitter_ms=2.0, domain_id=next_domain_id(), models=models,
                          dds_profile=profile)
    assert all(c == 0 for c in r["exit_codes"].values()), r["exit_codes"]
    logs = "".join(p.read_text(errors="replace") for p in (tmp_path / "work").glob("*.log"))
    assert "XMLPARSER" not in logs and "Error" not in logs, logs[-2000:]  # Fast DDS took the profile
    assert sum(r["dropped_packets"].values()) > 0  # the link really lost packets
    nodes = r["nodes"]
    steps = nodes["sim"]["steps"]
    assert nodes["sim"]["episodes"] == 2 and steps > 0
    # No step waited out the sim's action timeout (a repair that slow would end its episode as
    # interrupted, and that step's features would count in no step).
    assert nodes["sim"]["interrupted"] == [], nodes["sim"]["interrupted"]
    # The writers whose messages cross the link drained before they exited: the sim's last state
    # of an episode and the far recorder's copies are needed by nobody to go on, so only this
    # drain repairs their losses.
    assert nodes["sim"]["all_acked"] and nodes["observer"]["all_acked"], (nodes["sim"], nodes["observer"])
    # Reliable QoS repaired every loss: each step's message made it across and through the relay.
    sent = nodes["observer"]["sent"][TOPIC_FEATURES]
    assert sent["messages"] == steps == nodes["channel"]["passed"]
    assert nodes["robot"]["received"][TOPIC_FEATURES_RX]["messages"] == steps
    assert nodes["robot"]["rejected_messages"] == 0
    # One run key on both hosts: every node tags and checks, nothing fails its tag (the relay's
    # lockstep erasures, if any, would be tagged by it), the key file is private.
    from dfc_ros.nodes.auth import SCHEME, TAG_BYTES

    assert {n: nodes[n]["auth"] for n in ("sim", "observer", "robot", "channel")} == dict.fromkeys(
        ("sim", "observer", "robot", "channel"), SCHEME)
    assert nodes["sim"]["rejected_messages"] == nodes["observer"]["rejected_messages"] == 0
    assert nodes["channel"]["unauthenticated"] == {}
    assert (tmp_path / "work" / "run.key").stat().st_mode & 0o777 == 0o600
    # A 3-bit Features message: 36 B of header, ids and lengths + 3 B payload + the tag, padded to 4.
    assert sent["bytes"] == steps * (36 + 3 + TAG_BYTES + 1)
    assert nodes["channel"]["held_ms"]["p50"] >= 3.0
    counts = _bag_counts(tmp_path / "work" / "run.mcap")
    assert counts[TOPIC_FEATURES] == counts[TOPIC_FEATURES_RX] == steps
    assert counts[TOPIC_ACTION] == nodes["robot"]["actions"]
    assert counts[TOPIC_SIM_STATE] == nodes["sim"]["sent"][TOPIC_SIM_STATE]["messages"]
    # The wire: every features sample crossed the observer's link, with exactly the CDR bytes
    # the observer counted; framing and reliability traffic come on top.
    wire = r["wire"]["by_topic"]["rt/dfc/features"]["out"]
    assert wire["unique_samples"] == steps
    assert wire["unique_payload_bytes"] == sent["bytes"]
    assert wire["frame_bytes"] > sent["bytes"]
    # The states came in over the link. A remote writer whose SEDP announcement the capture
    # missed (dropped packets) is listed under its GUID instead of its topic name.
    states_sent = nodes["sim"]["sent"][TOPIC_SIM_STATE]["messages"]
    by_topic = r["wire"]["by_topic"]
    incoming = [v["in"]["unique_samples"] for k, v in by_topic.items()
                if "in" in v and (k == "rt/dfc/sim_state" or k.startswith("writer "))]
    assert states_sent in incoming, (states_sent, incoming)


def test_fast_repair_profile_covers_the_dfc_topics():
    """The lossy-link profile is well-formed XML and names each dfc topic (rmw_fastrtps matches
    profiles to topics by name: a renamed topic would silently fall back to the defaults)."""
    import xml.etree.ElementTree as ET

    from dfc_ros.nodes.qos import TOPIC_TYPES

    ns = {"d": "http://www.eprosima.com/XMLSchemas/fastRTPS_Profiles"}
    root = ET.parse(two_hosts.LOSSY_LINK_PROFILE).getroot()
    for kind in ("data_writer", "data_reader"):
        names = {e.get("profile_name") for e in root.iterfind(f"d:profiles/d:{kind}", ns)}
        assert names == set(TOPIC_TYPES), (kind, names)
    periods = root.findall("d:profiles/d:data_writer/d:times/d:heartbeatPeriod/d:nanosec", ns)
    assert periods and all(int(p.text) == 20_000_000 for p in periods)
