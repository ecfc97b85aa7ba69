"""The stage table on Ray: every stage a Ray task, started when the stages it needs are done.

``connect`` starts a local Ray instance (``--cpus`` CPUs, no dashboard, every address on
127.0.0.1, usage reporting off) or joins a cluster (``--address`` / ``RAY_ADDRESS``). ``execute``
runs a ``pipeline.Runner``'s stages: the runner decides what each stage does (train, which
evaluations; its rules for resume, ``--only``, ``--no-train``, ``--assemble-only``), a task does
it in a scratch folder of the node it lands on, and the driver writes what the task returns into
the run's folder. No shared filesystem is assumed: a task's inputs (the files of the stages it
needs) reach it through the object store, and its checkpoints (safetensors bytes + JSON),
evaluation rows and log come back the same way.

A task whose worker dies is run once more (``max_retries=1``); an exception in a stage is not
retried. After a failure no new stage starts; the running ones finish and are kept, then the run
fails naming the stages and their logs (``OUT/logs/STAGE.log``). Ctrl-C cancels the running tasks
and keeps what is done: ``--resume`` carries on.
"""

from __future__ import annotations

import io
import os
import shutil
import socket
import sys
import tempfile
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

from rich.console import Console
from rich.live import Live
from rich.table import Table

from dfc_ros import checkpoint

if TYPE_CHECKING:
    from dfc_ros.train.pipeline import Runner, Stage

# A stage's files: path relative to the run's folder -> bytes.
Files = dict[str, bytes]
# Builds the stage table for an output folder (picklable: a worker builds it for its scratch folder).
MakeTable = Callable[[Path], "list[Stage]"]

LOCALHOST = "127.0.0.1"


class RayStartError(RuntimeError):
    """Ray could not be started or joined (one line, for the CLI)."""


def _quiet_env() -> None:
    """No usage reports to an outside server (Ray asks one unless told not to)."""
    os.environ["RAY_USAGE_STATS_ENABLED"] = "0"


def connect(address: str | None = None, cpus: int | None = None) -> str:
    """Start a local Ray instance of ``cpus`` CPUs (default: ``os.cpu_count()``), bound to
    127.0.0.1 and without a dashboard, or join the cluster at ``address`` (or ``RAY_ADDRESS``).
    Returns the address of the cluster's GCS. A closed ``address`` fails in seconds."""
    _quiet_env()
    address = address or os.environ.get("RAY_ADDRESS") or None
    if address:
        _check_reachable(address)
    import ray
    from ray._private import ray_constants

    if ray.is_initialized():
        ray.shutdown()
    common: dict[str, Any] = dict(include_dashboard=False, log_to_driver=False, configure_logging=True,
                                  logging_level="warning")
    if address:
        if address.rpartition(":")[0] in (LOCALHOST, "localhost"):
            ray_constants.ENABLE_RAY_CLUSTER = False  # a cluster on this machine: this driver on 127.0.0.1 too
        try:
            ray.init(address=address, **common)
        except (ConnectionError, RuntimeError, ValueError) as e:
            raise RayStartError(f"cannot join the Ray cluster at {address}: {str(e).splitlines()[0]}") from None
    else:
        # The local instance's processes bind the node's IP, which Ray takes from the default
        # route unless clusters are "disabled" (its macOS/Windows default): then 127.0.0.1.
        ray_constants.ENABLE_RAY_CLUSTER = False
        # address="local": a new instance of its own even when another Ray runs on this machine
        # (without it ray.init joins that one, and refuses num_cpus).
        ray.init(address="local", num_cpus=cpus or os.cpu_count() or 1, _node_ip_address=LOCALHOST, **common)
    gcs = ray.get_runtime_context().gcs_address
    if not address and not gcs.startswith(LOCALHOST + ":"):
        ray.shutdown()
        raise RayStartError(f"the local Ray instance bound {gcs}, not {LOCALHOST}")
    return gcs


def _check_reachable(address: str, timeout: float = 3.0) -> None:
    """``HOST:PORT`` accepts a TCP connection within ``timeout`` s (else one line); other forms
    (``auto``, ``ray://...``) are left to Ray."""
    host, sep, port = address.rpartition(":")
    if not sep or not port.isdigit() or "/" in address:
        return
    try:
        socket.create_connection((host, int(port)), timeout=timeout).close()
    except OSError as e:
        raise RayStartError(f"no Ray cluster at {address} ({e.strerror or e})") from None


def shutdown() -> None:
    import ray

    if ray.is_initialized():
        ray.shutdown()


def max_node_cpus() -> float:
    import ray

    return max((n["Resources"].get("CPU", 0.0) for n in ray.nodes() if n["Alive"]), default=0.0)


def total_cpus() -> float:
    """The CPUs of the cluster's live nodes (it may grow while a run goes on)."""
    import ray

    return sum(n["Resources"].get("CPU", 0.0) for n in ray.nodes() if n["Alive"])


# --- In a task ------------------------------------------------------------------------------


class _Progress:
    """A Ray actor (no CPU) the tasks tell when they start and send their output to; the driver
    drains it. Logs survive a killed worker up to its last flush (< 1 s)."""

    def __init__(self) -> None:
        self.events: list[tuple[str, str, int, float]] = []  # (stage, node id, attempt, time)
        self.logs: dict[str, list[str]] = {}
        self.attempts: dict[str, int] = {}

    def started(self, stage: str, node: str) -> int:
        self.attempts[stage] = self.attempts.get(stage, 0) + 1
        self.events.append((stage, node, self.attempts[stage], time.time()))
        return self.attempts[stage]

    def log(self, stage: str, text: str) -> None:
        self.logs.setdefault(stage, []).append(text)

    def drain(self) -> tuple[list[tuple[str, str, int, float]], dict[str, str]]:
        events, logs = self.events, {k: "".join(v) for k, v in self.logs.items()}
        self.events, self.logs = [], {}
        return events, logs


class _LogStream(io.TextIOBase):
    """A text stream that sends what is written to the progress actor, at most every 0.5 s."""

    def __init__(self, progress: Any, stage: str):
        self.progress, self.stage = progress, stage
        self.buf: list[str] = []
        self.last = time.monotonic()

    def writable(self) -> bool:
        return True

    def write(self, s: str) -> int:
        self.buf.append(s)
        if time.monotonic() - self.last > 0.5:
            self.flush()
        return len(s)

    def flush(self) -> None:
        if self.buf:
            self.progress.log.remote(self.stage, "".join(self.buf))
            self.buf = []
        self.last = time.monotonic()

    def close_sync(self) -> None:
        import ray

        text, self.buf = "".join(self.buf), []
        ray.get(self.progress.log.remote(self.stage, text))


def _files_of(root: Path) -> set[str]:
    return {str(p.relative_to(root)) for p in root.rglob("*") if p.is_file()}


def _stage_task(make_table: MakeTable, name: str, train: bool, evaluations: Sequence[str], out_dir: str,
                argv: list[str], progress: Any, *inputs: Files) -> dict:
    """Run stage ``name`` of ``make_table(scratch)`` in a scratch folder: write ``inputs`` there,
    train (``train``), run the ``evaluations`` named, and return every file the stage wrote
    (its JSON with the scratch folder's path replaced by ``out_dir``), the evaluation rows (the
    same), the seconds, and the node it ran on."""
    import ray

    node = ray.get_runtime_context().get_node_id()
    attempt = ray.get(progress.started.remote(name, node))
    scratch = Path(tempfile.mkdtemp(prefix="dfc-stage-"))
    log = _LogStream(progress, name)
    saved = sys.stdout, sys.stderr, sys.argv
    sys.stdout = sys.stderr = log
    sys.argv = argv  # the checkpoints' "command" is the driver's
    try:
        if attempt > 1:
            print(f"--- attempt {attempt} (the worker of the one before died) ---")
        print(f"{name} on node {node} in {scratch}")
        for files in inputs:
            for rel, data in files.items():
                (scratch / rel).parent.mkdir(parents=True, exist_ok=True)
                (scratch / rel).write_bytes(data)
        given = _files_of(scratch)
        stage = {s.name: s for s in make_table(scratch)}[name]
        train_seconds = None
        if train:
            assert stage.train is not None
            t = time.perf_counter()
            stage.train()
            train_seconds = time.perf_counter() - t
        by_name = {ev.name: ev for ev in stage.evaluations}
        rows, eval_seconds = {}, {}
        for ev_name in evaluations:
            t = time.perf_counter()
            print(f"eval {ev_name}")
            rows[ev_name] = by_name[ev_name].run()
            eval_seconds[ev_name] = time.perf_counter() - t
        out: Files = {}
        for rel in sorted(_files_of(scratch) - given):
            data = (scratch / rel).read_bytes()
            if rel.endswith(".json"):
                data = data.replace(str(scratch).encode(), out_dir.encode())
            out[rel] = data
        return {"files": out, "rows": _relocate(rows, str(scratch), out_dir), "train_seconds": train_seconds,
                "eval_seconds": eval_seconds, "node": node}
    finally:
        sys.stdout, sys.stderr, sys.argv = saved
        log.close_sync()
        shutil.rmtree(scratch, ignore_errors=True)


def _relocate(value: Any, old: str, new: str) -> Any:
    """``value`` with ``old`` replaced by ``new`` in every string (nested dicts and lists)."""
    if isinstance(value, str):
        return value.replace(old, new)
    if isinstance(value, dict):
        return {k: _relocate(v, old, new) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return type(value)(_relocate(v, old, new) for v in value)
    return value


# --- The driver -----------------------------------------------------------------------------


def stage_files(stage: Stage, out_dir: Path) -> Files:
    """The files of a made stage: its outputs and, for a checkpoint, its JSON."""
    paths = [p for o in stage.outputs for p in (o, *([checkpoint.meta_path(o)] if o.suffix == ".safetensors" else []))]
    return {str(p.relative_to(out_dir)): p.read_bytes() for p in paths if p.is_file()}


def write_files(stage: Stage, files: Files, out_dir: Path) -> None:
    """Write a task's files into ``out_dir``, the stage's declared outputs last (each via a
    temporary file), so that a stage counts as made only once all its files are there."""
    outputs = {str(p.relative_to(out_dir)) for p in stage.outputs}
    for rel in sorted(files, key=lambda r: r in outputs):
        path = out_dir / rel
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_name(path.name + ".part")
        tmp.write_bytes(files[rel])
        tmp.replace(path)


@dataclass
class _Row:
    state: str = "waiting"
    started: float | None = None
    ended: float | None = None
    node: str = ""
    note: str = ""
    expected: float | None = None  # seconds, as recorded by an earlier run


@dataclass
class Progress:
    """What the live table shows: each stage's state, elapsed time and, where an earlier run
    recorded the stage's time, how much of it is left (ETA)."""

    rows: dict[str, _Row] = field(default_factory=dict)

    def table(self) -> Table:
        t = Table("stage", "state", "elapsed", "ETA", "node", title="dfc pipeline on Ray")
        now = time.time()
        for name, r in self.rows.items():
            if r.state in ("waiting", "made") and not r.note:
                continue  # what is to do, is being done or was done in this run (the caption counts the rest)
            elapsed = "" if r.started is None else f"{(r.ended or now) - r.started:7.1f} s"
            eta = ""
            if r.expected is not None and r.state in ("queued", "running"):
                eta = f"{max(r.expected - (now - (r.started or now)), 0.0) / 60:5.1f} min"
            colour = {"done": "green", "failed": "red", "running": "yellow", "skipped": "dim"}.get(r.state, "")
            state = f"[{colour}]{r.state}[/{colour}]" if colour else r.state
            t.add_row(name, state + (f" ({r.note})" if r.note else ""), elapsed, eta, r.node[:8])
        counts: dict[str, int] = {}
        for r in self.rows.values():
            counts[r.state] = counts.get(r.state, 0) + 1
        left = sum(r.expected or 0.0 for r in self.rows.values() if r.state in ("waiting", "queued", "running"))
        t.caption = ", ".join(f"{v} {k}" for k, v in sorted(counts.items())) + (
            f"; recorded time of what is left: {left / 60:.0f} CPU-min" if left else "")
        return t


def recorded_seconds(stages: Sequence[Stage], results: dict) -> dict[str, float]:
    """Each stage's time in an earlier run's results file (its training and its evaluations),
    where that run recorded it."""
    trained, evals = results.get("train_seconds_by_model", {}), results.get("eval_seconds_by_name", {})
    out = {}
    for s in stages:
        parts = [trained.get(s.name)] * (s.train is not None) + [evals.get(ev.name) for ev in s.evaluations]
        if parts and all(isinstance(v, int | float) for v in parts):
            out[s.name] = float(sum(parts))
    return out


def priorities(stages: Sequence[Stage], seconds: dict[str, float]) -> dict[str, float]:
    """Each stage's longest chain of ``seconds`` from its start to the end of the run (its own
    time and that of the stages after it that need it; a stage with no time counts 0 s). The
    engine submits the ready stages longest chain first (table order among equals), so what sets
    the run's length starts early and the short stages fill the CPUs at the end."""
    names = {s.name for s in stages}
    after: dict[str, list[str]] = {s.name: [] for s in stages}
    for s in stages:
        for n in s.needs:
            if n in names:
                after[n].append(s.name)
    chain: dict[str, float] = {}
    for s in reversed(stages):  # table order puts every stage after the stages it needs
        chain[s.name] = seconds.get(s.name, 0.0) + max((chain[n] for n in after[s.name]), default=0.0)
    return chain


def by_priority(ready: Sequence[Stage], chain: dict[str, float]) -> list[Stage]:
    """``ready`` longest chain first (``priorities``), table order among equals."""
    return sorted(ready, key=lambda s: -chain.get(s.name, 0.0))


class StageFailed(RuntimeError):
    pass


def execute(runner: Runner, make_table: MakeTable, console: Console, stages: Sequence[Stage] | None = None,
            poll_s: float = 0.5, expected: dict[str, float] | None = None) -> dict[str, str]:
    """Run ``stages`` (default: the runner's selected ones) as Ray tasks on the connected
    cluster, each once the stages it needs are done (``Runner.ready``); returns the node id
    each task ran on. The runner's rules say what each stage does (``Runner.plan``); the
    driver writes each task's files, evaluation rows and log (``OUT/logs/``) as it ends.
    ``expected``: seconds per stage (``recorded_seconds``) for the live table's ETA and the
    order in which ready stages are submitted (``priorities``)."""
    import ray

    pending = list(runner.selected if stages is None else stages)
    out_dir = runner.out_dir
    log_dir = out_dir / "logs"
    log_dir.mkdir(parents=True, exist_ok=True)
    remote = ray.remote(_stage_task)
    progress_actor: Any = ray.remote(num_cpus=0)(_Progress).remote()
    largest = max_node_cpus()
    for s in pending:
        if s.cpus > largest:  # it would wait for ever
            raise StageFailed(f"{s.name} needs {s.cpus} CPUs (--threads); the largest Ray node has {largest:g}")
    view = Progress({s.name: _Row(expected=(expected or {}).get(s.name)) for s in pending})
    chain = priorities(pending, expected or {})
    finished: set[str] = set()
    started: set[str] = set()
    running: dict[Any, Stage] = {}
    refs: dict[str, Any] = {}  # a finished stage's files in the object store, put once
    nodes: dict[str, str] = {}
    failed: list[str] = []

    def files_ref(name: str) -> Any:
        if name not in refs:
            refs[name] = ray.put(stage_files(runner.by_name[name], out_dir))
        return refs[name]

    def drain() -> None:
        events, logs = ray.get(progress_actor.drain.remote())
        for name, node, attempt, t in events:
            r = view.rows[name]
            r.state, r.started, r.node = "running", t, node
            r.note = f"attempt {attempt}" if attempt > 1 else ""
            if not console.is_terminal:  # no live table: a line per change
                console.print(f"{name}: running on node {node[:8]}{f' ({r.note})' if r.note else ''}")
            if attempt == 1:
                (log_dir / f"{name}.log").write_text("")
        for name, text in logs.items():
            with (log_dir / f"{name}.log").open("a") as f:
                f.write(text)

    def start(stage: Stage) -> None:
        started.add(stage.name)
        trains, evaluations = runner.plan(stage)
        if not trains and not evaluations:
            finished.add(stage.name)
            view.rows[stage.name].state = "skipped" if not stage.made() else "made"
            if runner.skipped.get(stage.name):
                view.rows[stage.name].note = runner.skipped[stage.name]
            return
        inputs = [files_ref(n) for n in stage.needs if runner.by_name[n].made()]
        ref = remote.options(num_cpus=stage.cpus, max_retries=1, retry_exceptions=False,
                             name=f"dfc:{stage.name}").remote(
            make_table, stage.name, trains, [ev.name for ev in evaluations], str(out_dir), list(sys.argv),
            progress_actor, *inputs)
        running[ref] = stage
        view.rows[stage.name].state = "queued"

    def finish(ref: Any) -> None:
        stage = running.pop(ref)
        row = view.rows[stage.name]
        try:
            result = ray.get(ref)
        except ray.exceptions.RayError as e:
            drain()
            row.state, row.ended = "failed", time.time()
            kind = type(e).__name__
            failed.append(f"{stage.name} ({kind}; logs/{stage.name}.log)")
            with (log_dir / f"{stage.name}.log").open("a") as f:
                f.write(f"\n--- {kind} ---\n{e}\n")
            console.print(f"[red]{stage.name} failed ({kind}); its log: {log_dir / (stage.name + '.log')}")
            return
        drain()
        write_files(stage, result["files"], out_dir)
        if result["train_seconds"] is not None:
            runner.times[stage.name] = result["train_seconds"]
        for name, r in result["rows"].items():
            runner.times[f"eval_{name}"] = result["eval_seconds"][name]
            runner.record(runner.evaluations[name], r, new=True)
        if result["rows"]:
            runner.write_results()
        nodes[stage.name] = result["node"]
        finished.add(stage.name)
        row.state, row.ended = "done", time.time()
        if not console.is_terminal:
            console.print(f"{stage.name}: done in {row.ended - (row.started or row.ended):.1f} s")

    live = Live(view.table(), console=console, refresh_per_second=2, transient=False,
                auto_refresh=console.is_terminal)
    try:
        with live:
            while True:
                if not failed:
                    # A stage is submitted only when the cluster has its CPUs free: a task blocked in
                    # ray.get (its start call to the progress actor: long on a fresh worker) lends its
                    # CPUs back, and Ray would start a queued task on them beside it, for good.
                    capacity = total_cpus()
                    for stage in by_priority(runner.ready(pending, finished), chain):
                        busy = sum(s.cpus for s in running.values())
                        if stage.name not in started and (not running or busy + stage.cpus <= capacity):
                            start(stage)
                if not running:
                    if failed or not [s for s in runner.ready(pending, finished) if s.name not in started]:
                        break
                    continue
                done, _ = ray.wait(list(running), num_returns=1, timeout=poll_s)
                drain()
                for ref in done:
                    finish(ref)
                live.update(view.table())
            live.update(view.table())
    except KeyboardInterrupt:
        for ref in running:
            try:
                ray.cancel(ref, force=True)
            except Exception:  # Ray may be going down too (Ctrl-C reaches its processes)
                pass
        console.print(f"[yellow]interrupted: {len(finished)} stage(s) done and kept; "
                      f"{len(running)} cancelled; `--resume` carries on")
        raise
    finally:
        try:
            ray.kill(progress_actor)
        except Exception:  # as above
            pass
    if failed:
        raise StageFailed(f"pipeline stage(s) failed: {'; '.join(failed)}")
    return nodes
