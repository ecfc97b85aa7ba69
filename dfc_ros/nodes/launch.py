"""The orchestrator: recorder, robot, observer and sim as four OS processes over DDS.

:func:`run_system` (what ``dfc run`` calls) starts the recorder, robot, observer and sim
(``python -m dfc_ros.nodes.<x>_node``) on one ROS domain with localhost-only discovery,
waits for the sim to finish its episodes (the nodes' start-up gates make sure everything is
matched before step 0: see ``sim_node``), then SIGTERMs the robot and observer, then the
recorder (which drains what DDS still holds and closes the bag), collects every node's stats
JSON and returns (and prints) the run summary. Node logs go to ``<workdir>/<node>.log``; a
node that fails makes the run fail and its log tail is shown.

The first half of this module is the command-line / process contract every node follows
(``--flag`` per ROS parameter, ``--domain-id``, ``--stats-json``, ``--ros-args`` passed to
rclpy, clean exit on SIGINT/SIGTERM); it imports nothing heavy.
"""

from __future__ import annotations

import argparse
import faulthandler
import json
import math
import os
import signal
import subprocess
import sys
import tempfile
import threading
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

# Network safety: the orchestrator's own environment (and so its children's) is localhost-only.
os.environ.setdefault("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")

# ---------------------------------------------------------------------------------------
# Node process contract (shared by sim_node, observer_node, robot_node)
# ---------------------------------------------------------------------------------------


# How long a stopping node waits for its subscribers to acknowledge its last messages. FastDDS
# readers acknowledge on the writer's periodic heartbeat (~3 s by default), and a sample lost
# on first transmission can only be repaired after one, so the wait covers one period; it
# returns as soon as everything is acknowledged.
ACK_TIMEOUT_S: float = 3.5
# Shared by the publishing nodes. A lossy link needs more than one heartbeat period: each repair
# round (heartbeat, ACKNACK, retransmission) can itself lose a packet.
ACK_TIMEOUT_PARAMETER: tuple[Any, str] = (
    ACK_TIMEOUT_S, "on exit, wait up to this many seconds for subscribers to acknowledge the last messages")
MODES: tuple[str, ...] = ("lockstep", "realtime")


def _bool(text: str) -> bool:
    t = str(text).strip().lower()
    if t in ("1", "true", "yes", "on"):
        return True
    if t in ("0", "false", "no", "off"):
        return False
    raise argparse.ArgumentTypeError(f"expected true/false, got {text!r}")


def parse_node_args(prog: str, doc: str | None, parameters: dict[str, tuple[Any, str]],
                    argv: Sequence[str] | None) -> tuple[argparse.Namespace, list[str]]:
    """One ``--flag`` per ROS parameter (same name, dashes) + ``--domain-id``; everything from
    ``--ros-args`` on is left for rclpy."""
    parser = argparse.ArgumentParser(prog=prog, description=doc,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--domain-id", type=int, default=None,
                        help="ROS_DOMAIN_ID (default: environment, else 0)")
    for name, (default, help_text) in parameters.items():
        kind = _bool if isinstance(default, bool) else type(default)
        parser.add_argument(f"--{name.replace('_', '-')}", dest=name, type=kind, default=None,
                            help=f"{help_text} (default {default!r})")
    raw = list(sys.argv[1:] if argv is None else argv)
    if "--ros-args" in raw:
        cut = raw.index("--ros-args")
        raw, ros_args = raw[:cut], raw[cut:]
    else:
        ros_args = []
    return parser.parse_args(raw), ros_args


def parameter_overrides(args: argparse.Namespace, parameters: dict[str, tuple[Any, str]]) -> list[Any]:
    """rclpy ``Parameter`` overrides for the flags given on the command line."""
    from rclpy.parameter import Parameter

    return [Parameter(n, value=getattr(args, n)) for n in parameters if getattr(args, n, None) is not None]


def declare_parameters(node: Any, parameters: dict[str, tuple[Any, str]]) -> dict[str, Any]:
    """Declare every parameter with its default; returns the values in force."""
    for name, (default, _help) in parameters.items():
        node.declare_parameter(name, default)
    return {name: node.get_parameter(name).value for name in parameters}


# Shared by sim, observer and robot (run_system passes one value to all three): lockstep with
# K episodes in flight. The sim runs episode e in lane e % K, so the observer and the robot keep
# one memory per lane and find it by ``episode % K``; K processes-deep pipelining lets the
# three processes work at once instead of each waiting for the others' turn.
PARALLEL_EPISODES_PARAMETER: tuple[Any, str] = (
    1, "lockstep: episodes in flight (episode e runs in lane e % K; all three nodes must agree)")


def declare_node_parameters(node: Any, parameters: dict[str, tuple[Any, str]]) -> dict[str, Any]:
    """The start every dfc node shares: declare its ROS parameters and check its ``mode``
    (and ``parallel_episodes``, ``ack_timeout_s`` where the node has them)."""
    p = declare_parameters(node, parameters)
    node.mode = str(p["mode"])
    if node.mode not in MODES:
        raise ValueError(f"mode must be one of {MODES}, got {node.mode!r}")
    if "parallel_episodes" in p:
        k = int(p["parallel_episodes"])
        if k < 1:
            raise ValueError(f"parallel_episodes must be >= 1, got {k}")
        if k > 1 and node.mode != "lockstep":
            raise ValueError(f"parallel_episodes {k} needs lockstep mode (real time runs one episode)")
        node.parallel_episodes = k
    if "ack_timeout_s" in p:
        node.ack_timeout_s = float(p["ack_timeout_s"])
        if node.ack_timeout_s < 0:
            raise ValueError(f"ack_timeout_s must be >= 0, got {node.ack_timeout_s}")
    return p


def drain(publisher: Any, timeout_s: float) -> bool | None:
    """Wait until every sample ``publisher`` sent is acknowledged by its (reliable) subscribers,
    up to ``timeout_s``; returns whether they all were (None: ROS was already shut down)."""
    from rclpy.duration import Duration

    try:
        return bool(publisher.wait_for_all_acked(Duration(seconds=float(timeout_s))))
    except Exception:  # noqa: BLE001 - context already shut down
        return None


def wire_size(serialized: bytes) -> int:
    """Bytes a serialized message occupies on DDS: rclpy's CDR (4-byte encapsulation header
    included) padded to a multiple of 4, as the DDS writer sends it (and the recorder's raw
    subscription receives it)."""
    n = len(serialized)
    return n + (-n % 4)


def write_json_atomic(path: str | os.PathLike[str], data: Any) -> None:
    """Write JSON via a temporary file + rename (a reader never sees half a file)."""
    p = Path(path)
    p.parent.mkdir(parents=True, exist_ok=True)
    tmp = p.with_name(p.name + ".tmp")
    tmp.write_text(json.dumps(data, indent=2, default=float) + "\n")
    tmp.replace(p)


def percentiles(samples: Sequence[float], qs: Sequence[float] = (50, 99)) -> dict[str, float]:
    """``{"n", "p50", "p99", "mean", "max"}`` of ``samples`` (zeros when empty)."""
    import numpy as np

    if len(samples) == 0:
        return {"n": 0, **{f"p{q:g}": 0.0 for q in qs}, "mean": 0.0, "max": 0.0}
    a = np.asarray(samples, dtype=np.float64)
    out: dict[str, float] = {"n": int(a.size)}
    for q in qs:
        out[f"p{q:g}"] = float(np.percentile(a, q))
    out["mean"] = float(a.mean())
    out["max"] = float(a.max())
    return out


class SampleWindow:
    """The last ``capacity`` timing samples in a preallocated ring buffer.

    A node that runs for days must not grow: plain lists of per-step timings did (32 bytes a
    sample, per list). Percentiles in the stats are then over the most recent samples;
    ``count`` is the number ever added.
    """

    def __init__(self, capacity: int = 100_000) -> None:
        import numpy as np

        self._buf = np.zeros(capacity, dtype=np.float64)
        self.count = 0

    def append(self, value: float) -> None:
        self._buf[self.count % len(self._buf)] = value
        self.count += 1

    def values(self) -> Any:
        """The retained samples (unordered once the buffer has wrapped)."""
        return self._buf[: min(self.count, len(self._buf))]

    def __len__(self) -> int:
        return min(self.count, len(self._buf))


# A stopping node's spin ends within its poll (0.1 s) of SIGTERM, and its wait for
# acknowledgements (ack_timeout_s) and DDS teardown normally take well under a second. Once, on
# CI, a robot was still running 20 s after SIGTERM with its work done; ExitWatchdog bounds each
# phase by this much (beyond ack_timeout_s), under dfc run's STOP_GRACE_S before SIGKILL.
TEARDOWN_LIMIT_S: float = 6.0
# What ExitWatchdog prints when it fires (the run summary and the tests look for it in the logs).
CUT_SHORT_MARK: str = " did not finish within "


class ExitWatchdog:
    """Ends the process if a phase of its shutdown outlives a deadline: prints which phase and
    every thread's stack (where it was stuck) to stderr, then ``os._exit`` with the node's own
    exit code (``exit_code``: 1 until the node has one; only the clean-up is cut short).

    :meth:`watch_signals` arms it when SIGINT/SIGTERM arrives even while the main thread is
    stuck in C code (where no Python signal handler can run): the signal's wakeup byte
    (``signal.set_wakeup_fd``) is read by a thread of its own.
    """

    def __init__(self, prog: str) -> None:
        self.prog = prog
        self.exit_code = 1
        self._timer: threading.Timer | None = None
        self._lock = threading.Lock()

    def arm(self, seconds: float, phase: str) -> None:
        """(Re)start the countdown for ``phase``."""
        with self._lock:
            self._arm(seconds, phase)

    def _arm(self, seconds: float, phase: str) -> None:
        if self._timer is not None:
            self._timer.cancel()
        self._timer = threading.Timer(seconds, self._fire, args=(seconds, phase))
        self._timer.daemon = True
        self._timer.start()

    def watch_signals(self, seconds: float = TEARDOWN_LIMIT_S,
                      phase: str = "the spin's end after the stop signal") -> None:
        """On the first SIGINT/SIGTERM, arm ``seconds`` for ``phase`` unless a later phase
        was armed already (main thread only; the Python handlers stay as they are)."""
        import socket

        if threading.current_thread() is not threading.main_thread():
            return  # signals reach the main thread only; its own handlers are not ours to watch
        receive, send = socket.socketpair()
        send.setblocking(False)
        signal.set_wakeup_fd(send.fileno(), warn_on_full_buffer=False)
        self._wakeup = (receive, send)  # kept alive with the watchdog

        def wait_for_stop_signal() -> None:
            while True:
                data = receive.recv(64)
                if not data:
                    return
                if any(b in (signal.SIGINT, signal.SIGTERM) for b in data):
                    with self._lock:
                        if self._timer is None:
                            self._arm(seconds, phase)
                    return

        threading.Thread(target=wait_for_stop_signal, name="exit-watchdog", daemon=True).start()

    def teardown(self, exit_code: int) -> None:
        """The node's work is done (stats written, exit code known): bound what is left, the
        DDS teardown (TEARDOWN_LIMIT_S) and the process exit (:meth:`backstop`, 2 s later)."""
        self.exit_code = int(exit_code)
        self.arm(TEARDOWN_LIMIT_S, "the DDS teardown")
        self.backstop(TEARDOWN_LIMIT_S + 2.0)

    @staticmethod
    def backstop(seconds: float) -> None:
        """The kernel ends the process (SIGALRM's default action, exit status -14) if it still
        runs ``seconds`` from now: this also covers the exit itself, after Python's finalization
        stopped the watchdog's thread (Fast DDS's static destructors have hung processes at
        exit, e.g. eProsima/Fast-DDS#1921). Main thread only."""
        signal.signal(signal.SIGALRM, signal.SIG_DFL)
        signal.alarm(max(1, math.ceil(seconds)))

    def _fire(self, seconds: float, phase: str) -> None:
        print(f"{self.prog}: {phase}{CUT_SHORT_MARK}{seconds:g} s; exiting "
              f"(code {self.exit_code}). Where each thread was:", file=sys.stderr, flush=True)
        faulthandler.dump_traceback(sys.stderr, all_threads=True)
        sys.stderr.flush()
        os._exit(self.exit_code)


def enable_stack_dumps() -> None:
    """SIGUSR1 prints every thread's Python stack to stderr: a node that does not stop can be
    asked where it is (the tests' NodeProc does so before giving up on one)."""
    faulthandler.register(signal.SIGUSR1, all_threads=True)


def run_node_main(prog: str, doc: str | None, parameters: dict[str, tuple[Any, str]],
                  argv: Sequence[str] | None, make_node: Callable[[list[Any], Any], Any]) -> int:
    """The ``main`` of a node process.

    The node object provides ``finished() -> bool``, ``finalize() -> bool | None`` (wait for
    acks; whether all came goes into the stats as ``all_acked``), ``stats() -> dict``,
    ``exit_code`` and ``exit_reason``; it gets the process's stop flag.
    SIGINT/SIGTERM at any time (model loading included) end the process cleanly: stats JSON
    written, exit code 0 unless the node itself failed. Bad parameters / missing models:
    one line on stderr, exit 2. Once the node is built, :class:`ExitWatchdog` bounds each
    phase of the stop: the spin's end after a signal (TEARDOWN_LIMIT_S), the stats and the wait
    for acknowledgements (``ack_timeout_s`` + TEARDOWN_LIMIT_S), the teardown (TEARDOWN_LIMIT_S).
    """
    args, ros_args = parse_node_args(prog, doc, parameters, argv)
    from rclpy.exceptions import ParameterException

    from dfc_ros import checkpoint
    from dfc_ros.nodes.common import (
        ShutdownRequest,
        init_ros,
        install_signal_handlers,
        restore_signal_handlers,
        shutdown_ros,
        spin_until_shutdown,
    )

    enable_stack_dumps()
    stop = ShutdownRequest()
    previous = install_signal_handlers(stop)
    node = None
    try:
        try:
            init_ros(args.domain_id, [prog, *ros_args])
            node = make_node(parameter_overrides(args, parameters), stop)
        except (checkpoint.CheckpointError, ParameterException, ValueError, FileNotFoundError) as e:
            print(f"{prog}: error: {e}", file=sys.stderr)
            return 2
        watchdog = ExitWatchdog(prog)
        watchdog.watch_signals()
        if not stop.is_set():
            spin_until_shutdown(node, stop, until=node.finished)
        watchdog.exit_code = int(node.exit_code)
        watchdog.arm(getattr(node, "ack_timeout_s", 0.0) + TEARDOWN_LIMIT_S,
                     "the stats and the wait for acknowledgements")
        # Stats first: the orchestrator takes the file's appearance as "this node is done"
        # and stops the peers while this process still waits for its last acknowledgements.
        stats = node.stats()
        stats["exit_code"] = int(node.exit_code)
        stats["stop_signal"] = stop.signum
        stats["cpu_s"] = time.process_time()  # this process's CPU (all threads), start-up included
        stats_path = getattr(args, "stats_json", None) or node.get_parameter("stats_json").value
        if stats_path:
            write_json_atomic(stats_path, stats)
        acked = node.finalize()
        if stats_path:  # again, now knowing whether the last messages got through
            write_json_atomic(stats_path, {**stats, "all_acked": acked})
        if node.exit_reason:
            print(f"{prog}: {node.exit_reason}", file=sys.stderr)
        watchdog.teardown(node.exit_code)
        return int(node.exit_code)
    finally:
        for sig in (signal.SIGINT, signal.SIGTERM):
            signal.signal(sig, signal.SIG_IGN)  # a second Ctrl-C while closing: no traceback
        shutdown_ros(node)
        restore_signal_handlers(previous)
        if threading.current_thread() is threading.main_thread():
            signal.set_wakeup_fd(-1)


# ---------------------------------------------------------------------------------------
# The orchestrator
# ---------------------------------------------------------------------------------------

NODES = ("recorder", "robot", "channel", "observer", "sim")


class RunError(RuntimeError):
    """A run that could not start or whose nodes failed (message says which and why).
    ``exit_code``: what the command exits with (128 + signal number when a signal stopped it)."""

    def __init__(self, message: str, exit_code: int = 1) -> None:
        super().__init__(message)
        self.exit_code = exit_code


class RunStopped(Exception):
    """SIGINT / SIGTERM / SIGHUP reached the launcher: stop every node, report, exit non-zero."""

    def __init__(self, signum: int) -> None:
        super().__init__(signal.Signals(signum).name)
        self.signum = signum


STOP_SIGNALS = (signal.SIGINT, signal.SIGTERM, signal.SIGHUP)


def _stop_on_signals() -> tuple[dict[int, Any], list[int]]:
    """Make the first SIGINT/SIGTERM/SIGHUP raise :class:`RunStopped` in the launcher (main
    thread only); later ones are remembered, not raised, so the clean-up runs to its end.
    Returns the previous handlers and the list the signals are appended to."""
    received: list[int] = []
    if threading.current_thread() is not threading.main_thread():
        return {}, received

    def handler(signum: int, _frame: Any) -> None:
        received.append(signum)
        if len(received) == 1:
            raise RunStopped(signum)

    return {sig: signal.signal(sig, handler) for sig in STOP_SIGNALS}, received


def _die_with_parent() -> None:
    """In a node's child process before exec: the kernel sends it SIGTERM if the launcher dies
    without stopping it (SIGKILL, a crash), so no node outlives its run (Linux prctl)."""
    import ctypes

    try:
        ctypes.CDLL(None, use_errno=True).prctl(1, signal.SIGTERM)  # PR_SET_PDEATHSIG
    except (OSError, AttributeError):  # not Linux: the launcher's own stop is all there is
        pass


def node_command(node: str, args: dict[str, Any], python: str | None = None) -> list[str]:
    """``python -m dfc_ros.nodes.<node>_node --flag value ...`` for a node."""
    cmd = [python or sys.executable, "-m", f"dfc_ros.nodes.{node}_node"]
    for k, v in args.items():
        if v is None:
            continue
        if isinstance(v, bool):
            v = "true" if v else "false"
        cmd += [f"--{k.replace('_', '-')}", str(v)]
    return cmd


def _default_domain() -> int:
    env = os.environ.get("ROS_DOMAIN_ID", "").strip()
    return int(env) if env.isdigit() else 0


def _tail(path: Path, lines: int = 15) -> str:
    try:
        text = path.read_text(errors="replace").splitlines()
    except OSError:
        return ""
    return "\n".join(text[-lines:])


def _read_json(path: Path) -> dict[str, Any] | None:
    try:
        return json.loads(path.read_text())
    except (OSError, ValueError):
        return None


# How long a node gets to exit after SIGTERM before SIGKILL. It normally takes well under a
# second, but it may first wait ACK_TIMEOUT_S for acknowledgements and then close DDS; a robot
# on this 2-core machine under a second heavy job once needed more than 10 s.
STOP_GRACE_S: float = 20.0


def _stop_all(procs: dict[str, subprocess.Popen[bytes]], timeout: float) -> dict[str, int]:
    """SIGTERM every process at once, then wait for each (SIGKILL after ``timeout``)."""
    for proc in procs.values():
        if proc.poll() is None:
            proc.send_signal(signal.SIGTERM)
    deadline = time.monotonic() + timeout
    for proc in procs.values():
        try:
            proc.wait(max(0.1, deadline - time.monotonic()))
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()
    return {name: int(proc.returncode) for name, proc in procs.items()}


def run_system(
    episodes: int = 1,
    level: str = "C",
    beta: float = 0.1,
    robot: str = "robust",
    mode: str = "lockstep",
    bag: str | os.PathLike[str] | None = None,
    json_path: str | os.PathLike[str] | None = None,
    seed: int = 0,
    static_bits: int = -1,
    domain_id: int | None = None,
    vqvae_path: str | os.PathLike[str] | None = None,
    robot_path: str | os.PathLike[str] | None = None,
    observer_path: str | os.PathLike[str] | None = None,
    record: bool = True,
    workdir: str | os.PathLike[str] | None = None,
    match_timeout_s: float = 60.0,
    timeout_s: float | None = None,
    print_summary: bool = True,
    python: str | None = None,
    action_timeout_s: float = 0.0,
    channel_loss: float = 0.0,
    channel_delay_ms: float = 0.0,
    channel_jitter_ms: float = 0.0,
    channel_seed: int = 0,
    parallel_episodes: int = 1,
) -> dict[str, Any]:
    """Run the four-process system for ``episodes`` episodes; returns the summary dict.

    ``parallel_episodes`` K > 1 (lockstep): K episodes in flight (see ``sim_node``); the
    episodes and their lengths are the same as with K = 1.

    With any ``channel_*`` setting non-zero a fifth process, the channel relay
    (``channel_node``), sits between observer and robot: the robot then acts on
    ``/dfc/features_rx`` and the bag records both sides of the link.

    Raises :class:`RunError` (after stopping every process) when a node fails; the summary
    then is in ``err.summary`` if one could be built.
    """
    from dfc_ros import models_registry
    from dfc_ros.nodes.common import child_env

    if episodes < 1:
        raise ValueError("episodes must be >= 1")
    if mode not in MODES:
        raise ValueError(f"mode must be one of {MODES}, got {mode!r}")
    if level not in models_registry.LEVELS:
        raise ValueError(f"level must be one of {models_registry.LEVELS}, got {level!r}")
    if robot not in models_registry.ROBOT_VARIANTS:
        raise ValueError(f"robot must be one of {models_registry.ROBOT_VARIANTS}, got {robot!r}")
    if not -1 <= static_bits <= 6:
        raise ValueError(f"static codebook bits must be in 0..6, got {static_bits}")
    if parallel_episodes < 1:
        raise ValueError(f"parallel episodes must be >= 1, got {parallel_episodes}")
    if parallel_episodes > 1 and mode != "lockstep":
        raise ValueError("parallel episodes need lockstep mode (real time runs one episode at a time)")
    from dfc_ros.nodes.channel_node import check_channel
    from dfc_ros.nodes.qos import TOPIC_FEATURES_RX

    check_channel(channel_loss, channel_delay_ms, channel_jitter_ms)
    use_channel = channel_loss > 0 or channel_delay_ms > 0 or channel_jitter_ms > 0
    domain = _default_domain() if domain_id is None else int(domain_id)
    if not 0 <= domain <= 101:
        raise ValueError(f"ROS domain id must be in 0..101, got {domain}")

    # Resolve and check every model before starting anything.
    vq_p = models_registry.require(vqvae_path or models_registry.vqvae_path(), "VQ-VAE")
    rb_p = models_registry.require(robot_path or models_registry.robot_path(robot), f"robot ({robot})")
    ob_p: Path | None = None
    if static_bits < 0:
        ob_p = models_registry.require(observer_path or models_registry.observer_path(level, beta, robot),
                                       f"observer (level {level}, beta {beta:g}, robot {robot})")
    from dfc_ros import checkpoint

    for model_path in (vq_p, rb_p, ob_p):  # a corrupt file fails here, in one line
        if model_path is not None:
            checkpoint.verify(model_path)

    work = Path(workdir) if workdir is not None else Path(tempfile.mkdtemp(prefix="dfc_run_"))
    work.mkdir(parents=True, exist_ok=True)
    bag_path: Path | None = None
    if record:
        from dfc_ros.nodes.recorder_node import default_bag_path

        bag_path = Path(bag) if bag is not None else default_bag_path()
        bag_path.parent.mkdir(parents=True, exist_ok=True)

    nodes = [n for n in NODES if (n != "recorder" or record) and (n != "channel" or use_channel)]
    stats_paths = {n: work / f"{n}.json" for n in nodes}
    for p in stats_paths.values():
        p.unlink(missing_ok=True)
    n_rec = 1 if record else 0
    common = {"domain_id": domain, "match_timeout_s": match_timeout_s}
    lanes = {"parallel_episodes": parallel_episodes}
    node_args: dict[str, dict[str, Any]] = {
        "robot": {**common, **lanes, "mode": mode, "robot": robot, "robot_path": rb_p, "vqvae_path": vq_p,
                  "action_subscribers": 2 + n_rec, "stats_json": stats_paths["robot"],
                  "features_topic": TOPIC_FEATURES_RX if use_channel else None},
        "observer": {**common, **lanes, "mode": mode, "level": level, "beta": beta, "robot": robot,
                     "vqvae_path": vq_p, "observer_path": ob_p, "static_bits": static_bits,
                     "robot_path": rb_p,  # a replica-trained observer predicts this robot
                     "seed": seed, "features_subscribers": 1 + n_rec,
                     "stats_json": stats_paths["observer"]},
        "sim": {**common, **lanes, "mode": mode, "episodes": episodes, "seed": seed,
                "state_subscribers": 1 + n_rec, "stats_json": stats_paths["sim"],
                "action_timeout_s": action_timeout_s or None},
    }
    if use_channel:
        node_args["channel"] = {**common, "mode": mode, "loss": channel_loss, "delay_ms": channel_delay_ms,
                                "jitter_ms": channel_jitter_ms, "seed": channel_seed,
                                "output_subscribers": 1 + n_rec, "stats_json": stats_paths["channel"]}
    if record:
        node_args["recorder"] = {"domain_id": domain, "bag_path": bag_path, "stats_json": stats_paths["recorder"],
                                 "received_features_topic": TOPIC_FEATURES_RX if use_channel else None}
    env = child_env(domain)
    procs: dict[str, subprocess.Popen[bytes]] = {}
    logs: dict[str, Path] = {}
    t0 = time.monotonic()
    failure: str | None = None
    stop_signal: int | None = None
    previous_handlers, signals = _stop_on_signals()
    try:
        for name in nodes:
            logs[name] = work / f"{name}.log"
            with open(logs[name], "wb") as log:
                procs[name] = subprocess.Popen(
                    node_command(name, node_args[name], python), env=env, stdout=log,
                    stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL, start_new_session=True,
                    preexec_fn=_die_with_parent)
        sim = procs["sim"]
        # The sim writes its stats JSON when its last episode is done (then it waits for its
        # last states to be acknowledged and exits): either ends the run.
        while sim.poll() is None and not stats_paths["sim"].exists():
            for name, proc in procs.items():
                if name != "sim" and proc.poll() is not None:
                    failure = f"{name} node exited early (code {proc.returncode})"
                    break
            if failure:
                break
            if timeout_s is not None and time.monotonic() - t0 > timeout_s:
                failure = f"run did not finish within {timeout_s:g} s"
                break
            time.sleep(0.05)
        if failure is None and sim.poll() is not None and sim.returncode != 0:
            failure = f"sim node failed (code {sim.returncode})"
    except (KeyboardInterrupt, RunStopped) as e:
        stop_signal = e.signum if isinstance(e, RunStopped) else signal.SIGINT
        failure = f"stopped by {signal.Signals(stop_signal).name}"
    finally:
        # Producers first, together (each waits until its last messages are acknowledged),
        # then the recorder, which drains what DDS still holds and closes the bag.
        others = {n: p for n, p in procs.items() if n not in ("recorder", "sim")}
        codes = _stop_all(others, STOP_GRACE_S)
        if "sim" in procs:
            try:  # a finished sim exits by itself once its last states are acknowledged
                procs["sim"].wait(5.0 if failure is None else 0.0)
            except subprocess.TimeoutExpired:
                pass
            codes = {"sim": _stop_all({"sim": procs["sim"]}, STOP_GRACE_S)["sim"], **codes}
        if "recorder" in procs:
            codes.update(_stop_all({"recorder": procs["recorder"]}, STOP_GRACE_S))
        for sig, handler in previous_handlers.items():
            signal.signal(sig, handler)
    if stop_signal is None and signals:  # it came while the nodes were being stopped anyway
        stop_signal = signals[0]
        failure = failure or f"stopped by {signal.Signals(stop_signal).name}"
    wall = time.monotonic() - t0

    stats = {n: _read_json(p) for n, p in stats_paths.items() if n in procs}
    for name, code in codes.items():
        if failure is None and code != 0:
            failure = f"{name} node exited with code {code}"
            if code == -signal.SIGALRM:
                failure += " (SIGALRM: its exit hung after the DDS teardown; see ExitWatchdog.backstop)"
        if failure is None and stats.get(name) is None:
            failure = f"{name} node wrote no stats ({stats_paths[name]})"
    summary = summarize(stats, bag_path, wall, codes, logs)
    if use_channel:
        ch = stats.get("channel") or {}
        summary["channel"] = {**(ch.get("channel") or {}), "erased": ch.get("erased", 0),
                              "passed": ch.get("passed", 0), "held_ms": ch.get("held_ms", {})}
    summary.update({"mode": mode, "parallel_episodes": parallel_episodes, "level": level, "beta": beta, "robot": robot, "seed": seed,
                    "static_bits": static_bits, "domain_id": domain, "workdir": str(work),
                    "models": {"vqvae": str(vq_p), "robot": str(rb_p),
                               "observer": str(ob_p) if ob_p else f"static {static_bits} bits"},
                    "ok": failure is None, "error": failure,
                    "stop_signal": signal.Signals(stop_signal).name if stop_signal is not None else None})
    if json_path is not None:
        write_json_atomic(json_path, summary)
    if print_summary:
        print_run_summary(summary)
    if failure is not None:
        details = []
        for name, code in codes.items():
            if code not in (0, -signal.SIGTERM if stop_signal is not None else 0) and name in logs:
                details.append(f"--- {name} (exit {code}) {logs[name]} ---\n{_tail(logs[name])}")
        err = RunError(failure + ("\n" + "\n".join(details) if details else ""),
                       128 + stop_signal if stop_signal is not None else 1)
        err.summary = summary  # type: ignore[attr-defined]
        raise err
    return summary


def summarize(stats: dict[str, dict[str, Any] | None], bag: Path | None, wall_s: float,
              codes: dict[str, int], logs: dict[str, Path]) -> dict[str, Any]:
    """The run summary from the nodes' stats JSONs (see the module doc of ``dfc run``)."""
    sim = stats.get("sim") or {}
    obs = stats.get("observer") or {}
    rob = stats.get("robot") or {}
    rec = stats.get("recorder") or {}
    topics: dict[str, dict[str, int]] = {}
    for node in (sim, obs, rob, stats.get("channel") or {}):  # what each topic's publisher sent
        for topic, v in (node.get("sent") or {}).items():
            topics[topic] = dict(v)
    decisions = int(obs.get("decisions", 0))
    sum_bits = int(obs.get("sum_codebook_bits", 0))
    avg_bits = sum_bits / decisions if decisions else 0.0
    return {
        "episodes": int(sim.get("episodes", 0)),
        "episode_lengths": sim.get("lengths", []),
        "mean_episode_length": float(sim.get("mean_episode_length", 0.0)),
        "avg_bits_per_feature": avg_bits,
        "avg_bits_per_step": 8 * avg_bits,
        "steps": int(sim.get("steps", 0)),
        "steps_per_second": float(sim.get("steps_per_second", 0.0)),
        "rejected_messages": int(rob.get("rejected_messages", 0)),
        "deadline_misses": int(sim.get("deadline_misses", 0)),
        "interrupted_episodes": int(sim.get("interrupted_episodes", 0)),
        "latency_ms": sim.get("latency_ms", {}),
        "observer_compute_ms": obs.get("compute_ms", {}),
        "robot_compute_ms": rob.get("compute_ms", {}),
        "topics": dict(sorted(topics.items())),
        "recorded": rec.get("topics", {}),
        "received": {n: (s or {}).get("received", {}) for n, s in stats.items() if n != "recorder"},
        "cpu_s": {n: float(s["cpu_s"]) for n, s in stats.items() if s and "cpu_s" in s},
        "bag": str(bag) if bag is not None else None,
        "wall_s": wall_s,
        "exit_codes": codes,
        "shutdowns_cut_short": sorted(n for n, p in logs.items() if _log_has(p, CUT_SHORT_MARK)),
        "logs": {n: str(p) for n, p in logs.items()},
    }


def _log_has(path: Path, text: str) -> bool:
    try:
        return text in path.read_text(errors="replace")
    except OSError:
        return False


def print_run_summary(summary: dict[str, Any], console: Any | None = None) -> None:
    """The end-of-run report as rich tables."""
    from rich.console import Console
    from rich.table import Table

    console = console or Console()
    t = Table(title=f"dfc run ({summary.get('mode', '?')}, level {summary.get('level', '?')}, "
                    f"beta {summary.get('beta', '?')}, robot {summary.get('robot', '?')})")
    t.add_column("metric")
    t.add_column("value", justify="right")
    lat = summary.get("latency_ms") or {}
    rows = [
        ("episodes", f"{summary['episodes']}"),
        ("mean episode length", f"{summary['mean_episode_length']:.1f}"),
        ("avg bits per feature", f"{summary['avg_bits_per_feature']:.3f}"),
        ("avg payload bits per step", f"{summary['avg_bits_per_step']:.2f}"),
        ("env steps", f"{summary['steps']}"),
        ("steps per second", f"{summary['steps_per_second']:.1f}"),
        ("state->action latency p50 / p99 ms",
         f"{lat.get('p50', 0.0):.2f} / {lat.get('p99', 0.0):.2f}"),
        ("deadline misses", f"{summary['deadline_misses']}"),
        ("rejected feature messages", f"{summary['rejected_messages']}"),
        ("interrupted episodes", f"{summary.get('interrupted_episodes', 0)}"),
    ]
    ch = summary.get("channel")
    if ch:
        rows.append(("channel loss / delay / jitter",
                     f"{ch.get('loss', 0):g} / {ch.get('delay_ms', 0):g} ms / {ch.get('jitter_ms', 0):g} ms"))
        rows.append(("channel erased / passed", f"{ch.get('erased', 0)} / {ch.get('passed', 0)}"))
    for k, v in rows:
        t.add_row(k, v)
    console.print(t)
    tt = Table(title="Traffic per topic (sent by its publisher; recorded)")
    for col in ("topic", "messages", "bytes", "payload bits", "recorded msgs"):
        tt.add_column(col, justify="left" if col == "topic" else "right")
    recorded = summary.get("recorded") or {}
    for topic, v in summary["topics"].items():
        pb = v.get("payload_bits")
        rec = recorded.get(topic, {}).get("messages")
        tt.add_row(topic, f"{v['messages']:,}", f"{v['bytes']:,}", "-" if pb is None else f"{pb:,}",
                   "-" if rec is None else f"{rec:,}")
    console.print(tt)
    if summary.get("bag"):
        console.print(f"bag: [bold]{summary['bag']}[/bold]")
    for name in summary.get("shutdowns_cut_short") or []:
        console.print(f"[yellow]{name}: its shutdown hung and was cut short after its work was done; "
                      f"where it hung: {summary['logs'][name]}[/yellow]")
    if summary.get("error"):
        console.print(f"[red]run failed: {summary['error']}[/red]")


def main(argv: Sequence[str] | None = None) -> int:
    """``python -m dfc_ros.nodes.launch`` (the same as ``dfc run``)."""
    parser = argparse.ArgumentParser(prog="dfc-launch", description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--episodes", type=int, default=1)
    parser.add_argument("--level", default="C", choices=("A", "B", "C"))
    parser.add_argument("--beta", type=float, default=0.1)
    parser.add_argument("--robot", default="robust", choices=("paper", "robust"))
    parser.add_argument("--static", type=int, default=-1, dest="static_bits")
    parser.add_argument("--mode", default="lockstep", choices=MODES)
    parser.add_argument("--bag", default=None)
    parser.add_argument("--no-bag", action="store_true")
    parser.add_argument("--json", default=None, dest="json_path")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--domain-id", type=int, default=None)
    parser.add_argument("--vqvae-path", default=None)
    parser.add_argument("--robot-path", default=None)
    parser.add_argument("--observer-path", default=None)
    a = parser.parse_args(argv)
    from dfc_ros.checkpoint import CheckpointError

    try:
        run_system(a.episodes, a.level, a.beta, a.robot, a.mode, a.bag, a.json_path, a.seed,
                   a.static_bits, a.domain_id, a.vqvae_path, a.robot_path, a.observer_path,
                   record=not a.no_bag)
    except (ValueError, CheckpointError) as e:
        print(f"dfc-launch: error: {e}", file=sys.stderr)
        return 2
    except RunError as e:
        print(f"dfc-launch: {e}", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
