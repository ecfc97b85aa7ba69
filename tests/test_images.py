"""Images people can look at: one real run over DDS (tiny random models, own domain) with
``--images`` and ``--live``, a WebSocket client on the live view while it runs; its bag read back
with rosbags (sensor_msgs/Image of the right size, one per step, stamped like the features),
``dfc bag info`` keeping them apart from the link traffic, and ``dfc bag video`` (one frame per
step; the re-rendered frames equal the recorded ones)."""

from __future__ import annotations

import json
import socket
import struct
import threading
import time
from collections import Counter
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import pytest
from conftest import invoke_dfc, next_domain_id
from node_procs import make_tiny_models
from rosbags.highlevel import AnyReader

from dfc_ros.topics import (
    IMAGE_TOPICS,
    TOPIC_ACTION,
    TOPIC_CAMERA,
    TOPIC_FEATURES,
    TOPIC_RECONSTRUCTION,
    TOPIC_SIM_STATE,
    TYPE_IMAGE,
)

H, W = 160, 360  # sim.render.DEFAULT_CAMERA
SERVED = {TOPIC_SIM_STATE, TOPIC_FEATURES, TOPIC_ACTION, TOPIC_CAMERA, TOPIC_RECONSTRUCTION}


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


class LiveClient:
    """A Foxglove WebSocket client (the protocol's JSON control messages, binary message data):
    subscribes to every advertised channel and counts what arrives, until ``stop``."""

    def __init__(self, port: int, timeout_s: float = 90.0) -> None:
        from websockets.sync.client import connect

        deadline = time.monotonic() + timeout_s
        while True:  # the server comes up with the live node, seconds after the run starts
            try:
                # websockets 17 wants its connection entered, as a `with` block does.
                self.ws = connect(f"ws://127.0.0.1:{port}",
                                  subprotocols=["foxglove.sdk.v1", "foxglove.websocket.v1"]).__enter__()
                break
            except OSError:
                if time.monotonic() > deadline:
                    raise
                time.sleep(0.2)
        self.channels: dict[int, dict[str, Any]] = {}
        self.counts: Counter[str] = Counter()
        self.samples: dict[str, bytes] = {}
        self.stopped = threading.Event()

    def subscribe(self) -> None:
        while len(self.channels) < len(SERVED):
            msg = json.loads(self.ws.recv(timeout=30))
            if msg["op"] == "advertise":
                fresh = [c for c in msg["channels"] if c["id"] not in self.channels]
                self.channels.update({c["id"]: c for c in fresh})
                self.ws.send(json.dumps({"op": "subscribe",
                                         "subscriptions": [{"id": c["id"], "channelId": c["id"]} for c in fresh]}))

    def receive(self) -> None:
        while not self.stopped.is_set():
            try:
                data = self.ws.recv(timeout=0.5)
            except TimeoutError:
                continue
            except Exception:  # noqa: BLE001 - the server went away with the run
                return
            if isinstance(data, bytes) and data[0] == 0x01:  # message data: op, subscription id, log time, payload
                (sub,) = struct.unpack_from("<I", data, 1)
                topic = self.channels[sub]["topic"]
                self.counts[topic] += 1
                self.samples.setdefault(topic, data[13:])


@pytest.fixture(scope="module")
def run(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Any]:
    from dfc_ros.nodes.launch import run_system

    d = tmp_path_factory.mktemp("images")
    models = make_tiny_models(d / "models")
    port = _free_port()
    out: dict[str, Any] = {}

    def go() -> None:
        try:
            out["summary"] = run_system(
                episodes=3, seed=5, bag=d / "run.mcap", domain_id=next_domain_id(), vqvae_path=models["vqvae"],
                robot_path=models["robot"], observer_path=models["observer"], workdir=d / "work", timeout_s=180,
                print_summary=False, images=True, live=True, live_port=port, live_wait_clients=1)
        except Exception as e:  # noqa: BLE001 - reported by the test
            out["error"] = e

    thread = threading.Thread(target=go)
    thread.start()
    client: LiveClient | None = None
    try:
        client = LiveClient(port)
        client.subscribe()  # the run starts once this client has subscribed (live_wait_clients=1)
        receiver = threading.Thread(target=client.receive)
        receiver.start()
        thread.join(240)
    finally:
        if client is not None:
            client.stopped.set()
            receiver.join(10)
            client.ws.close()
        thread.join(240)
    if "error" in out:
        raise out["error"]
    return {**out, "bag": d / "run.mcap", "dir": d, "models": models, "live": client}


def _by_topic(bag: Path) -> dict[str, list[Any]]:
    got: dict[str, list[Any]] = {}
    with AnyReader([bag]) as reader:
        for conn, _t, raw in reader.messages(connections=reader.connections):
            got.setdefault(conn.topic, []).append((conn.msgtype, reader.deserialize(raw, conn.msgtype)))
    return got


def _stamp(m: Any) -> tuple[int, int]:
    return (m.header.stamp.sec, m.header.stamp.nanosec)


def test_images_in_the_bag_one_per_step_stamped_like_the_features(run: dict[str, Any]) -> None:
    s = run["summary"]
    steps = s["steps"]
    assert steps == sum(s["episode_lengths"]) > 0
    got = _by_topic(run["bag"])
    features = [m for _, m in got[TOPIC_FEATURES]]
    for topic in IMAGE_TOPICS:
        images = got[topic]
        assert len(images) == steps, topic
        for msgtype, m in images:
            assert msgtype == TYPE_IMAGE
            assert (m.height, m.width, m.encoding, m.step, len(m.data)) == (H, W, "mono8", W, H * W)
            assert m.header.frame_id == "dfc_camera"
        # One image per Features message, with its stamp (the state's).
        assert sorted(_stamp(m) for _, m in images) == sorted(_stamp(m) for m in features), topic
    # The camera frame shows the cart: it differs from the empty background.
    from dfc_ros.sim.render import DEFAULT_CAMERA

    first = got[TOPIC_CAMERA][0][1]
    assert (np.frombuffer(first.data, np.uint8).reshape(H, W) != DEFAULT_CAMERA.background()).any()
    # Not link traffic: the summary's topics (what the paper counts) leave them out.
    assert set(s["topics"]) == {TOPIC_SIM_STATE, TOPIC_FEATURES, TOPIC_ACTION}
    assert {t: v["messages"] for t, v in s["images"].items()} == dict.fromkeys(IMAGE_TOPICS, steps)


def test_bag_info_lists_images_apart(run: dict[str, Any]) -> None:
    from dfc_ros.bag.info import bag_info

    info = bag_info(run["bag"])
    assert set(info["topics"]) == {TOPIC_SIM_STATE, TOPIC_FEATURES, TOPIC_ACTION}
    assert set(info["images"]) == set(IMAGE_TOPICS)
    for v in info["images"].values():
        assert (v["messages"], v["width"], v["height"], v["encoding"]) == (run["summary"]["steps"], W, H, "mono8")
        assert v["bytes"] == run["summary"]["images"][TOPIC_CAMERA]["bytes"]
    code, text = invoke_dfc(["bag", "info", str(run["bag"])])
    assert code == 0 and "not link traffic" in text and "360x160 mono8" in text


def test_video_one_frame_per_step(run: dict[str, Any]) -> None:
    lengths = run["summary"]["episode_lengths"]
    mp4, gif = run["dir"] / "ep1.mp4", run["dir"] / "ep1.gif"
    code, text = invoke_dfc(["bag", "video", str(run["bag"]), "--episode", "1", "--out", str(mp4)])
    assert code == 0, text
    cap = cv2.VideoCapture(str(mp4))
    n = 0
    while True:
        ok, frame = cap.read()
        if not ok:
            break
        n += 1
        assert frame.shape == (H + 44, 2 * W + 2, 3)
    assert n == lengths[1]
    code, text = invoke_dfc(["bag", "video", str(run["bag"]), "--episode", "1", "--out", str(gif), "--source",
                             "render", "--vqvae", str(run["models"]["vqvae"]), "--every", "2"])
    assert code == 0, text
    from PIL import Image

    with Image.open(gif) as im:
        assert im.n_frames == (lengths[1] + 1) // 2


def test_rerendered_frames_equal_the_recorded_images(run: dict[str, Any]) -> None:
    from dfc_ros.bag.video import VideoConfig, frames

    recorded = list(frames(run["bag"], VideoConfig(episode=0, source="images")))
    drawn = list(frames(run["bag"], VideoConfig(episode=0, source="render", vqvae_path=str(run["models"]["vqvae"]))))
    assert len(recorded) == len(drawn) == run["summary"]["episode_lengths"][0]
    for a, b in zip(recorded, drawn):
        assert np.abs(a.astype(int) - b.astype(int)).max() <= 1  # the decoder's float rounding at most


def test_live_view_serves_every_channel(run: dict[str, Any]) -> None:
    from mcap.records import Schema
    from mcap_ros2.decoder import DecoderFactory

    client: LiveClient = run["live"]
    by_topic = {c["topic"]: c for c in client.channels.values()}
    assert set(by_topic) == SERVED
    assert all(c["encoding"] == "cdr" and c["schemaEncoding"] == "ros2msg" for c in by_topic.values())
    assert all(client.counts[t] > 0 for t in SERVED), dict(client.counts)
    # What a Foxglove app does with them: decode the CDR with the advertised schema.
    c = by_topic[TOPIC_RECONSTRUCTION]
    decode = DecoderFactory().decoder_for("cdr", Schema(id=1, name=c["schemaName"], encoding="ros2msg",
                                                      data=c["schema"].encode()))
    assert decode is not None
    m = decode(client.samples[TOPIC_RECONSTRUCTION])
    assert (m.height, m.width, m.encoding, len(m.data)) == (H, W, "mono8", H * W)
    assert run["summary"]["live"]["clients"] == 1


def test_bad_input() -> None:
    from dfc_ros.nodes.launch import RunConfig

    with pytest.raises(ValueError, match="live_host: '0.0.0.0' is not a loopback address"):
        RunConfig(live=True, live_host="0.0.0.0")
    code, text = invoke_dfc(["run", "--live", "--live-port", "70000"])
    assert code == 2 and "--live-port" in text
    code, text = invoke_dfc(["bag", "video", __file__, "--out", "x.avi"])
    assert code == 2 and "the output must end in .mp4 or .gif" in text
