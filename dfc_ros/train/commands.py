"""``dfc collect``, ``dfc train ...``, ``dfc models``, ``dfc pipeline`` (``dfc eval`` is with the
other evaluation commands, ``eval/commands.py``). Each option's range is checked where it is
declared (``min`` / ``max``, choices); ``dfc train X --help`` lists the keys of X's typed config
that ``--set`` overrides, with their defaults and help (``config.describe``)."""

from __future__ import annotations

import importlib
import json
from pathlib import Path
from typing import Annotated, Any, Literal

import typer
from rich.console import Console
from rich.markup import escape
from rich.table import Table
from typer.core import TyperCommand

from dfc_ros import checkpoint
from dfc_ros.config import ConfigError, apply_overrides, describe

console = Console()
train_app = typer.Typer(help="Train one model (typed config; override any field with --set key=value).",
                        no_args_is_help=True)

SetOpt = Annotated[list[str] | None, typer.Option("--set", help="config override key=value (repeatable)")]


def _config_help(config: str) -> type[TyperCommand]:
    """A command class whose help ends with the ``--set`` keys of the config ``module:Class``
    (imported only when the help is shown: the trainers import torch)."""

    class ConfigHelp(TyperCommand):
        @property
        def epilog(self) -> str:
            module, name = config.split(":")
            rows = describe(getattr(importlib.import_module(module), name)())
            lines = [f"  [bold]{escape(k)}[/bold]={escape(str(v))}: {escape(h)}" for k, v, h in rows]
            return "\b\n--set keys (key=default: what it is):\n" + "\n".join(lines)

        @epilog.setter
        def epilog(self, value: Any) -> None:
            pass

    return ConfigHelp


def _configure(cfg, sets):
    try:
        return apply_overrides(cfg, sets)
    except ConfigError as e:
        raise typer.BadParameter(str(e), param_hint="--set") from None


def _print_metrics(metrics: dict) -> None:
    console.print_json(json.dumps(metrics, default=float))


@train_app.command("vqvae", cls=_config_help("dfc_ros.train.vqvae:VQVAEConfig"))
def train_vqvae(
    bag: Annotated[Path | None, typer.Option(
        help="training bag from `dfc collect` (default: collect in memory)")] = None,
    test_bag: Annotated[Path | None, typer.Option(help="held-out bag")] = None,
    set_: SetOpt = None,
):
    """VQ-VAE: encoder/decoder + 6-bit codebook jointly, then 1..5-bit codebooks on the frozen encoder."""
    from dfc_ros.train import collect, vqvae

    cfg = _configure(vqvae.VQVAEConfig(), set_)
    data = collect.read_bag(bag) if bag else None
    test = collect.read_bag(test_bag) if test_bag else None
    _print_metrics(vqvae.train(cfg, data, test))


RobotVariant = Literal["paper", "robust", "jpeg"]  # agents/robot.py: VARIANTS


@train_app.command("robot", cls=_config_help("dfc_ros.train.robot:RobotConfig"))
def train_robot(variant: Annotated[RobotVariant, typer.Option(help="robot variant")] = "robust", set_: SetOpt = None):
    """Robot: recurrent actor-critic on the received codewords (recurrent PPO)."""
    from dfc_ros.train import robot

    _print_metrics(robot.train(_configure(robot.RobotConfig(variant=variant), set_)))


@train_app.command("neural-codec", cls=_config_help("dfc_ros.train.neural_codec:NeuralCodecConfig"))
def train_neural_codec(
    lmbda: Annotated[float, typer.Option(help="distortion weight (larger = more bytes, better images)")] = 0.004,
    set_: SetOpt = None,
):
    """Neural image codec baseline: factorized-prior autoencoder with a range-coded bitstream."""
    from dfc_ros.train import neural_codec

    if lmbda <= 0:  # an open range, which typer's min cannot state
        raise typer.BadParameter("must be > 0", param_hint="--lmbda")
    _print_metrics(neural_codec.train(_configure(neural_codec.NeuralCodecConfig(lmbda=lmbda), set_)))


@train_app.command("estimator", cls=_config_help("dfc_ros.train.estimator:AdaptConfig"))
def train_estimator(
    adapt_to: Annotated[Path | None, typer.Option(
        help="fine-tune the general estimator on this observer's traffic "
             "(writes models/estimator_for_<observer>)")] = None,
    adapt_static: Annotated[int | None, typer.Option(
        min=1, max=6, help="fine-tune the general estimator on a static codebook's traffic (estimator_for_static<v>)")
    ] = None,
    set_: SetOpt = None,
):
    """Level B estimator: LSTM from robot-side messages to the state (the general one, or one
    adapted to a sender's traffic). The --set keys below are the adapted one's; the general
    one's are EstimatorConfig's (train/estimator.py)."""
    from dfc_ros.train import estimator

    if adapt_to is None and adapt_static is None:
        _print_metrics(estimator.train(_configure(estimator.EstimatorConfig(), set_)))
        return
    if adapt_to is not None and adapt_static is not None:
        raise typer.BadParameter("give one of --adapt-to and --adapt-static", param_hint="--adapt-static")
    if adapt_to is not None and not checkpoint.exists(adapt_to):
        raise typer.BadParameter(f"no observer model at {adapt_to} (see `dfc models`)", param_hint="--adapt-to")
    cfg = estimator.AdaptConfig(observer=str(adapt_to or ""), static_bits=-1 if adapt_static is None else adapt_static)
    _print_metrics(estimator.adapt(_configure(cfg, set_)))


@train_app.command("observer", cls=_config_help("dfc_ros.train.observer:ObserverConfig"))
def train_observer(
    level: Annotated[Literal["A", "B", "C"], typer.Option(help="the level whose reward it learns")] = "C",
    beta: Annotated[float, typer.Option(min=0.0, help="cost per bit per feature")] = 0.05,
    robot: Annotated[str, typer.Option(help="robot variant: paper | robust")] = "robust",
    set_: SetOpt = None,
):
    """Observer: codebook-selection policy for one level and beta (recurrent PPO)."""
    from dfc_ros.train import observer

    _print_metrics(observer.train(_configure(observer.ObserverConfig(level=level, beta=beta, robot=robot), set_)))


def collect_cmd(
    out: Annotated[Path, typer.Argument(help="MCAP bag to write")],
    transitions: Annotated[int, typer.Option(min=1, help="steps to collect")] = 50_000,
    seed: Annotated[int, typer.Option(help="episode seed")] = 1,
):
    """Random-policy episodes from random resets, written as a bag of SimState messages."""
    from dfc_ros.train import collect

    n = collect.write_bag(collect.collect_random(transitions, seed), out)
    console.print(f"wrote {n} steps to {out}")


def models_cmd(json_out: Annotated[bool, typer.Option("--json", help="print JSON")] = False):
    """List every shipped model: kind, level, beta, robot variant, its eval figures."""
    rows = []
    for path in sorted(checkpoint.MODELS_DIR.glob("*.safetensors")):
        meta = checkpoint.load_meta(path)
        cfg, m = meta.get("config", {}), meta.get("metrics", {})
        name = path.stem
        kind = name.split("_")[0]
        rows.append({
            "name": name, "kind": kind, "level": cfg.get("level"), "beta": cfg.get("beta"),
            "robot": cfg.get("robot") or cfg.get("variant"), "size_bytes": path.stat().st_size,
            "mean_episode_length": m.get("mean_episode_length"), "avg_bits_per_feature": m.get("avg_bits_per_feature"),
            "psnr_db": m.get("psnr_db") or m.get("psnr_db_6bit"),
            "state_mse": m.get("state_mse") or m.get("test_state_mse"),
            "command": meta.get("command"),
        })
    if json_out:
        print(json.dumps(rows, indent=2, default=float))
        return
    table = Table("name", "kind", "level", "beta", "robot", "KB", "ep. length", "bits/feat", "PSNR dB", "state MSE")
    f = lambda v, fmt: "-" if v is None else format(v, fmt)  # noqa: E731
    for r in rows:
        table.add_row(r["name"], r["kind"], r["level"] or "-", f(r["beta"], "g"), r["robot"] or "-",
                      f(r["size_bytes"] / 1024, ".0f"), f(r["mean_episode_length"], ".1f"),
                      f(r["avg_bits_per_feature"], ".2f"), f(r["psnr_db"], ".2f"), f(r["state_mse"], ".3g"))
    console.print(table)


def _stage_groups(value: str | None) -> list[str] | None:
    """``--only`` as a list of stage groups (``pipeline.stage_groups`` checks them)."""
    if not value:
        return None
    from dfc_ros.train import pipeline

    try:
        return pipeline.stage_groups(value.split(","))
    except ValueError as e:
        raise typer.BadParameter(str(e)) from None


def pipeline_cmd(
    quick: Annotated[bool, typer.Option(help="tiny sizes, same code path (CI smoke test)")] = False,
    out: Annotated[Path | None, typer.Option(
        help="model folder (default: the shipped models, or a temp dir with --quick)")] = None,
    results: Annotated[Path | None, typer.Option(help="results JSON")] = None,
    seed: Annotated[int, typer.Option(help="base seed")] = 0,
    resume: Annotated[bool, typer.Option(help="skip stages whose checkpoint already exists")] = False,
    assemble_only: Annotated[bool, typer.Option(
        help="train/evaluate nothing; write the results file from finished evaluations")] = False,
    no_train: Annotated[bool, typer.Option(
        help="train nothing; evaluate the trained models and baselines not yet evaluated")] = False,
    only: Annotated[str | None, typer.Option(
        callback=_stage_groups,
        help="comma-separated stage groups after the estimator (see `dfc_ros/train/pipeline.py: STAGE_GROUPS`): "
             "C, statics, voi, action, B, C-replica, A-distortion, B-distortion, B-estimate, jpeg, A, paper, "
             "neural-codec, jpeg-dynamic, paper-retrained (default: those the targets need, see --baselines)")] = None,
    baselines: Annotated[bool, typer.Option(
        help="also the action, JPEG, neural-codec, dynamic-JPEG and paper-retrained baselines (default: only the "
             "groups the targets need: C, statics, voi, B, C-replica, A-distortion, B-distortion, B-estimate, A, "
             "paper)")] = False,
    threads: Annotated[int, typer.Option(
        min=1, help="torch threads (and Ray CPUs) of the shared stages (VQ-VAE, robust robot, estimator, "
                    "estimator_for_static6); every other stage takes 1")] = 2,
    cpus: Annotated[int | None, typer.Option(
        min=1, help="CPUs of the local Ray instance (default: all of this machine's)")] = None,
    address: Annotated[str | None, typer.Option(
        help="run on the Ray cluster at this address (default: $RAY_ADDRESS, else a local instance on 127.0.0.1)")
    ] = None,
):
    """collect -> VQ-VAE -> robots -> estimator -> observers -> eval, every stage a Ray task
    (a local instance unless --address / RAY_ADDRESS), with a live table and OUT/logs/STAGE.log."""
    import tempfile

    from dfc_ros.train import pipeline, ray_engine

    if quick:
        out = out or Path(tempfile.mkdtemp(prefix="dfc-quick-"))
        results = results or out / "eval.json"
    out = out or checkpoint.MODELS_DIR
    results = results or pipeline.RESULTS_FILE
    given: list[str] | None = only  # type: ignore[assignment]  # as _stage_groups parsed it
    groups = pipeline.run_groups(given, baselines, trains=not (no_train or assemble_only))
    try:
        pipeline.run("quick" if quick else "full", out, results, seed, console, resume=resume,
                     assemble_only=assemble_only, no_train=no_train, only=groups, threads=threads, cpus=cpus,
                     address=address)
    except ray_engine.RayStartError as e:  # one line, in seconds
        console.print(f"[red]Error:[/red] {escape(str(e))}", highlight=False)
        raise typer.Exit(2) from None
    except ray_engine.StageFailed as e:
        console.print(f"[red]{escape(str(e))}")
        raise typer.Exit(1) from None
    except KeyboardInterrupt:
        raise typer.Exit(130) from None
    console.print(f"models in {out}, results in {results}")


def register(app: typer.Typer) -> None:
    app.add_typer(train_app, name="train")
    app.command("collect")(collect_cmd)
    app.command("models")(models_cmd)
    app.command("pipeline")(pipeline_cmd)
