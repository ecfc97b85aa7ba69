"""Bad input: a fuzzed feature topic (random CDR bytes, mutated messages, bad fields) against
the robot node as a real process over real DDS; hypothesis properties of the payload decoder
and the robot's validation; foreign domains and foreign types on the feature topic; malformed
bags and model files given to the CLI (one-line error, non-zero exit, never a traceback,
never an unpickled checkpoint)."""

from __future__ import annotations

import math
import pickle
import random
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import typer
from conftest import next_domain_id
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from node_procs import NodeProc, Peer, make_tiny_models, stop_all, wait_until
from typer.testing import CliRunner

from dfc_ros import checkpoint
from dfc_ros.codec import wire
from dfc_ros.codec.vqvae import MAX_BITS, N_FEATURES
from dfc_ros.nodes.qos import TOPIC_ACTION, TOPIC_FEATURES, qos_profile

UP_S = 60.0
REASONS = {"undecodable", "bits_out_of_range", "payload_length", "step_out_of_range",
           "stale_episode", "out_of_order"}


@pytest.fixture(scope="module")
def models(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    return make_tiny_models(tmp_path_factory.mktemp("models"), seed=3)


def _features(episode: int, step: int, bits: int, payload: bytes, frame_id: str = "") -> Any:
    from dfc_msgs.msg import Features

    m = Features(episode=episode, step=step, codebook_bits=bits)
    m.payload = payload
    m.header.frame_id = frame_id
    return m


def _good(episode: int, step: int, bits: int = 3) -> Any:
    return _features(episode, step, bits, wire.pack(np.arange(N_FEATURES) % (1 << bits), bits) if bits else b"")


def _state_free_reason(blob: bytes) -> str | None:
    """The rejection a Features blob gets whatever the robot's state, judged here on our own
    (rclpy's deserializer + the documented field rules); None when it would depend on the
    robot's state (episode / step order) or is valid."""
    from dfc_msgs.msg import Features
    from rclpy.serialization import deserialize_message

    try:
        m = deserialize_message(blob, Features)
    except Exception:  # noqa: BLE001 - whatever the deserializer refuses
        return "undecodable"
    if not 0 <= m.codebook_bits <= MAX_BITS:
        return "bits_out_of_range"
    if len(m.payload) != m.codebook_bits:
        return "payload_length"
    if m.step >= 500:
        return "step_out_of_range"
    return None


def _fuzz_blobs(n: int, seed: int) -> list[tuple[bytes, str]]:
    """Random byte strings, mutated / truncated / extended valid messages and hand-made
    length fields, kept when their rejection does not depend on the robot's state."""
    from rclpy.serialization import serialize_message

    rng = random.Random(seed)
    bases = [bytearray(serialize_message(_good(0, s, b))) for s, b in ((5, 3), (6, 0), (7, 6))]
    out: list[tuple[bytes, str]] = []
    while len(out) < n:
        kind = rng.randrange(5)
        if kind == 0:  # pure noise
            blob = bytes(rng.randrange(256) for _ in range(rng.randrange(1, 96)))
        elif kind == 1:  # noise behind a valid little-endian CDR encapsulation header
            blob = b"\x00\x01\x00\x00" + bytes(rng.randrange(256) for _ in range(rng.randrange(0, 96)))
        else:
            b = bytearray(rng.choice(bases))
            if kind == 2:  # a few bytes replaced
                for _ in range(rng.randrange(1, 4)):
                    b[rng.randrange(len(b))] = rng.randrange(256)
            elif kind == 3:  # cut short
                b = b[: rng.randrange(1, len(b))]
            else:  # garbage appended, or a length field (frame_id / payload) set huge
                if rng.random() < 0.5:
                    b += bytes(rng.randrange(256) for _ in range(rng.randrange(1, 16)))
                else:
                    at = 12 if rng.random() < 0.5 else len(b) - 4 - (len(b) - 4) % 4
                    b[at:at + 4] = rng.choice([b"\xff\xff\xff\xff", b"\x00\x00\x01\x00", b"\x40\x00\x00\x00"])
            blob = bytes(b)
        # DDS may hand the subscriber the sample zero-padded to a multiple of 4 bytes (seen
        # between processes; then a message cut by 1..3 bytes decodes): keep only blobs that
        # get the same verdict either way.
        why = _state_free_reason(blob)
        if why is not None and why == _state_free_reason(blob + bytes(-len(blob) % 4)):
            out.append((blob, why))
    return out


# -- the robot node under a fuzzed feature topic ---------------------------------------------

def test_robot_node_survives_a_fuzzed_feature_topic(tmp_path: Path, ros_domain: int,
                                                     models: dict[str, Path]) -> None:
    from dfc_msgs.msg import Action, Features
    from rclpy.duration import Duration

    robot = NodeProc("robot", ros_domain, tmp_path, robot_path=models["robot"],
                     vqvae_path=models["vqvae"], action_subscribers="test_peer", match_timeout_s=UP_S)
    peer = Peer(ros_domain)
    actions: list[Any] = []
    try:
        pub = peer.node.create_publisher(Features, TOPIC_FEATURES, qos_profile())
        peer.node.create_subscription(Action, TOPIC_ACTION, actions.append, qos_profile())
        wait_until(lambda: pub.get_subscription_count() > 0, UP_S, "the robot", [robot], peer.spin)

        expected: dict[str, int] = dict.fromkeys(REASONS, 0)
        want_actions: list[tuple[int, int]] = []
        published = 0
        t_first = time.monotonic()

        def send(msg: Any, reason: str | None) -> None:
            nonlocal published
            pub.publish(msg)  # a Features message, or bytes: published raw, as they are
            published += 1
            if reason is None:
                m = msg
                want_actions.append((m.episode, m.step))
                n = len(want_actions)
                wait_until(lambda: len(actions) >= n, 20.0, f"action {n}", [robot], peer.spin)
            else:
                expected[reason] += 1

        # 1. Fuzz, with a valid message after every 60 bad ones: each must still be answered.
        send(_good(0, 0), None)
        for i, (blob, reason) in enumerate(_fuzz_blobs(300, seed=7)):
            send(blob, reason)
            if i % 60 == 59:
                send(_good(0, len(want_actions)), None)
        step = len(want_actions)
        # 2. Well-formed CDR with bad fields.
        for msg, reason in [
            (_features(0, step, 7, bytes(7)), "bits_out_of_range"),
            (_features(0, step, 255, b""), "bits_out_of_range"),
            (_features(0, step, 2, bytes(5)), "payload_length"),  # 5 bytes for a 2-bit codebook
            (_features(0, step, 0, b"\x00"), "payload_length"),  # "no transmission" with a payload
            (_features(0, step, 6, bytes(3)), "payload_length"),
            (_features(0, 500, 3, bytes(3)), "step_out_of_range"),
            (_features(0, 2**32 - 1, 0, b""), "step_out_of_range"),
            (_good(0, 0), "out_of_order"),  # a step already handled
            (_good(0, step - 1), "out_of_order"),  # a duplicate of the last one
            (_good(0, step), None),
            (_good(0, step + 2, 0), None),  # a gap is fine (bridged as "no transmission")
            (_good(0, step + 1), "out_of_order"),  # the step that came too late
            (_good(1, 0, 6), None),  # next episode
            (_good(0, step + 5), "stale_episode"),  # the old episode id again
            (_good(1, 1, 1), None),
        ]:
            send(msg, reason)
        assert pub.wait_for_all_acked(Duration(seconds=10))
        peer.spin_for(0.5)  # any wrong extra action would arrive now
        elapsed = time.monotonic() - t_first
        assert [(a.episode, a.step) for a in actions] == want_actions
        assert all(a.action in (0, 1) and 0.0 <= a.prob_right <= 1.0 and math.isfinite(a.value)
                   for a in actions)
        assert robot.alive()
        assert robot.stop() == 0, robot.text()[-3000:]
    finally:
        stop_all([robot])
        peer.close()

    s = robot.stats()
    want = {k: v for k, v in expected.items() if v}
    assert s["rejected_by_reason"] == want
    assert s["rejected_messages"] == sum(want.values()) > 300
    assert s["actions"] == len(want_actions)
    assert s["received"][TOPIC_FEATURES]["messages"] == published
    log = robot.text()
    assert "Traceback" not in log, log[-3000:]
    # Counted, and logged rate-limited (one line a second), never by the C deserializer.
    lines = log.count("rejected Features message")
    assert 1 <= lines <= elapsed + 2, (lines, elapsed)
    assert "sequence size exceeds remaining buffer" not in log


def test_other_domain_and_foreign_type_are_ignored(tmp_path: Path, ros_domain: int,
                                                   models: dict[str, Path]) -> None:
    """Valid Features on another ROS_DOMAIN_ID get no answer; a std_msgs/String publisher on
    /dfc/features does not even match the robot's subscription."""
    from dfc_msgs.msg import Action, Features
    from rclpy.duration import Duration
    from std_msgs.msg import String

    robot = NodeProc("robot", ros_domain, tmp_path, robot_path=models["robot"],
                     vqvae_path=models["vqvae"], action_subscribers="test_peer", match_timeout_s=UP_S)
    peer = Peer(ros_domain)
    stranger = Peer(next_domain_id(), "stranger")  # same topics, another domain
    foreign = Peer(ros_domain, "foreign")  # same domain and topic, another type
    peers = (peer, stranger, foreign)
    mine: list[Any] = []
    theirs: list[Any] = []
    try:
        pub = peer.node.create_publisher(Features, TOPIC_FEATURES, qos_profile())
        peer.node.create_subscription(Action, TOPIC_ACTION, mine.append, qos_profile())
        s_pub = stranger.node.create_publisher(Features, TOPIC_FEATURES, qos_profile())
        stranger.node.create_subscription(Action, TOPIC_ACTION, theirs.append, qos_profile())
        f_pub = foreign.node.create_publisher(String, TOPIC_FEATURES, qos_profile())

        def spin() -> None:
            for p in peers:
                p.spin(0.01)

        wait_until(lambda: pub.get_subscription_count() > 0, UP_S, "the robot", [robot], spin)
        for i in range(10):
            s_pub.publish(_good(0, i))
            f_pub.publish(String(data=f"not features {i}"))
        end = time.monotonic() + 1.5
        while time.monotonic() < end:
            spin()
        assert s_pub.get_subscription_count() == 0
        assert f_pub.get_subscription_count() == 0
        pub.publish(_good(0, 0))
        wait_until(lambda: len(mine) >= 1, 20.0, "the robot's action", [robot], spin)
        assert pub.wait_for_all_acked(Duration(seconds=5))
        end = time.monotonic() + 0.5
        while time.monotonic() < end:
            spin()
        assert [(a.episode, a.step) for a in mine] == [(0, 0)]
        assert theirs == []
        assert robot.stop() == 0, robot.text()[-3000:]
    finally:
        stop_all([robot])
        for p in peers:
            p.close()
    s = robot.stats()
    assert s["received"][TOPIC_FEATURES]["messages"] == 1
    assert s["rejected_messages"] == 0 and s["actions"] == 1
    assert "Traceback" not in robot.text()


# -- properties of the decoder and the validation --------------------------------------------

@settings(max_examples=300, deadline=None)
@given(payload=st.binary(max_size=12), bits=st.integers(-4, 300))
def test_unpack_accepts_exactly_the_well_formed(payload: bytes, bits: int) -> None:
    try:
        idx = wire.unpack(payload, bits)
    except wire.PayloadError:
        assert not (0 <= bits <= MAX_BITS and len(payload) == bits)
        return
    assert 0 <= bits <= MAX_BITS and len(payload) == bits
    if bits == 0:
        assert idx.shape == (0,)
        return
    assert idx.shape == (N_FEATURES,) and idx.dtype == np.int64
    assert idx.min() >= 0 and idx.max() < (1 << bits)
    assert wire.pack(idx, bits) == payload


@settings(max_examples=300, deadline=None)
@given(data=st.one_of(
    st.binary(max_size=96),
    st.builds(lambda tail: b"\x00\x01\x00\x00" + tail, st.binary(max_size=96)),
))
def test_cdr_precheck_never_refuses_what_deserializes(data: bytes) -> None:
    from dfc_msgs.msg import Features
    from rclpy.serialization import deserialize_message

    from dfc_ros.nodes.cores import features_cdr_problem

    problem = features_cdr_problem(data)
    assert problem is None or isinstance(problem, str)
    if problem is not None:
        with pytest.raises(Exception):  # noqa: B017 - rclpy raises its RMWError
            deserialize_message(data, Features)


@settings(max_examples=100, deadline=None)
@given(episode=st.integers(0, 2**32 - 1), step=st.integers(0, 2**32 - 1),
       bits=st.integers(0, MAX_BITS), frame_id=st.text(max_size=9))
def test_cdr_precheck_passes_every_real_message(episode: int, step: int, bits: int, frame_id: str) -> None:
    from rclpy.serialization import serialize_message

    from dfc_ros.nodes.cores import features_cdr_problem

    assert features_cdr_problem(serialize_message(_features(episode, step, bits, bytes(bits), frame_id))) is None


@pytest.fixture(scope="module")
def loaded(models: dict[str, Path]) -> tuple[Any, Any]:
    from dfc_ros.agents.robot import Robot
    from dfc_ros.codec.vqvae import VQVAE

    vq = VQVAE()
    checkpoint.load(vq, models["vqvae"])
    return vq.eval(), Robot.load(models["robot"])


_episode = st.one_of(st.integers(0, 3), st.sampled_from([2**31, 2**32 - 1]))
_step = st.one_of(st.integers(0, 12), st.sampled_from([499, 500, 2**32 - 1]))
_bits = st.one_of(st.integers(0, 7), st.integers(8, 255))


@st.composite
def _message(draw: st.DrawFn) -> tuple[int, int, int, bytes]:
    bits = draw(_bits)
    if draw(st.booleans()) and bits <= MAX_BITS:
        payload = draw(st.binary(min_size=bits, max_size=bits))
    else:
        payload = draw(st.binary(max_size=10))
    return draw(_episode), draw(_step), bits, payload


@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(messages=st.lists(_message(), min_size=1, max_size=15))
def test_robot_core_only_ever_rejects(loaded: tuple[Any, Any], messages: list[tuple[int, int, int, bytes]]) -> None:
    """Whatever arrives, RobotCore either rejects it with a documented reason and keeps its
    state, or acts on it: a valid action, and its episode/step bookkeeping moves as documented."""
    from dfc_ros.nodes.cores import RobotCore

    vq, robot = loaded
    core = RobotCore(vq, robot)
    acted: list[tuple[int, int]] = []
    for episode, step, bits, payload in messages:
        before = (core.episode, core.last_step, core.episodes_seen, core.bridged_steps)
        why = core.reason(episode, step, bits, len(payload))
        if why is not None:
            kind, text = why
            assert kind in REASONS and isinstance(text, str) and text
            assert (core.episode, core.last_step, core.episodes_seen, core.bridged_steps) == before
            if kind in ("bits_out_of_range", "payload_length"):
                with pytest.raises(wire.PayloadError):
                    wire.unpack(payload, bits)
            continue
        r = core.receive(episode, step, bits, payload)
        assert (r.episode, r.step, r.codebook_bits) == (episode, step, bits)
        assert r.action in (0, 1) and 0.0 <= r.prob_right <= 1.0 and math.isfinite(r.value)
        new_episode = episode != before[0]
        gap = step if new_episode else step - before[1] - 1
        assert gap >= 0 and (core.episode, core.last_step) == (episode, step)
        assert core.episodes_seen == before[2] + int(new_episode)
        assert core.bridged_steps == before[3] + gap
        acted.append((episode, step))
    # What was acted on is strictly increasing in (episode, step).
    assert acted == sorted(set(acted))


# -- malformed files given to the CLI --------------------------------------------------------

@pytest.fixture(scope="module")
def cli() -> typer.Typer:
    from dfc_ros.eval.commands import register as register_eval
    from dfc_ros.nodes.commands import register as register_nodes
    from dfc_ros.train.commands import register as register_train

    app = typer.Typer(pretty_exceptions_enable=False)
    register_nodes(app)
    register_train(app)
    register_eval(app)
    return app


def _invoke(app: typer.Typer, args: list[str]) -> tuple[int, str]:
    res = CliRunner().invoke(app, args, env={"COLUMNS": "400"})
    assert res.exception is None or isinstance(res.exception, SystemExit), (args, repr(res.exception))
    assert "Traceback" not in res.output, (args, res.output)
    return res.exit_code, res.output


def _one_line_error(app: typer.Typer, args: list[str], needle: str = "") -> str:
    code, out = _invoke(app, args)
    lines = [ln for ln in out.splitlines() if ln.strip()]
    assert code != 0, (args, out)
    assert len(lines) == 1, (args, out)
    assert "error" in out.lower() and needle in out, (args, out)
    return out


class _Evil:
    """Unpickling this creates a file: proof that a checkpoint was unpickled."""

    def __init__(self, marker: Path) -> None:
        self.marker = marker

    def __reduce__(self) -> tuple[Any, ...]:
        return (Path.touch, (self.marker,))


@pytest.fixture(scope="module")
def bad_files(tmp_path_factory: pytest.TempPathFactory, models: dict[str, Path]) -> dict[str, Path]:
    import torch

    from dfc_ros.bag.writer import BagWriter
    from dfc_ros.nodes.qos import TYPE_ACTION, TYPE_FEATURES

    d = tmp_path_factory.mktemp("bad")
    f = {"marker": d / "UNPICKLED"}
    # Bags.
    good = d / "good.mcap"
    with BagWriter(good, chunk_size=2048, flush_interval_s=None) as w:
        w.add_topic(TOPIC_FEATURES, TYPE_FEATURES)
        w.add_topic(TOPIC_ACTION, TYPE_ACTION)
        for i in range(200):
            w.write_msg(TOPIC_FEATURES, {"header": {"stamp": {"sec": 1, "nanosec": i}, "frame_id": ""},
                                         "episode": 0, "step": i, "codebook_bits": 0, "payload": b""},
                        1_000 + i)
    data = good.read_bytes()
    f["good_bag"] = good
    for name, blob in {"text_bag": b"this is not a bag\n" * 10, "empty_bag": b"",
                       "magic_only_bag": data[:8], "header_cut_bag": data[:20],
                       "half_bag": data[: len(data) // 2]}.items():
        (d / f"{name}.mcap").write_bytes(blob)
        f[name] = d / f"{name}.mcap"
    from mcap.reader import make_reader

    with open(good, "rb") as fh:
        chunk = make_reader(fh).get_summary().chunk_indexes[0]  # type: ignore[union-attr]
    flipped = bytearray(data)
    flipped[chunk.chunk_start_offset + chunk.chunk_length // 2] ^= 0xFF  # inside the compressed data
    f["flipped_bag"] = d / "flipped_bag.mcap"
    f["flipped_bag"].write_bytes(bytes(flipped))
    # Model files (checkpoint names without suffix, as the CLI takes them).
    weights = checkpoint.weights_path(models["robot"]).read_bytes()
    for name, blob in {"pickle_model": pickle.dumps({"net.weight": _Evil(f["marker"])}),
                       "garbage_model": b"\x08\x00\x00\x00\x00\x00\x00\x00{garbage}" + bytes(100),
                       "truncated_model": weights[: len(weights) // 2],
                       "empty_model": b""}.items():
        (d / f"{name}.safetensors").write_bytes(blob)
        f[name] = d / name
    torch.save({"net.weight": torch.zeros(3)}, d / "torch_model.safetensors")  # a zip of pickles
    f["torch_model"] = d / "torch_model"
    (d / "badmeta_model.safetensors").write_bytes(weights)
    (d / "badmeta_model.json").write_text("{not json")
    f["badmeta_model"] = d / "badmeta_model"
    f["wrong_model"] = models["observer"]  # a valid checkpoint of another network
    return f


BAD_BAGS = ["text_bag", "empty_bag", "flipped_bag"]
BAD_MODELS = ["pickle_model", "torch_model", "garbage_model", "truncated_model", "empty_model",
              "badmeta_model"]


def test_bag_commands_on_malformed_bags(cli: typer.Typer, bad_files: dict[str, Path],
                                        models: dict[str, Path], tmp_path: Path) -> None:
    for name in BAD_BAGS:
        bag = str(bad_files[name])
        _one_line_error(cli, ["bag", "info", bag])
        _one_line_error(cli, ["replay-robot", bag, "--robot", str(models["robot"]),
                              "--vqvae", str(models["vqvae"])])
        if name != "flipped_bag":  # not MCAP at all: recover refuses too
            _one_line_error(cli, ["bag", "recover", bag, "-o", str(tmp_path / f"{name}.out.mcap")],
                            "not an MCAP file")
    _one_line_error(cli, ["bag", "info", str(tmp_path / "missing.mcap")], "no such file")
    _one_line_error(cli, ["bag", "recover", str(tmp_path / "missing.mcap")], "no such file")
    _one_line_error(cli, ["bag", "recover", str(bad_files["good_bag"]), "-o", str(bad_files["good_bag"])],
                    "overwrite")
    # Truncated but with its start intact: read as far as the complete chunks go.
    for name in ("magic_only_bag", "header_cut_bag", "half_bag", "flipped_bag"):
        out = tmp_path / f"{name}.recovered.mcap"
        code, text = _invoke(cli, ["bag", "recover", str(bad_files[name]), "-o", str(out)])
        assert code == 0, text
        code, text = _invoke(cli, ["bag", "info", str(out), "--json"])
        assert code == 0 and '"complete": true' in text, text
    code, text = _invoke(cli, ["bag", "info", str(bad_files["half_bag"])])
    assert code == 0 and "TRUNCATED" in text, text


def test_model_commands_reject_malformed_checkpoints(cli: typer.Typer, bad_files: dict[str, Path],
                                                     models: dict[str, Path]) -> None:
    bag = str(bad_files["good_bag"])
    for name in [*BAD_MODELS, "wrong_model"]:
        bad = str(bad_files[name])
        _one_line_error(cli, ["replay-robot", bag, "--robot", bad, "--vqvae", str(models["vqvae"])])
        _one_line_error(cli, ["replay-robot", bag, "--robot", str(models["robot"]), "--vqvae", bad])
        if name == "wrong_model":
            continue  # a valid observer; in dfc run a valid file of the wrong network fails in its node
        _one_line_error(cli, ["eval", "--observer", bad, "--episodes", "1"])
        # dfc run checks every checkpoint before it starts a process.
        for flag, other in (("--robot-path", "--observer-path"), ("--observer-path", "--robot-path")):
            _one_line_error(cli, ["run", "--vqvae-path", str(models["vqvae"]), flag, bad,
                                  other, str(models["robot" if other == "--robot-path" else "observer"]),
                                  "--no-bag", "--timeout", "5"], "checkpoint")
    assert not bad_files["marker"].exists(), "a checkpoint was unpickled"


def test_evaluate_rejects_a_malformed_observer(bad_files: dict[str, Path], models: dict[str, Path]) -> None:
    """`dfc eval` always uses the shipped robot; with the test's models, the observer file
    itself is what is refused (before any episode runs)."""
    from dfc_ros.eval.evaluate import EvalConfig, evaluate

    for name in BAD_MODELS:
        cfg = EvalConfig(episodes=1, psnr=False, vqvae=str(models["vqvae"]), robot=str(models["robot"]),
                         observer=str(bad_files[name]), threads=1)
        with pytest.raises(checkpoint.CheckpointError, match=name):
            evaluate(cfg)
    assert not bad_files["marker"].exists()


def test_real_cli_processes_fail_in_one_line(bad_files: dict[str, Path], models: dict[str, Path]) -> None:
    """The same through the installed entry point in a child process: exit code, stderr."""
    cases = [
        (["bag", "info", str(bad_files["text_bag"])], 2),
        (["replay-robot", str(bad_files["good_bag"]), "--robot", str(bad_files["pickle_model"]),
          "--vqvae", str(models["vqvae"])], 2),
        (["run", "--vqvae-path", str(models["vqvae"]), "--robot-path", str(bad_files["truncated_model"]),
          "--observer-path", str(models["observer"]), "--no-bag"], 2),
    ]
    for args, code in cases:
        p = subprocess.run([sys.executable, "-m", "dfc_ros.cli", *args], capture_output=True, text=True,
                           timeout=120)
        out = p.stdout + p.stderr
        assert p.returncode == code, (args, out)
        assert "Traceback" not in out and len(out.strip().splitlines()) == 1, (args, out)
    assert not bad_files["marker"].exists()
