"""``dfc collect``, ``dfc train ...``, ``dfc eval``, ``dfc models``, ``dfc pipeline``."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Annotated, Optional

import typer
from rich.console import Console
from rich.table import Table

from dfc_ros import checkpoint
from dfc_ros.config import ConfigError, apply_overrides

console = Console()
train_app = typer.Typer(help="Train one model (typed config; override any field with --set key=value).",
                        no_args_is_help=True)

SetOpt = Annotated[Optional[list[str]], typer.Option("--set", help="config override key=value (repeatable)")]


def _configure(cfg, sets):
    try:
        return apply_overrides(cfg, sets)
    except ConfigError as e:
        raise typer.BadParameter(str(e), param_hint="--set") from None


def _print_metrics(metrics: dict) -> None:
    console.print_json(json.dumps(metrics, default=float))


@train_app.command("vqvae")
def train_vqvae(
    bag: Annotated[Optional[Path], typer.Option(help="training bag from `dfc collect` (default: collect in memory)")] = None,
    test_bag: Annotated[Optional[Path], typer.Option(help="held-out bag")] = None,
    set_: SetOpt = None,
):
    """VQ-VAE: encoder/decoder + 6-bit codebook jointly, then 1..5-bit codebooks on the frozen encoder."""
    from dfc_ros.train import collect, vqvae

    cfg = _configure(vqvae.VQVAEConfig(), set_)
    data = collect.read_bag(bag) if bag else None
    test = collect.read_bag(test_bag) if test_bag else None
    _print_metrics(vqvae.train(cfg, data, test))


@train_app.command("robot")
def train_robot(variant: Annotated[str, typer.Option(help="paper | robust | jpeg")] = "robust", set_: SetOpt = None):
    """Robot: recurrent actor-critic on the received codewords (recurrent PPO)."""
    from dfc_ros.agents.robot import VARIANTS
    from dfc_ros.train import robot

    if variant not in VARIANTS:
        raise typer.BadParameter(f"must be one of {VARIANTS}", param_hint="--variant")
    _print_metrics(robot.train(_configure(robot.RobotConfig(variant=variant), set_)))


@train_app.command("neural-codec")
def train_neural_codec(
    lmbda: Annotated[float, typer.Option(help="distortion weight (larger = more bytes, better images)")] = 0.004,
    set_: SetOpt = None,
):
    """Neural image codec baseline: factorized-prior autoencoder with a range-coded bitstream."""
    from dfc_ros.train import neural_codec

    if lmbda <= 0:
        raise typer.BadParameter("must be > 0", param_hint="--lmbda")
    _print_metrics(neural_codec.train(_configure(neural_codec.NeuralCodecConfig(lmbda=lmbda), set_)))


@train_app.command("estimator")
def train_estimator(
    adapt_to: Annotated[Optional[Path], typer.Option(
        help="fine-tune the general estimator on this observer's traffic (writes models/estimator_for_<observer>)")] = None,
    adapt_static: Annotated[Optional[int], typer.Option(
        help="fine-tune the general estimator on a static codebook's traffic, 1..6 (estimator_for_static<v>)")] = None,
    set_: SetOpt = None,
):
    """Level B estimator: LSTM from robot-side messages to the state (the general one, or one
    adapted to a sender's traffic)."""
    from dfc_ros.train import estimator

    if adapt_to is None and adapt_static is None:
        _print_metrics(estimator.train(_configure(estimator.EstimatorConfig(), set_)))
        return
    if adapt_to is not None and adapt_static is not None:
        raise typer.BadParameter("give one of --adapt-to and --adapt-static", param_hint="--adapt-static")
    if adapt_static is not None and not 1 <= adapt_static <= 6:
        raise typer.BadParameter("must be in 1..6", param_hint="--adapt-static")
    if adapt_to is not None and not checkpoint.exists(adapt_to):
        raise typer.BadParameter(f"no observer model at {adapt_to} (see `dfc models`)", param_hint="--adapt-to")
    cfg = estimator.AdaptConfig(observer=str(adapt_to or ""), static_bits=-1 if adapt_static is None else adapt_static)
    _print_metrics(estimator.adapt(_configure(cfg, set_)))


@train_app.command("observer")
def train_observer(
    level: Annotated[str, typer.Option(help="A | B | C")] = "C",
    beta: Annotated[float, typer.Option(help="cost per bit per feature")] = 0.05,
    robot: Annotated[str, typer.Option(help="robot variant: paper | robust")] = "robust",
    set_: SetOpt = None,
):
    """Observer: codebook-selection policy for one level and beta (recurrent PPO)."""
    from dfc_ros.train import observer

    if level not in ("A", "B", "C"):
        raise typer.BadParameter("must be A, B or C", param_hint="--level")
    if beta < 0:
        raise typer.BadParameter("must be >= 0", param_hint="--beta")
    _print_metrics(observer.train(_configure(observer.ObserverConfig(level=level, beta=beta, robot=robot), set_)))


def collect_cmd(
    out: Annotated[Path, typer.Argument(help="MCAP bag to write")],
    transitions: Annotated[int, typer.Option(help="steps to collect")] = 50_000,
    seed: Annotated[int, typer.Option(help="episode seed")] = 1,
):
    """Random-policy episodes from random resets, written as a bag of SimState messages."""
    from dfc_ros.train import collect

    if transitions <= 0:
        raise typer.BadParameter("must be > 0", param_hint="--transitions")
    n = collect.write_bag(collect.collect_random(transitions, seed), out)
    console.print(f"wrote {n} steps to {out}")


def eval_cmd(
    level: Annotated[Optional[str], typer.Option(help="observer level A | B | C")] = None,
    beta: Annotated[Optional[float], typer.Option(help="observer beta")] = None,
    static: Annotated[Optional[int], typer.Option(help="fixed codebook bits 0..6 instead of an observer")] = None,
    voi: Annotated[Optional[float], typer.Option(help="value-of-information baseline with this threshold 0..1")] = None,
    distortion_rule: Annotated[Optional[float], typer.Option(
        help="distortion-rule baseline (no learning): latent PSNR - LAMBDA x bits, LAMBDA >= 0")] = None,
    estimate_rule: Annotated[Optional[float], typer.Option(
        help="Level B estimate-rule baseline (no learning): distance of the robot side's estimate to the "
             "observer's 6-bit one (estimator_for_static6) + LAMBDA x bits, LAMBDA >= 0")] = None,
    estimate_threshold: Annotated[float, typer.Option(
        help="the estimate rule's VoI threshold 0..1 on the robot replica's P(right)")] = 0.3,
    jpeg: Annotated[Optional[str], typer.Option(
        help="JPEG baseline SCALE,QUALITY,GRAY_LEVELS (e.g. 0.25,30,256) with robot_jpeg")] = None,
    neural_codec: Annotated[Optional[Path], typer.Option(
        help="neural-codec baseline: this codec checkpoint, with robot_neural")] = None,
    robot: Annotated[str, typer.Option(
        help="robot models/robot_ROBOT: paper | robust | jpeg_dynamic (the JPEG link: level v = DYNAMIC_PALETTE[v-1])")
    ] = "robust",
    observer: Annotated[Optional[Path], typer.Option(help="observer checkpoint (overrides level/beta)")] = None,
    episodes: Annotated[int, typer.Option(help="test episodes")] = 100,
    seed: Annotated[int, typer.Option(help="test seed (training seeds are < 1000)")] = 10_000,
    psnr: Annotated[bool, typer.Option(help="measure robot-side reconstruction PSNR")] = True,
    loss: Annotated[float, typer.Option(help="channel erasure probability per message, 0..1")] = 0.0,
    estimator: Annotated[str, typer.Option(
        help="Level B estimator for state_mse: general (models/estimator) | adapted (the one fine-tuned on "
             "this observer's or codebook's traffic, `dfc train estimator --adapt-to`) | a checkpoint path")
    ] = "general",
    json_path: Annotated[Optional[Path], typer.Option("--json", help="write the metrics here")] = None,
    models: Annotated[Optional[Path], typer.Option(
        help="folder of the VQ-VAE, robots, estimators and observers (default: the shipped models), "
             "e.g. a `dfc pipeline --out` folder")] = None,
):
    """Greedy evaluation: episode length, bits, PSNR, state MSE, RMSDs, level histogram."""
    from dfc_ros.eval.evaluate import EvalConfig, evaluate
    from dfc_ros.train.observer import default_path

    models = models or checkpoint.MODELS_DIR
    if not models.is_dir():
        raise typer.BadParameter(f"no folder {models}", param_hint="--models")
    if episodes <= 0:
        raise typer.BadParameter("must be > 0", param_hint="--episodes")
    if static is not None and not 0 <= static <= 6:
        raise typer.BadParameter("must be in 0..6", param_hint="--static")
    if not 0.0 <= loss <= 1.0:
        raise typer.BadParameter("must be in 0..1", param_hint="--loss")
    if jpeg is not None or neural_codec is not None:
        _eval_image_codec(jpeg, neural_codec, episodes, seed, json_path, models)
        return
    cfg = EvalConfig(episodes=episodes, seed=seed, psnr=psnr, loss=loss, robot=str(models / f"robot_{robot}"),
                     vqvae=str(models / "vqvae"), estimator=str(models / "estimator"))
    if voi is not None:
        if not 0.0 <= voi <= 1.0:
            raise typer.BadParameter("must be in 0..1", param_hint="--voi")
        cfg.voi_threshold = voi
    elif distortion_rule is not None:
        if distortion_rule < 0:
            raise typer.BadParameter("must be >= 0", param_hint="--distortion-rule")
        cfg.distortion_lambda = distortion_rule
    elif estimate_rule is not None:
        if estimate_rule < 0:
            raise typer.BadParameter("must be >= 0", param_hint="--estimate-rule")
        if not 0.0 <= estimate_threshold <= 1.0:
            raise typer.BadParameter("must be in 0..1", param_hint="--estimate-threshold")
        reference = models / "estimator_for_static6"
        if not checkpoint.exists(reference):
            raise typer.BadParameter(f"no reference estimator at {reference} (`dfc train estimator --adapt-static 6`)",
                                     param_hint="--estimate-rule")
        cfg.estimate_lambda, cfg.estimate_threshold, cfg.reference_estimator = estimate_rule, estimate_threshold, str(reference)
    elif static is not None:
        cfg.static_bits = static
    else:
        if observer is None:
            if level is None or beta is None:
                raise typer.BadParameter("give --level and --beta, --observer, or --static")
            observer = models / default_path(level, beta, robot).name
        if not checkpoint.exists(observer):
            raise typer.BadParameter(f"no observer model at {observer} (see `dfc models`)")
        cfg.observer = str(observer)
    cfg.estimator = _estimator_for(estimator, cfg, models)
    try:
        result = evaluate(cfg)
    except checkpoint.CheckpointError as e:
        console.print(f"[red]error:[/red] {e}")
        raise typer.Exit(1) from None
    hist = result.pop("level_histogram")
    result.pop("config")
    table = _metrics_table(result)
    table.add_row("levels 0..6", " ".join(f"{h:.2f}" for h in hist))
    console.print(table)
    if json_path:
        json_path.write_text(json.dumps({**result, "level_histogram": hist, "config": vars(cfg)}, indent=2) + "\n")


def _estimator_for(choice: str, cfg, models: Path) -> str:
    """The ``--estimator`` choice as a checkpoint path for ``cfg``'s observer or codebook (an
    adapted one in the folder ``models``)."""
    from dfc_ros.train.estimator import adapted_path

    if choice == "general":
        return cfg.estimator
    if choice == "adapted":
        if cfg.voi_threshold >= 0:
            raise typer.BadParameter("no adapted estimator for the VoI baseline", param_hint="--estimator")
        path = adapted_path(cfg.observer, cfg.static_bits, models)
        how = f"`dfc train estimator --adapt-to {cfg.observer}`" if cfg.observer else \
            f"`dfc train estimator --adapt-static {cfg.static_bits}`"
    else:
        path, how = Path(choice), "a checkpoint path, general or adapted"
    if not checkpoint.exists(path):
        raise typer.BadParameter(f"no estimator at {path} ({how})", param_hint="--estimator")
    return str(path)


def _metrics_table(result: dict) -> Table:
    table = Table("metric", "value")
    for k, v in result.items():
        table.add_row(k, "-" if v is None else f"{v:.4g}" if isinstance(v, float) else str(v))
    return table


def _eval_image_codec(jpeg: str | None, neural_codec: Path | None, episodes: int, seed: int,
                      json_path: Path | None, models: Path) -> None:
    from dfc_ros.codec.jpeg import JpegSetting
    from dfc_ros.eval.image_codecs import ImageEvalConfig, evaluate_image_codec

    if jpeg is not None and neural_codec is not None:
        raise typer.BadParameter("give one of --jpeg and --neural-codec", param_hint="--neural-codec")
    if neural_codec is not None:
        if not checkpoint.exists(neural_codec):
            raise typer.BadParameter(f"no neural codec at {neural_codec} (`dfc train neural-codec`)",
                                     param_hint="--neural-codec")
        cfg = ImageEvalConfig(neural_codec=str(neural_codec), robot=str(models / "robot_neural"),
                              vqvae=str(models / "vqvae"), episodes=episodes, seed=seed)
        hint, how = "--neural-codec", "`dfc train robot --variant jpeg --set neural_codecs=...` (README)"
    else:
        try:
            scale, quality, levels = jpeg.split(",")
            setting = JpegSetting(float(scale), int(quality), int(levels))
        except ValueError as e:
            why = str(e) if "must be" in str(e) else "expected SCALE,QUALITY,GRAY_LEVELS, e.g. 0.25,30,256"
            raise typer.BadParameter(why, param_hint="--jpeg") from None
        cfg = ImageEvalConfig(setting.scale, setting.quality, setting.gray_levels, episodes=episodes, seed=seed,
                              robot=str(models / "robot_jpeg"), vqvae=str(models / "vqvae"))
        hint, how = "--jpeg", "`dfc train robot --variant jpeg`"
    if not checkpoint.exists(cfg.robot):
        raise typer.BadParameter(f"no image-link robot at {cfg.robot} ({how})", param_hint=hint)
    result = evaluate_image_codec(cfg)
    console.print(_metrics_table({k: v for k, v in result.items() if k != "config"}))
    if json_path:
        json_path.write_text(json.dumps(result, indent=2) + "\n")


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
            "psnr_db": m.get("psnr_db") or m.get("psnr_db_6bit"), "state_mse": m.get("state_mse") or m.get("test_state_mse"),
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


def pipeline_cmd(
    quick: Annotated[bool, typer.Option(help="tiny sizes, same code path (CI smoke test)")] = False,
    out: Annotated[Optional[Path], typer.Option(help="model folder (default: the shipped models, or a temp dir with --quick)")] = None,
    results: Annotated[Optional[Path], typer.Option(help="results JSON")] = None,
    seed: Annotated[int, typer.Option(help="base seed")] = 0,
    resume: Annotated[bool, typer.Option(help="skip stages whose checkpoint already exists")] = False,
    assemble_only: Annotated[bool, typer.Option(help="train/evaluate nothing; write the results file from finished evaluations")] = False,
    no_train: Annotated[bool, typer.Option(help="train nothing; evaluate the trained models and baselines not yet evaluated")] = False,
    only: Annotated[Optional[str], typer.Option(
        help="comma-separated stage groups after the estimator (see `dfc_ros/train/pipeline.py: STAGE_GROUPS`): "
             "C, statics, voi, B, C-replica, A-distortion, B-distortion, jpeg, A, paper, neural-codec, jpeg-dynamic, "
             "paper-retrained")] = None,
    workers: Annotated[int, typer.Option(
        help="run the stage groups after the estimator in this many processes at once (threads split between them)")] = 1,
    threads: Annotated[int, typer.Option(help="torch threads (with --workers N: split over the N processes)")] = 2,
    lane: Annotated[bool, typer.Option(hidden=True, help="internal: a --workers lane (earlier stages are done)")] = False,
):
    """collect -> VQ-VAE -> robots -> estimator -> observers -> eval, printing per-stage times."""
    import tempfile

    from dfc_ros.train import pipeline

    if quick:
        out = out or Path(tempfile.mkdtemp(prefix="dfc-quick-"))
        results = results or out / "eval.json"
    out = out or checkpoint.MODELS_DIR
    results = results or pipeline.RESULTS_FILE
    groups = [g for g in only.split(",") if g] if only else None
    unknown = sorted(set(groups or ()) - set(pipeline.STAGE_GROUPS))
    if unknown:
        raise typer.BadParameter(f"unknown stage group(s) {unknown}; known: {', '.join(pipeline.STAGE_GROUPS)}",
                                 param_hint="--only")
    if workers < 1:
        raise typer.BadParameter("must be >= 1", param_hint="--workers")
    if threads < 1:
        raise typer.BadParameter("must be >= 1", param_hint="--threads")
    pipeline.run("quick" if quick else "full", out, results, seed, console, resume=resume,
                 assemble_only=assemble_only, no_train=no_train, only=groups, threads=threads, workers=workers,
                 lane=lane)
    console.print(f"models in {out}, results in {results}")


def register(app: typer.Typer) -> None:
    app.add_typer(train_app, name="train")
    app.command("collect")(collect_cmd)
    app.command("eval")(eval_cmd)
    app.command("models")(models_cmd)
    app.command("pipeline")(pipeline_cmd)
