"""The learning pipeline end to end on the quick preset (same code path as the full run),
then the CLI's eval/models on its output, and config overrides."""

import json
import shutil
import subprocess
import sys
from functools import partial
from pathlib import Path

import pytest
from conftest import invoke_dfc

from dfc_ros.codec import jpeg
from dfc_ros.config import ConfigError, apply_overrides
from dfc_ros.train import pipeline, ray_engine
from dfc_ros.train.observer import ObserverConfig

DFC = [sys.executable, "-m", "dfc_ros.cli"]


@pytest.mark.slow
@pytest.mark.timeout(1200)  # the session's quick pipeline run (the quick_pipeline fixture) may be this test's
def test_quick_pipeline_end_to_end(quick_pipeline: Path, tmp_path: Path):
    """The session's ``dfc pipeline --quick`` run (``quick_pipeline``): every checkpoint and
    evaluation; then, on a copy of its folder, resume, ``dfc eval --models`` and a partial run."""
    out = quick_pipeline  # the checkpoints' configs name their inputs by this folder's paths
    results = out / "eval.json"
    for name in ("vqvae", "robot_paper", "robot_robust", "robot_jpeg", "estimator", "observer_A_beta1_robust",
                 "observer_A_beta1_robust_distortion", "observer_B_beta0.005_robust",
                 "observer_B_beta0.001_robust_distortion", "observer_B_beta0.0001_robust_replica_estimate",
                 "estimator_for_static6", "observer_C_beta0.05_robust", "observer_C_beta0.05_robust_replica",
                 "neural_codec_lmbda0.004", "robot_neural", "robot_paper1bit", "robot_jpeg_dynamic",
                 "observer_C_beta0.001_jpeg_dynamic"):
        assert (out / f"{name}.safetensors").is_file(), name
        meta = json.loads((out / f"{name}.json").read_text())
        assert meta["config"] and "command" in meta
        if name.startswith("observer") or name in ("robot_robust", "robot_paper", "robot_paper1bit"):
            # checkpoint selection on validation episodes ran (train/observer.py, train/robot.py)
            assert "selected_update" in meta["metrics"] and meta["config"]["select_episodes"] == 2, name
    assert json.loads((out / "vqvae.json").read_text())["config"]["decoder"] == "scene"  # pipeline.SCENE_RECIPE
    robust = json.loads((out / "robot_robust.json").read_text())["config"]  # pipeline.ROBUST_ROBOT_RECIPE
    assert robust["action_input"] and robust["select_loss"] == 0.3
    assert not json.loads((out / "robot_paper.json").read_text())["config"]["action_input"]  # the paper's robot
    data = json.loads(results.read_text())
    assert {"collect", "vqvae", "estimator", "total"} <= set(data["stage_seconds"])
    schemes = {r["scheme"] for r in data["results"]}
    assert schemes == {"dynamic-A", "dynamic-A-distortion", "dynamic-B", "dynamic-B-distortion", "dynamic-B-estimate",
                       "dynamic-C", "dynamic-C-replica", "static", "voi", "action", "action-on-change", "jpeg",
                       "neural-codec", "dynamic-jpeg"}
    # Level B with each sender's own estimator (the general one fine-tuned on its traffic): the
    # robust robot's static rows and every Level B observer.
    adapted = [r for r in data["results"] if r.get("state_mse_adapted") is not None]
    assert {(r["scheme"], r.get("bits"), r["beta"]) for r in adapted} == (
        {("static", b, None) for b in range(1, 7)} | {("dynamic-B", None, 0.005), ("dynamic-B-distortion", None, 0.001),
                                                      ("dynamic-B-estimate", None, 0.0001)})
    assert json.loads((out / "estimator.json").read_text())["config"]["actions"]  # knows the robot's actions
    distortion = json.loads((out / "observer_B_beta0.001_robust_distortion.json").read_text())["config"]
    assert distortion["distortion"] and distortion["imitate_lambda"] == pytest.approx(0.6)
    # the estimate observer: its reference is static 6-bit's adapted estimator, made once before
    # the groups and re-used by the statics group as that codebook's receiver
    est_obs = json.loads((out / "observer_B_beta0.0001_robust_replica_estimate.json").read_text())["config"]
    assert est_obs["estimate"] and est_obs["replica"] and est_obs["imitate_threshold"] == pipeline.ESTIMATE_THRESHOLD
    assert est_obs["reference_estimator"] == str(out / "estimator_for_static6")
    assert "estimator_for_static6" in data["stage_seconds"]
    for r in adapted:
        meta = json.loads(Path(r["estimator_adapted"] + ".json").read_text())
        assert meta["config"]["init"] == str(out / "estimator") and meta["config"]["actions"]
        assert meta["config"]["static_bits"] == (r["bits"] if r["scheme"] == "static" else -1)
    # dynamic JPEG: the robot fine-tuned from robot_jpeg with per-step settings, the palette's
    # static points with it, and the observer; all priced in real JPEG bytes
    dyn_robot = json.loads((out / "robot_jpeg_dynamic.json").read_text())["config"]
    assert dyn_robot["image_schedule"] == "step" and dyn_robot["init"] == str(out / "robot_jpeg")
    palette = [r for r in data["results"] if r["robot"] == "jpeg_dynamic" and r["scheme"] == "jpeg"]
    assert [r["setting"] for r in palette] == [s.name for s in jpeg.DYNAMIC_PALETTE]
    assert [r["level_histogram"].index(1.0) for r in palette] == [1, 2, 3, 4, 5, 6]
    (dyn,) = [r for r in data["results"] if r["scheme"] == "dynamic-jpeg"]
    assert dyn["beta"] == 0.001 and dyn["robot"] == "jpeg_dynamic" and dyn["state_mse"] is None
    sent = 1 - dyn["level_histogram"][0]
    assert (dyn["bytes_per_step"] > 100 * sent) if sent > 0 else dyn["bytes_per_step"] == 0
    assert json.loads((out / "robot_neural.json").read_text())["config"]["init"] == str(out / "robot_jpeg")
    assert {r["robot"] for r in data["results"] if r["scheme"] == "neural-codec"} == {"neural", "jpeg"}
    # the static baseline with a robot trained on its codebook (quick: 1 bit only)
    assert json.loads((out / "robot_paper1bit.json").read_text())["config"]["paper_bits"] == 1
    retrained = [r for r in data["results"] if r["robot"] == "paper-retrained"]
    assert [(r["scheme"], r["bits"], r["avg_bits_per_feature"]) for r in retrained] == [("static", 1, 1.0)]
    for r in data["results"]:
        assert 1 <= r["mean_episode_length"] <= 500
        if r["scheme"] == "jpeg":  # real JPEG sizes: hundreds of bytes a step
            assert r["robot"] in ("jpeg", "jpeg_dynamic") and 100 < r["bytes_per_step"] < 5000
            continue
        if r["scheme"] == "dynamic-jpeg":
            continue
        if r["scheme"].startswith("action"):  # Level C's lower bound: 1 bit per message, no features
            assert r["level_histogram"] is None and r["psnr_db"] is None and r["state_mse"] is None
            assert r["avg_bits_per_step"] == pytest.approx(r["sent_fraction"])
            assert r["avg_bits_per_feature"] == pytest.approx(r["sent_fraction"] / 8)
            continue
        if r["scheme"] == "neural-codec":  # real range-coded sizes
            assert r["bytes_per_step"] > 0 and r["lmbda"] == 0.004
            continue
        assert 0 <= r["avg_bits_per_feature"] <= 6
        assert abs(sum(r["level_histogram"]) - 1) < 1e-6
    static3 = [r for r in data["results"] if r["scheme"] == "static" and r["bits"] == 3][0]
    assert static3["avg_bits_per_feature"] == 3.0 and static3["level_histogram"][3] == 1.0
    # Training data went through MCAP and reads back with an independent reader.
    from rosbags.highlevel import AnyReader

    with AnyReader([out / "bags" / "vqvae_train.mcap"]) as reader:
        assert sum(1 for _ in reader.messages()) == 600
    # On a copy from here: resume skips every finished stage.
    work = tmp_path / "run"
    shutil.copytree(out, work)
    again = pipeline.run("quick", work, work / "eval.json", resume=True)
    assert set(again["stage_seconds"]) == {"total"}
    # `dfc eval --models` on the run's folder reproduces the pipeline's own evaluation.
    (row,) = [r for r in data["results"] if r["scheme"] == "dynamic-C"]
    cli_json = tmp_path / "cli_eval.json"
    subprocess.run(DFC + ["eval", "--models", str(work), "--level", "C", "--beta", "0.05", "--episodes", "4",
                          "--json", str(cli_json)], check=True, capture_output=True, timeout=300)
    cli = json.loads(cli_json.read_text())
    assert cli["config"]["vqvae"] == str(work / "vqvae")
    assert cli["config"]["robot"] == str(work / "robot_robust")
    for key in ("mean_episode_length", "avg_bits_per_feature", "psnr_db", "state_mse"):
        assert cli[key] == pytest.approx(row[key]), key
    # A run of some stage groups only (two such runs can share the machine)
    part = pipeline.run("quick", work, tmp_path / "part.json", resume=True, only=["jpeg", "neural-codec"])
    assert {r["scheme"] for r in part["results"]} == {"jpeg", "neural-codec"}


def test_full_preset_trains_the_scene_recipe_vqvae(tmp_path):
    """The full pipeline's VQ-VAE stage is the scene recipe by steps, not by a time budget (a run
    is the same on any machine)."""
    cfg = pipeline._Table(pipeline.PRESETS["full"], False, tmp_path, 0, 1).vq_cfg
    assert (cfg.decoder, cfg.joint_levels, cfg.steps, cfg.time_budget_s) == ("scene", True, 20_000, 0.0)
    assert {k: getattr(cfg, k) for k in pipeline.SCENE_RECIPE} == pipeline.SCENE_RECIPE


def _pipeline_budget():
    import importlib.util
    path = Path(__file__).parents[1] / "bench" / "pipeline_budget.py"
    spec = importlib.util.spec_from_file_location("pipeline_budget", path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_pipeline_budget_replays_the_ray_engine():
    from dfc_ros.train.pipeline import Stage

    budget = _pipeline_budget()
    # a -> b, c independent of both: on 2 CPUs c runs beside a; on 1 after b; a 2-CPU stage waits for both
    a, b, c = Stage("a"), Stage("b", needs=("a",)), Stage("c")
    seconds = {"a": 10.0, "b": 5.0, "c": 3.0}
    assert budget.replay([a, b, c], seconds, 2)[0] == 15.0
    assert budget.replay([a, b, c], seconds, 1)[0] == 18.0
    wide = Stage("w", cpus=2)
    span, start = budget.replay([a, c, wide], {**seconds, "w": 4.0}, 2)
    assert start["w"] == 10.0 and span == 14.0
    assert budget.critical_chain([a, b, c], seconds) == (15.0, ["a", "b"])
    # ready stages go longest chain first: z (and what needs it) before the short x and y
    x, y, z, z2 = Stage("x"), Stage("y"), Stage("z"), Stage("z2", needs=("z",))
    times = {"x": 1.0, "y": 1.0, "z": 6.0, "z2": 4.0}
    assert ray_engine.priorities([x, y, z, z2], times) == {"x": 1.0, "y": 1.0, "z": 10.0, "z2": 4.0}
    assert [s.name for s in ray_engine.by_priority([x, y, z], ray_engine.priorities([x, y, z, z2], times))] == \
        ["z", "x", "y"]
    assert budget.replay([x, y, z, z2], times, 2)[0] == 10.0
    assert budget.replay([x, y, z, z2], times, 2, prioritized=False)[0] == 11.0
    # the shipped set's results recorded a time for every stage of the full table's target groups and
    # action baselines (data collection aside: the set has none of the baselines that need a robot on
    # the VQ-VAE's features, docs/pipeline.md), and its two-CPU replay is at least its CPU-seconds / 2
    run = json.loads((Path(__file__).parents[1] / "results" / "eval.json").read_text())
    stages = pipeline.stage_table("full", Path("unused"))
    secs = ray_engine.recorded_seconds(stages, run)
    unrecorded = {s.name for s in stages if s.train is not None or s.evaluations} - set(secs)
    not_made = {s.name for s in stages if s.groups and set(s.groups) <= {"jpeg", "neural-codec", "jpeg-dynamic",
                                                                          "paper-retrained"}}
    assert unrecorded == {"collect"} | (not_made - {f"neural_codec_lmbda{lm:g}" for lm in pipeline.NEURAL_LAMBDAS})
    span, _ = budget.replay(stages, secs, 2)
    assert sum(secs[s.name] * min(s.cpus, 2) for s in stages if s.name in secs) / 2 <= span
    shipped = str(Path(__file__).parents[1] / "results" / "eval.json")
    assert budget.main([shipped, "--only", "C,nope"]) == 2


def test_config_overrides():
    cfg = apply_overrides(ObserverConfig(), ["beta=0.2", "ppo.lr=1e-4", "level=A"])
    assert cfg.beta == 0.2 and cfg.ppo.lr == 1e-4 and cfg.level == "A"
    with pytest.raises(ConfigError):
        apply_overrides(ObserverConfig(), ["nope=1"])
    with pytest.raises(ConfigError):
        apply_overrides(ObserverConfig(), ["beta=abc"])


@pytest.mark.parametrize("args", [["eval", "--static", "9"], ["eval", "--episodes", "0", "--static", "1"],
                                  ["train", "observer", "--level", "D"], ["train", "robot", "--set", "bogus=1"],
                                  ["pipeline", "--only", "C,nope"], ["pipeline", "--cpus", "0"],
                                  ["train", "estimator", "--adapt-static", "9"],
                                  ["eval", "--static", "3", "--estimator", "/nonexistent"],
                                  ["eval", "--static", "1", "--models", "/nonexistent"],
                                  ["eval", "--distortion-rule", "-1"]])
def test_bad_cli_arguments_one_line_error(args):
    code, out = invoke_dfc(args)
    assert code == 2, out
    assert "Traceback" not in out


def test_stage_table_declares_its_dependencies():
    """Every stage comes after what it needs; every model has one stage."""
    from dfc_ros import models_registry

    for preset in ("full", "quick"):
        stages = pipeline.stage_table(preset, Path("/nonexistent"))
        seen: set[str] = set()
        for s in stages:
            assert set(s.needs) <= seen, s.name
            seen.add(s.name)
        names = [s.name for s in stages]
        assert len(names) == len(set(names))
        assert [s.name for s in stages if s.shared and not s.scratch] == [
            models_registry.VQVAE, "robot_robust", models_registry.ESTIMATOR, "estimator_for_static6"]
    full = {s.name: s for s in pipeline.stage_table("full", Path("/nonexistent"))}
    assert set(full["robot_paper"].groups) == {"paper", "paper-retrained"}  # one robot_paper, not two
    assert full["robot_neural"].needs[:2] == (models_registry.VQVAE, "robot_jpeg")
    assert "estimator_for_static6" in full["observer_B_beta0.0001_robust_replica_estimate"].needs


def test_a_plain_run_trains_the_target_groups_and_baselines_on_request():
    """``dfc pipeline`` without --only: the groups the targets need; --baselines adds the rest
    (also to an --only list); a run that trains nothing takes every group unless --only narrows it."""
    target = pipeline.run_groups(None, baselines=False, trains=True)
    assert target == list(pipeline.TARGET_GROUPS) and set(target) < set(pipeline.STAGE_GROUPS)
    assert {"jpeg", "neural-codec", "jpeg-dynamic", "paper-retrained", "action"} == set(pipeline.BASELINE_GROUPS)
    assert pipeline.run_groups(None, baselines=True, trains=True) is None  # every group
    assert pipeline.run_groups(None, baselines=False, trains=False) is None
    assert pipeline.run_groups(["voi", "C"], baselines=False, trains=True) == ["C", "voi"]
    assert pipeline.run_groups(["C"], baselines=True, trains=False) == ["C", *[
        g for g in pipeline.STAGE_GROUPS if g in pipeline.BASELINE_GROUPS]]
    with pytest.raises(ValueError, match="unknown stage group"):
        pipeline.run_groups(["C", "nope"], baselines=False, trains=True)
    runner = _runner(Path("/nonexistent"), pipeline.stage_table("full", Path("/nonexistent")),
                     only=pipeline.run_groups(None, baselines=False, trains=True))
    names = {s.name for s in runner.selected}
    assert "robot_robust" in names and "robot_jpeg" not in names and "robot_paper" in names


def _fake_table(tmp_path, made):
    """Stages that write a file each (no training): a -> b -> c, with a scratch stage before a."""
    def write(name):
        made.append(name)
        (tmp_path / name).write_text(name)

    def stage(name, needs=(), **kw):
        return pipeline.Stage(name, needs, (tmp_path / name,), partial(write, name), **kw)

    return [stage("scratch", shared=True, scratch=True), stage("a", ("scratch",), shared=True),
            stage("b", ("a",), groups=("C",)), stage("c", ("b",), groups=("voi",)), stage("d", ("a",), groups=("B",))]


def _runner(tmp_path, stages, **kw):
    from rich.console import Console

    return pipeline.Runner(stages, tmp_path, tmp_path / "r.json", "quick", 0, Console(quiet=True), **kw)


def test_runner_rules(tmp_path):
    made: list[str] = []
    stages = _fake_table(tmp_path, made)
    runner = _runner(tmp_path, stages)
    assert [s.name for s in runner.ready(runner.selected, set())] == ["scratch"]
    assert [s.name for s in runner.ready(runner.selected, {"scratch", "a"})] == ["b", "d"]  # what could run at once
    runner.run(runner.selected)
    assert made == ["scratch", "a", "b", "c", "d"]
    made.clear()
    runner = _runner(tmp_path, stages, resume=True)  # all made: nothing trains, the scratch stage neither
    runner.run(runner.selected)
    assert made == [] and runner.times == {}
    (tmp_path / "c").unlink()
    (tmp_path / "scratch").unlink()
    for kw in ({"no_train": True}, {"assemble_only": True}):
        runner = _runner(tmp_path, stages, **kw)
        runner.run(runner.selected)
        assert made == []
    runner = _runner(tmp_path, stages, resume=True, only=["voi"])  # only c; the scratch stage is not needed
    runner.run(runner.selected)
    assert made == ["c"]
    made.clear()
    runner = _runner(tmp_path, stages, only=["B"])  # not resumed: the shared stages and d again
    runner.run(runner.selected)
    assert made == ["scratch", "a", "d"]
    made.clear()
    (tmp_path / "b").unlink()
    runner = _runner(tmp_path, stages, resume=True, only=["voi"])  # c needs b, which is missing: skipped
    (tmp_path / "c").unlink()
    runner.run(runner.selected)
    assert made == []


def test_train_help_lists_the_config_keys():
    code, out = invoke_dfc(["train", "observer", "--help"])
    assert code == 0
    text = " ".join(out.split())
    assert "imitate_threshold=0.2: the VoI rule's threshold" in text and "ppo.lr=" in text


def test_field_help_reads_metadata_then_the_comment_after_then_the_comments_above():
    from dataclasses import dataclass, field

    from dfc_ros.config import field_help

    @dataclass
    class Cfg:
        a: int = 1  # after a
        # above b,
        # two lines
        b: int = 2
        # a comment block ended by a blank line

        c: int = 3
        d: int = field(default=4, metadata={"help": "from metadata"})  # not this
        # above e
        e: int = 5  # after e wins

    assert field_help(Cfg) == {"a": "after a", "b": "above b, two lines", "c": "", "d": "from metadata",
                               "e": "after e wins"}


def test_model_names_in_one_place():
    from dfc_ros import models_registry as mr
    from dfc_ros.codec.vqvae import MAX_BITS
    from dfc_ros.train import neural_codec, robot
    from dfc_ros.train.observer import default_path

    assert mr.FULL_BITS == MAX_BITS
    assert mr.robot_name("paper") == "robot_paper" and mr.robot_name("paper", 2) == "robot_paper2bit"
    assert (mr.robot_name("jpeg", image_schedule="step") == "robot_jpeg_dynamic"
            == robot.default_path("jpeg", 6, "step").name)
    assert mr.observer_name("B", 1e-4, "robust", True, estimate=True) == "observer_B_beta0.0001_robust_replica_estimate"
    assert default_path("C", 0.1, "robust").name == mr.observer_name("C", 0.1) == mr.observer_path("C", 0.1).name
    assert mr.adapted_estimator_name("x/observer_B_beta0.001_robust") == "estimator_for_observer_B_beta0.001_robust"
    assert neural_codec.default_path(0.004).name == mr.neural_codec_name(0.004) == "neural_codec_lmbda0.004"
