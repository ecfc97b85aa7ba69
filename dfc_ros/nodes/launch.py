"""The launcher: recorder, robot, observer, sim (and a channel relay) as OS processes over DDS.

:func:`run_system` (what ``dfc run`` calls) takes a :class:`RunConfig`, checked once when it
is made, starts the nodes (``python -m dfc_ros.nodes.<x>_node``) on one ROS domain with
localhost-only discovery, waits for the sim to finish its episodes (the nodes' start-up gates
make sure everything is matched before step 0: see ``sim_node``), then SIGTERMs the robot and
observer, then the recorder (which takes what DDS still holds and closes the bag), collects
every node's stats JSON and returns (and prints) the run summary. Node logs go to
``<workdir>/<node>.log``; a node that fails makes the run fail and its log tail is shown.
SIGINT / SIGTERM / SIGHUP to the launcher stop every node the same way, write the summary as
far as the run got and exit 128 + the signal number. Importing this module does not import
rclpy.

Authentication (``nodes/auth.py``): by default each run gets a fresh key and nonce in
``<workdir>/run.key`` (mode 0600), handed to the sim, observer, robot and channel relay as
their ``key_file``; ``key_file`` names a shared one instead (created if missing), ``auth=False``
runs without tags (comparison runs). The summary says which (``auth``) and counts every
node's rejections (``rejected_by_node``).
"""

from __future__ import annotations

import dataclasses
import json
import os
import signal
import subprocess
import sys
import tempfile
import threading
import time
from dataclasses import dataclass
from enum import Enum
from pathlib import Path
from typing import Any

from dfc_ros.nodes.auth import SCHEME, TAG_BYTES
from dfc_ros.nodes.process import cut_short_at, is_loopback, write_json_atomic

# Network safety: the launcher's own environment (and so its children's) is localhost-only.
os.environ.setdefault("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")


class Level(str, Enum):
    """What the observer was trained for: A image PSNR, B state MSE, C control reward."""

    A = "A"
    B = "B"
    C = "C"


class RobotVariant(str, Enum):
    """The robot: ``paper`` (trained on 6-bit features only) or ``robust`` (every codebook, silence)."""

    paper = "paper"
    robust = "robust"


class Mode(str, Enum):
    """How the sim steps: ``lockstep`` (waits for each action) or ``realtime`` (50 Hz clock)."""

    lockstep = "lockstep"
    realtime = "realtime"


# Lockstep episodes in flight when the run has several: sim, observer and robot then work at the
# same time instead of taking turns (bench/throughput.py measures the setups side by side).
DEFAULT_PARALLEL_EPISODES: int = 3
# The rclpy executor every node process of a run spins (nodes/common.py: make_executor).
DEFAULT_EXECUTOR: str = "events"


@dataclass(frozen=True)
class RunConfig:
    """One run of the system; every field is checked when it is made (ValueError, one line)."""

    episodes: int = 1  # episodes to complete
    level: Level = Level.C  # the observer's level (picks the shipped observer)
    beta: float = 0.1  # the observer's cost per bit (picks the shipped observer)
    robot: RobotVariant = RobotVariant.robust  # the robot variant
    mode: Mode = Mode.lockstep  # lockstep or realtime
    bag: str | os.PathLike[str] | None = None  # MCAP output (default bags/run-<timestamp>.mcap)
    record: bool = True  # run the recorder
    json_path: str | os.PathLike[str] | None = None  # write the summary as JSON here
    seed: int = 0  # episode e is reset with seed + e
    static_bits: int = -1  # 0..6: a static codebook every step instead of the observer policy
    domain_id: int | None = None  # ROS_DOMAIN_ID 0..101 (default: environment, else 0)
    vqvae_path: str | os.PathLike[str] | None = None  # default: the shipped one
    robot_path: str | os.PathLike[str] | None = None  # default: the shipped one of ``robot``
    observer_path: str | os.PathLike[str] | None = None  # default: the shipped one of level/beta/robot
    workdir: str | os.PathLike[str] | None = None  # node logs and stats (default: a new temp dir)
    match_timeout_s: float = 60.0  # a node whose peers have not matched by then exits 3
    timeout_s: float | None = None  # fail if the run takes longer
    python: str | None = None  # interpreter for the nodes (default: this one)
    action_timeout_s: float | None = None  # lockstep: interrupt an unanswered step (None: the sim's default)
    channel_loss: float = 0.0  # channel relay: erasure probability per message
    channel_delay_ms: float = 0.0  # channel relay: one-way delay
    channel_jitter_ms: float = 0.0  # channel relay: extra uniform delay 0..J ms
    channel_seed: int = 0  # channel relay: seed of its draws
    parallel_episodes: int | None = None  # lockstep episodes in flight (None: DEFAULT_PARALLEL_EPISODES, <= episodes)
    executor: str = DEFAULT_EXECUTOR  # rclpy executor of the node processes: events | single
    auth: bool = True  # tag every message with the run key and reject what fails (nodes/auth.py)
    key_file: str | os.PathLike[str] | None = None  # the run key (created if missing); None: a fresh one in workdir
    # Node names (a monitor, a bridge, a test's peer) whose subscriptions on every dfc topic the
    # start-up gates wait for too, so that they hear the run from its step 0.
    extra_subscribers: tuple[str, ...] = ()
    images: bool = False  # viewer node: /dfc/camera and /dfc/reconstruction (sensor_msgs/Image), recorded
    live: bool = False  # live node: the topics over the Foxglove WebSocket protocol on live_host:live_port
    live_host: str = "127.0.0.1"  # live: the address the server binds to (a loopback one)
    live_port: int = 8765  # live: its TCP port
    live_wait_clients: int = 0  # live: start the run once this many WebSocket clients subscribed

    def __post_init__(self) -> None:
        from dfc_ros.nodes.common import EXECUTORS
        from dfc_ros.nodes.cores import check_channel

        def coerce(name: str, kind: type[Enum]) -> None:
            try:
                object.__setattr__(self, name, kind(getattr(self, name)))
            except ValueError:
                raise ValueError(f"{name}: must be one of {', '.join(m.value for m in kind)}, "
                                 f"got {getattr(self, name)!r}") from None

        coerce("level", Level)
        coerce("robot", RobotVariant)
        coerce("mode", Mode)
        if self.episodes < 1:
            raise ValueError("episodes: must be >= 1")
        if not -1 <= self.static_bits <= 6:
            raise ValueError(f"static_bits: a static codebook must be 0..6 bits, got {self.static_bits}")
        if self.beta < 0:
            raise ValueError(f"beta: must be >= 0, got {self.beta:g}")
        lanes = self.parallel_episodes
        if lanes is None:
            lanes = min(self.episodes, DEFAULT_PARALLEL_EPISODES) if self.mode is Mode.lockstep else 1
            object.__setattr__(self, "parallel_episodes", lanes)
        if lanes < 1:
            raise ValueError(f"parallel_episodes: must be >= 1, got {lanes}")
        if lanes > 1 and self.mode is not Mode.lockstep:
            raise ValueError("parallel_episodes: more than 1 needs lockstep mode (real time runs one episode)")
        try:
            check_channel(self.channel_loss, self.channel_delay_ms, self.channel_jitter_ms)
        except ValueError as e:
            raise ValueError(f"channel: {e}") from None
        if self.domain_id is not None and not 0 <= int(self.domain_id) <= 101:
            raise ValueError(f"domain_id: a ROS domain id must be in 0..101, got {self.domain_id}")
        if self.executor not in EXECUTORS:
            raise ValueError(f"executor: must be one of {', '.join(EXECUTORS)}, got {self.executor!r}")
        object.__setattr__(self, "extra_subscribers", tuple(self.extra_subscribers))
        if not all(isinstance(n, str) and n and "," not in n for n in self.extra_subscribers):
            raise ValueError(f"extra_subscribers: node names, got {self.extra_subscribers!r}")
        if not 0 <= self.live_port <= 65535:
            raise ValueError(f"live_port: must be in 0..65535, got {self.live_port}")
        if self.live_wait_clients < 0:
            raise ValueError(f"live_wait_clients: must be >= 0, got {self.live_wait_clients}")
        if not is_loopback(self.live_host):
            raise ValueError(f"live_host: {self.live_host!r} is not a loopback address (the live view stays on "
                             "this machine; dfc-live --allow-remote true serves beyond it)")
        if self.key_file is not None and not self.auth:
            raise ValueError("key_file: a key file with authentication off (--no-auth) would not be used")

    @property
    def uses_channel(self) -> bool:
        return self.channel_loss > 0 or self.channel_delay_ms > 0 or self.channel_jitter_ms > 0


NODES = ("recorder", "live", "viewer", "robot", "channel", "observer", "sim")
OPT_IN = {"recorder": "record", "live": "live", "viewer": "images", "channel": "uses_channel"}  # node -> the flag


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


def run_system(config: RunConfig | None = None, print_summary: bool = True, **fields: Any) -> dict[str, Any]:
    """Run the system for ``config.episodes`` episodes; returns the summary dict. ``fields``:
    :class:`RunConfig` fields to set (on ``config`` or on the defaults).

    ``parallel_episodes`` K > 1 (lockstep): K episodes in flight (see ``sim_node``); the
    episodes and their lengths are the same as with K = 1. With any ``channel_*`` setting
    non-zero a fifth process, the channel relay (``channel_node``), sits between observer and
    robot: the robot then acts on ``/dfc/features_rx`` and the bag records both sides.

    Raises :class:`RunError` (after stopping every process) when a node fails or a signal
    stopped the run; the summary then is in ``err.summary``.
    """
    cfg = dataclasses.replace(config, **fields) if config is not None else RunConfig(**fields)
    return _run(cfg, print_summary)


def _run(cfg: RunConfig, print_summary: bool) -> dict[str, Any]:
    from dfc_ros import checkpoint, models_registry
    from dfc_ros.nodes.common import child_env
    from dfc_ros.nodes.qos import IMAGE_TOPICS, TOPIC_ACTION, TOPIC_FEATURES, TOPIC_FEATURES_RX, TOPIC_SIM_STATE
    from dfc_ros.nodes.runtime import CHANNEL, LIVE, OBSERVER, RECORDER, ROBOT, VIEWER, action_readers

    level, robot, mode, beta = cfg.level.value, cfg.robot.value, cfg.mode.value, cfg.beta
    record, use_channel, parallel_episodes = cfg.record, cfg.uses_channel, cfg.parallel_episodes
    domain = _default_domain() if cfg.domain_id is None else int(cfg.domain_id)
    if not 0 <= domain <= 101:
        raise ValueError(f"ROS domain id must be in 0..101, got {domain}")

    # Resolve and check every model before starting anything.
    vq_p = models_registry.require(Path(cfg.vqvae_path or models_registry.vqvae_path()), "VQ-VAE")
    rb_p = models_registry.require(Path(cfg.robot_path or models_registry.robot_path(robot)), f"robot ({robot})")
    ob_p: Path | None = None
    if cfg.static_bits < 0:
        ob_p = models_registry.require(Path(cfg.observer_path or models_registry.observer_path(level, beta, robot)),
                                       f"observer (level {level}, beta {beta:g}, robot {robot})")
    for model_path in (vq_p, rb_p, ob_p):  # a corrupt file fails here, in one line
        if model_path is not None:
            checkpoint.verify(model_path)

    work = Path(cfg.workdir) if cfg.workdir is not None else Path(tempfile.mkdtemp(prefix="dfc_run_"))
    work.mkdir(parents=True, exist_ok=True)
    key_path, run_key = _run_key(cfg, work)
    bag_path: Path | None = None
    if record:
        from dfc_ros.bag.writer import default_bag_path

        bag_path = Path(cfg.bag) if cfg.bag is not None else default_bag_path()
        bag_path.parent.mkdir(parents=True, exist_ok=True)

    nodes = [n for n in NODES if n not in OPT_IN or getattr(cfg, OPT_IN[n])]
    stats_paths = {n: work / f"{n}.json" for n in nodes}
    for p in stats_paths.values():
        p.unlink(missing_ok=True)
    rec = [RECORDER] if record else []
    rec += list(cfg.extra_subscribers)  # they wait for these like for the recorder
    if cfg.live:
        rec.append(LIVE)
    image_subscribers = [n for n in (RECORDER, LIVE) if n in rec]  # the viewer waits for them on its images
    # The viewer draws the states the observer gets and the features the robot gets, from step 0.
    viewer = [VIEWER] if cfg.images else []
    common = {"domain_id": domain, "match_timeout_s": cfg.match_timeout_s, "key_file": key_path}
    lanes = {"parallel_episodes": parallel_episodes}
    node_args: dict[str, dict[str, Any]] = {
        "robot": {**common, **lanes, "mode": mode, "robot": robot, "robot_path": rb_p, "vqvae_path": vq_p,
                  "action_subscribers": ",".join(action_readers(mode, *rec)), "stats_json": stats_paths["robot"],
                  "features_topic": TOPIC_FEATURES_RX if use_channel else None},
        "observer": {**common, **lanes, "mode": mode, "level": level, "beta": beta, "robot": robot,
                     "vqvae_path": vq_p, "observer_path": ob_p, "static_bits": cfg.static_bits,
                     "robot_path": rb_p,  # a replica-trained observer predicts this robot
                     "seed": cfg.seed, "features_subscribers": ",".join([CHANNEL if use_channel else ROBOT, *rec,
                                                       *([] if use_channel else viewer)]),
                     "stats_json": stats_paths["observer"]},
        "sim": {**common, **lanes, "mode": mode, "episodes": cfg.episodes, "seed": cfg.seed,
                "state_subscribers": ",".join([OBSERVER, *rec, *viewer]), "stats_json": stats_paths["sim"],
                "action_timeout_s": cfg.action_timeout_s},
    }
    if use_channel:
        node_args["channel"] = {**common, "mode": mode, "loss": cfg.channel_loss, "delay_ms": cfg.channel_delay_ms,
                                "jitter_ms": cfg.channel_jitter_ms, "seed": cfg.channel_seed,
                                "output_subscribers": ",".join([ROBOT, *rec, *viewer]),
                                "stats_json": stats_paths["channel"]}
    if record:
        node_args["recorder"] = {"domain_id": domain, "bag_path": bag_path, "stats_json": stats_paths["recorder"],
                                 "received_features_topic": TOPIC_FEATURES_RX if use_channel else None,
                                 "image_topics": ",".join(IMAGE_TOPICS) if cfg.images else None}
    if cfg.images:
        node_args["viewer"] = {**common, "vqvae_path": vq_p, "stats_json": stats_paths["viewer"],
                               "features_topic": TOPIC_FEATURES_RX if use_channel else TOPIC_FEATURES,
                               "image_subscribers": ",".join(image_subscribers)}
    if cfg.live:
        served = [TOPIC_SIM_STATE, TOPIC_FEATURES, TOPIC_ACTION, *([TOPIC_FEATURES_RX] if use_channel else []),
                  *(IMAGE_TOPICS if cfg.images else ())]
        node_args["live"] = {"domain_id": domain, "match_timeout_s": cfg.match_timeout_s, "host": cfg.live_host,
                             "port": cfg.live_port, "topics": ",".join(served),
                             "wait_clients": cfg.live_wait_clients, "stats_json": stats_paths["live"]}
    env = {**child_env(domain), "DFC_EXECUTOR": cfg.executor}
    timeout_s, json_path, python = cfg.timeout_s, cfg.json_path, cfg.python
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
        # The viewer and the live bridge after the sim: they take what is still on its way.
        others = {n: p for n, p in procs.items() if n not in ("recorder", "sim", "viewer", "live")}
        codes = _stop_all(others, STOP_GRACE_S)
        if "sim" in procs:
            try:  # a finished sim exits by itself once its last states are acknowledged
                procs["sim"].wait(5.0 if failure is None else 0.0)
            except subprocess.TimeoutExpired:
                pass
            codes = {"sim": _stop_all({"sim": procs["sim"]}, STOP_GRACE_S)["sim"], **codes}
        codes.update(_stop_all({n: p for n, p in procs.items() if n in ("viewer", "live")}, STOP_GRACE_S))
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
        if failure is None and stats.get(name) is None:
            failure = f"{name} node wrote no stats ({stats_paths[name]})"
    summary = summarize(stats, bag_path, wall, codes, logs)
    if use_channel:
        ch = stats.get("channel") or {}
        summary["channel"] = {**(ch.get("channel") or {}), "erased": ch.get("erased", 0),
                              "passed": ch.get("passed", 0), "held_ms": ch.get("held_ms", {})}
    if cfg.images:  # not link traffic: apart from "topics", which the paper's numbers come from
        summary["images"] = (stats.get("viewer") or {}).get("sent", {})
    if cfg.live:
        lv = stats.get("live") or {}
        summary["live"] = {"url": f"ws://{cfg.live_host}:{lv.get('port', cfg.live_port)}",
                           "clients": lv.get("clients", 0), "forwarded": lv.get("forwarded", {})}
    summary.update({"mode": mode, "parallel_episodes": parallel_episodes, "level": level, "beta": beta,
                    "robot": robot, "seed": cfg.seed, "static_bits": cfg.static_bits, "executor": cfg.executor,
                    "domain_id": domain, "workdir": str(work),
                    "auth": {"scheme": SCHEME, "tag_bytes": TAG_BYTES, "key_file": str(key_path),
                             "nonce": run_key.nonce.hex()} if run_key is not None else {"scheme": "off"},
                    "models": {"vqvae": str(vq_p), "robot": str(rb_p),
                               "observer": str(ob_p) if ob_p else f"static {cfg.static_bits} bits"},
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


def _run_key(cfg: RunConfig, work: Path) -> tuple[Path | None, Any]:
    """The key file the nodes get and its key: ``cfg.key_file`` (created if missing), else a
    fresh one in ``work`` (mode 0600, replacing an earlier run's); (None, None) without auth.
    A bad key file is a ValueError (one line, before any node starts)."""
    from dfc_ros.nodes.auth import ensure_key_file, write_key_file

    if not cfg.auth:
        return None, None
    if cfg.key_file is not None:
        path = Path(cfg.key_file).absolute()
        try:
            return path, ensure_key_file(path)
        except ValueError as e:
            raise ValueError(f"key_file: {e}") from None
    path = work.absolute() / "run.key"
    path.unlink(missing_ok=True)
    return path, write_key_file(path)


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
        # Every receiver's rejections (tags, decoding, order) by reason; the relay forwards
        # untagged messages unchanged for the robot to reject (its "unauthenticated").
        "rejected_by_node": {n: dict((stats.get(n) or {}).get("rejected_by_reason") or {})
                             for n in ("sim", "observer", "robot") if stats.get(n)},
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
        "episodes_unix_s": sim.get("episodes_unix_s", [None, None]),  # the sim's first state .. last episode
        "exit_codes": codes,
        "shutdowns_cut_short": sorted(n for n, p in logs.items() if _log_cut_short(p)),
        "logs": {n: str(p) for n, p in logs.items()},
    }


def _auth_line(auth: dict[str, Any]) -> str:
    if auth.get("scheme", "off") == "off":
        return "off"
    return f"{auth['scheme']}, +{auth['tag_bytes']} B/msg"


def _log_cut_short(path: Path) -> bool:
    try:
        return cut_short_at(path.read_text(errors="replace")) >= 0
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
        ("rejected at sim / observer / robot",
         " / ".join(str(sum((summary.get("rejected_by_node") or {}).get(n, {}).values()))
                    for n in ("sim", "observer", "robot"))),
        ("authentication", _auth_line(summary.get("auth") or {})),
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
    for topic, v in (summary.get("images") or {}).items():
        console.print(f"{topic} (sensor_msgs/Image, not link traffic): {v['messages']:,} images, {v['bytes']:,} bytes")
    if summary.get("live"):
        console.print(f"live view: {summary['live']['url']} ({summary['live']['clients']} client(s))")
    if summary.get("bag"):
        console.print(f"bag: [bold]{summary['bag']}[/bold]")
    for name in summary.get("shutdowns_cut_short") or []:
        console.print(f"[yellow]{name}: its shutdown hung and was cut short after its work was done; "
                      f"where it hung: {summary['logs'][name]}[/yellow]")
    if summary.get("error"):
        console.print(f"[red]run failed: {summary['error']}[/red]")
