"""Checkpoint selection in training: observers and robots validate their greedy policy on
fixed validation episodes and save the best-scoring weights, not the last."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch

from dfc_ros import checkpoint
from dfc_ros.agents.observer import Observer
from dfc_ros.agents.robot import Robot, RobotSpec
from dfc_ros.codec.vqvae import VQVAE
from dfc_ros.envs.system import StepResult
from dfc_ros.eval.evaluate import EpisodeSums
from dfc_ros.train import observer as observer_train
from dfc_ros.train import robot as robot_train
from dfc_ros.train.ppo import PPOConfig

PPO = dict(num_envs=4, num_steps=16)


def _models(tmp_path: Path) -> tuple[VQVAE, Robot]:
    torch.manual_seed(0)
    vq, robot = VQVAE(), Robot(RobotSpec("robust"))
    checkpoint.save(vq, tmp_path / "vqvae", {})
    checkpoint.save(robot, tmp_path / "robot_robust", robot.spec)
    return vq, robot


def _scripted(monkeypatch: pytest.MonkeyPatch, module, net_of, scores: list[float], key: str) -> list[dict]:
    """Replace ``module.validate`` by the real one whose score is replaced by the next of
    ``scores``; record the weights each call saw."""
    real = module.validate
    seen: list[dict] = []

    def validate(cfg, model, *args):
        v = real(cfg, model, *args)
        seen.append({k: t.clone() for k, t in net_of(model).state_dict().items()})
        return {**v, key: scores[len(seen) - 1]}

    monkeypatch.setattr(module, "validate", validate)
    return seen


def _same(a: dict, b: dict) -> bool:
    return all(torch.equal(a[k], b[k]) for k in a)


def test_validation_score_is_each_levels_objective() -> None:
    run = EpisodeSums(length=np.array([10, 30]), steps=40, hist=np.zeros(7), with_psnr=True,
                      sums={"reward": 24.0, "bytes": 80.0, "psnr": 800.0, "mse": 2.0},
                      psnr_sum=np.array([200.0, 600.0]), psnr_steps=np.array([10, 30]))
    assert observer_train.validation_score("C", 0.1, run) == pytest.approx((24.0 - 8.0) / 2)  # per episode
    assert observer_train.validation_score("A", 0.1, run) == pytest.approx((800.0 - 8.0) / 40)  # per step
    assert observer_train.validation_score("B", 0.01, run) == pytest.approx((-2.0 - 0.8) / 40)
    # With Level B's survival reward, the return per episode: a fall costs the steps it cuts off.
    assert observer_train.validation_score("B", 0.01, run, 0.1) == pytest.approx((-2.0 + 0.1 * 40 - 0.8) / 2)
    short = EpisodeSums(length=np.array([5, 5]), steps=10, hist=np.zeros(7), with_psnr=True,
                        sums={"reward": 6.0, "bytes": 0.0, "psnr": 200.0, "mse": 0.1},
                        psnr_sum=np.array([100.0, 100.0]), psnr_steps=np.array([5, 5]))
    assert observer_train.validation_score("B", 0.01, short) > observer_train.validation_score("B", 0.01, run)
    assert observer_train.validation_score("B", 0.01, short, 0.1) < observer_train.validation_score("B", 0.01, run, 0.1)


def test_level_b_reward_pays_for_each_step_the_episode_goes_on() -> None:
    cfg = observer_train.ObserverConfig(level="B")
    assert observer_train.survival_reward(cfg) == observer_train.DEFAULT_SURVIVAL["B"] > 0
    assert observer_train.survival_reward(observer_train.ObserverConfig(level="B", survival=0.0)) == 0.0
    assert observer_train.survival_reward(observer_train.ObserverConfig(level="A")) == 0.0
    assert observer_train.survival_reward(observer_train.ObserverConfig(level="C")) == 0.0
    z = np.zeros(2)
    res = StepResult(bits=np.array([2, 0]), delivered_bits=np.array([2, 0]), state=np.zeros((2, 4)), action=z,
                     prob_right=z, reward=z, terminated=z.astype(bool), truncated=z.astype(bool), psnr_db=None,
                     state_mse=np.array([0.02, 0.05]), payload_bytes=np.array([2.0, 0.0]))
    r = observer_train.level_reward("B", res, 0.01, observer_train.survival_reward(cfg))
    np.testing.assert_allclose(r, [0.1 - 0.02 - 0.02, 0.1 - 0.05])


def test_observer_saves_its_best_validated_weights(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    vq, robot = _models(tmp_path)
    cfg = observer_train.ObserverConfig(
        level="C", beta=0.05, total_steps=4 * 4 * 16, select_every=1, select_episodes=3, threads=1,
        vqvae=str(tmp_path / "vqvae"), robot_path=str(tmp_path / "robot_robust"), out=str(tmp_path / "observer"),
        ppo=PPOConfig(**PPO))
    # The real validation is deterministic: the same weights score the same on the same episodes.
    fresh = Observer(observer_train.ObserverSpec("C", 0.05))
    assert observer_train.validate(cfg, fresh, robot, vq, None) == observer_train.validate(cfg, fresh, robot, vq, None)
    seen = _scripted(monkeypatch, observer_train, lambda o: o.net, [1.0, 3.0, 2.0, 0.5], "score")
    metrics = observer_train.train(cfg)
    assert len(seen) == 4 and not _same(seen[1], seen[3])  # training moved on after the best
    assert metrics["selected_update"] == 1 and metrics["validation_score"] == 3.0
    assert _same(Observer.load(tmp_path / "observer").net.state_dict(), seen[1])
    log = checkpoint.load_meta(tmp_path / "observer")["log"]
    assert [entry["validation"]["score"] for entry in log] == [1.0, 3.0, 2.0, 0.5]


def test_warm_started_observer_validates_from_the_end_of_imitation(tmp_path: Path,
                                                                   monkeypatch: pytest.MonkeyPatch) -> None:
    """A replica observer: the imitation phase's policies are no candidates, but the one it
    ends with is (PPO must beat it to be kept)."""
    _models(tmp_path)
    cfg = observer_train.ObserverConfig(
        level="C", beta=0.05, replica=True, imitate_steps=2 * 4 * 16, total_steps=5 * 4 * 16, select_every=2,
        select_episodes=2, threads=1, vqvae=str(tmp_path / "vqvae"), robot_path=str(tmp_path / "robot_robust"),
        out=str(tmp_path / "observer"), ppo=PPOConfig(**PPO))
    seen = _scripted(monkeypatch, observer_train, lambda o: o.net, [5.0, 1.0, 2.0], "score")
    metrics = observer_train.train(cfg)
    log = checkpoint.load_meta(tmp_path / "observer")["log"]
    # imitation's last, every 2nd, the last
    assert [entry["update"] for entry in log if "validation" in entry] == [1, 3, 4]
    assert metrics["selected_update"] == 1
    assert _same(Observer.load(tmp_path / "observer").net.state_dict(), seen[0])


def test_robot_saves_its_best_validated_weights(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    _models(tmp_path)
    cfg = robot_train.RobotConfig(
        variant="robust", total_steps=5 * 4 * 16, curriculum=0.4, select_every=1, select_episodes=2, threads=1,
        vqvae=str(tmp_path / "vqvae"), out=str(tmp_path / "robot"), ppo=PPOConfig(**PPO))
    seen = _scripted(monkeypatch, robot_train, lambda r: r.net, [7.0, 9.0, 8.0], "mean_len")
    metrics = robot_train.train(cfg)
    log = checkpoint.load_meta(tmp_path / "robot")["log"]
    # Only once the curriculum is over (difficulty 1 from update 2 of 5).
    assert [entry["update"] for entry in log if "validation" in entry] == [2, 3, 4]
    assert all(entry["validation"]["bits"] == 1 for entry in log if "validation" in entry)  # robust: 1-bit messages
    assert metrics["selected_update"] == 3 and metrics["validation_mean_len"] == 9.0
    assert _same(Robot.load(tmp_path / "robot").net.state_dict(), seen[1]) and not _same(seen[1], seen[2])


def test_robot_stops_at_a_validation_that_lasts_every_episode(tmp_path: Path,
                                                                monkeypatch: pytest.MonkeyPatch) -> None:
    """``stop_at_cap``: a validation at the episode cap can never be beaten (ties keep the
    earliest), so training ends there with those weights; off, it trains on and keeps the same."""
    from dfc_ros.sim.cartpole import MAX_STEPS

    _models(tmp_path)
    saved, real = {}, robot_train.validate
    for stop in (True, False):
        monkeypatch.setattr(robot_train, "validate", real)
        cfg = robot_train.RobotConfig(
            variant="robust", total_steps=6 * 4 * 16, curriculum=0.0, select_every=1, select_episodes=2, threads=1,
            stop_at_cap=stop, vqvae=str(tmp_path / "vqvae"), out=str(tmp_path / f"robot_{stop}"),
            ppo=PPOConfig(**PPO))
        seen = _scripted(monkeypatch, robot_train, lambda r: r.net, [300.0, MAX_STEPS, 420.0, MAX_STEPS, 1.0, 2.0],
                         "mean_len")
        metrics = robot_train.train(cfg)
        # Validations from update 1 (the first ends the curriculum's clean start).
        assert metrics["selected_update"] == 2 and metrics["validation_mean_len"] == MAX_STEPS
        assert metrics["updates"] == (3 if stop else 6) and metrics["planned_updates"] == 6
        assert len(seen) == metrics["updates"] - 1
        saved[stop] = Robot.load(tmp_path / f"robot_{stop}").net.state_dict()
        assert _same(saved[stop], seen[1])
    assert _same(saved[True], saved[False])


def test_robot_with_its_previous_action_trains_saves_and_loads(tmp_path: Path) -> None:
    """``action_input``: the robot's input gains the one-hot of its previous action (3 numbers),
    the checkpoint says so and loads as such; ``select_loss`` erases the validation messages."""
    from dfc_ros.agents.robot import ACTION_CODES, input_dim

    _models(tmp_path)
    cfg = robot_train.RobotConfig(
        variant="robust", total_steps=3 * 4 * 16, curriculum=0.0, select_every=1, select_episodes=2, threads=1,
        action_input=True, select_loss=0.3, vqvae=str(tmp_path / "vqvae"), out=str(tmp_path / "robot"),
        ppo=PPOConfig(**PPO))
    robot_train.train(cfg)
    robot = Robot.load(tmp_path / "robot")
    assert robot.spec.action_input and robot.net.trunk.in_dim == input_dim("robust") + ACTION_CODES
    log = checkpoint.load_meta(tmp_path / "robot")["log"]
    assert [e["validation"]["loss"] for e in log if "validation" in e] == [0.3, 0.3]  # updates 1 and 2
