"""The shipped trained models: the README's main job on a few episodes (four real processes
over DDS, bag read back by rosbags), and the shipped Level C observer doing better than
silence with the shipped robot (and balancing for hundreds of steps)."""

from __future__ import annotations

import json

import pytest
from conftest import next_domain_id
from rosbags.highlevel import AnyReader

from dfc_ros import checkpoint, models_registry
from dfc_ros.eval.evaluate import EvalConfig, evaluate
from dfc_ros.nodes.qos import TOPIC_FEATURES

OBSERVER = models_registry.observer_path("C", 0.1, "robust")
REPLICA_OBSERVER = models_registry.observer_path("C", 0.1, "robust", replica=True)
ROBOT = models_registry.robot_path("robust")

pytestmark = pytest.mark.skipif(not checkpoint.exists(OBSERVER), reason="shipped Level C observer missing")


@pytest.mark.slow
def test_main_job_with_shipped_models(tmp_path):
    from dfc_ros.nodes.launch import run_system

    summary = run_system(episodes=3, level="C", beta=0.1, robot="robust", mode="lockstep",
                         bag=tmp_path / "run.mcap", json_path=tmp_path / "s.json", seed=0,
                         domain_id=next_domain_id(), workdir=tmp_path / "work", timeout_s=240,
                         print_summary=False)
    assert summary["episodes"] == 3
    assert all(c == 0 for c in summary["exit_codes"].values()), summary["exit_codes"]
    assert summary["rejected_messages"] == 0
    on_disk = json.loads((tmp_path / "s.json").read_text())
    assert 0 <= on_disk["avg_bits_per_feature"] <= 6
    steps = sum(summary["episode_lengths"])
    with AnyReader([tmp_path / "run.mcap"]) as reader:
        feats = [c for c in reader.connections if c.topic == TOPIC_FEATURES]
        n_features = sum(1 for _ in reader.messages(connections=feats))
    assert n_features == steps  # lockstep: one Features message per step, skips included


@pytest.mark.slow
@pytest.mark.parametrize("observer, at_least", [
    (REPLICA_OBSERVER, 450),  # the Level C target; ours with a robot replica (results/eval.json: 493.0 over 100)
    (OBSERVER, 300),  # the plain one (results/eval.json: 481.9 over 100): guards against a ~30-step policy
])
def test_shipped_level_c_observer_balances(observer, at_least):
    common = dict(episodes=20, seed=777, robot=str(ROBOT), psnr=False, estimator="")
    dynamic = evaluate(EvalConfig(observer=str(observer), **common))
    silent = evaluate(EvalConfig(static_bits=0, **common))
    assert dynamic["mean_episode_length"] > silent["mean_episode_length"]
    assert dynamic["avg_bits_per_feature"] > 0
    assert dynamic["mean_episode_length"] >= at_least, dynamic["mean_episode_length"]


@pytest.mark.slow
def test_real_time_keeps_the_lockstep_episodes(tmp_path):
    """Command 1's observer (Level C with a robot replica) at 50 Hz: the robot hears every episode
    (an episode's first message is always sent), every episode is as long as in lockstep on the
    same seeds unless the sim counted a timing fault in it (a deadline miss, or an action after
    its tick), and deadline misses are rare. Not a timing assertion: on a loaded machine faults
    may happen; what must not happen is an episode cut short with no fault to explain it."""
    from dfc_ros.nodes.launch import run_system

    common = dict(episodes=3, level="C", beta=0.1, observer_path=REPLICA_OBSERVER, seed=0, record=False,
                  timeout_s=300, print_summary=False)
    rt = run_system(mode="realtime", domain_id=next_domain_id(), workdir=tmp_path / "rt", **common)
    ls = run_system(mode="lockstep", domain_id=next_domain_id(), workdir=tmp_path / "ls", **common)
    assert rt["ok"] and ls["ok"], (rt["error"], ls["error"])
    sim = json.loads((tmp_path / "rt" / "sim.json").read_text())
    robot = json.loads((tmp_path / "rt" / "robot.json").read_text())
    faults = sim["timing_faults_by_episode"]
    assert robot["episodes_seen"] == 3, robot
    for e, (real_time, lockstep) in enumerate(zip(rt["episode_lengths"], ls["episode_lengths"], strict=True)):
        assert real_time == lockstep or str(e) in faults, (e, rt["episode_lengths"], ls["episode_lengths"], faults)
    # Rare, not none: a loaded 2-core CI has missed 1.5 % of the steps; a robot that stopped
    # acting on silence (its clock lock) would miss most of them (the observer skips most steps).
    assert rt["deadline_misses"] <= 0.05 * rt["steps"], (rt["deadline_misses"], faults)


def test_psnr_on_a_sample_of_steps_estimates_the_full_measure() -> None:
    """``psnr_every=4`` (the shipped Level A observer): the same run (lengths, bits, levels),
    the PSNR of about a quarter of the steps, within a few of its standard errors of the PSNR
    of every step."""
    observer = models_registry.observer_path("A", 2.0, "robust", distortion=True)
    common = dict(episodes=6, seed=777, robot=str(ROBOT), estimator="", observer=str(observer))
    full = evaluate(EvalConfig(**common))
    part = evaluate(EvalConfig(psnr_every=4, **common))
    for key in ("mean_episode_length", "avg_bits_per_feature", "level_histogram"):
        assert part[key] == full[key], key
    steps = round(full["mean_episode_length"] * 6)
    assert full["psnr_steps"] == steps
    assert abs(part["psnr_steps"] - steps / 4) < 4 * (steps * 0.25 * 0.75) ** 0.5, part["psnr_steps"]
    assert 0 < part["psnr_sem_db"] and abs(part["psnr_db"] - full["psnr_db"]) < 4 * part["psnr_sem_db"]
