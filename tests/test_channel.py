"""The lossy/late channel: the relay's decisions, the in-process erasure model, and the relay as
a fifth real process between observer and robot (lockstep and real time), read back from the bag."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch
from conftest import next_domain_id
from node_procs import make_tiny_models
from rosbags.highlevel import AnyReader

from dfc_ros.agents.observer import StaticObserver
from dfc_ros.agents.robot import Robot, RobotSpec
from dfc_ros.codec.vqvae import VQVAE
from dfc_ros.envs.system import RemoteSystem
from dfc_ros.nodes.cores import ChannelCore, check_channel
from dfc_ros.nodes.qos import TOPIC_FEATURES, TOPIC_FEATURES_RX


def test_channel_core_erasure_rate_and_delays():
    core = ChannelCore(loss=0.3, delay_ms=5.0, jitter_ms=2.0, seed=0, lockstep=True)
    erased = sum(core.erase(e, t, 4) for e in range(100) for t in range(100))
    assert 2800 < erased < 3200  # binomial(10000, 0.3): sd 46
    assert not any(core.erase(0, t, 0) for t in range(1000))  # "nothing sent" markers pass
    delays = np.array([core.delay() for _ in range(1000)])
    assert delays.min() >= 0.005 and delays.max() <= 0.007 and delays.std() > 1e-4
    assert core.erased == erased and core.passed == 10_000 - erased + 1000


@pytest.mark.parametrize("loss, delay, jitter", [(-0.1, 0, 0), (1.5, 0, 0), (0.1, -1, 0), (0.1, 0, -2)])
def test_check_channel_rejects_bad_settings(loss, delay, jitter):
    with pytest.raises(ValueError):
        check_channel(loss, delay, jitter)


def _system(**kwargs) -> RemoteSystem:
    torch.manual_seed(0)
    return RemoteSystem(6, seed=3, vqvae=VQVAE(), robot=Robot(RobotSpec("robust")), **kwargs)


def test_in_process_erasures():
    for loss, expect in ((0.0, 6), (1.0, 0)):
        system = _system(loss=loss)
        chooser = StaticObserver(6, 6)
        for _ in range(3):
            res = system.transmit(chooser.choose(system.observe()))
            assert (res.bits == 6).all()
            assert (res.delivered_bits == expect).all()
    # Whatever is sent, at loss 1 the robot side gets nothing.
    lossless, erased = _system(loss=0.0), _system(loss=1.0)
    for _ in range(4):
        lossless.observe(), erased.observe()
        a, b = lossless.transmit(np.full(6, 3)), erased.transmit(np.full(6, 3))
        assert (a.delivered_bits == 3).all() and (b.delivered_bits == 0).all()
    with pytest.raises(ValueError):
        _system(loss=1.5)


def _features_bits(bag: Path) -> dict[str, list[int]]:
    from rosbags.typesys import Stores, get_typestore

    out: dict[str, list[int]] = {TOPIC_FEATURES: [], TOPIC_FEATURES_RX: []}
    with AnyReader([bag], default_typestore=get_typestore(Stores.ROS2_JAZZY)) as reader:
        conns = [c for c in reader.connections if c.topic in out]
        for conn, _t, raw in reader.messages(connections=conns):
            out[conn.topic].append(int(reader.deserialize(raw, conn.msgtype).codebook_bits))
    return out


@pytest.mark.parametrize("mode", ["lockstep", "realtime"])
def test_run_through_lossy_late_relay(tmp_path: Path, mode: str):
    from dfc_ros.nodes.launch import run_system

    models = make_tiny_models(tmp_path / "models")
    # Real time: 4 episodes (~40 steps, 0.8 s); with 2, a node starved for a few hundred ms at
    # the start (a loaded machine) left the relay nothing to count.
    episodes = 2 if mode == "lockstep" else 4
    summary = run_system(
        episodes=episodes, mode=mode, static_bits=6, bag=tmp_path / "run.mcap", seed=5, domain_id=next_domain_id(),
        vqvae_path=models["vqvae"], robot_path=models["robot"], workdir=tmp_path / "work", timeout_s=120,
        print_summary=False, channel_loss=0.4, channel_delay_ms=2.0, channel_jitter_ms=3.0, channel_seed=1)
    assert summary["ok"] and summary["episodes"] == episodes, summary["error"]
    assert all(c == 0 for c in summary["exit_codes"].values()), summary["exit_codes"]
    ch = summary["channel"]
    bits = _features_bits(tmp_path / "run.mcap")
    sent, rx = bits[TOPIC_FEATURES], bits[TOPIC_FEATURES_RX]
    assert len(sent) == summary["topics"][TOPIC_FEATURES]["messages"] > 0
    assert ch["erased"] + ch["passed"] == len(sent)
    assert 0 < ch["erased"] < len(sent)  # 40 % of a few dozen messages
    assert ch["held_ms"]["p50"] >= 2.0  # the delay is real
    if mode == "lockstep":
        # Every step still reaches the robot: an erasure arrives as a bits-0 message.
        assert len(rx) == len(sent) == summary["steps"]
        assert rx.count(0) == ch["erased"] and all(b == 6 for b in sent)
        # The robot reports each erasure (its Action's codebook_bits 0) and the observer takes
        # it as feedback before its next choice: every one but an episode's last step's.
        lost = json.loads((tmp_path / "work" / "observer.json").read_text())["messages_reported_lost"]
        assert ch["erased"] - episodes <= lost <= ch["erased"]
    else:
        assert len(rx) == len(sent) - ch["erased"] and all(b == 6 for b in rx)
    robot = summary["received"]["robot"]
    assert robot[TOPIC_FEATURES_RX]["messages"] == len(rx)
    if mode == "lockstep":
        assert summary["rejected_messages"] == 0
    else:
        # Jitter may reorder messages held together (a relay starved for a few steps receives
        # them at once); the robot rejects the stale ones, as documented, and nothing else.
        reasons = json.loads((tmp_path / "work" / "robot.json").read_text())["rejected_by_reason"]
        assert set(reasons) <= {"stale_episode", "out_of_order"}, reasons
        assert sum(reasons.values()) == summary["rejected_messages"] < len(rx)
