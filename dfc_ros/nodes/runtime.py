"""One runtime for every dfc node process: the base class, the start-up gate, the process contract.

:class:`DfcNode` (an ``rclpy.node.Node``) declares its class's ``PARAMETERS`` table (name ->
(default, help); one ``--flag`` each on the command line), owns the stop flag, the exit code
and the exit reason, gates start-up on named peers (:meth:`DfcNode.wait_for_peers`) and
provides the contract :func:`run_node_main` drives: ``finished()``, ``finalize()`` (wait for
acknowledgements, close files), ``stats()``. Every node (sim, observer, robot, channel
relay, recorder) runs through :func:`run_node_main`: SIGINT/SIGTERM at any time end it
cleanly (stats JSON written, exit 0 unless the node itself failed); bad parameters or
missing models give one line on stderr and exit 2; a peer that never matches exits 3.
"""

from __future__ import annotations

# Network safety first: sets ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST before rclpy loads.
from dfc_ros.nodes.common import ShutdownRequest  # isort: skip

import argparse
import signal
import sys
import threading
import time
from collections import Counter
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any, ClassVar

from rclpy.node import Node

from dfc_ros.nodes.auth import SCHEME, LinkAuth
from dfc_ros.nodes.process import (
    MODES,
    TEARDOWN_LIMIT_S,
    ExitWatchdog,
    enable_stack_dumps,
    exit_process,
    parse_node_args,
    write_json_atomic,
)

# How long a stopping node waits for its subscribers to acknowledge its last messages. FastDDS
# readers acknowledge on the writer's periodic heartbeat (~3 s by default), and a sample lost
# on first transmission can only be repaired after one, so the wait covers one period; it
# returns as soon as everything is acknowledged.
ACK_TIMEOUT_S: float = 3.5
# Shared by the publishing nodes. A lossy link needs more than one heartbeat period: each repair
# round (heartbeat, ACKNACK, retransmission) can itself lose a packet.
ACK_TIMEOUT_PARAMETER: tuple[Any, str] = (
    ACK_TIMEOUT_S, "on exit, wait up to this many seconds for subscribers to acknowledge the last messages")
# Shared by sim, observer and robot (the launcher passes one value to all three): lockstep with
# K episodes in flight. The sim runs episode e in lane e % K, so the observer and the robot keep
# one memory per lane and find it by ``episode % K``.
PARALLEL_EPISODES_PARAMETER: tuple[Any, str] = (
    1, "lockstep: episodes in flight (episode e runs in lane e % K; all three nodes must agree)")
MATCH_TIMEOUT_PARAMETER: tuple[Any, str] = (60.0, "give up (exit 3) if the peers have not matched by then")
# Shared by the nodes that send or check sim states, features and actions (sim, observer, robot,
# channel relay; nodes/auth.py). The recorder has no key: it records what crossed the wire.
KEY_FILE_PARAMETER: tuple[Any, str] = (
    "", "run key file (mode 0600; dfc run writes one per run): tag what this node sends, reject what it "
        "receives without this run's tag; empty = authentication off")
# A named peer is present but the endpoint's matched count stays below the number of
# QoS-compatible endpoints on the topic (a bystander whose QoS only rclpy's check accepts):
# start after this long anyway, once the named peers' count is matched.
BYSTANDER_SETTLE_S: float = 2.0

# The tail every link node (sim, observer, robot, relay) declares: its peers' match timeout, the
# run key, the wait for acknowledgements on exit, its stats file.
LINK_PARAMETERS: dict[str, tuple[Any, str]] = {
    "match_timeout_s": MATCH_TIMEOUT_PARAMETER,
    "key_file": KEY_FILE_PARAMETER,
    "ack_timeout_s": ACK_TIMEOUT_PARAMETER,
    "stats_json": ("", "write statistics as JSON here on exit"),
}

# The node names of the dfc roles (the peers the gates wait for).
SIM, OBSERVER, ROBOT, CHANNEL, RECORDER = "dfc_sim", "dfc_observer", "dfc_robot", "dfc_channel", "dfc_recorder"
# The opt-in ones: images (dfc run --images) and the Foxglove WebSocket bridge (dfc run --live).
VIEWER, LIVE = "dfc_viewer", "dfc_live"


def action_readers(mode: str, *others: str) -> list[str]:
    """The link nodes that read ``/dfc/action`` in ``mode``, then ``others``: the sim, and in real
    time the observer. In lockstep the observer takes its feedback from the SimState (the action
    and codebook bits the robot sent for the step before); one reader fewer is one delivery and
    one callback fewer per step."""
    return [SIM, *([OBSERVER] if mode == "realtime" else []), *others]


def parameter_overrides(args: argparse.Namespace, parameters: dict[str, tuple[Any, str]]) -> list[Any]:
    """rclpy ``Parameter`` overrides for the flags given on the command line."""
    from rclpy.parameter import Parameter

    return [Parameter(n, value=getattr(args, n)) for n in parameters if getattr(args, n, None) is not None]


def peer_names(text: str) -> tuple[str, ...]:
    """``"dfc_observer,dfc_recorder"`` -> the node names (empty entries dropped)."""
    return tuple(n.strip() for n in str(text).split(",") if n.strip())


def wait_acked(publisher: Any, timeout_s: float) -> bool | None:
    """Wait until every sample ``publisher`` sent is acknowledged by its (reliable) subscribers,
    up to ``timeout_s``; returns whether they all were (None: ROS was already shut down)."""
    from rclpy.duration import Duration

    try:
        return bool(publisher.wait_for_all_acked(Duration(seconds=float(timeout_s))))
    except Exception:  # noqa: BLE001 - context already shut down
        return None


@dataclass(frozen=True)
class PeerNeed:
    """What one of our endpoints waits for: these nodes' endpoints on its topic, matched."""

    endpoint: Any  # our rclpy Publisher or Subscription
    peers: tuple[str, ...]  # node names (e.g. ("dfc_observer", "dfc_recorder"))

    def check(self, node: Node) -> tuple[bool, bool, str]:
        """(ready, ready but for a bystander, what is still missing). Ready: every named peer
        has an endpoint on the topic in the ROS graph and the matched count covers every
        QoS-compatible endpoint there, so a bystander (a monitor, a second recorder) cannot
        stand in for a peer that has not matched yet."""
        from rclpy.publisher import Publisher
        from rclpy.qos import QoSCompatibility, qos_check_compatible

        topic = self.endpoint.topic_name
        if isinstance(self.endpoint, Publisher):
            mine, others = node.get_publishers_info_by_topic(topic), node.get_subscriptions_info_by_topic(topic)
            matched, kind = self.endpoint.get_subscription_count(), "subscribers"
        else:
            mine, others = node.get_subscriptions_info_by_topic(topic), node.get_publishers_info_by_topic(topic)
            matched, kind = self.endpoint.get_publisher_count(), "publishers"
        own = [i for i in mine if i.node_name == node.get_name() and i.node_namespace == node.get_namespace()]
        missing = [p for p in self.peers if p not in {i.node_name for i in others}]
        if not own or missing:
            who = ", ".join(missing) or "(own endpoint not in the graph yet)"
            return False, False, f"{topic}: {kind} {who} missing"
        ours = own[0].qos_profile  # as discovered: the form the others' profiles come in

        def compatible(info: Any) -> bool:
            pub, sub = (ours, info.qos_profile) if kind == "subscribers" else (info.qos_profile, ours)
            return qos_check_compatible(pub, sub)[0] != QoSCompatibility.ERROR

        want = sum(1 for i in others if compatible(i))
        if matched >= max(want, len(self.peers)):
            return True, True, ""
        return False, matched >= len(self.peers), f"{topic}: {matched}/{want} {kind} matched"


class DfcNode(Node):
    """Base of every dfc node: its parameters, stop flag, exit code and reason, start-up gate and
    the contract :func:`run_node_main` drives. A subclass sets the class attributes below,
    builds its endpoints in ``__init__`` and overrides ``finished`` / ``finalize`` / ``stats``."""

    NAME: ClassVar[str]  # ROS node name (what the peers' gates look for)
    PROG: ClassVar[str]  # console script
    SUMMARY: ClassVar[str]  # --help text: a few lines
    PARAMETERS: ClassVar[dict[str, tuple[Any, str]]]  # name -> (default, one-line help)
    EXECUTOR: ClassVar[str | None] = None  # rclpy executor kind (None: common.make_executor's default)

    def __init__(self, parameter_overrides: list[Any] | None = None, stop: ShutdownRequest | None = None) -> None:
        super().__init__(self.NAME, parameter_overrides=parameter_overrides or [], start_parameter_services=False)
        self.params = self._declare_parameters()
        self.stop = stop or ShutdownRequest()
        self.exit_code = 0
        self.exit_reason: str | None = None
        self.matched_after_s: float | None = None
        self._created = time.monotonic()
        self.rejected_by_topic: dict[str, Counter[str]] = {}  # topic -> reason -> messages (see reject)

    def _declare_parameters(self) -> dict[str, Any]:
        """Declare every parameter with its default; check the shared ones; the values in force."""
        for name, (default, _help) in self.PARAMETERS.items():
            self.declare_parameter(name, default)
        p = {name: self.get_parameter(name).value for name in self.PARAMETERS}
        self.mode = str(p.get("mode", "lockstep"))
        if self.mode not in MODES:
            raise ValueError(f"mode must be one of {MODES}, got {self.mode!r}")
        self.parallel_episodes = int(p.get("parallel_episodes", 1))
        if self.parallel_episodes < 1:
            raise ValueError(f"parallel_episodes must be >= 1, got {self.parallel_episodes}")
        if self.parallel_episodes > 1 and self.mode != "lockstep":
            raise ValueError(f"parallel_episodes {self.parallel_episodes} needs lockstep mode "
                             "(real time runs one episode)")
        self.ack_timeout_s = float(p.get("ack_timeout_s", 0.0))
        if self.ack_timeout_s < 0:
            raise ValueError(f"ack_timeout_s must be >= 0, got {self.ack_timeout_s}")
        # A bad key file (missing, readable by others, malformed) is a KeyFileError (ValueError):
        # one line, exit 2.
        self.auth = LinkAuth.from_key_file(str(p.get("key_file") or "") or None)
        if "key_file" in self.PARAMETERS:
            self.get_logger().info(self.auth.describe())
        return p

    # -- rejected input ---------------------------------------------------------------------
    def reject(self, topic: str, kind: str, text: str, what: str = "message") -> None:
        """Count a message dropped before it touched any state, by topic and reason, and log
        it (rate-limited: one line a second)."""
        counts = self.rejected_by_topic.setdefault(topic, Counter())
        counts[kind] += 1
        total = sum(sum(c.values()) for c in self.rejected_by_topic.values())
        self.get_logger().warning(f"rejected {what} on {topic} ({kind}): {text} [{total} rejected so far]",
                                  throttle_duration_sec=1.0)

    def rejection_stats(self) -> dict[str, Any]:
        """``rejected_messages``, ``rejected_by_reason`` (all topics) and ``rejected_by_topic``."""
        by_reason: Counter[str] = Counter()
        for counts in self.rejected_by_topic.values():
            by_reason.update(counts)
        return {"auth": SCHEME if self.auth.enabled else "off",
                "rejected_messages": sum(by_reason.values()), "rejected_by_reason": dict(by_reason),
                "rejected_by_topic": {t: dict(c) for t, c in sorted(self.rejected_by_topic.items())}}

    # -- start-up gate ------------------------------------------------------------------
    def wait_for_peers(self, needs: Sequence[PeerNeed], label: str, then: Callable[[], None]) -> None:
        """Poll (10 ms) until every need is met (see :meth:`PeerNeed.check`), then log
        ``"<label> matched ..."`` and call ``then``; exit 3 if ``match_timeout_s`` passes first."""
        timeout_s = float(self.params.get("match_timeout_s", MATCH_TIMEOUT_PARAMETER[0]))
        settling: list[float] = []  # when only bystanders were left unmatched

        def poll() -> None:
            results = [need.check(self) for need in needs]
            now = time.monotonic()
            ready = all(r[0] for r in results)
            if not ready and all(r[1] for r in results):
                settling.append(now)
                ready = now - settling[0] >= BYSTANDER_SETTLE_S
            if ready:
                timer.cancel()
                self.destroy_timer(timer)
                self.matched_after_s = now - self._created
                peers = sorted({p for need in needs for p in need.peers})
                self.get_logger().info(f"{label} matched ({', '.join(peers)}) after {self.matched_after_s:.2f} s")
                then()
            elif now - self._created > timeout_s:
                timer.cancel()
                self.fail(3, f"peers did not match within {timeout_s:g} s: "
                             + "; ".join(r[2] for r in results if not r[0]))

        timer = self.create_timer(0.01, poll)

    def fail(self, code: int, reason: str) -> None:
        """End the node with exit ``code`` and ``reason`` (logged, in the stats)."""
        self.exit_code, self.exit_reason = code, reason
        self.get_logger().error(reason)
        self.stop.set()

    # -- the contract run_node_main drives ------------------------------------------------
    def finished(self) -> bool:
        """The node's work is done (the spin ends); most nodes run until they are stopped."""
        return False

    def finalize(self) -> bool | None:
        """After the spin: wait for the last messages to be acknowledged, close files. Returns
        whether every subscriber acknowledged (None: nothing to wait for)."""
        return None

    def finalize_limit_s(self) -> float:
        """How long :meth:`finalize` may take (beyond the teardown limit)."""
        return self.ack_timeout_s

    def stats(self) -> dict[str, Any]:
        """The statistics JSON; subclasses extend it."""
        return {"node": self.NAME, "mode": self.mode, "matched_after_s": self.matched_after_s,
                "exit_reason": self.exit_reason}




def run_node_main(node_class: type[DfcNode], argv: Sequence[str] | None = None) -> int:
    """The ``main`` of a node process (every dfc console script): runs the node and ends the
    process with its exit code (``process.exit_process``: no interpreter finalization, whose
    Fast DDS destructors can hang).

    SIGINT/SIGTERM at any time (model loading included) end the process cleanly: stats JSON
    written, exit code 0 unless the node itself failed. Bad parameters / missing models: one
    line on stderr, exit 2. Once the node is built, :class:`ExitWatchdog` bounds each phase of
    the stop: the spin's end after a signal (TEARDOWN_LIMIT_S), the stats and ``finalize``
    (``finalize_limit_s()`` + TEARDOWN_LIMIT_S), the teardown (TEARDOWN_LIMIT_S).
    """
    exit_process(_run_node(node_class, argv))


def _run_node(node_class: type[DfcNode], argv: Sequence[str] | None) -> int:
    prog = node_class.PROG
    args, ros_args = parse_node_args(prog, node_class.SUMMARY, node_class.PARAMETERS, argv)
    from rclpy.exceptions import ParameterException

    from dfc_ros import checkpoint
    from dfc_ros.nodes.common import (
        init_ros,
        install_signal_handlers,
        restore_signal_handlers,
        shutdown_ros,
        spin_until_shutdown,
    )

    enable_stack_dumps()
    stop = ShutdownRequest()
    previous = install_signal_handlers(stop)
    node: DfcNode | None = None
    try:
        try:
            init_ros(args.domain_id, [prog, *ros_args])
            node = node_class(parameter_overrides(args, node_class.PARAMETERS), stop)
        except (checkpoint.CheckpointError, ParameterException, ValueError, FileNotFoundError) as e:
            print(f"{prog}: error: {e}", file=sys.stderr)
            return 2
        watchdog = ExitWatchdog(prog)
        watchdog.watch_signals()
        if not stop.is_set():
            spin_until_shutdown(node, stop, executor=node.EXECUTOR, until=node.finished)
        for sig in (signal.SIGINT, signal.SIGTERM):
            signal.signal(sig, signal.SIG_IGN)  # a second Ctrl-C while closing: no half-closed bag
        watchdog.exit_code = int(node.exit_code)
        watchdog.arm(node.finalize_limit_s() + TEARDOWN_LIMIT_S, "the stats and the finalize step")
        stats_path = getattr(args, "stats_json", None) or node.params.get("stats_json")

        def write_stats(**extra: Any) -> None:
            if stats_path:
                write_json_atomic(stats_path, {**node.stats(), "exit_code": int(node.exit_code),
                                               "stop_signal": stop.signum, "cpu_s": time.process_time(), **extra})

        # Stats first: the launcher takes the sim's file as "the run is done" and stops the
        # peers while this process still waits for its last acknowledgements.
        write_stats()
        acked = node.finalize()
        write_stats(all_acked=acked)  # again, now knowing whether the last messages got through
        if node.exit_reason:
            print(f"{prog}: {node.exit_reason}", file=sys.stderr)
        watchdog.teardown(node.exit_code)
        return int(node.exit_code)
    finally:
        for sig in (signal.SIGINT, signal.SIGTERM):
            signal.signal(sig, signal.SIG_IGN)
        shutdown_ros(node)
        restore_signal_handlers(previous)
        if threading.current_thread() is threading.main_thread():
            signal.set_wakeup_fd(-1)
