"""Start-up and shutdown that bystanders and supervisors cannot break (real processes over real
DDS, loopback, own domains, tiny random models): the start-up gate waits for its peers by name
(a bystander subscriber does not stand in for one), a run with a bystander on every topic
completes, and SIGTERM to the PID of ``dfc run`` (as ``timeout``, ``kill`` or a CI job cancel
send it) stops every process of the run, leaves a readable bag and the summary JSON, and exits
128 + 15."""

from __future__ import annotations

import json
import signal
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import pytest
from conftest import next_domain_id
from node_procs import Peer, make_tiny_models, wait_until
from rosbags.highlevel import AnyReader

from dfc_ros.bag.reader import is_complete
from dfc_ros.nodes.common import child_env
from dfc_ros.nodes.monitor import node_pids
from dfc_ros.nodes.qos import TOPIC_ACTION, TOPIC_FEATURES, TOPIC_SIM_STATE, qos_profile

TOPICS = (TOPIC_SIM_STATE, TOPIC_FEATURES, TOPIC_ACTION)


@pytest.fixture(scope="module")
def tiny_models(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    return make_tiny_models(tmp_path_factory.mktemp("models"), seed=5)


def _subscribe_everything(peer: Peer, got: dict[str, int], durability: Any = None) -> None:
    from dfc_msgs.msg import Action, Features, SimState
    from rclpy.qos import DurabilityPolicy, QoSProfile

    qos = qos_profile() if durability is None else QoSProfile(depth=10, durability=durability)
    assert durability in (None, DurabilityPolicy.TRANSIENT_LOCAL)
    for topic, kind in zip(TOPICS, (SimState, Features, Action)):
        def count(_m: Any, topic: str = topic) -> None:
            got[topic] = got.get(topic, 0) + 1

        peer.node.create_subscription(kind, topic, count, qos)


def test_the_gate_waits_for_named_peers_not_a_count() -> None:
    """A publisher that needs ``dfc_observer``: a bystander subscriber (even two of them, one
    of whose QoS can never match) does not make it ready; the named peer, once matched, does."""
    from dfc_msgs.msg import SimState
    from rclpy.qos import DurabilityPolicy

    from dfc_ros.nodes.runtime import PeerNeed

    domain = next_domain_id()
    me, bystander, observer = Peer(domain, "dfc_sim"), Peer(domain, "bystander"), Peer(domain, "dfc_observer")
    try:
        pub = me.node.create_publisher(SimState, TOPIC_SIM_STATE, qos_profile())
        need = PeerNeed(pub, ("dfc_observer",))
        _subscribe_everything(bystander, {})
        _subscribe_everything(bystander, {}, DurabilityPolicy.TRANSIENT_LOCAL)  # incompatible: never matches
        wait_until(lambda: pub.get_subscription_count() >= 1, 30, "the bystander's match", [], me.spin)
        me.spin_for(0.5)
        ready, _, why = need.check(me.node)
        assert not ready and "dfc_observer missing" in why, why
        observer.node.create_subscription(SimState, TOPIC_SIM_STATE, lambda _m: None, qos_profile())
        wait_until(lambda: need.check(me.node)[0], 30, "the named peer", [], me.spin)
        assert pub.get_subscription_count() == 2  # the observer and the compatible bystander
    finally:
        for p in (me, bystander, observer):
            p.close()


def test_a_run_with_a_bystander_on_every_topic_completes(tmp_path: Path, tiny_models: dict[str, Path]) -> None:
    """An unrelated process already subscribed to every dfc topic (a monitor, a bridge, a second
    recorder), with a compatible and an incompatible QoS: the run completes its episodes, none
    interrupted, and the recorder has every message."""
    from rclpy.qos import DurabilityPolicy

    from dfc_ros.nodes.launch import run_system

    domain = next_domain_id()
    bystander = Peer(domain, "bystander")
    got: dict[str, int] = {}
    try:
        _subscribe_everything(bystander, got)
        _subscribe_everything(bystander, {}, DurabilityPolicy.TRANSIENT_LOCAL)
        s = run_system(episodes=3, seed=4, domain_id=domain, bag=tmp_path / "run.mcap",
                       vqvae_path=tiny_models["vqvae"], robot_path=tiny_models["robot"],
                       observer_path=tiny_models["observer"], workdir=tmp_path / "work", timeout_s=120,
                       print_summary=False)
        bystander.spin_for(1.0)  # take what its reader queued while the run went on
    finally:
        bystander.close()
    assert s["ok"] and s["episodes"] == 3 and s["interrupted_episodes"] == 0, s
    sent = {t: v["messages"] for t, v in s["topics"].items()}
    assert {t: v["messages"] for t, v in s["recorded"].items()} == sent
    # Nobody waits for a bystander: it gets what was sent after it matched (discovery between
    # an old participant and new ones can take longer than this short run), never more.
    assert all(got.get(t, 0) <= n for t, n in sent.items()), (got, sent)


def test_sigterm_to_dfc_run_stops_every_process(tmp_path: Path, tiny_models: dict[str, Path]) -> None:
    """SIGTERM to the PID a harness started ``dfc run`` as (the venv's console script): within a
    few seconds no node of the run is left, the bag is complete and readable, the summary JSON
    says how far the run got and why it stopped, and the exit code is 128 + 15."""
    domain = next_domain_id()
    bag, summary = tmp_path / "stopped.mcap", tmp_path / "stopped.json"
    dfc = Path(sys.executable).parent / "dfc"
    proc = subprocess.Popen(
        [str(dfc), "run", "--episodes", "100000", "--domain-id", str(domain), "--bag", str(bag),
         "--json", str(summary), "--vqvae-path", str(tiny_models["vqvae"]), "--robot-path",
         str(tiny_models["robot"]), "--observer-path", str(tiny_models["observer"])],
        env=child_env(domain), stdout=subprocess.PIPE, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL)
    watcher = Peer(domain, "watcher")
    states: list[int] = []
    try:
        from dfc_msgs.msg import SimState

        watcher.node.create_subscription(SimState, TOPIC_SIM_STATE, lambda m: states.append(m.step), qos_profile())
        wait_until(lambda: len(states) >= 50 or proc.poll() is not None, 120, "the run's first steps", [], watcher.spin)
        assert proc.poll() is None, proc.communicate()[0].decode()[-3000:]
        assert set(node_pids(domain)) == {"recorder", "robot", "observer", "sim"}
        proc.send_signal(signal.SIGTERM)
        out, _ = proc.communicate(timeout=60)
    finally:
        watcher.close()
        if proc.poll() is None:
            proc.kill()
            proc.communicate()
    assert proc.returncode == 128 + signal.SIGTERM, out.decode()[-3000:]
    deadline = time.monotonic() + 5.0
    while node_pids(domain) and time.monotonic() < deadline:
        time.sleep(0.1)
    assert node_pids(domain) == {}, "nodes outlived the run"
    assert is_complete(bag)
    with AnyReader([bag]) as reader:
        counts = {c.topic: c.msgcount for c in reader.connections}
    assert counts[TOPIC_SIM_STATE] >= 50
    s = json.loads(summary.read_text())
    assert s["stop_signal"] == "SIGTERM" and not s["ok"] and s["steps"] > 0
    assert "Traceback" not in out.decode()
