"""The action baselines (Level C's lower bound, agents/observer.py: ActionObserver): the observer
sends the robot's action (1 bit) every step or only when it changes, the robot side applies it
or repeats its last one; their messages' bytes from the real serializer."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from dfc_ros import checkpoint, models_registry
from dfc_ros.agents.observer import ActionObserver, StaticObserver
from dfc_ros.agents.robot import ActionReceiver, Robot, RobotSpec
from dfc_ros.codec import wire
from dfc_ros.codec.vqvae import VQVAE, load_vqvae
from dfc_ros.envs.system import RemoteSystem
from dfc_ros.eval import message_bytes
from dfc_ros.eval.evaluate import run_episodes


def test_robot_side_applies_or_repeats():
    rx = ActionReceiver(3)
    assert rx.act(np.array([False, False, False]), np.array([1, 1, 1])).tolist() == [0, 0, 0]  # nothing yet: left
    assert rx.act(np.array([True, True, False]), np.array([1, 0, 1])).tolist() == [1, 0, 0]
    assert rx.act(np.array([False, True, False]), np.array([0, 1, 0])).tolist() == [1, 1, 0]  # silence repeats
    rx.reset(np.array([True, False, False]))
    assert rx.act(np.zeros(3, bool), np.zeros(3, np.int64)).tolist() == [0, 1, 0]


def test_action_payload_is_one_bit_in_one_byte():
    assert [wire.pack_action(a) for a in (0, 1)] == [b"\x00", b"\x80"]
    assert [wire.unpack_action(wire.pack_action(a)) for a in (0, 1)] == [0, 1]
    for bad in (b"", b"\x01", b"\x80\x00"):
        with pytest.raises(wire.PayloadError):
            wire.unpack_action(bad)
    with pytest.raises(wire.PayloadError):
        wire.pack_action(2)


def _untrained(n: int, seed: int, loss: float = 0.0) -> tuple[Robot, RemoteSystem]:
    torch.manual_seed(0)
    robot = Robot(RobotSpec("robust"))
    system = RemoteSystem(n, seed=seed, vqvae=VQVAE(), robot=robot, loss=loss)
    mean, std = system.link.feature_stats(n=64)
    robot.net.trunk.set_input_norm(mean, std * 0.01)  # an untrained robot whose action follows its input
    return robot, system


@pytest.mark.parametrize("on_change", [False, True])
def test_sends_the_replicas_action_and_the_robot_applies_it(on_change):
    n = 4
    robot, system = _untrained(n, seed=3)
    obs = ActionObserver(robot, system.link, n, on_change=on_change)
    last_sent = np.full(n, -1)
    switches = 0
    for _ in range(40):
        send, action = obs.command(system.observe())
        res = system.transmit_action(send, action)
        expect = action != last_sent if on_change else np.ones(n, bool)
        assert send.tolist() == expect.tolist()
        last_sent = np.where(send, action, last_sent)
        assert res.action.tolist() == action.tolist()  # lossless: the robot does what the replica does
        assert res.message_bits.tolist() == send.astype(float).tolist()  # exactly 1 bit a message, 0 on silence
        assert res.payload_bytes.tolist() == send.astype(float).tolist()  # in one byte
        assert res.psnr_db is None and res.state_mse is None
        switches += int((send & (last_sent != -1)).sum())
        if res.done.any():
            obs.reset(torch.as_tensor(res.done))
            last_sent[res.done] = -1
    if on_change:
        assert 0 < switches < 40 * n  # it sent some changes and stayed silent on some steps


def test_lost_action_leaves_the_robot_repeating():
    n = 6
    robot, system = _untrained(n, seed=5, loss=0.5)
    obs = ActionObserver(robot, system.link, n)
    held = np.zeros(n, np.int64)
    lost = 0
    for _ in range(30):
        send, action = obs.command(system.observe())
        res = system.transmit_action(send, action)
        got = res.delivered_bits > 0
        held = np.where(got, action, held)
        assert res.action.tolist() == held.tolist()
        assert res.bits.tolist() == [1] * n  # paid for whether or not it arrived
        lost += int((~got).sum())
        held[res.done] = 0
        if res.done.any():
            obs.reset(torch.as_tensor(res.done))
    assert 0 < lost < 30 * n


def test_cdr_bytes_from_the_real_serializer():
    """The sizes eval reports are what rclpy serializes (and the nodes count: padded to 4)."""
    from dfc_msgs.msg import Features
    from rclpy.serialization import serialize_message

    from dfc_ros.bag.traffic import wire_size

    def rclpy_bytes(bits: int, payload: bytes) -> int:
        m = Features()
        m.header.stamp.sec, m.header.stamp.nanosec = 1_766_000_000, 5
        m.episode, m.step, m.codebook_bits, m.payload = 3, 9, bits, payload
        return wire_size(serialize_message(m))

    for v in range(7):
        assert message_bytes.features_bytes(v) == rclpy_bytes(v, bytes(v))
    assert message_bytes.action_bytes() == rclpy_bytes(0, wire.pack_action(1))
    # an action message weighs what a 1-bit codebook's does: the header is most of it
    assert message_bytes.action_bytes() == message_bytes.features_bytes(1) > message_bytes.features_bytes(0)
    per_step = message_bytes.action_cdr_bytes_per_step(0.25)
    assert per_step["realtime"] == pytest.approx(0.25 * message_bytes.action_bytes())
    assert per_step["lockstep"] == pytest.approx(per_step["realtime"] + 0.75 * message_bytes.features_bytes(0))


SHIPPED_ROBOT = models_registry.robot_path("robust")


@pytest.mark.skipif(not checkpoint.exists(SHIPPED_ROBOT), reason="shipped robust robot missing")
def test_shipped_models_short_episodes():
    """With the shipped VQ-VAE and robust robot, two 60-step episodes: sending the action every
    step is the static 6-bit run action for action at 1 bit a step; on-change keeps every action
    and sends on fewer steps."""
    checkpoint.set_threads(1)
    vq = load_vqvae(models_registry.vqvae_path())
    robot = Robot.load(SHIPPED_ROBOT)

    def run(make):
        system = RemoteSystem(2, seed=10_000, vqvae=vq, robot=robot)
        system.env.max_steps = 60
        actions = []
        orig = system.env.step

        def step(a):
            actions.append(np.asarray(a).copy())
            return orig(a)

        system.env.step = step  # type: ignore[method-assign]
        return run_episodes(system, make(system), 2), np.stack(actions)

    six, six_actions = run(lambda s: StaticObserver(6, 2))
    every, every_actions = run(lambda s: ActionObserver(robot, s.link, 2))
    change, change_actions = run(lambda s: ActionObserver(robot, s.link, 2, on_change=True))
    assert six.length.tolist() == every.length.tolist() == change.length.tolist() == [60, 60]
    assert np.array_equal(six_actions, every_actions) and np.array_equal(six_actions, change_actions)
    assert every.sums["bits"] == every.steps == 120 and every.sums["bytes"] == 120
    assert every.hist[1] == 120
    switches = int((np.diff(six_actions, axis=0) != 0).sum()) + 2  # + the first step of each episode
    assert change.sums["bits"] == change.hist[1] == switches < 120
    assert six.sums["bits"] == 8 * 6 * 120  # the static run's for comparison: 48 bits a step
