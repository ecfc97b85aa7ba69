"""The pipeline on Ray: the engine's scheduling, retries and failures on a table of fake stages
(a local instance), a bad --address, and the quick pipeline giving identical checkpoints and
evaluations on a local instance and on a two-node cluster on this machine."""

import json
import os
import re
import shutil
import signal
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass
from functools import partial
from pathlib import Path

import pytest

from dfc_ros.train import pipeline, ray_engine

DFC = [sys.executable, "-m", "dfc_ros.cli"]
os.environ["RAY_USAGE_STATS_ENABLED"] = "0"  # before anything here imports ray


def _write(out_dir: str, name: str, needs: tuple, note: str = "") -> None:
    """A fake stage's output: its name and its inputs' contents (which it reads from its own
    scratch folder: they reached it through the object store)."""
    inputs = [(Path(out_dir) / n).read_text() for n in needs]
    print(f"{name} writes")
    (Path(out_dir) / name).write_text(f"{name}{note}({','.join(inputs)})")


def _rendezvous(shared: str, me: str, other: str, *args) -> None:
    """Write once the ``other`` stage has started too (else after 60 s, noted): two stages that
    only meet when they run at once."""
    (Path(shared) / f"{me}.started").touch()
    t = time.monotonic()
    while not (Path(shared) / f"{other}.started").exists() and time.monotonic() - t < 60:
        time.sleep(0.05)
    _write(*args, note="" if (Path(shared) / f"{other}.started").exists() else " alone")


def _die(shared: str, always: bool, *args) -> None:
    """Kill this task's worker (kill -9): the first time only, or every time."""
    marker = Path(shared) / f"{args[1]}.died"
    if always or not marker.exists():
        marker.touch()
        print("about to die", flush=True)
        time.sleep(1.0)  # the log line reaches the driver
        os.kill(os.getpid(), signal.SIGKILL)
    _write(*args)


def _timed(shared: str, out_dir: str, name: str) -> None:
    """Work 2 s, noting when."""
    start = time.time()
    time.sleep(2.0)
    (Path(shared) / f"{name}.ran").write_text(f"{start} {time.time()}")
    (Path(out_dir) / name).write_text(name)


@dataclass(frozen=True)
class TwoFirstStages:
    """g and h (1 CPU each), both ready at the start."""

    shared: str

    def __call__(self, out_dir: Path) -> list[pipeline.Stage]:
        return [pipeline.Stage(n, (), (out_dir / n,), partial(_timed, self.shared, str(out_dir), n), groups=(g,))
                for n, g in (("g", "B-distortion"), ("h", "B-estimate"))]


@dataclass(frozen=True)
class FakeTable:
    """scratch -> a -> (b, d at once) -> c; e dies once, f always (all need a)."""

    shared: str  # a folder the test and the tasks share (markers only; the stages' files do not go there)

    def __call__(self, out_dir: Path) -> list[pipeline.Stage]:
        def stage(name, needs, train, **kw):
            return pipeline.Stage(name, needs, (out_dir / name,), partial(train, str(out_dir), name, needs), **kw)

        sh = self.shared
        return [stage("scratch", (), _write, shared=True, scratch=True), stage("a", ("scratch",), _write, shared=True),
                stage("b", ("a",), partial(_rendezvous, sh, "b", "d"), groups=("C",)),
                stage("c", ("b",), _write, groups=("voi",)),
                stage("d", ("a",), partial(_rendezvous, sh, "d", "b"), groups=("B",)),
                stage("e", ("a",), partial(_die, sh, False), groups=("A",)),
                stage("f", ("a",), partial(_die, sh, True), groups=("jpeg",))]


def test_one_cpu_runs_one_stage_at_a_time(tmp_path):
    """On a fresh 1-CPU instance two stages of 1 CPU, both ready at the start, run one after the
    other: a task blocked in ``ray.get`` (its start call, long on a fresh worker) lends its CPU
    back, so the engine submits a stage only when the cluster has its CPUs free."""
    from ray import cloudpickle
    from rich.console import Console

    cloudpickle.register_pickle_by_value(sys.modules[__name__])
    out, shared = tmp_path / "out", tmp_path / "shared"
    out.mkdir()
    shared.mkdir()
    table = TwoFirstStages(str(shared))
    ray_engine.connect(cpus=1)
    try:
        runner = pipeline.Runner(table(out), out, out / "r.json", "quick", 0, Console(quiet=True),
                                 only=["B-distortion", "B-estimate"])
        assert set(ray_engine.execute(runner, table, Console(quiet=True))) == {"g", "h"}
    finally:
        ray_engine.shutdown()
    (s1, e1), (s2, e2) = sorted(tuple(map(float, (shared / f"{n}.ran").read_text().split())) for n in "gh")
    assert s2 >= e1, f"g and h ran at once on 1 CPU: {s1:.2f}-{e1:.2f} and {s2:.2f}-{e2:.2f}"


def test_ray_engine_runs_fake_stages_by_their_needs(tmp_path):
    import ray
    from ray import cloudpickle
    from rich.console import Console

    cloudpickle.register_pickle_by_value(sys.modules[__name__])  # the workers cannot import this file
    out, shared = tmp_path / "out", tmp_path / "shared"
    out.mkdir()
    shared.mkdir()
    table = FakeTable(str(shared))
    console = Console(quiet=True)

    def runner(**kw):
        return pipeline.Runner(table(out), out, out / "r.json", "quick", 0, console, **kw)

    t = time.perf_counter()
    address = ray_engine.connect(cpus=2)
    try:
        assert address.startswith("127.0.0.1:")
        start_s = time.perf_counter() - t
        r = runner(only=["C", "voi", "B"])
        nodes = ray_engine.execute(r, table, console)
        assert set(nodes) == {"scratch", "a", "b", "c", "d"}
        # b and d met (they ran at once); c read b's output, written by the driver into out/
        assert (out / "b").read_text() == "b(a(scratch()))" and (out / "d").read_text() == "d(a(scratch()))"
        assert (out / "c").read_text() == "c(b(a(scratch())))"
        assert "c writes" in (out / "logs" / "c.log").read_text()
        assert not list(out.glob("*.part"))
        # resumed: nothing to do, no task
        r = runner(resume=True, only=["C", "voi", "B"])
        assert ray_engine.execute(r, table, console) == {} and r.times == {}
        # c missing and resumed: only c runs (the scratch stage is not needed: nothing before c trains)
        (out / "c").unlink()
        r = runner(resume=True, only=["voi"])
        assert set(ray_engine.execute(r, table, console)) == {"c"}
        # e's worker is killed: run once more, and done
        r = runner(resume=True, only=["A"])
        assert set(ray_engine.execute(r, table, console)) == {"e"}
        assert (out / "e").read_text() == "e(a(scratch()))"
        log = (out / "logs" / "e.log").read_text()
        assert "about to die" in log and "attempt 2" in log
        # f's worker is killed every time: after the retry the run fails naming f and its log
        r = runner(resume=True, only=["jpeg"])
        with pytest.raises(ray_engine.StageFailed, match=r"f \(.*logs/f\.log"):
            ray_engine.execute(r, table, console)
        log = (out / "logs" / "f.log").read_text()
        assert log.count("about to die") == 2 and not (out / "f").exists()
        # a killed task's scratch folder stays behind (its log names it)
        for name in ("e", "f"):
            for folder in re.findall(r" in (/\S+dfc-stage-\S+)", (out / "logs" / f"{name}.log").read_text()):
                shutil.rmtree(folder, ignore_errors=True)
    finally:
        ray_engine.shutdown()
    assert not ray.is_initialized()
    print(f"local Ray instance started in {start_s:.1f} s")


def test_bad_address_fails_in_seconds_with_one_line(tmp_path):
    t = time.perf_counter()
    p = subprocess.run(DFC + ["pipeline", "--quick", "--out", str(tmp_path), "--address", "127.0.0.1:9"],
                       capture_output=True, text=True, timeout=120)
    assert p.returncode == 2
    lines = [ln for ln in (p.stdout + p.stderr).splitlines() if ln.strip()]
    assert len(lines) == 1 and "no Ray cluster at 127.0.0.1:9" in lines[0], lines
    assert time.perf_counter() - t < 30  # mostly the CLI's imports


def _figures(out: Path) -> tuple[dict, dict]:
    """Every checkpoint's tensors and every evaluation's figures (times and paths left out)."""
    from safetensors.numpy import load_file

    weights = {p.name: load_file(str(p)) for p in sorted(out.glob("*.safetensors"))}

    def strip(v):
        if isinstance(v, dict):
            return {k: strip(x) for k, x in v.items() if not k.endswith("seconds") and k != "config"}
        if isinstance(v, list):
            return [strip(x) for x in v]
        return v.replace(str(out), "OUT") if isinstance(v, str) else v

    evals = {p.name: strip(json.loads(p.read_text())) for p in sorted((out / "eval").glob("*.json"))}
    evals["results"] = strip(json.loads((out / "eval.json").read_text())["results"])
    evals["metrics"] = {p.name: strip(json.loads(p.read_text())["metrics"]) for p in sorted(out.glob("*.json"))
                        if p.with_suffix(".safetensors").is_file()}
    return weights, evals


@pytest.mark.slow
@pytest.mark.timeout(1200)  # two quick runs (one may be the session's quick_pipeline): ~100 s here alone
def test_quick_pipeline_identical_on_a_two_node_cluster(quick_pipeline: Path, tmp_path: Path):
    """``dfc pipeline --quick`` on a local instance (the session's ``quick_pipeline`` run) and on
    a two-node cluster (two raylets on this machine, 1 CPU each, their own temp folders,
    127.0.0.1, token authentication): the same weights, bit for bit, and the same evaluation
    figures; the cluster ran stages on both nodes."""
    import ray
    from ray._private import ray_constants
    from ray.cluster_utils import Cluster

    env = {**os.environ, "RAY_USAGE_STATS_ENABLED": "0"}
    local, remote = quick_pipeline, tmp_path / "cluster"
    quick = ["pipeline", "--quick", "--baselines", "--threads", "1"]  # every stage fits a 1-CPU node
    ray_constants.ENABLE_RAY_CLUSTER = False  # the nodes bind 127.0.0.1
    common = dict(num_cpus=1, node_ip_address="127.0.0.1", object_store_memory=200 * 2**20)
    temp = Path(tempfile.mkdtemp(prefix="dfc-ray-"))  # short: Ray's socket paths must fit in 107 bytes
    cluster = Cluster(initialize_head=True, enable_token_auth=True,  # sets RAY_AUTH_MODE here, for the driver
                      head_node_args=dict(include_dashboard=False, temp_dir=str(temp / "head"), **common))
    try:
        cluster.add_node(temp_dir=str(temp / "node2"), **common)
        assert cluster.address.startswith("127.0.0.1:")
        t = time.perf_counter()
        p = subprocess.run(DFC + quick + ["--out", str(remote), "--address", cluster.address],
                           env={**env, "RAY_AUTH_MODE": os.environ["RAY_AUTH_MODE"]},
                           capture_output=True, text=True, timeout=1800)
        assert p.returncode == 0, p.stdout[-3000:] + p.stderr[-3000:]
        cluster_s = time.perf_counter() - t
    finally:
        cluster.shutdown()
        shutil.rmtree(temp, ignore_errors=True)
    assert not ray.is_initialized()
    record = json.loads((remote / "eval.json").read_text())["ray"]
    assert len(set(record["stage_nodes"].values())) == 2  # both nodes ran stages
    (w1, e1), (w2, e2) = _figures(local), _figures(remote)
    assert sorted(w1) == sorted(w2) and len(w1) >= 18
    for name in w1:
        assert w1[name].keys() == w2[name].keys(), name
        for k in w1[name]:
            assert w1[name][k].tobytes() == w2[name][k].tobytes(), (name, k)
    assert e1 == e2
    print(f"quick pipeline on a two-node cluster: {cluster_s:.0f} s")
