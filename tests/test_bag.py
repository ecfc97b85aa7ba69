"""BagWriter output read back by independent readers (rosbags, mcap + mcap_ros2), schema
text, traffic accounting, bag info, and tolerant reading of truncated bags."""

from __future__ import annotations

import shutil
from collections import Counter
from pathlib import Path
from typing import Any

import pytest
from mcap.exceptions import McapError
from mcap.reader import make_reader
from mcap.records import Chunk, Message
from mcap.stream_reader import StreamReader, breakup_chunk
from mcap_ros2.decoder import DecoderFactory
from rosbags.highlevel import AnyReader

from dfc_ros.bag.info import bag_info
from dfc_ros.bag.reader import (
    is_complete,
    iter_raw,
    read_messages,
    recover,
    topic_stats,
)
from dfc_ros.bag.schema import REPO_MSG_DIR, SEPARATOR, schema_text
from dfc_ros.bag.traffic import TrafficCounter, features_codebook_bits
from dfc_ros.bag.writer import BagWriter
from dfc_ros.nodes.qos import (
    TOPIC_ACTION,
    TOPIC_FEATURES,
    TOPIC_SIM_STATE,
    TYPE_ACTION,
    TYPE_FEATURES,
    TYPE_SIM_STATE,
)

T0 = 1_700_000_000_000_000_000


def _header(i: int) -> dict[str, Any]:
    return {"stamp": {"sec": 1000 + i // 50, "nanosec": (i % 50) * 20_000_000}, "frame_id": ""}


def features(i: int, episode: int = 0) -> dict[str, Any]:
    bits = i % 7
    return {"header": _header(i), "episode": episode, "step": i, "codebook_bits": bits,
            "payload": bytes((i + k) % 256 for k in range(bits))}


def sim_state(i: int, episode: int = 0, last: bool = False) -> dict[str, Any]:
    return {"header": _header(i), "episode": episode, "step": i, "x": 0.01 * i,
            "x_dot": -0.5 + i / 100, "theta": 0.001 * i, "theta_dot": 0.25,
            "action": i % 2 if i else -1, "action_codebook_bits": i % 7 if i else 255,
            "reward": 0.5 if i else 0.0, "terminated": last, "truncated": False,
            "deadline_missed": False, "interrupted": False}


def action(i: int, episode: int = 0) -> dict[str, Any]:
    return {"header": _header(i), "episode": episode, "step": i, "action": i % 2,
            "prob_right": 0.25, "value": 1.5, "codebook_bits": i % 7}


MAKERS = {TOPIC_FEATURES: (TYPE_FEATURES, features), TOPIC_SIM_STATE: (TYPE_SIM_STATE, sim_state),
          TOPIC_ACTION: (TYPE_ACTION, action)}


def to_ros(msg_cls: type, fields: dict[str, Any]) -> Any:
    """An rclpy message object from a nested dict."""
    msg = msg_cls()
    for name, value in fields.items():
        current = getattr(msg, name)
        if isinstance(value, dict):
            setattr(msg, name, to_ros(type(current), value))
        else:
            setattr(msg, name, value)
    return msg


def plain(value: Any) -> Any:
    """Normalize a decoded field (bytes / numpy / array) for comparison."""
    if isinstance(value, (bytes, bytearray)):
        return list(value)
    if hasattr(value, "tolist"):
        return value.tolist()
    return value


def assert_fields(decoded: Any, expected: dict[str, Any]) -> None:
    for name, value in expected.items():
        got = getattr(decoded, name)
        if isinstance(value, dict):
            assert_fields(got, value)
        elif isinstance(value, float):
            assert got == pytest.approx(value, rel=1e-6)
        else:
            assert plain(got) == plain(value), name


def write_sample_bag(path: Path, n: int, raw_from_rclpy: bool) -> dict[str, list[dict[str, Any]]]:
    """n messages per topic: Features via write_msg, SimState/Action via write_raw."""
    sent: dict[str, list[dict[str, Any]]] = {t: [] for t in MAKERS}
    ros_classes: dict[str, type] = {}
    if raw_from_rclpy:
        from dfc_msgs.msg import Action, Features, SimState

        ros_classes = {TYPE_FEATURES: Features, TYPE_SIM_STATE: SimState, TYPE_ACTION: Action}
    with BagWriter(path) as w:
        for topic, (msgtype, _) in MAKERS.items():
            w.add_topic(topic, msgtype)
        for i in range(n):
            for topic, (msgtype, make) in MAKERS.items():
                fields = make(i)
                t = T0 + i * 20_000_000
                if topic == TOPIC_FEATURES:
                    w.write_msg(topic, fields, t)
                elif raw_from_rclpy:
                    from rclpy.serialization import serialize_message

                    w.write_raw(topic, serialize_message(to_ros(ros_classes[msgtype], fields)), t)
                else:
                    w.write_raw(topic, w.serialize(msgtype, fields), t)
                sent[topic].append(fields)
    return sent


def test_schema_text_is_full_definition() -> None:
    for name in ("Features", "Action", "SimState"):
        text = schema_text(f"dfc_msgs/msg/{name}")
        assert text.startswith((REPO_MSG_DIR / f"{name}.msg").read_text().rstrip("\n"))
        blocks = text.split(SEPARATOR + "\n")
        assert [b.splitlines()[0] for b in blocks[1:]] == [
            "MSG: std_msgs/Header", "MSG: builtin_interfaces/Time"]


@pytest.mark.parametrize("raw_from_rclpy", [True, False])
def test_roundtrip_rosbags_and_mcap(tmp_path: Path, raw_from_rclpy: bool) -> None:
    n = 120
    path = tmp_path / "sample.mcap"
    sent = write_sample_bag(path, n, raw_from_rclpy)
    assert is_complete(path)

    # 1) rosbags: registers the types from the bag's own schema text.
    got: dict[str, list[Any]] = {t: [] for t in MAKERS}
    with AnyReader([path]) as reader:
        assert {c.topic: c.msgtype for c in reader.connections} == {
            t: m for t, (m, _) in MAKERS.items()}
        for conn, _t, raw in reader.messages(connections=reader.connections):
            got[conn.topic].append(reader.deserialize(raw, conn.msgtype))
    for topic in MAKERS:
        assert len(got[topic]) == n
        for decoded, expected in zip(got[topic], sent[topic]):
            assert_fields(decoded, expected)

    # 2) mcap's own reader + mcap_ros2 decoder, through the summary / index.
    with open(path, "rb") as f:
        mreader = make_reader(f, validate_crcs=True, decoder_factories=[DecoderFactory()])
        summary = mreader.get_summary()
        assert summary is not None and summary.statistics is not None
        assert summary.statistics.message_count == 3 * n
        assert len(summary.chunk_indexes) >= 1
        assert all(ci.compression == "zstd" for ci in summary.chunk_indexes)
        assert mreader.get_header().profile == "ros2"
        counts: Counter[str] = Counter()
        for schema, channel, _msg, decoded in mreader.iter_decoded_messages():
            assert schema is not None and schema.encoding == "ros2msg"
            assert channel.message_encoding == "cdr"
            assert_fields(decoded, sent[channel.topic][counts[channel.topic]])
            counts[channel.topic] += 1
    assert counts == {t: n for t in MAKERS}

    # 3) our reader agrees.
    ours = Counter(topic for topic, _t, _m in read_messages(path))
    assert ours == {t: n for t in MAKERS}
    assert {t: s["messages"] for t, s in topic_stats(path).items()} == {t: n for t in MAKERS}


def test_mcap_ros2_encoding_matches_rclpy(tmp_path: Path) -> None:
    """write_msg (no rclpy) and rclpy agree on the wire format, both ways.

    Not byte for byte: Fast CDR leaves alignment padding uninitialized (it holds whatever
    was in memory), mcap_ros2 writes zeros. Same length, same decoded values.
    """
    from dfc_msgs.msg import Action, Features, SimState
    from mcap_ros2._dynamic import generate_dynamic
    from rclpy.serialization import deserialize_message, serialize_message

    w = BagWriter(tmp_path / "x.mcap")
    for cls, msgtype, make in ((Features, TYPE_FEATURES, features),
                               (SimState, TYPE_SIM_STATE, sim_state),
                               (Action, TYPE_ACTION, action)):
        decode = generate_dynamic(msgtype, schema_text(msgtype))[msgtype]
        for i in range(8):
            fields = make(i)
            fields["header"]["frame_id"] = "f" * i  # exercise string padding/alignment
            ours = w.serialize(msgtype, fields)
            theirs = serialize_message(to_ros(cls, fields))
            assert len(ours) == len(theirs)
            assert deserialize_message(ours, cls) == to_ros(cls, fields)
            assert_fields(decode(theirs), fields)
    w.close()


def test_traffic_counter_reads_codebook_bits() -> None:
    w = BagWriter.__new__(BagWriter)  # only serialize(); no file
    w._encoders = {}
    counter = TrafficCounter()
    total_bits = 0
    for i in range(30):
        fields = features(i)
        fields["header"]["frame_id"] = "x" * (i % 9)
        cdr = w.serialize(TYPE_FEATURES, fields)
        assert features_codebook_bits(cdr) == fields["codebook_bits"]
        counter.add_cdr(TOPIC_FEATURES, cdr)
        counter.add_cdr(TOPIC_ACTION, b"\x00\x01\x00\x00" + bytes(20))
        total_bits += 8 * fields["codebook_bits"]
    d = counter.as_dict()
    assert d[TOPIC_FEATURES]["messages"] == 30 and d[TOPIC_FEATURES]["payload_bits"] == total_bits
    assert d[TOPIC_ACTION] == {"messages": 30, "bytes": 30 * 24}


def test_bag_info_episodes(tmp_path: Path) -> None:
    path = tmp_path / "eps.mcap"
    lengths = [5, 9]
    with BagWriter(path) as w:
        t = T0
        for ep, length in enumerate(lengths):
            for k in range(length + 1):  # states 0..length
                w.write_msg(TOPIC_SIM_STATE, sim_state(k, ep, last=k == length), t,
                            msgtype=TYPE_SIM_STATE)
                if k < length:
                    w.write_msg(TOPIC_FEATURES, features(k, ep), t + 1, msgtype=TYPE_FEATURES)
                t += 20_000_000
    info = bag_info(path)
    assert [e["length"] for e in info["episodes"]] == lengths
    assert info["mean_episode_length"] == pytest.approx(7.0)
    for e, length in zip(info["episodes"], lengths):
        assert e["payload_bits"] == sum(8 * (k % 7) for k in range(length))
        assert e["terminated"]
    assert info["topics"][TOPIC_FEATURES]["messages"] == sum(lengths)
    assert info["topics"][TOPIC_FEATURES]["payload_bits"] == sum(
        e["payload_bits"] for e in info["episodes"])
    assert info["topics"][TOPIC_SIM_STATE]["rate_hz"] == pytest.approx(50.0, rel=0.01)


def _chunk_messages(path: Path) -> list[int]:
    """Messages per chunk, in file order (independent of dfc_ros.bag.reader)."""
    out = []
    with open(path, "rb") as f:
        for record in StreamReader(f, emit_chunks=True).records:
            if isinstance(record, Chunk):
                out.append(sum(isinstance(r, Message) for r in breakup_chunk(record)))
    return out


def test_truncated_bag_yields_complete_chunks(tmp_path: Path) -> None:
    path = tmp_path / "full.mcap"
    n = 400
    with BagWriter(path, chunk_size=4096, flush_interval_s=None) as w:
        w.add_topic(TOPIC_SIM_STATE, TYPE_SIM_STATE)
        for i in range(n):
            w.write_msg(TOPIC_SIM_STATE, sim_state(i), T0 + i)
    per_chunk = _chunk_messages(path)
    assert len(per_chunk) >= 3 and sum(per_chunk) == n
    with open(path, "rb") as f:
        last = make_reader(f).get_summary().chunk_indexes[-1]  # type: ignore[union-attr]
    cut = last.chunk_start_offset + last.chunk_length // 2
    broken = tmp_path / "broken.mcap"
    broken.write_bytes(path.read_bytes()[:cut])

    assert not is_complete(broken)
    with pytest.raises(McapError):  # mcap's strict (seeking) reader gives up on it
        list(iter_raw(broken, tolerant=False))
    steps = [m.step for _t, _ts, m in read_messages(broken)]
    assert steps == list(range(n - per_chunk[-1]))

    fixed = tmp_path / "fixed.mcap"
    assert recover(broken, fixed) == n - per_chunk[-1]
    with AnyReader([fixed]) as reader:
        assert sum(1 for _ in reader.messages()) == n - per_chunk[-1]


def test_crash_loses_only_unflushed_chunk(tmp_path: Path) -> None:
    """What a killed recorder leaves: flushed chunks on disk, no summary."""
    path = tmp_path / "live.mcap"
    w = BagWriter(path, flush_interval_s=60.0)
    w.add_topic(TOPIC_ACTION, TYPE_ACTION)
    for i in range(10):
        w.write_msg(TOPIC_ACTION, action(i), T0 + i)
    w.flush()
    for i in range(10, 13):
        w.write_msg(TOPIC_ACTION, action(i), T0 + i)
    snapshot = tmp_path / "crashed.mcap"
    shutil.copyfile(path, snapshot)  # the file as the OS has it now
    w.close()
    assert [m.step for _t, _ts, m in read_messages(snapshot)] == list(range(10))
    assert [m.step for _t, _ts, m in read_messages(path)] == list(range(13))
