"""Authenticated links (dfc_ros/nodes/auth.py): the run key file, the tag's place in each
message type's CDR, what fails and why; the receivers' rules against replays within a run;
and the whole system (real processes over real DDS, loopback, own domains, tiny random models)
under an attacker on the same domain that forges answers to every state, replays an earlier
run's recorded messages and this run's own: none of its messages is accepted, every episode is
the one a run without it has (the same seeds), and every receiver counts what it rejected.
Without authentication the same forger steers the sim."""

from __future__ import annotations

import json
import os
import random
import threading
import time
from pathlib import Path
from typing import Any

import pytest
from conftest import invoke_dfc, next_domain_id
from hypothesis import given, settings
from hypothesis import strategies as st
from node_procs import Peer, make_tiny_models

from dfc_ros.nodes.auth import (
    TAG_BYTES,
    KeyFileError,
    Kind,
    LinkAuth,
    RunKey,
    ensure_key_file,
    read_key_file,
    tag_offset,
    write_key_file,
)
from dfc_ros.nodes.qos import TOPIC_ACTION, TOPIC_FEATURES, TOPIC_SIM_STATE, qos_profile
from dfc_ros.nodes.runtime import RECORDER, PeerNeed

TOPIC_KIND = {TOPIC_SIM_STATE: Kind.SIM_STATE, TOPIC_FEATURES: Kind.FEATURES, TOPIC_ACTION: Kind.ACTION}


def _msg(kind: Kind, episode: int = 3, step: int = 9, frame_id: str = "", bits: int = 3) -> Any:
    from dfc_msgs.msg import Action, Features, SimState

    if kind is Kind.FEATURES:
        m = Features(episode=episode, step=step, codebook_bits=bits, payload=bytes(range(bits)))
    elif kind is Kind.ACTION:
        m = Action(episode=episode, step=step, action=1, prob_right=0.7, value=3.5, codebook_bits=bits)
    else:
        m = SimState(episode=episode, step=step, x=0.1, x_dot=-0.2, theta=0.01, theta_dot=0.3, action=1,
                     reward=0.9, truncated=True)
    m.header.frame_id = frame_id
    m.header.stamp.sec, m.header.stamp.nanosec = 1_766_000_000, 5
    return m


def _serialized(kind: Kind, **kw: Any) -> bytes:
    from rclpy.serialization import serialize_message

    return serialize_message(_msg(kind, **kw))


# -- the key file -----------------------------------------------------------------------------

def test_key_file_is_private_and_checked(tmp_path: Path) -> None:
    path = tmp_path / "run.key"
    key = write_key_file(path)
    assert os.stat(path).st_mode & 0o777 == 0o600
    assert read_key_file(path) == key and ensure_key_file(path) == key
    with pytest.raises(KeyFileError, match="already exists"):
        write_key_file(path)
    os.chmod(path, 0o640)
    with pytest.raises(KeyFileError, match="group or others"):
        read_key_file(path)
    made = ensure_key_file(tmp_path / "new.key")  # created when missing
    assert made != key and read_key_file(tmp_path / "new.key") == made
    for text in ("", "{}", '{"dfc_run_key": 1, "key": "00", "nonce": "00"}', "not json"):
        bad = tmp_path / f"bad{len(text)}.key"
        bad.write_text(text)
        os.chmod(bad, 0o600)
        with pytest.raises(KeyFileError):
            read_key_file(bad)
    with pytest.raises(KeyFileError, match="not found"):
        read_key_file(tmp_path / "missing.key")


def test_bad_key_files_are_one_line_errors(tmp_path: Path) -> None:
    """`dfc run`: a key file readable by others, or one with --no-auth, exits 2 in one line
    before any node starts."""
    from dfc_ros.nodes.launch import RunConfig

    shared = tmp_path / "shared.key"
    write_key_file(shared)
    os.chmod(shared, 0o644)
    code, out = invoke_dfc(["run", "--key-file", str(shared), "--no-bag"])
    assert code == 2 and "group or others" in out and "Traceback" not in out, out
    assert len([ln for ln in out.splitlines() if ln.strip()]) == 1, out
    code, out = invoke_dfc(["run", "--key-file", str(shared), "--no-auth"])
    assert code == 2 and "--key-file" in out and "Traceback" not in out, out
    with pytest.raises(ValueError, match="key_file"):
        RunConfig(key_file=shared, auth=False)


# -- the tag in the CDR of each type ----------------------------------------------------------

@settings(max_examples=60, deadline=None)
@given(kind=st.sampled_from(list(Kind)), frame_id=st.text(max_size=11), bits=st.integers(0, 6),
       episode=st.integers(0, 2**32 - 1), step=st.integers(0, 2**32 - 1), pad=st.integers(0, 3))
def test_every_message_signs_and_checks(kind: Kind, frame_id: str, bits: int, episode: int, step: int,
                                        pad: int) -> None:
    """rclpy puts the tag in the last 8 bytes (so ``sign`` may), the layout walk finds it there
    whatever the frame_id and payload, DDS's zero padding after it is accepted, and the signed
    message decodes with the tag in its field."""
    from dfc_msgs.msg import Action, Features, SimState
    from rclpy.serialization import deserialize_message

    data = _serialized(kind, episode=episode, step=step, frame_id=frame_id, bits=bits)
    assert tag_offset(kind, data) == len(data) - TAG_BYTES
    auth = LinkAuth(RunKey.new())
    signed = auth.sign(kind, data)
    assert len(signed) == len(data) and signed[:-TAG_BYTES] == data[:-TAG_BYTES]
    assert auth.check(kind, signed) is None
    assert auth.check(kind, signed + bytes(pad)) is None
    cls = {Kind.FEATURES: Features, Kind.ACTION: Action, Kind.SIM_STATE: SimState}[kind]
    m = deserialize_message(signed, cls)
    assert bytes(m.tag) == signed[-TAG_BYTES:] and (m.episode, m.step) == (episode, step)


@settings(max_examples=40, deadline=None)
@given(kind=st.sampled_from(list(Kind)), frame_id=st.text(max_size=5), where=st.integers(0, 10_000),
       flip=st.integers(1, 255))
def test_any_changed_byte_fails(kind: Kind, frame_id: str, where: int, flip: int) -> None:
    """Change any one byte of a signed message (a field, a length, the tag): it fails."""
    auth = LinkAuth(RunKey.new())
    signed = bytearray(auth.sign(kind, _serialized(kind, frame_id=frame_id)))
    signed[where % len(signed)] ^= flip
    why = auth.check(kind, bytes(signed))
    assert why is not None and why[0] in ("bad_tag", "undecodable", "no_tag"), why


def test_what_fails_and_why() -> None:
    key = RunKey.new()
    auth = LinkAuth(key)
    data = {k: _serialized(k) for k in Kind}
    signed = {k: auth.sign(k, d) for k, d in data.items()}
    for k in Kind:
        assert auth.check(k, data[k])[0] == "no_tag"  # sent without a key
        assert LinkAuth(RunKey.new()).check(k, signed[k])[0] == "bad_tag"  # another run's key
        assert LinkAuth(RunKey(key.key, os.urandom(16))).check(k, signed[k])[0] == "bad_tag"  # same key, other run
        assert auth.check(k, signed[k][:-1])[0] == "undecodable"  # cut into the tag
        assert auth.check(k, signed[k] + bytes(4))[0] == "undecodable"  # more than padding after it
        assert auth.check(k, signed[k] + b"\x01")[0] == "undecodable"
        assert auth.check(k, b"\x00\x01\x00\x00" + bytes(8))[0] == "undecodable"
        for other in Kind:  # one type's signed bytes never pass as another's
            if other is not k:
                assert auth.check(other, signed[k]) is not None
    # Switched off: nothing is tagged, nothing is checked.
    off = LinkAuth(None)
    assert off.sign(Kind.ACTION, data[Kind.ACTION]) == data[Kind.ACTION]
    assert off.check(Kind.ACTION, b"garbage") is None and not off.enabled


@settings(max_examples=300, deadline=None)
@given(kind=st.sampled_from(list(Kind)), data=st.one_of(
    st.binary(max_size=120), st.builds(lambda tail: b"\x00\x01\x00\x00" + tail, st.binary(max_size=120))))
def test_check_rejects_any_bytes_without_raising(kind: Kind, data: bytes) -> None:
    why = LinkAuth(RunKey.new()).check(kind, data)
    assert why is not None and why[0] in ("undecodable", "no_tag", "bad_tag") and why[1]


def test_a_node_with_a_bad_key_file_exits_2_in_one_line(tmp_path: Path) -> None:
    import subprocess
    import sys

    from dfc_ros.nodes.common import child_env

    key = tmp_path / "open.key"
    write_key_file(key)
    os.chmod(key, 0o604)
    domain = next_domain_id()
    r = subprocess.run([sys.executable, "-m", "dfc_ros.nodes.sim_node", "--key-file", str(key), "--domain-id",
                        str(domain)], env=child_env(domain), capture_output=True, text=True, timeout=120)
    err = [ln for ln in r.stderr.splitlines() if ln.strip()]
    assert r.returncode == 2 and len(err) == 1 and "group or others" in err[0], r.stderr
    assert "Traceback" not in r.stdout + r.stderr


def test_features_precheck_knows_the_tag() -> None:
    from dfc_ros.nodes.cores import features_cdr_problem

    data = _serialized(Kind.FEATURES, bits=6)
    assert features_cdr_problem(data) is None
    assert "tag" in features_cdr_problem(data[:-1])


# -- the receivers' rules against replays within a run ------------------------------------------

def test_sim_keeps_the_latest_revision_by_stamp() -> None:
    """Real time: a revision (later stamp) replaces a provisional action; a replayed copy of the
    provisional one, arriving after it, is ignored."""
    from dfc_ros.nodes.cores import SimCore

    core = SimCore(1, 0, 500, 1, True, lambda *a: None, lambda: None)
    core.start()
    core.action(0, 0, 1, 0.0, stamp_ns=100)  # provisional
    core.action(0, 0, 0, 0.0, stamp_ns=200)  # its revision
    core.action(0, 0, 1, 0.0, stamp_ns=100)  # the provisional one replayed
    assert core.lanes[0].pending_action == 0 and core.revised_actions == 1 and core.ignored_actions == 1
    core.action(0, 1, 1, 0.0, stamp_ns=300)  # early, for the next step
    core.action(0, 1, 0, 0.0, stamp_ns=250)  # an older one for it
    core.tick()
    assert core.lanes[0].pending_action == 1 and core.ignored_actions == 2


def test_observer_admits_states_in_order_and_a_restarted_sim() -> None:
    from dfc_ros.nodes.cores import ObserverCore

    core = ObserverCore.__new__(ObserverCore)  # admit_state and robot_acted need no models
    core.last_state, core.last_state_stamp_ns, core.last_state_t, core.restarts = None, 0, 0.0, 0
    core.feedback = {}
    assert core.admit_state(0, 0, 1_000, 10.0) is None
    assert core.admit_state(0, 1, 1_001, 10.0) is None
    assert core.admit_state(0, 1, 1_001, 10.0)[0] == "out_of_order"  # a duplicate / replay
    assert core.admit_state(0, 0, 1_000, 10.0)[0] == "out_of_order"  # a replayed step 0
    assert core.admit_state(1, 0, 1_002, 10.0) is None  # the next episode
    assert core.admit_state(0, 5, 1_003, 10.0)[0] == "stale_episode"
    assert core.admit_state(0, 0, 999, 99.0)[0] == "stale_episode"  # old stamp: a gap alone is not enough
    assert core.admit_state(0, 0, 999, 99.0, restart_gap_s=2.0) is None  # without a key it is
    assert core.admit_state(0, 0, 5_000, 99.0) is None and core.restarts == 2  # a later stamp: a new sim
    core.robot_acted(0, 0, 1, stamp_ns=10, bits=0)
    core.robot_acted(0, 0, 0, stamp_ns=20, bits=3)  # the revision (the late message arrived)
    core.robot_acted(0, 0, 1, stamp_ns=10, bits=0)  # the provisional one replayed
    assert core.feedback[(0, 0)] == (20, 0, 3)


def test_robot_with_a_key_needs_a_later_stamp_to_restart() -> None:
    import numpy as np

    from dfc_ros.agents.robot import Robot, RobotSpec
    from dfc_ros.codec import wire
    from dfc_ros.codec.vqvae import VQVAE
    from dfc_ros.nodes.cores import RobotCore

    core = RobotCore(VQVAE(), Robot(RobotSpec("robust")), restart_gap_s=None)
    p3 = wire.pack(np.arange(8) % 8, 3)
    core.receive(0, 0, 3, p3)
    core.receive(0, 1, 3, p3)
    core.last_valid_t, core.last_valid_stamp_ns = 100.0, 5_000
    assert not core.check_restart(0, 0, 4_000, 1_000.0)  # a replayed step 0, however late
    assert core.check_restart(0, 0, 5_001, 100.1) and core.restarts == 1


# -- the system under attack --------------------------------------------------------------------

EPISODES, SEED = 4, 11


@pytest.fixture(scope="module")
def models(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    return make_tiny_models(tmp_path_factory.mktemp("models"), seed=6)


def _run(workdir: Path, models: dict[str, Path], domain: int, **kw: Any) -> dict[str, Any]:
    from dfc_ros.nodes.launch import run_system

    return run_system(episodes=EPISODES, seed=SEED, mode="lockstep", domain_id=domain, bag=workdir / "run.mcap",
                      vqvae_path=models["vqvae"], robot_path=models["robot"], observer_path=models["observer"],
                      workdir=workdir, timeout_s=180, print_summary=False, **kw)


def _attacked_run(workdir: Path, models: dict[str, Path], domain: int, **kw: Any) -> dict[str, Any]:
    """A run whose start-up gates wait for the attacker's subscriptions too, so that it hears
    every state from step 0 (discovery with a participant that was there first can lag)."""
    return _run(workdir, models, domain, extra_subscribers=("attacker",), **kw)


@pytest.fixture(scope="module")
def baseline(tmp_path_factory: pytest.TempPathFactory, models: dict[str, Path]) -> dict[str, Any]:
    """A run nobody attacks; its bag is what the replayer replays in the next run."""
    work = tmp_path_factory.mktemp("baseline")
    s = _run(work, models, next_domain_id())
    assert s["ok"] and s["auth"]["scheme"] != "off"
    assert s["rejected_by_node"] == {"sim": {}, "observer": {}, "robot": {}}
    return {"summary": s, "bag": work / "run.mcap", "key": work / "run.key"}


def _decode(topic: str, data: bytes) -> Any:
    from dfc_msgs.msg import Action, Features, SimState
    from rclpy.serialization import deserialize_message

    return deserialize_message(data, {TOPIC_SIM_STATE: SimState, TOPIC_FEATURES: Features, TOPIC_ACTION: Action}[topic])


def _bag_by_step(bag: Path) -> dict[str, dict[tuple[int, int], bytes]]:
    """A bag's raw messages per topic by (episode, step) (the first of each)."""
    from dfc_ros.bag.reader import iter_raw

    out: dict[str, dict[tuple[int, int], bytes]] = {t: {} for t in TOPIC_KIND}
    for raw in iter_raw(bag, list(TOPIC_KIND)):
        m = _decode(raw.topic, raw.data)
        out[raw.topic].setdefault((m.episode, m.step), raw.data)
    return out


class Attacker:
    """A participant on the run's domain without its key, spun in a thread. On every
    non-final state (e, t) of the run it publishes, on each of the three topics:
    ``forge``: a well-formed message of its own for (e, t) -- Features with 6 bits of random
    payload and a random tag, an Action with a random action and an all-zero tag (a sender
    without a key; ``prob_right`` -1 marks it), the state (e, t + 1) with a random tag;
    ``replay``: the messages of an earlier run's bag for (e, t) (the state: (e, t + 1)), the
    same seeds, so the same episode and step, content and all but the stamps and the tag;
    ``echo``: this run's own messages for (e, t - 1), as it captured them from the wire."""

    def __init__(self, domain: int, forge: bool = True, replay_bag: Path | None = None, echo: bool = False) -> None:
        self.peer = Peer(domain, "attacker")
        self.forge, self.echo = forge, echo
        self.recorded = _bag_by_step(replay_bag) if replay_bag is not None else None
        self.captured: dict[str, dict[tuple[int, int], bytes]] = {t: {} for t in TOPIC_KIND}
        self.sent: dict[str, int] = {f"{what}:{t}": 0 for what in ("forge", "replay", "echo") for t in TOPIC_KIND}
        self.mine: set[bytes] = set()
        self.rng = random.Random(5)
        from dfc_msgs.msg import Action, Features, SimState

        self.classes = ((TOPIC_SIM_STATE, SimState), (TOPIC_FEATURES, Features), (TOPIC_ACTION, Action))
        self.pubs = {t: self.peer.node.create_publisher(c, t, qos_profile()) for t, c in self.classes}
        # The attacker subscribes (and the run, whose gates wait for its subscriptions, starts)
        # only once the recorder has matched its writers, so the bag holds what it sends from
        # step 0 on. (The recorder subscribes before the link nodes' gates open; waiting for
        # their readers here would deadlock with those gates.)
        self.needs = [PeerNeed(pub, (RECORDER,)) for pub in self.pubs.values()]
        self.subscribed = False
        self.error: Exception | None = None
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._spin, daemon=True)

    def __enter__(self) -> Attacker:
        self._thread.start()
        return self

    def __exit__(self, *exc: Any) -> None:
        self._stop.set()
        self._thread.join(10)
        self.peer.close()
        if self.error is not None:
            raise AssertionError(f"the attacker failed: {self.error!r}") from self.error

    def _spin(self) -> None:
        try:
            give_up = time.monotonic() + 120
            while not self._stop.is_set():
                self.peer.spin(0.01)
                if not self.subscribed and all(n.check(self.peer.node)[0] for n in self.needs):
                    for topic, cls in self.classes:
                        self.peer.node.create_subscription(cls, topic, lambda d, t=topic: self._heard(t, d),
                                                           qos_profile(), raw=True)
                    self.subscribed = True
                elif not self.subscribed and time.monotonic() > give_up:
                    raise TimeoutError("the recorder never matched the attacker's writers")
        except Exception as e:  # noqa: BLE001 - reported by __exit__
            self.error = e

    def _send(self, what: str, topic: str, data: bytes) -> None:
        self.mine.add(data)
        self.pubs[topic].publish(data)
        self.sent[f"{what}:{topic}"] += 1

    def _heard(self, topic: str, data: bytes) -> None:
        if data in self.mine:
            return  # our own
        m = _decode(topic, data)
        self.captured[topic].setdefault((m.episode, m.step), data)
        if topic != TOPIC_SIM_STATE or m.terminated or m.truncated or m.interrupted:
            return
        e, t = m.episode, m.step
        if self.forge:
            from rclpy.serialization import serialize_message

            f = _msg(Kind.FEATURES, e, t, bits=6)
            f.payload = self.rng.randbytes(6)
            f.tag = list(self.rng.randbytes(TAG_BYTES))
            self._send("forge", TOPIC_FEATURES, serialize_message(f))
            a = _msg(Kind.ACTION, e, t)
            a.action, a.prob_right = self.rng.randrange(2), -1.0
            self._send("forge", TOPIC_ACTION, serialize_message(a))
            s = _msg(Kind.SIM_STATE, e, t + 1)
            s.truncated, s.x, s.theta = False, self.rng.uniform(-2, 2), self.rng.uniform(-0.2, 0.2)
            s.tag = list(self.rng.randbytes(TAG_BYTES))
            self._send("forge", TOPIC_SIM_STATE, serialize_message(s))
        if self.recorded is not None:
            for topic_, key in ((TOPIC_FEATURES, (e, t)), (TOPIC_ACTION, (e, t)), (TOPIC_SIM_STATE, (e, t + 1))):
                if key in self.recorded[topic_]:
                    self._send("replay", topic_, self.recorded[topic_][key])
        if self.echo and t > 0:
            for topic_ in TOPIC_KIND:
                old = self.captured[topic_].get((e, t - 1))
                if old is not None:
                    self._send("echo", topic_, old)


def _verified(bag: Path, key_file: Path) -> tuple[dict[str, list[Any]], dict[str, int]]:
    """The bag's messages that carry the run's tag, per topic, each distinct one once (an
    echoed copy is the same bytes), decoded; and how many others each topic holds."""
    from dfc_ros.bag.reader import iter_raw

    auth = LinkAuth(read_key_file(key_file))
    good: dict[str, list[Any]] = {t: [] for t in TOPIC_KIND}
    seen: set[bytes] = set()
    other = dict.fromkeys(TOPIC_KIND, 0)
    for raw in iter_raw(bag, list(TOPIC_KIND)):
        if auth.check(TOPIC_KIND[raw.topic], raw.data) is not None:
            other[raw.topic] += 1
        elif raw.data not in seen:
            seen.add(raw.data)
            good[raw.topic].append(_decode(raw.topic, raw.data))
    return good, other


def _content(topic: str, m: Any) -> tuple[Any, ...]:
    """What a message says, stamps and tag aside."""
    if topic == TOPIC_FEATURES:
        return (m.episode, m.step, m.codebook_bits, bytes(m.payload))
    if topic == TOPIC_ACTION:
        return (m.episode, m.step, m.action, m.prob_right, m.value, m.codebook_bits)
    return (m.episode, m.step, m.x, m.x_dot, m.theta, m.theta_dot, m.action, m.reward, m.terminated, m.truncated)


@pytest.mark.slow
def test_nobody_without_the_key_steers_the_run(tmp_path: Path, models: dict[str, Path],
                                                baseline: dict[str, Any]) -> None:
    """Forged answers to every state, the earlier run's recorded messages and this run's own
    messages replayed, on all three topics while the run goes on: not one is accepted (the
    tagged messages in the bag are exactly the baseline run's, action values included, which
    a single accepted foreign message would have changed), the episodes are the baseline's,
    and each receiver counted its rejections by reason."""
    domain = next_domain_id()
    with Attacker(domain, forge=True, replay_bag=baseline["bag"], echo=True) as attacker:
        s = _attacked_run(tmp_path, models, domain)
    assert s["ok"], s["error"]
    base = baseline["summary"]
    assert s["episode_lengths"] == base["episode_lengths"] and s["interrupted_episodes"] == 0
    sent = attacker.sent
    assert all(n > 0 for n in sent.values()), sent

    # The bag holds what crossed the wire, the attacker's messages too; those with this run's
    # tag are the baseline run's messages, one for one.
    good, other = _verified(tmp_path / "run.mcap", tmp_path / "run.key")
    want, _ = _verified(baseline["bag"], baseline["key"])
    for topic in TOPIC_KIND:  # (the lanes interleave differently from run to run)
        assert sorted(_content(topic, m) for m in good[topic]) == sorted(_content(topic, m) for m in want[topic]), topic
        assert other[topic] <= sent[f"forge:{topic}"] + sent[f"replay:{topic}"]
    assert other[TOPIC_FEATURES] > 0
    assert s["topics"][TOPIC_FEATURES]["messages"] == s["steps"] == len(good[TOPIC_FEATURES])

    # Each receiver rejected, by reason, never more than the attacker sent of that kind.
    by = s["rejected_by_node"]
    robot = by["robot"]
    assert set(robot) <= {"bad_tag", "out_of_order", "stale_episode"}, robot  # replays: order rules
    assert 0 < robot["bad_tag"] <= sent[f"forge:{TOPIC_FEATURES}"] + sent[f"replay:{TOPIC_FEATURES}"]
    assert 0 < robot.get("out_of_order", 0) <= sent[f"echo:{TOPIC_FEATURES}"]
    received = s["received"]["robot"][TOPIC_FEATURES]["messages"]
    assert received == s["steps"] + sum(robot.values())  # it acted once on each of the rest
    sim = by["sim"]
    assert set(sim) <= {"bad_tag", "no_tag"} and sim.get("no_tag", 0) > 0 and sim.get("bad_tag", 0) > 0, sim
    assert sim["no_tag"] <= sent[f"forge:{TOPIC_ACTION}"] and sim["bad_tag"] <= sent[f"replay:{TOPIC_ACTION}"]
    obs = json.loads((tmp_path / "observer.json").read_text())
    states = obs["rejected_by_topic"][TOPIC_SIM_STATE]
    # this run's own states echoed: out of order, or of an episode already over (stale)
    assert set(states) <= {"bad_tag", "out_of_order", "stale_episode"} and states["bad_tag"] > 0, states
    assert states["bad_tag"] <= sent[f"forge:{TOPIC_SIM_STATE}"] + sent[f"replay:{TOPIC_SIM_STATE}"]
    assert 0 < states.get("out_of_order", 0) + states.get("stale_episode", 0) <= sent[f"echo:{TOPIC_SIM_STATE}"]
    # in lockstep the observer's feedback is in the (checked) SimStates: it reads no /dfc/action at all
    assert TOPIC_ACTION not in obs["rejected_by_topic"] and TOPIC_ACTION not in obs["received"]
    assert obs["decisions"] == s["steps"]
    assert obs["sim_restarts"] == 0


@pytest.mark.slow
def test_without_auth_the_forger_steers_the_sim(tmp_path: Path, models: dict[str, Path],
                                                baseline: dict[str, Any]) -> None:
    """The control: the same forger against a run with ``auth=False``. Its actions reach the
    sim before the robot's and are applied (the states' applied actions are the forger's where
    they differ from the robot's), which is what the tags prevent above."""
    domain = next_domain_id()
    with Attacker(domain, forge=True) as attacker:
        s = _attacked_run(tmp_path, models, domain, auth=False)
    assert s["ok"] and s["auth"] == {"scheme": "off"}, s["error"]
    assert attacker.sent[f"forge:{TOPIC_ACTION}"] > 0
    assert s["rejected_by_node"]["sim"] == {}  # nothing is checked
    from dfc_ros.bag.reader import iter_raw

    applied: dict[tuple[int, int], int] = {}
    robot: dict[tuple[int, int], int] = {}
    for raw in iter_raw(tmp_path / "run.mcap", [TOPIC_SIM_STATE, TOPIC_ACTION]):
        m = _decode(raw.topic, raw.data)
        if raw.topic == TOPIC_SIM_STATE and m.step > 0 and m.tag.tolist() == [0] * TAG_BYTES:
            applied.setdefault((m.episode, m.step - 1), m.action)
        elif raw.topic == TOPIC_ACTION and m.prob_right >= 0:
            robot.setdefault((m.episode, m.step), m.action)
    steered = [k for k, a in applied.items() if k in robot and robot[k] != a]
    assert steered, "the forged actions never won: the control shows nothing"
