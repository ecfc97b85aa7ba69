"""Faults in the running system, as real node processes over real DDS (loopback, own domain,
tiny random models): kill -9 of the recorder (bag readable, `dfc bag recover`), kill -9 and
restart of the robot or the observer mid-episode (the sim waits, interrupts the episode, marked
so on the wire and in the bag; the new node takes over), kill -9 and restart of the sim (a new
run the robot recognises), nodes that cannot match their peers (exit 3, no hang), start order
independence."""

from __future__ import annotations

import signal
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import pytest
from conftest import next_domain_id
from node_procs import NodeProc, Peer, exit_report, make_tiny_models, stop_all, stop_together, wait_until
from rosbags.highlevel import AnyReader

from dfc_ros.bag.reader import is_complete, iter_raw, read_messages
from dfc_ros.nodes.qos import TOPIC_ACTION, TOPIC_FEATURES, TOPIC_SIM_STATE, qos_profile
from dfc_ros.nodes.runtime import action_readers

TOPICS = (TOPIC_SIM_STATE, TOPIC_FEATURES, TOPIC_ACTION)
UP_S = 60.0  # start-up (imports + discovery) on a loaded 2-core machine
# The kill -9 + restart tests run their nodes over UDP only. Fast DDS's shared-memory transport
# can leave a process restarted after a crash matched but receiving nothing (eProsima/Fast-DDS
# #5053, #2811): one CI run of the observer restart below never finished although the new
# observer had matched (13 runs here with the default transports did not reproduce it).
# See README "Faults".
RESTART_ENV = {"FASTDDS_BUILTIN_TRANSPORTS": "UDPv4"}


@pytest.fixture(scope="module")
def models(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    return make_tiny_models(tmp_path_factory.mktemp("models"), seed=2)


def _dfc(*args: str, timeout: float = 60.0) -> subprocess.CompletedProcess[str]:
    """The real `dfc` command line in a child process (its exit code and all its output)."""
    return subprocess.run([sys.executable, "-m", "dfc_ros.cli", *args], capture_output=True,
                          text=True, timeout=timeout)


def _node_args(models: dict[str, Path], record: bool) -> dict[str, dict[str, Any]]:
    rec = ["dfc_recorder"] if record else []
    return {
        "robot": {"robot_path": models["robot"], "vqvae_path": models["vqvae"],
                  "action_subscribers": ",".join(action_readers("lockstep", *rec)), "match_timeout_s": UP_S},
        "observer": {"observer_path": models["observer"], "vqvae_path": models["vqvae"],
                     "features_subscribers": ",".join(["dfc_robot", *rec]), "match_timeout_s": UP_S},
        "sim": {"state_subscribers": ",".join(["dfc_observer", *rec]), "match_timeout_s": UP_S},
    }


def _per_topic_sent(*stats: dict[str, Any]) -> dict[str, int]:
    out: dict[str, int] = {}
    for s in stats:
        for topic, v in s["sent"].items():
            out[topic] = out.get(topic, 0) + int(v["messages"])
    return out


# -- kill -9 of the recorder -----------------------------------------------------------------

def test_recorder_kill9_leaves_a_recoverable_bag(tmp_path: Path, ros_domain: int,
                                                 models: dict[str, Path]) -> None:
    bag = tmp_path / "crash.mcap"
    args = _node_args(models, record=True)
    procs: list[NodeProc] = []
    try:
        rec = NodeProc("recorder", ros_domain, tmp_path, bag_path=bag, flush_interval_s=0.2,
                       chunk_size=16 * 1024)
        procs.append(rec)
        for name in ("robot", "observer", "sim"):
            procs.append(NodeProc(name, ros_domain, tmp_path, **args[name]))
        robot, observer, sim = procs[1:]
        sim.wait_log("matched", UP_S)

        # Some chunks on disk (the file grows while the run goes on: read it tolerantly).
        def on_disk() -> int:
            try:
                return sum(1 for _ in iter_raw(bag))
            except ValueError:  # not even the magic written yet
                return 0

        wait_until(lambda: on_disk() >= 300, 60.0, "300 recorded messages on disk", procs)
        rec.kill9()
        assert rec.proc.returncode == -signal.SIGKILL
        # The others do not depend on the recorder once running: they go on.
        n_before = on_disk()
        time.sleep(0.5)
        assert robot.alive() and observer.alive() and sim.alive()
        codes = stop_together([sim, observer, robot])
        assert codes == {"sim": 0, "observer": 0, "robot": 0}, exit_report(codes, procs)
    finally:
        stop_all(procs)

    sent = _per_topic_sent(sim.stats(), observer.stats(), robot.stats())
    assert not is_complete(bag)  # no summary: the recorder never closed it
    # Our tolerant reader: every message of the complete chunks, per topic a prefix of what
    # the publisher sent (DDS sequence numbers 1..k with no gap), never more than was sent.
    got: dict[str, list[int]] = {t: [] for t in TOPICS}
    for raw in iter_raw(bag):
        got[raw.topic].append(raw.sequence)
    counts = {t: len(v) for t, v in got.items()}
    assert sum(counts.values()) == n_before
    for t in TOPICS:
        assert 0 < counts[t] <= sent[t], (t, counts, sent)
        assert got[t] == list(range(1, counts[t] + 1)), t
    # Decoded, the state stream is a run of whole episodes plus the start of one.
    states = [(m.episode, m.step) for _t, _ns, m in read_messages(bag, TOPIC_SIM_STATE)]
    for (e0, s0), (e1, s1) in zip(states, states[1:]):
        assert (e1, s1) in ((e0, s0 + 1), (e0 + 1, 0)), (e0, s0, e1, s1)

    # `dfc bag info` reads it as a truncated bag; `dfc bag recover` writes a complete copy.
    info = _dfc("bag", "info", str(bag))
    assert info.returncode == 0 and "TRUNCATED" in info.stdout, info.stdout + info.stderr
    fixed = tmp_path / "fixed.mcap"
    res = _dfc("bag", "recover", str(bag), "-o", str(fixed))
    assert res.returncode == 0, res.stdout + res.stderr
    assert f"{n_before:,} messages recovered" in " ".join(res.stdout.split())
    assert "Traceback" not in res.stdout + res.stderr
    assert is_complete(fixed)
    # rosbags, independent of our code, reads the recovered bag: the same messages.
    rb: dict[str, int] = dict.fromkeys(TOPICS, 0)
    with AnyReader([fixed]) as reader:
        for conn, _t, raw in reader.messages(connections=reader.connections):
            reader.deserialize(raw, conn.msgtype)
            rb[conn.topic] += 1
    assert rb == counts


# -- kill -9 and restart of the robot --------------------------------------------------------

@pytest.mark.parametrize("victim", ["robot", "observer"])
def test_kill9_and_restart_resumes(tmp_path: Path, ros_domain: int, models: dict[str, Path],
                                   victim: str) -> None:
    """Kill -9 the robot or the observer mid-episode, restart it. The test's peer listens to
    the states and actions (one more action subscriber, one more state subscriber); the
    recorder records, and its bag must mark the interrupted episodes too."""
    from dfc_msgs.msg import Action, SimState

    from dfc_ros.bag.info import bag_info
    from dfc_ros.nodes.launch import summarize

    # Tiny random models drop the pole in ~10 steps: enough episodes that the run outlasts
    # the kill and the restart (6 took 0.25 s on a fast machine, over before the kill).
    episodes = 40
    timeout_s = 1.5
    bag = tmp_path / "run.mcap"
    args = _node_args(models, record=True)
    args["robot"]["action_subscribers"] += ",test_peer"
    args["sim"]["state_subscribers"] += ",test_peer"
    ready = {"robot": "action subscribers matched", "observer": "features subscribers matched"}
    peer = Peer(ros_domain)
    # (sim's publish stamp ns, episode, step, final): stamps, not receipt times, since the
    # peer may process its queue late.
    states: list[tuple[int, int, int, bool]] = []
    markers: list[tuple[int, int]] = []  # the sim's interruption markers: (episode, step)
    actions: list[tuple[int, int]] = []

    def on_state(m: SimState) -> None:
        if m.interrupted:
            markers.append((m.episode, m.step))
        else:
            states.append((m.header.stamp.sec * 10**9 + m.header.stamp.nanosec, m.episode, m.step,
                           m.terminated or m.truncated))

    peer.node.create_subscription(SimState, TOPIC_SIM_STATE, on_state, qos_profile())
    peer.node.create_subscription(Action, TOPIC_ACTION, lambda m: actions.append((m.episode, m.step)),
                                  qos_profile())
    procs: list[NodeProc] = []
    try:
        recorder = NodeProc("recorder", ros_domain, tmp_path, env=RESTART_ENV, bag_path=bag)
        node = {n: NodeProc(n, ros_domain, tmp_path, tag=f"{n}1" if n == victim else None, env=RESTART_ENV,
                            **args[n])
                for n in ("robot", "observer")}
        sim = NodeProc("sim", ros_domain, tmp_path, env=RESTART_ENV, episodes=episodes, action_timeout_s=timeout_s,
                       **args["sim"])
        procs += [recorder, *node.values(), sim]
        survivor = node["observer" if victim == "robot" else "robot"]
        # Kill in the middle of the second episode.
        wait_until(lambda: any(e == 1 and s >= 2 for _t, e, s, _f in states), UP_S,
                   "episode 1 under way", procs, peer.spin)
        t_kill = time.time_ns()
        node[victim].kill9()
        # Start the new one only once the sim has given up on the dead one, so the
        # interruption does not depend on how fast a restarted node can match.
        wait_until(lambda: "episode interrupted" in sim.text(), UP_S, "the sim's interruption",
                   [survivor, sim, recorder], peer.spin)
        restarted = NodeProc(victim, ros_domain, tmp_path, tag=f"{victim}2", env=RESTART_ENV, **args[victim])
        procs.append(restarted)
        wait_until(lambda: ready[victim] in restarted.text(), UP_S, f"the new {victim}",
                   [restarted, survivor, sim, recorder], peer.spin)
        t_up = time.time_ns()
        # Spin the peer meanwhile: its queue of states and actions must not overflow.
        wait_until(lambda: not sim.alive(), 120, "the sim's end", [restarted, survivor, recorder], peer.spin,
                   show=[sim])
        assert sim.wait(5) == 0, sim.text()[-3000:]
        peer.spin_for(0.5)
        codes = stop_together([survivor, restarted])
        assert codes == {survivor.name: 0, restarted.name: 0}, exit_report(codes, procs)
        assert stop_together([recorder]) == {"recorder": 0}
    finally:
        stop_all(procs)
        peer.close()

    s = sim.stats()
    assert s["episodes"] == episodes and len(s["lengths"]) == episodes
    assert s["interrupted_episodes"] >= 1
    interrupted = {i["episode"] for i in s["interrupted"]}
    # Each interruption is on the wire as a marker repeating the episode's last state ...
    assert markers == [(i["episode"], i["step"]) for i in s["interrupted"]]
    # ... and so in the bag: rosbags reads the markers, `bag_info` lists those episodes as
    # interrupted and averages the completed ones, like the sim.
    with AnyReader([bag]) as reader:
        conns = [c for c in reader.connections if c.topic == TOPIC_SIM_STATE]
        in_bag = [(m.episode, m.step) for m in (reader.deserialize(raw, c.msgtype)
                                                for c, _t, raw in reader.messages(connections=conns))
                  if m.interrupted]
    assert in_bag == markers
    info = bag_info(bag)
    assert info["interrupted_episodes"] == s["interrupted_episodes"]
    assert sorted(e["episode"] for e in info["episodes"] if e["interrupted"]) == sorted(interrupted)
    assert info["mean_episode_length"] == pytest.approx(sum(s["lengths"]) / episodes)
    stamp = {(e, st): t for t, e, st, _f in states}
    # While no robot answers, lockstep waits: after the kill and before the new node is up,
    # the sim publishes at most the state answering an action sent just before the kill (plus
    # the next episode's step 0 if that one ended it), then only the step 0 of each episode it
    # starts after interrupting one, each a full timeout after the state left unanswered.
    down = [(e, st) for t, e, st, _f in states if t_kill < t < t_up]
    assert len([1 for e, st in down if st != 0]) <= 1, down
    before = [(e, st) for t, e, st, _f in states if t < t_kill][-1]
    first = s["interrupted"][0]
    assert (first["episode"], first["step"]) in (before, (before[0], before[1] + 1), (before[0] + 1, 0))
    for i in s["interrupted"]:
        waited = stamp[(i["episode"] + 1, 0)] - stamp[(i["episode"], i["step"])]
        assert waited >= 0.9 * timeout_s * 1e9, (i, waited)
        assert i["step"] == max(st for _t, e, st, _f in states if e == i["episode"])
    # Completed episodes: whole (states 0..T with the final flag on T), one action per step;
    # interrupted ones have no final state. Episode ids run on without gaps.
    by_ep: dict[int, list[tuple[int, bool]]] = {}
    for _t, e, st, final in states:
        by_ep.setdefault(e, []).append((st, final))
    completed = sorted(set(by_ep) - interrupted)
    assert sorted(by_ep) == list(range(max(by_ep) + 1))
    assert len(completed) == episodes
    for e, length in zip(completed, s["lengths"]):
        assert [st for st, _f in by_ep[e]] == list(range(length + 1)), e
        assert by_ep[e][-1][1] and not any(f for _st, f in by_ep[e][:-1])
        assert sorted(st for ae, st in actions if ae == e) == list(range(length)), e
    for e in interrupted:
        assert not any(f for _st, f in by_ep[e])
    # Later episodes are normal: the restarted node serves every step of them, nothing is
    # rejected.
    later = [e for e in completed if e > max(interrupted)]
    assert later, (completed, interrupted)
    st2, st_survivor = restarted.stats(), survivor.stats()
    robot_stats = st2 if victim == "robot" else st_survivor
    assert robot_stats["rejected_messages"] == 0
    served = st2["actions"] if victim == "robot" else st2["decisions"]
    assert served == sum(len(by_ep[e]) - 1 for e in later)
    assert "Traceback" not in sim.text() + survivor.text() + restarted.text()
    assert "interrupted" in sim.text()
    both = {"robot": st2, "observer": st_survivor} if victim == "robot" else {"robot": st_survivor, "observer": st2}
    summary = summarize({"sim": s, **both}, None, 0.0, {}, {})
    assert summary["interrupted_episodes"] == s["interrupted_episodes"]
    assert summary["episodes"] == episodes


# -- peers that never come -------------------------------------------------------------------

@pytest.mark.slow
def test_sim_kill9_and_restart_starts_a_new_run(tmp_path: Path, ros_domain: int,
                                                models: dict[str, Path]) -> None:
    """The restarted sim numbers its episodes from 0 again: the robot recognises the new run
    (its step 0 stamped later than anything before) instead of rejecting it as stale, the
    observer resets, and every state of the new run gets its action. The nodes share a run key
    (authenticated links, as under ``dfc run``): the new sim's tagged stamp, not a silent gap,
    is what marks the new run."""
    from dfc_msgs.msg import Action, SimState

    from dfc_ros.nodes.auth import write_key_file

    args = _node_args(models, record=False)
    key = tmp_path / "run.key"
    write_key_file(key)
    for a in args.values():
        a["key_file"] = key
    args["robot"]["action_subscribers"] += ",test_peer"
    args["sim"]["state_subscribers"] += ",test_peer"
    peer = Peer(ros_domain)
    states: list[tuple[int, int, int, bool]] = []  # (sim generation, episode, step, final)
    actions: list[tuple[int, int]] = []
    generation = [1]
    peer.node.create_subscription(
        SimState, TOPIC_SIM_STATE,
        lambda m: states.append((generation[0], m.episode, m.step, m.terminated or m.truncated)), qos_profile())
    peer.node.create_subscription(Action, TOPIC_ACTION, lambda m: actions.append((m.episode, m.step)),
                                  qos_profile())
    procs: list[NodeProc] = []
    try:
        robot = NodeProc("robot", ros_domain, tmp_path, env=RESTART_ENV, **args["robot"])
        observer = NodeProc("observer", ros_domain, tmp_path, env=RESTART_ENV, **args["observer"])
        sim1 = NodeProc("sim", ros_domain, tmp_path, tag="sim1", env=RESTART_ENV, episodes=1000, **args["sim"])
        procs += [robot, observer, sim1]
        wait_until(lambda: any(e >= 2 and st >= 2 for _g, e, st, _f in states), UP_S, "episode 2 under way",
                   procs, peer.spin)
        sim1.kill9()
        peer.spin_for(0.5)
        n_before = len(actions)
        generation[0] = 2
        sim2 = NodeProc("sim", ros_domain, tmp_path, tag="sim2", env=RESTART_ENV, episodes=3, **args["sim"])
        procs.append(sim2)
        wait_until(lambda: not sim2.alive(), 120, "the new sim's end", [robot, observer], peer.spin, show=[sim2])
        assert sim2.wait(5) == 0, sim2.text()[-3000:]
        peer.spin_for(0.5)
        codes = stop_together([observer, robot])
        assert codes == {"observer": 0, "robot": 0}, exit_report(codes, procs)
    finally:
        stop_all(procs)
        peer.close()
    s2, rs = sim2.stats(), robot.stats()
    assert s2["episodes"] == 3 and s2["interrupted_episodes"] == 0
    assert rs["sim_restarts"] == 1 and rs["rejected_messages"] == 0, rs
    os_ = observer.stats()
    assert os_["sim_restarts"] == 1 and os_["rejected_messages"] == 0, os_
    new_run = [(e, st) for g, e, st, final in states if g == 2 and not final]
    assert {e for e, _st in new_run} == {0, 1, 2}
    assert set(new_run) <= set(actions[n_before:])  # every state of the new run was answered


def test_unmatched_nodes_exit_with_a_clear_message(tmp_path: Path, ros_domain: int,
                                                   models: dict[str, Path]) -> None:
    """Each node alone on its domain, with a 2 s match timeout: exit code 3, a line saying
    which peers are missing, no traceback, no hang."""
    args = _node_args(models, record=True)
    for a in args.values():
        a["match_timeout_s"] = 2.0
    t0 = time.monotonic()
    # Each on a domain of its own (together, the robot's action publisher would match the
    # sim's subscription, and so on).
    procs = [NodeProc(name, ros_domain if name == "sim" else next_domain_id(), tmp_path, **a)
             for name, a in args.items()]
    try:
        codes = {p.name: p.wait(UP_S) for p in procs}
    finally:
        stop_all(procs)
    assert time.monotonic() - t0 < UP_S
    assert codes == {"robot": 3, "observer": 3, "sim": 3}
    needles = {"robot": "peers did not match within 2 s: /dfc/action: subscribers dfc_sim, dfc_recorder missing",
               "observer": "peers did not match within 2 s: /dfc/features: subscribers dfc_robot, dfc_recorder missing",
               "sim": "peers did not match within 2 s: /dfc/sim_state: subscribers dfc_observer, dfc_recorder "
                      "missing; /dfc/action: publishers dfc_robot missing"}
    for p in procs:
        text = p.text()
        assert needles[p.name] in text, text
        assert "Traceback" not in text, text
        assert p.stats()["exit_code"] == 3


# -- start order -----------------------------------------------------------------------------

@pytest.mark.parametrize("order", [("sim", "observer", "robot", "recorder"),
                                   ("recorder", "robot", "sim", "observer")],
                         ids=["reverse", "observer-last"])
def test_start_order_does_not_matter(tmp_path: Path, models: dict[str, Path],
                                     order: tuple[str, ...]) -> None:
    """Each node is started once the previous one is up and waiting; the run completes its
    episodes and the bag holds everything sent."""
    domain = next_domain_id()
    episodes = 3
    bag = tmp_path / "order.mcap"
    args = _node_args(models, record=True)
    args["sim"]["episodes"] = episodes
    args["recorder"] = {"bag_path": bag}
    ready = {"recorder": "recording", "robot": "waiting for", "observer": "waiting for",
             "sim": "waiting for"}
    procs: dict[str, NodeProc] = {}
    try:
        for name in order:
            procs[name] = NodeProc(name, domain, tmp_path, **args[name])
            procs[name].wait_log(ready[name], UP_S)
        assert procs["sim"].wait(120) == 0, procs["sim"].text()[-3000:]
        codes = stop_together([procs["robot"], procs["observer"]])
        codes.update(stop_together([procs["recorder"]]))
        assert codes == {"robot": 0, "observer": 0, "recorder": 0}, exit_report(codes, list(procs.values()))
    finally:
        stop_all(list(procs.values()))
    s = procs["sim"].stats()
    assert s["episodes"] == episodes and s["interrupted_episodes"] == 0
    sent = _per_topic_sent(s, procs["observer"].stats(), procs["robot"].stats())
    steps = sum(s["lengths"])
    assert sent == {TOPIC_SIM_STATE: steps + episodes, TOPIC_FEATURES: steps, TOPIC_ACTION: steps}
    rec = procs["recorder"].stats()
    assert {t: v["messages"] for t, v in rec["topics"].items()} == sent
    assert is_complete(bag)
    assert all("Traceback" not in p.text() for p in procs.values())


# -- an interrupted episode among episodes in flight ------------------------------------------

def test_episodes_in_flight_survive_an_interruption(tmp_path: Path, ros_domain: int) -> None:
    """The sim with 2 lanes (``parallel_episodes``), the test process as its robot: it answers
    every episode but 0. Episode 1 finishes while 0 waits; when 0's action times out the sim
    marks it interrupted and, to complete the 3 episodes asked for, runs episode 2 in lane 0
    and episode 3 in lane 1 (retired after episode 1, given one more id by the interruption)."""
    from dfc_msgs.msg import Action, SimState

    peer = Peer(ros_domain)
    states: list[tuple[int, int, bool, bool]] = []  # (episode, step, final, interrupted)
    pub = peer.node.create_publisher(Action, TOPIC_ACTION, qos_profile())

    def on_state(m: SimState) -> None:
        final = bool(m.terminated or m.truncated)
        states.append((m.episode, m.step, final, bool(m.interrupted)))
        if m.episode != 0 and not final and not m.interrupted:
            pub.publish(Action(episode=m.episode, step=m.step, action=m.step % 2))

    peer.node.create_subscription(SimState, TOPIC_SIM_STATE, on_state, qos_profile())
    sim = NodeProc("sim", ros_domain, tmp_path, episodes=3, parallel_episodes=2, max_steps=4,
                   action_timeout_s=1.0, state_subscribers="test_peer", action_publishers="test_peer",
                   match_timeout_s=UP_S)
    try:
        wait_until(lambda: not sim.alive(), UP_S + 30, "the sim's end", [], peer.spin, show=[sim])
        assert sim.wait(5) == 0, sim.text()[-3000:]
        peer.spin_for(0.3)
    finally:
        stop_all([sim])
        peer.close()
    st = sim.stats()
    assert st["parallel_episodes"] == 2 and st["completed"]
    assert st["interrupted"] == [{"episode": 0, "step": 0}]
    assert st["episodes"] == 3 and st["lengths"] == [4, 4, 4]  # episodes 1, 2, 3
    assert [s[:2] for s in states if s[3]] == [(0, 0)]
    for e in (1, 2, 3):
        assert [s[1] for s in states if s[0] == e] == list(range(5)), states
    # Episode 3 (lane 1's second) started only after episode 0's interruption.
    assert states.index((0, 0, False, True)) < states.index((3, 0, False, False))
    assert st["ignored_actions"] == 0


# -- a shutdown that hangs is cut short, and says where it hung -------------------------------

def _stuck_process(arm: str) -> subprocess.Popen[str]:
    code = ("import signal, sys, time\n"
            "from dfc_ros.nodes.process import ExitWatchdog\n"
            "signal.signal(signal.SIGTERM, lambda *_: None)  # a handler that only flags a stop\n"
            "w = ExitWatchdog('dfc-test')\n"
            "w.exit_code = 3\n"
            f"{arm}\n"
            "print('armed', flush=True)\n"
            "def stuck_in_teardown():\n"
            "    time.sleep(30)\n"
            "stuck_in_teardown()\n")
    return subprocess.Popen([sys.executable, "-c", code], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)


@pytest.mark.parametrize("arm", ["w.arm(0.3, 'the DDS teardown')",
                                 "w.watch_signals(0.3, 'the DDS teardown')"],
                         ids=["phase", "after-sigterm"])
def test_exit_watchdog_ends_a_stuck_shutdown_and_shows_where(arm: str) -> None:
    """``ExitWatchdog`` (armed by every node's main): past a phase's deadline, or past the
    deadline after SIGTERM while the main thread stays busy, the process exits with the node's
    own exit code and prints each thread's stack."""
    proc = _stuck_process(arm)
    try:
        assert proc.stdout.readline() == "armed\n"
        t0 = time.monotonic()
        if "watch_signals" in arm:
            time.sleep(1.0)
            assert proc.poll() is None  # nothing armed before the signal
            proc.send_signal(signal.SIGTERM)
        out, err = proc.communicate(timeout=20)
    finally:
        proc.kill()
    assert proc.returncode == 3 and time.monotonic() - t0 < 15, err
    assert "dfc-test: the DDS teardown did not finish within 0.3 s" in err
    assert "stuck_in_teardown" in err  # the stack of the stuck thread


def test_exit_watchdog_backstop_ends_a_process_whose_exit_hangs() -> None:
    """The last resort armed for the DDS teardown ends the process with the node's own exit
    code even while C code holds the GIL (no Python thread, the watchdog's included, can run:
    a call through ``ctypes.PyDLL`` keeps the GIL), and prints the stacks first."""
    code = ("import ctypes\n"
            "from dfc_ros.nodes.process import ExitWatchdog\n"
            "ExitWatchdog.backstop(1.5, 3)\n"
            "def stuck_holding_the_gil():\n"
            "    ctypes.PyDLL(None).sleep(30)\n"
            "stuck_holding_the_gil()\n")
    t0 = time.monotonic()
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=20)
    assert out.returncode == 3 and time.monotonic() - t0 < 15, out
    from dfc_ros.nodes.process import cut_short_at

    assert cut_short_at(out.stderr) >= 0 and "stuck_holding_the_gil" in out.stderr, out.stderr


def test_run_summary_names_a_node_whose_shutdown_was_cut_short(tmp_path: Path) -> None:
    """``dfc run``'s summary lists (and prints) the nodes whose ExitWatchdog fired."""
    import io

    from rich.console import Console

    from dfc_ros.nodes.launch import print_run_summary, summarize
    from dfc_ros.nodes.process import CUT_SHORT_MARK

    logs = {"robot": tmp_path / "robot.log", "sim": tmp_path / "sim.log"}
    logs["robot"].write_text(f"dfc-robot: the DDS teardown{CUT_SHORT_MARK}6 s; exiting (code 0).\n")
    logs["sim"].write_text("[INFO] done\n")
    summary = summarize({}, None, 1.0, {"robot": 0, "sim": 0}, logs)
    assert summary["shutdowns_cut_short"] == ["robot"]
    out = io.StringIO()
    print_run_summary(summary, Console(file=out, width=200))
    assert "robot: its shutdown hung and was cut short" in out.getvalue()
