"""The robot node as a real process over real DDS (loopback, own domain): malformed Features
rejected with a reason and counted while valid ones keep being answered; the robot never
subscribes to the true state. Plus the plain per-step classes the nodes are shells over."""

from __future__ import annotations

import json
import signal
import subprocess
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import torch

from dfc_ros import checkpoint
from dfc_ros.agents.observer import Observer, ObserverRuntime, ObserverSpec, StaticObserver
from dfc_ros.agents.robot import Robot, RobotSpec
from dfc_ros.codec import wire
from dfc_ros.codec.vqvae import VQVAE
from dfc_ros.nodes.common import child_env
from dfc_ros.nodes.qos import TOPIC_ACTION, TOPIC_FEATURES, TOPIC_SIM_STATE, qos_profile

MATCH_TIMEOUT_S = 30.0


@pytest.fixture(scope="module")
def tiny_models(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    """Random-weight models (the plumbing does not need trained ones)."""
    d = tmp_path_factory.mktemp("models")
    torch.manual_seed(0)
    paths = {"vqvae": d / "vqvae", "robot": d / "robot_robust", "observer": d / "observer_C"}
    checkpoint.save(VQVAE(), paths["vqvae"], {})
    checkpoint.save(Robot(RobotSpec("robust")), paths["robot"], RobotSpec("robust"))
    checkpoint.save(Observer(ObserverSpec("C", 0.1)), paths["observer"], ObserverSpec("C", 0.1))
    return paths


# -- plain per-step classes ------------------------------------------------------------------

def test_fused_step_matches_the_module_step() -> None:
    """The nodes' fused actor-critic step (input norm folded in, one gate matmul) gives the
    module's logits, value and LSTM state over a run of steps, at batch 1 and 5."""
    from dfc_ros.agents.recurrent import FusedStep, RecurrentActorCritic

    torch.manual_seed(0)
    net = RecurrentActorCritic(75, 7).eval()
    net.trunk.set_input_norm(torch.rand(64) * 0.3, torch.rand(64) * 0.2 + 0.05)
    torch.nn.init.normal_(net.policy.weight)  # logits of a trained size, not the tiny init
    fused = FusedStep(net)
    for n in (1, 5):
        s_ref = s_fused = net.initial_state(n)
        with torch.inference_mode():
            for _ in range(20):
                x = torch.randn(n, 75)
                logits, value, s_ref = net.step(x, s_ref)
                f_logits, f_value, s_fused = fused(x, s_fused)
                assert torch.allclose(f_logits, logits, atol=1e-4) and torch.allclose(f_value, value, atol=1e-5)
                assert all(torch.allclose(a, b, atol=1e-5) for a, b in zip(s_fused, s_ref))


def test_observer_core_packs_what_it_chose(tiny_models: dict[str, Path]) -> None:
    from dfc_ros.nodes.cores import ObserverCore

    vq = VQVAE()
    checkpoint.load(vq, tiny_models["vqvae"])
    core = ObserverCore(vq, StaticObserver(3))
    bits, payload = core.step(0, 0, 0.1, 0.02, -1)
    assert bits == 3 and len(payload) == 3
    idx = wire.unpack(payload, 3)
    assert idx.min() >= 0 and idx.max() < 8
    policy = ObserverRuntime(Observer.load(tiny_models["observer"]))
    core = ObserverCore(vq, policy)
    for t in range(5):
        core.robot_acted(0, t - 1, t % 2) if t else None
        bits, payload = core.step(0, t, 0.01 * t, 0.0, (t - 1) % 2 if t else -1)
        assert 0 <= bits <= 6 and len(payload) == bits
    assert core.feedback_from_topic == 4 and core.feedback_from_state == 0


def test_robot_core_validation(tiny_models: dict[str, Path]) -> None:
    from dfc_ros.nodes.cores import RobotCore

    vq = VQVAE()
    checkpoint.load(vq, tiny_models["vqvae"])
    core = RobotCore(vq, Robot.load(tiny_models["robot"]))
    p3 = wire.pack(np.arange(8) % 8, 3)
    assert core.reason(0, 0, 3, 3) is None
    core.receive(0, 0, 3, p3)
    assert core.reason(0, 1, 7, 7)[0] == "bits_out_of_range"
    assert core.reason(0, 1, 3, 2)[0] == "payload_length"
    assert core.reason(0, 0, 3, 3)[0] == "out_of_order"
    assert core.reason(0, 600, 0, 0)[0] == "step_out_of_range"
    r = core.receive(0, 3, 0, b"")  # a gap of two steps is bridged as "no transmission"
    assert (r.step, r.codebook_bits, core.bridged_steps) == (3, 0, 2)
    core.receive(1, 0, 3, p3)  # a new episode resets the memory
    assert core.reason(0, 5, 3, 3)[0] == "stale_episode"
    assert core.episodes_seen == 2


def test_robot_core_recognises_a_restarted_sim(tiny_models: dict[str, Path]) -> None:
    """Step 0 of an old episode id is a new run when its stamp is newer than the last accepted
    message's (however soon the sim came back) or after a silent gap; an old message (older
    stamp, no gap) stays stale."""
    from dfc_ros.nodes.cores import RobotCore

    vq = VQVAE()
    checkpoint.load(vq, tiny_models["vqvae"])
    core = RobotCore(vq, Robot.load(tiny_models["robot"]), restart_gap_s=2.0)
    p3 = wire.pack(np.arange(8) % 8, 3)
    for ep in range(3):
        core.receive(ep, 0, 3, p3)
        core.receive(ep, 1, 3, p3)
    core.last_valid_t, core.last_valid_stamp_ns = 100.0, 5_000
    assert not core.check_restart(0, 0, 4_000, 100.1)  # a delayed old message
    assert not core.check_restart(2, 2, 6_000, 100.1)  # in order: no restart needed
    assert not core.check_restart(1, 3, 6_000, 100.1)  # not a step 0
    assert core.reason(0, 0, 3, 3)[0] == "stale_episode"
    assert core.check_restart(0, 0, 5_001, 100.1)  # the new sim, 0.1 s after the old one
    assert core.reason(0, 0, 3, 3) is None and core.restarts == 1
    core.receive(0, 0, 3, p3)
    core.receive(0, 1, 3, p3)
    core.last_valid_t, core.last_valid_stamp_ns = 100.0, 9_000
    core.episode = 4
    assert core.check_restart(0, 0, 1_000, 102.5)  # a clock behind, but a silent gap
    assert core.restarts == 2


# -- the robot node over DDS -----------------------------------------------------------------

def _wait(predicate: Callable[[], bool], timeout: float, proc: subprocess.Popen[bytes],
          spin: Callable[[], None], what: str) -> None:
    deadline = time.monotonic() + timeout
    while not predicate():
        if proc.poll() is not None:
            out, _ = proc.communicate()
            pytest.fail(f"robot exited early rc={proc.returncode}\n{out.decode()}")
        if time.monotonic() > deadline:
            pytest.fail(f"timed out waiting for {what}")
        spin()


def test_robot_node_rejects_malformed_features_and_never_sees_the_state(
    tmp_path: Path, ros_domain: int, python_exe: str, repo_root: Path, tiny_models: dict[str, Path]
) -> None:
    import rclpy
    from dfc_msgs.msg import Action, Features
    from rclpy.context import Context
    from rclpy.duration import Duration
    from rclpy.executors import SingleThreadedExecutor
    from rclpy.signals import SignalHandlerOptions

    stats_path = tmp_path / "robot.json"
    proc = subprocess.Popen(
        [python_exe, "-m", "dfc_ros.nodes.robot_node", "--domain-id", str(ros_domain),
         "--vqvae-path", str(tiny_models["vqvae"]), "--robot-path", str(tiny_models["robot"]),
         "--action-subscribers", "test_peer", "--stats-json", str(stats_path)],
        cwd=repo_root, env=child_env(ros_domain), stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
    )
    ctx = Context()
    rclpy.init(context=ctx, domain_id=ros_domain, signal_handler_options=SignalHandlerOptions.NO)
    actions: list[Any] = []
    try:
        node = rclpy.create_node("test_peer", context=ctx)
        executor = SingleThreadedExecutor(context=ctx)
        executor.add_node(node)
        spin = lambda: executor.spin_once(timeout_sec=0.02)  # noqa: E731
        pub = node.create_publisher(Features, TOPIC_FEATURES, qos_profile())
        node.create_subscription(Action, TOPIC_ACTION, actions.append, qos_profile())
        # The robot subscribes to features only after its action publisher matched us.
        _wait(lambda: pub.get_subscription_count() > 0, MATCH_TIMEOUT_S, proc, spin, "the robot")

        # Graph check: the robot's only subscription is the features topic.
        subs = dict(node.get_subscriber_names_and_types_by_node("dfc_robot", "/"))
        assert TOPIC_FEATURES in subs
        assert TOPIC_SIM_STATE not in subs, subs
        assert all(not t.endswith("sim_state") for t in subs), subs
        pubs = dict(node.get_publisher_names_and_types_by_node("dfc_robot", "/"))
        assert TOPIC_ACTION in pubs

        def features(episode: int, step: int, bits: int, payload: bytes) -> Features:
            m = Features(episode=episode, step=step, codebook_bits=bits)
            m.payload = payload
            return m

        good = lambda s: features(0, s, 3, wire.pack(np.arange(8) % 8, 3))  # noqa: E731
        sequence = [
            (good(0), True),
            (features(0, 1, 3, b"\x00\x01"), False),  # payload one byte short for 3 bits
            (features(0, 1, 7, bytes(7)), False),  # 7 bits per feature does not exist
            (good(1), True),
            (good(0), False),  # out of order (step 0 after step 1)
            (good(1), False),  # duplicate
            (features(0, 2, 0, b""), True),  # an explicit "no transmission" is valid
            (good(3), True),
        ]
        expected_steps = []
        for msg, valid in sequence:
            pub.publish(msg)
            if valid:
                expected_steps.append(msg.step)
                n = len(expected_steps)
                _wait(lambda n=n: len(actions) >= n, 10.0, proc, spin, f"action {n}")
        assert pub.wait_for_all_acked(Duration(seconds=5))
        # Let any (wrong) extra action arrive before judging.
        end = time.monotonic() + 0.3
        while time.monotonic() < end:
            spin()
        assert [(a.episode, a.step) for a in actions] == [(0, s) for s in expected_steps]
        assert [a.codebook_bits for a in actions] == [3, 3, 0, 3]
        assert all(a.action in (0, 1) and 0.0 <= a.prob_right <= 1.0 for a in actions)
        proc.send_signal(signal.SIGTERM)
        out, _ = proc.communicate(timeout=30)
        executor.shutdown()
        node.destroy_node()
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.communicate()
        ctx.try_shutdown()

    text = out.decode()
    assert proc.returncode == 0, text
    assert "Traceback" not in text, text
    assert "rejected Features message" in text, text
    stats = json.loads(stats_path.read_text())
    assert stats["rejected_messages"] == 4
    assert stats["rejected_by_reason"] == {"payload_length": 1, "bits_out_of_range": 1, "out_of_order": 2}
    assert stats["actions"] == 4
    assert stats["received"][TOPIC_FEATURES]["messages"] == len(sequence)
    assert stats["sent"][TOPIC_ACTION]["messages"] == 4


def test_node_reports_missing_model_in_one_line(python_exe: str, repo_root: Path, tmp_path: Path,
                                               ros_domain: int) -> None:
    proc = subprocess.run(
        [python_exe, "-m", "dfc_ros.nodes.robot_node", "--domain-id", str(ros_domain),
         "--vqvae-path", str(tmp_path / "nope"), "--robot-path", str(tmp_path / "nope")],
        cwd=repo_root, env=child_env(ros_domain), capture_output=True, timeout=60,
    )
    assert proc.returncode == 2
    err = proc.stderr.decode()
    assert "Traceback" not in err and "checkpoint not found" in err, err


@pytest.mark.parametrize("module", ["sim_node", "observer_node", "robot_node", "channel_node", "recorder_node",
                                    "viewer_node", "live_node"])
def test_every_node_prints_its_help(module: str) -> None:
    """``dfc-<node> --help``: the node's short summary and one line per parameter (argparse
    formats help texts with %, so a parameter's help may not break it), exit 0."""
    import importlib

    node = importlib.import_module(f"dfc_ros.nodes.{module}")
    cls = next(v for v in vars(node).values() if isinstance(v, type) and v.__module__ == node.__name__
               and hasattr(v, "PARAMETERS") and hasattr(v, "SUMMARY"))
    from dfc_ros.nodes.process import parse_node_args

    with pytest.raises(SystemExit) as done:
        parse_node_args(cls.PROG, cls.SUMMARY, cls.PARAMETERS, ["--help"])
    assert done.value.code == 0


@pytest.mark.parametrize("kind", ["single", "events"])
def test_message_info_callbacks_work_under_either_executor(ros_domain: int, kind: str) -> None:
    """``WithMessageInfo`` (the recorder's raw callbacks): under both rclpy executors the callback
    gets the serialized message and its info (publication sequence numbers 1, 2, ...); a plain
    two-argument callback fails under the EventsExecutor of these wheels (why the wrapper exists)."""
    import rclpy
    from dfc_msgs.msg import Action
    from rclpy.context import Context
    from rclpy.signals import SignalHandlerOptions

    from dfc_ros.nodes.common import WithMessageInfo, make_executor

    ctx = Context()
    rclpy.init(context=ctx, domain_id=ros_domain, signal_handler_options=SignalHandlerOptions.NO)
    try:
        node = rclpy.create_node("info_peer", context=ctx)
        got: list[tuple[bytes, dict[str, Any]]] = []
        node.create_subscription(Action, "/info_test", WithMessageInfo(lambda m, i: got.append((m, i))),
                                 qos_profile(), raw=True)
        pub = node.create_publisher(Action, "/info_test", qos_profile())
        executor = make_executor(ctx, kind)
        executor.add_node(node)
        end = time.monotonic() + 10
        while time.monotonic() < end and pub.get_subscription_count() == 0:
            executor.spin_once(timeout_sec=0.05)
        for step in range(3):
            pub.publish(Action(episode=0, step=step, action=1))
        while time.monotonic() < end and len(got) < 3:
            executor.spin_once(timeout_sec=0.05)
        assert [type(m) for m, _ in got] == [bytes] * 3
        assert [i["publication_sequence_number"] for _, i in got] == [1, 2, 3]
        assert all(i["source_timestamp"] > 0 for _, i in got)
        if kind == "events":  # the wheels' behaviour the wrapper works around
            node.create_subscription(Action, "/info_test2", lambda m, i: None, qos_profile(), raw=True)
            pub2 = node.create_publisher(Action, "/info_test2", qos_profile())
            while time.monotonic() < end and pub2.get_subscription_count() == 0:
                executor.spin_once(timeout_sec=0.05)
            pub2.publish(Action(episode=0, step=0, action=1))
            with pytest.raises(Exception):  # noqa: B017, PT011 - SystemError here; any error will do
                while time.monotonic() < end:
                    executor.spin_once(timeout_sec=0.05)
        executor.shutdown()
        node.destroy_node()
    finally:
        rclpy.shutdown(context=ctx)
