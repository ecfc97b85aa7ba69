"""The recorder as a real process over real DDS (loopback, own domain): nothing lost,
clean exit on SIGTERM / SIGINT, bag readable by rosbags and by mcap + mcap_ros2."""

from __future__ import annotations

import json
import signal
import subprocess
import time
from pathlib import Path
from typing import Any

import pytest
from mcap.reader import make_reader
from mcap_ros2.decoder import DecoderFactory
from rosbags.highlevel import AnyReader

from dfc_ros.nodes.common import child_env
from dfc_ros.nodes.qos import TOPIC_ACTION, TOPIC_FEATURES, TOPIC_SIM_STATE, qos_profile

N = 600  # messages per topic, sent back to back with the nodes' QoS (keep_last 1000)
# A burst past any keep_last depth: a keep_last recorder loses some (it did: see
# recorder_qos_profile); sent from keep_all publishers so that the publishers keep them.
N_BURST = 3000
MATCH_TIMEOUT_S = 30.0


def _messages(i: int) -> dict[str, Any]:
    from dfc_msgs.msg import Action, Features, SimState

    bits = i % 7
    f = Features(episode=i // 50, step=i % 50, codebook_bits=bits, payload=bytes([i % 256] * bits))
    f.header.stamp.sec, f.header.stamp.nanosec = 10, i
    s = SimState(episode=i // 50, step=i % 50, x=0.001 * i, theta=-0.002 * i, action=i % 2,
                 reward=0.5, terminated=(i % 50 == 49))
    a = Action(episode=i // 50, step=i % 50, action=i % 2, prob_right=0.75, value=2.0,
               codebook_bits=bits)
    return {TOPIC_FEATURES: f, TOPIC_SIM_STATE: s, TOPIC_ACTION: a}


def _wait(predicate: Any, timeout: float, proc: subprocess.Popen[bytes], spin: Any) -> None:
    deadline = time.monotonic() + timeout
    while not predicate():
        if proc.poll() is not None:
            out, err = proc.communicate()
            pytest.fail(f"recorder exited early rc={proc.returncode}\n"
                        f"{out.decode()}\n{err.decode()}")
        if time.monotonic() > deadline:
            pytest.fail("timed out waiting for the recorder to match")
        spin()


def _session(
    tmp_path: Path, domain: int, python_exe: str, repo_root: Path, n: int,
    stop_signal: int, pub_qos: Any,
) -> None:
    """Recorder process + n messages per topic from this process; checks the bag."""
    import rclpy
    from dfc_msgs.msg import Action, Features, SimState
    from rclpy.context import Context
    from rclpy.duration import Duration
    from rclpy.signals import SignalHandlerOptions

    bag = tmp_path / "rec.mcap"
    stats_path = tmp_path / "stats.json"
    proc = subprocess.Popen(
        [python_exe, "-m", "dfc_ros.nodes.recorder_node", "--bag-path", str(bag),
         "--stats-json", str(stats_path), "--domain-id", str(domain)],
        cwd=repo_root, env=child_env(domain),
        stdout=subprocess.PIPE, stderr=subprocess.PIPE,
    )
    ctx = Context()
    rclpy.init(context=ctx, domain_id=domain, signal_handler_options=SignalHandlerOptions.NO)
    try:
        node = rclpy.create_node("test_publisher", context=ctx)
        pubs = {
            TOPIC_FEATURES: node.create_publisher(Features, TOPIC_FEATURES, pub_qos),
            TOPIC_SIM_STATE: node.create_publisher(SimState, TOPIC_SIM_STATE, pub_qos),
            TOPIC_ACTION: node.create_publisher(Action, TOPIC_ACTION, pub_qos),
        }
        # Publishing before discovery completes would drop messages: wait for the match.
        _wait(lambda: all(p.get_subscription_count() > 0 for p in pubs.values()),
              MATCH_TIMEOUT_S, proc, lambda: time.sleep(0.02))
        sent: dict[str, list[Any]] = {t: [] for t in pubs}
        for i in range(n):
            for topic, msg in _messages(i).items():
                pubs[topic].publish(msg)
                sent[topic].append(msg)
        # Reliable QoS: once acknowledged, the samples sit in the recorder's reader.
        for pub in pubs.values():
            assert pub.wait_for_all_acked(Duration(seconds=10))
        proc.send_signal(stop_signal)
        out, err = proc.communicate(timeout=30)
        node.destroy_node()
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.communicate()
        ctx.try_shutdown()

    text = out.decode() + err.decode()
    assert proc.returncode == 0, text
    assert "Traceback" not in text, text

    stats = json.loads(stats_path.read_text())
    assert {t: v["messages"] for t, v in stats["topics"].items()} == {t: n for t in pubs}
    assert stats["topics"][TOPIC_FEATURES]["payload_bits"] == sum(8 * (i % 7) for i in range(n))

    # rosbags, independent of our code.
    got: dict[str, list[Any]] = {t: [] for t in pubs}
    with AnyReader([bag]) as reader:
        for conn, _t, raw in reader.messages(connections=reader.connections):
            got[conn.topic].append(reader.deserialize(raw, conn.msgtype))
    assert {t: len(v) for t, v in got.items()} == {t: n for t in pubs}
    assert [m.step for m in got[TOPIC_FEATURES]] == [m.step for m in sent[TOPIC_FEATURES]]
    assert [m.payload.tolist() for m in got[TOPIC_FEATURES]] == [
        list(m.payload) for m in sent[TOPIC_FEATURES]]
    assert [m.x for m in got[TOPIC_SIM_STATE]] == [m.x for m in sent[TOPIC_SIM_STATE]]

    # mcap + mcap_ros2: same counts; serialized bytes match the stats; DDS sequence
    # numbers stored per message are gap-free.
    with open(bag, "rb") as f:
        mreader = make_reader(f, validate_crcs=True, decoder_factories=[DecoderFactory()])
        counts: dict[str, int] = {t: 0 for t in pubs}
        nbytes: dict[str, int] = {t: 0 for t in pubs}
        seqs: dict[str, list[int]] = {t: [] for t in pubs}
        for _schema, channel, message, decoded in mreader.iter_decoded_messages():
            counts[channel.topic] += 1
            nbytes[channel.topic] += len(message.data)
            seqs[channel.topic].append(message.sequence)
            assert decoded.step == sent[channel.topic][counts[channel.topic] - 1].step
    assert counts == {t: n for t in pubs}
    assert nbytes == {t: v["bytes"] for t, v in stats["topics"].items()}
    for topic, s in seqs.items():
        assert s == list(range(s[0], s[0] + n)), topic


@pytest.mark.parametrize("stop_signal", [signal.SIGTERM, signal.SIGINT], ids=["SIGTERM", "SIGINT"])
def test_recorder_records_everything(
    tmp_path: Path, ros_domain: int, python_exe: str, repo_root: Path, stop_signal: int
) -> None:
    _session(tmp_path, ros_domain, python_exe, repo_root, N, stop_signal, qos_profile())


def test_recorder_keeps_up_with_a_burst(
    tmp_path: Path, ros_domain: int, python_exe: str, repo_root: Path
) -> None:
    from rclpy.qos import HistoryPolicy, QoSProfile, ReliabilityPolicy

    keep_all = QoSProfile(history=HistoryPolicy.KEEP_ALL, depth=1,
                          reliability=ReliabilityPolicy.RELIABLE)
    _session(tmp_path, ros_domain, python_exe, repo_root, N_BURST, signal.SIGTERM, keep_all)
