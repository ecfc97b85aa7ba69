"""The whole system as four real processes over real DDS (loopback, own domain): a short
lockstep run with tiny random models, its bag read back by rosbags (independent of our code)
with nothing lost, the summary JSON, offline robot replay, bag replay, the CLI's errors."""

from __future__ import annotations

import json
import subprocess
import time
from pathlib import Path
from typing import Any

import pytest
import torch
from conftest import next_domain_id
from rosbags.highlevel import AnyReader

from dfc_ros import checkpoint
from dfc_ros.agents.observer import Observer, ObserverSpec
from dfc_ros.agents.robot import Robot, RobotSpec
from dfc_ros.codec.vqvae import VQVAE
from dfc_ros.nodes.common import child_env
from dfc_ros.nodes.qos import TOPIC_ACTION, TOPIC_FEATURES, TOPIC_SIM_STATE

JSON_KEYS = {"episodes", "mean_episode_length", "avg_bits_per_feature", "steps_per_second",
             "rejected_messages", "topics"}


@pytest.fixture(scope="module")
def tiny_models(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    d = tmp_path_factory.mktemp("models")
    torch.manual_seed(1)
    paths = {"vqvae": d / "vqvae", "robot": d / "robot_robust", "observer": d / "observer_C"}
    checkpoint.save(VQVAE(), paths["vqvae"], {})
    checkpoint.save(Robot(RobotSpec("robust")), paths["robot"], RobotSpec("robust"))
    checkpoint.save(Observer(ObserverSpec("C", 0.1)), paths["observer"], ObserverSpec("C", 0.1))
    return paths


@pytest.fixture(scope="module")
def run(tmp_path_factory: pytest.TempPathFactory, tiny_models: dict[str, Path]) -> dict[str, Any]:
    from dfc_ros.nodes.launch import run_system

    d = tmp_path_factory.mktemp("run")
    summary = run_system(
        episodes=4, mode="lockstep", bag=d / "run.mcap", json_path=d / "summary.json", seed=3,
        domain_id=next_domain_id(), vqvae_path=tiny_models["vqvae"], robot_path=tiny_models["robot"],
        observer_path=tiny_models["observer"], workdir=d / "work", timeout_s=120, print_summary=False,
    )
    return {"summary": summary, "bag": d / "run.mcap", "json": d / "summary.json", "dir": d}


def test_run_summary(run: dict[str, Any]) -> None:
    s = run["summary"]
    on_disk = json.loads(run["json"].read_text())
    assert JSON_KEYS <= set(on_disk)
    assert on_disk["episodes"] == s["episodes"] == 4
    assert all(c == 0 for c in s["exit_codes"].values()), s["exit_codes"]
    lengths = s["episode_lengths"]
    assert len(lengths) == 4 and s["mean_episode_length"] == sum(lengths) / 4
    steps = sum(lengths)
    assert s["steps"] == steps and s["steps_per_second"] > 0
    assert s["rejected_messages"] == 0
    assert 0.0 <= s["avg_bits_per_feature"] <= 6.0
    # Each process reports its CPU time (bench/throughput.py turns it into CPU per step).
    assert set(s["cpu_s"]) == {"sim", "observer", "robot", "recorder"} and all(v > 0 for v in s["cpu_s"].values())
    topics = on_disk["topics"]
    assert set(topics) == {TOPIC_SIM_STATE, TOPIC_FEATURES, TOPIC_ACTION}
    # Lockstep: one Features and one Action per step, T+1 states per episode of length T.
    assert topics[TOPIC_FEATURES]["messages"] == steps
    assert topics[TOPIC_ACTION]["messages"] == steps
    assert topics[TOPIC_SIM_STATE]["messages"] == steps + 4
    assert all(v["bytes"] > 0 for v in topics.values())
    # What crossed DDS as the recorder saw it is what the publishers sent.
    for topic, v in topics.items():
        assert s["recorded"][topic]["messages"] == v["messages"]
        assert s["recorded"][topic]["bytes"] == v["bytes"]


def check_bag_holds_every_episode(bag: Path, s: dict[str, Any]) -> dict[str, list[Any]]:
    """The bag, read by rosbags, holds what the publishers sent, every episode whole and in
    order; returns its messages per topic (in the bag's order)."""
    got: dict[str, list[Any]] = {TOPIC_SIM_STATE: [], TOPIC_FEATURES: [], TOPIC_ACTION: []}
    nbytes = dict.fromkeys(got, 0)
    with AnyReader([bag]) as reader:
        for conn, _t, raw in reader.messages(connections=reader.connections):
            got[conn.topic].append(reader.deserialize(raw, conn.msgtype))
            nbytes[conn.topic] += len(raw)
    assert {t: len(v) for t, v in got.items()} == {t: v["messages"] for t, v in s["topics"].items()}
    assert nbytes == {t: v["bytes"] for t, v in s["topics"].items()}
    states = got[TOPIC_SIM_STATE]
    for e, length in enumerate(s["episode_lengths"]):
        ep = [m for m in states if m.episode == e]
        assert [m.step for m in ep] == list(range(length + 1))
        assert ep[-1].terminated or ep[-1].truncated
        assert not any(m.terminated or m.truncated for m in ep[:-1])
        feats = [m for m in got[TOPIC_FEATURES] if m.episode == e]
        assert [m.step for m in feats] == list(range(length))
        assert all(len(m.payload) == m.codebook_bits for m in feats)
        acts = [m for m in got[TOPIC_ACTION] if m.episode == e]
        assert [m.step for m in acts] == list(range(length))
        # The sim applied exactly the robot's actions.
        assert [m.action for m in ep[1:]] == [a.action for a in acts]
    return got


def test_bag_holds_everything_sent(run: dict[str, Any]) -> None:
    check_bag_holds_every_episode(run["bag"], run["summary"])


def test_replay_robot_reproduces_the_recorded_actions(run: dict[str, Any], tiny_models: dict[str, Path]) -> None:
    from dfc_ros.nodes.replay import replay_robot

    out = replay_robot(run["bag"], tiny_models["robot"], tiny_models["vqvae"])
    steps = run["summary"]["steps"]
    assert out["exact"], out
    assert out["matched"] == out["recorded_actions"] == steps
    assert out["max_abs_prob_right_diff"] == 0.0


def test_replay_robot_compares_a_revised_step_twice(tmp_path: Path, tiny_models: dict[str, Path]) -> None:
    """Real time: a step acted on in silence and then revised by its late message has two
    actions; the replay compares each with its own (and an altered one is caught)."""
    from dfc_ros.bag.writer import BagWriter
    from dfc_ros.nodes.cores import RobotCore, load_robot_models
    from dfc_ros.nodes.qos import TYPE_ACTION, TYPE_FEATURES
    from dfc_ros.nodes.replay import replay_robot

    vq, robot, _ = load_robot_models(tiny_models["vqvae"], tiny_models["robot"])
    core = RobotCore(vq, robot, greedy=True)
    payload = {1: bytes([1]), 3: bytes([5, 0, 2])}
    # (kind, step, bits): messages for steps 0 and 1, silence for 2 and 3, step 2's message
    # late (a revision, then step 3 again in silence), then step 4's.
    script = [("msg", 0, 1), ("msg", 1, 3), ("silence", 2, 0), ("silence", 3, 0), ("msg", 2, 1), ("msg", 4, 3)]
    features, actions = [], []
    for kind, step, bits in script:
        if kind == "silence":
            actions.append(core.silence(0, step))
            continue
        features.append((step, bits))
        acted_until = core.last_step
        actions.append(core.receive(0, step, bits, payload[bits]))
        later = core.catch_up(acted_until)
        if later is not None:
            actions.append(later)
    assert [(a.step, a.codebook_bits) for a in actions] == [(0, 1), (1, 3), (2, 0), (3, 0), (2, 1), (3, 0), (4, 3)]

    def write(path: Path, flip: int | None = None) -> Path:
        with BagWriter(path, flush_interval_s=None) as w:
            w.add_topic(TOPIC_FEATURES, TYPE_FEATURES)
            w.add_topic(TOPIC_ACTION, TYPE_ACTION)
            for i, (step, bits) in enumerate(features):
                w.write_msg(TOPIC_FEATURES, {"header": {"stamp": {"sec": 1, "nanosec": i}, "frame_id": ""},
                                             "episode": 0, "step": step, "codebook_bits": bits,
                                             "payload": payload[bits]}, 1_000 + i)
            for i, a in enumerate(actions):
                w.write_msg(TOPIC_ACTION, {"header": {"stamp": {"sec": 2, "nanosec": i}, "frame_id": ""},
                                           "episode": 0, "step": a.step, "action": a.action ^ (i == flip),
                                           "prob_right": a.prob_right, "value": a.value,
                                           "codebook_bits": a.codebook_bits, "tag": bytes(8)}, 2_000 + i)
        return path

    out = replay_robot(write(tmp_path / "revised.mcap"), tiny_models["robot"], tiny_models["vqvae"])
    assert out["exact"] and out["recorded_actions"] == out["replayed_actions"] == out["matched"] == 7, out
    out = replay_robot(write(tmp_path / "altered.mcap", flip=2), tiny_models["robot"], tiny_models["vqvae"])
    assert not out["exact"] and out["mismatched"] == 1 and out["mismatches"][0]["step"] == 2, out


def test_cli_errors_are_one_line(tmp_path: Path, python_exe: str, repo_root: Path) -> None:
    """Bad arguments: exit 2 with a reason, no traceback (through the real `dfc` app)."""
    import typer
    from typer.testing import CliRunner

    from dfc_ros.nodes.commands import register

    app = typer.Typer(pretty_exceptions_enable=False)
    register(app)
    runner = CliRunner()
    for args, needle in [
        (["run", "--level", "D"], "--level"),
        (["run", "--episodes", "0"], "--episodes"),
        (["run", "--static", "9"], "--static"),
        (["run", "--parallel", "0"], "--parallel"),
        (["run", "--parallel", "2", "--mode", "realtime"], "--parallel"),
        (["run", "--replica", "--static", "3"], "--replica"),
        (["replay", str(tmp_path / "missing.mcap")], "no such file"),
        (["replay-robot", str(tmp_path / "missing.mcap")], "no such file"),
    ]:
        res = runner.invoke(app, args)
        assert res.exit_code == 2, (args, res.output)
        assert needle in res.output, (args, res.output)
        assert "Traceback" not in res.output
    res = runner.invoke(app, ["run", "--vqvae-path", str(tmp_path / "none")])
    assert res.exit_code == 2 and "checkpoint not found" in res.output, res.output
    res = runner.invoke(app, ["run", "--replica", "--beta", "0.77"])  # no such replica observer
    assert res.exit_code == 2 and "observer_C_beta0.77_robust_replica" in res.output, res.output


def test_bag_info_and_replay(run: dict[str, Any], python_exe: str, repo_root: Path) -> None:
    """`dfc bag info` agrees with the run; `dfc replay` republishes every message."""
    import rclpy
    from dfc_msgs.msg import Action, Features, SimState
    from rclpy.context import Context
    from rclpy.executors import SingleThreadedExecutor
    from rclpy.signals import SignalHandlerOptions

    from dfc_ros.bag.info import bag_info
    from dfc_ros.nodes.qos import qos_profile

    info = bag_info(run["bag"])
    s = run["summary"]
    assert [e["length"] for e in info["episodes"]] == s["episode_lengths"]
    assert info["avg_bits_per_feature"] == pytest.approx(s["avg_bits_per_feature"])

    domain = next_domain_id()
    ctx = Context()
    rclpy.init(context=ctx, domain_id=domain, signal_handler_options=SignalHandlerOptions.NO)
    counts = dict.fromkeys((TOPIC_SIM_STATE, TOPIC_FEATURES, TOPIC_ACTION), 0)
    proc = None
    try:
        node = rclpy.create_node("test_listener", context=ctx)
        for topic, kind in ((TOPIC_SIM_STATE, SimState), (TOPIC_FEATURES, Features), (TOPIC_ACTION, Action)):
            node.create_subscription(kind, topic, lambda _m, t=topic: counts.__setitem__(t, counts[t] + 1),
                                     qos_profile())
        executor = SingleThreadedExecutor(context=ctx)
        executor.add_node(node)
        proc = subprocess.Popen(
            [python_exe, "-c", "import sys; from dfc_ros.cli import main; sys.exit(main(sys.argv[1:]))",
             "replay", str(run["bag"]), "--rate", "20", "--domain-id", str(domain), "--match-timeout", "30"],
            cwd=repo_root, env=child_env(domain), stdout=subprocess.PIPE, stderr=subprocess.STDOUT)
        want = {t: v["messages"] for t, v in s["topics"].items()}
        deadline = time.monotonic() + 60
        while counts != want and time.monotonic() < deadline:
            executor.spin_once(timeout_sec=0.05)
            if proc.poll() is not None and counts != want:
                # The replayer waited for acknowledgements before exiting: all is delivered.
                end = time.monotonic() + 2
                while counts != want and time.monotonic() < end:
                    executor.spin_once(timeout_sec=0.05)
                break
        out, _ = proc.communicate(timeout=30)
        assert proc.returncode == 0, out.decode()
        assert counts == want, out.decode()
        executor.shutdown()
        node.destroy_node()
    finally:
        if proc is not None and proc.poll() is None:
            proc.kill()
            proc.communicate()
        ctx.try_shutdown()


def test_realtime_run_accounts_for_deadlines(tmp_path: Path, tiny_models: dict[str, Path]) -> None:
    """50 Hz real-time mode: completes, deadline misses in the summary are the states flagged
    in the bag, latency is within a step, and the robot replays exactly (silence included)."""
    from dfc_ros.nodes.launch import run_system
    from dfc_ros.nodes.replay import replay_robot

    bag = tmp_path / "rt.mcap"
    # 4 episodes (~40 steps, 0.8 s): with 2, a node starved for a few hundred ms at the start
    # (a loaded machine) left no action in time at all.
    episodes = 4
    s = run_system(episodes=episodes, mode="realtime", bag=bag, seed=5, domain_id=next_domain_id(),
                   vqvae_path=tiny_models["vqvae"], robot_path=tiny_models["robot"],
                   observer_path=tiny_models["observer"], workdir=tmp_path / "work", timeout_s=120,
                   print_summary=False)
    assert s["episodes"] == episodes and all(c == 0 for c in s["exit_codes"].values())
    flagged = 0
    n_states = 0
    with AnyReader([bag]) as reader:
        conns = [c for c in reader.connections if c.topic == TOPIC_SIM_STATE]
        for conn, _t, raw in reader.messages(connections=conns):
            m = reader.deserialize(raw, conn.msgtype)
            flagged += int(m.deadline_missed)
            n_states += 1
    assert n_states == s["steps"] + episodes
    assert flagged == s["deadline_misses"]
    assert s["steps_per_second"] == pytest.approx(50.0, rel=0.2)
    assert 0 < s["latency_ms"]["p50"] < 20.0
    out = replay_robot(bag, tiny_models["robot"], tiny_models["vqvae"])
    assert out["exact"], out


@pytest.mark.parametrize("what_if", ["replica", "distortion"])
def test_what_if_observer_runs_as_a_node(tmp_path: Path, tiny_models: dict[str, Path], what_if: str) -> None:
    """An observer trained with a robot replica (the observer node loads the robot the system
    runs for its replica) or with distortion inputs (the node keeps its copy of what the robot
    holds): the system completes with the robot answering every message."""
    from dfc_ros.nodes.launch import run_system

    torch.manual_seed(4)
    spec = ObserverSpec("C", 0.1, replica=True) if what_if == "replica" else ObserverSpec("A", 1.0, distortion=True)
    checkpoint.save(Observer(spec), tmp_path / "observer_what_if", spec)
    s = run_system(episodes=2, mode="lockstep", seed=6, domain_id=next_domain_id(), bag=None,
                   vqvae_path=tiny_models["vqvae"], robot_path=tiny_models["robot"],
                   observer_path=tmp_path / "observer_what_if", workdir=tmp_path / "work", timeout_s=120,
                   print_summary=False, parallel_episodes=1 if what_if == "replica" else 2)  # 2: spawned copies
    assert s["ok"] and all(c == 0 for c in s["exit_codes"].values()), s["exit_codes"]
    obs = json.loads((tmp_path / "work" / "observer.json").read_text())
    if what_if == "replica":
        assert obs["models"]["replica_robot"] == str(tiny_models["robot"])
    assert obs["decisions"] == s["steps"] and s["rejected_messages"] == 0


def test_the_other_executor_runs_the_same_episodes(tmp_path: Path, tiny_models: dict[str, Path],
                                                   run: dict[str, Any]) -> None:
    """The node processes can spin either rclpy executor (``dfc run --executor``; nodes/common.py):
    the one that is not ``dfc run``'s default runs the same seeded episodes in lockstep,
    recorded in full, and keeps the 50 Hz clock in real time."""
    from dfc_ros.nodes.common import EXECUTORS
    from dfc_ros.nodes.launch import DEFAULT_EXECUTOR, run_system

    other = next(x for x in EXECUTORS if x != DEFAULT_EXECUTOR)
    common = dict(episodes=4, seed=3, vqvae_path=tiny_models["vqvae"], robot_path=tiny_models["robot"],
                  observer_path=tiny_models["observer"], timeout_s=120, print_summary=False, executor=other)
    s = run_system(mode="lockstep", bag=tmp_path / "other.mcap", domain_id=next_domain_id(),
                   workdir=tmp_path / "lockstep", **common)
    assert s["ok"], s["exit_codes"]
    assert s["episode_lengths"] == run["summary"]["episode_lengths"]
    with AnyReader([tmp_path / "other.mcap"]) as reader:
        counts = {c.topic: c.msgcount for c in reader.connections}
    assert counts[TOPIC_FEATURES] == counts[TOPIC_ACTION] == s["steps"]
    rt = run_system(mode="realtime", bag=None, domain_id=next_domain_id(), workdir=tmp_path / "realtime",
                    **{**common, "episodes": 2})
    assert rt["ok"] and rt["steps_per_second"] == pytest.approx(50.0, rel=0.2)
    # The observer reads /dfc/action only in real time (in lockstep the next state carries it).
    assert TOPIC_ACTION not in s["received"]["observer"] and rt["received"]["observer"][TOPIC_ACTION]["messages"] > 0


def test_episodes_in_flight_run_the_same_episodes(tmp_path: Path, tiny_models: dict[str, Path],
                                                  run: dict[str, Any]) -> None:
    """``parallel_episodes`` = 3 (lockstep, episodes interleaved on the wire): the same seeded
    episodes as one at a time (the module's run), each whole in the bag, replayed exactly, and
    bag info agrees."""
    from dfc_ros.bag.info import bag_info
    from dfc_ros.nodes.launch import run_system
    from dfc_ros.nodes.replay import replay_robot

    common = dict(episodes=4, mode="lockstep", seed=3, vqvae_path=tiny_models["vqvae"],
                  robot_path=tiny_models["robot"], observer_path=tiny_models["observer"], timeout_s=120,
                  print_summary=False)
    bag = tmp_path / "lanes.mcap"
    s = run_system(bag=bag, domain_id=next_domain_id(), workdir=tmp_path / "lanes", parallel_episodes=3, **common)
    assert s["ok"] and s["parallel_episodes"] == 3, s["exit_codes"]
    assert s["episode_lengths"] == run["summary"]["episode_lengths"] and s["episodes"] == 4
    assert s["rejected_messages"] == 0
    got = check_bag_holds_every_episode(bag, s)
    order = [m.episode for m in got[TOPIC_SIM_STATE]]
    assert order != sorted(order), "episodes did not overlap"
    assert max(order) == 3  # lane 0 ran episodes 0 and 3; lane 2 only episode 2
    out = replay_robot(bag, tiny_models["robot"], tiny_models["vqvae"])
    assert out["exact"] and out["matched"] == s["steps"], out
    info = bag_info(bag)
    assert [e["length"] for e in info["episodes"]] == s["episode_lengths"]
