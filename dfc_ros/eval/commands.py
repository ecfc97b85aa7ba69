"""``dfc eval`` (one model or baseline), ``dfc report`` (figures, table, Pareto statements,
results/REPORT.md and the README's headline section), ``dfc channel-sweep``. Each option's
range is checked where it is declared (``min`` / ``max``, choices); what depends on files is
checked before anything loads."""

from __future__ import annotations

import json
from pathlib import Path
from typing import TYPE_CHECKING, Annotated, Any, Literal

import typer
from rich.console import Console
from rich.table import Table

from dfc_ros import checkpoint, models_registry

if TYPE_CHECKING:  # pragma: no cover - typing only
    from dfc_ros.codec.jpeg import JpegSetting
    from dfc_ros.eval.evaluate import EvalConfig

console = Console()


def _jpeg_setting(value: str | None) -> Any:
    """``--jpeg SCALE,QUALITY,GRAY_LEVELS`` as a ``JpegSetting`` (its own checks say what is
    wrong; typer reads this signature, so no forward reference in it)."""
    if value is None:
        return None
    from dfc_ros.codec.jpeg import JpegSetting

    try:
        scale, quality, levels = value.split(",")
        return JpegSetting(float(scale), int(quality), int(levels))
    except ValueError as e:
        why = str(e) if "must be" in str(e) else "expected SCALE,QUALITY,GRAY_LEVELS, e.g. 0.25,30,256"
        raise typer.BadParameter(why) from None


def eval_cmd(
    level: Annotated[Literal["A", "B", "C"] | None, typer.Option(help="observer level")] = None,
    beta: Annotated[float | None, typer.Option(help="observer beta")] = None,
    static: Annotated[int | None, typer.Option(min=0, max=6, help="fixed codebook bits instead of an observer")] = None,
    voi: Annotated[float | None, typer.Option(
        min=0.0, max=1.0, help="value-of-information baseline with this threshold")] = None,
    distortion_rule: Annotated[float | None, typer.Option(
        min=0.0, help="distortion-rule baseline (no learning): latent PSNR - LAMBDA x bits")] = None,
    estimate_rule: Annotated[float | None, typer.Option(
        min=0.0, help="Level B estimate-rule baseline (no learning): distance of the robot side's estimate to the "
                      "observer's 6-bit one (estimator_for_static6) + LAMBDA x bits")] = None,
    estimate_threshold: Annotated[float, typer.Option(
        min=0.0, max=1.0, help="the estimate rule's VoI threshold on the robot replica's P(right)")] = 0.3,
    send_action: Annotated[Literal["every-step", "on-change"] | None, typer.Option(
        help="Level C's lower bound (no learning): send the action the robot's policy takes on the 6-bit features "
             "(1 bit) every step, or only when it changes (the robot repeats its last action on silence or loss)")
    ] = None,
    jpeg: Annotated[str | None, typer.Option(
        callback=_jpeg_setting,
        help="JPEG baseline SCALE,QUALITY,GRAY_LEVELS (e.g. 0.25,30,256) with robot_jpeg")] = None,
    neural_codec: Annotated[Path | None, typer.Option(
        help="neural-codec baseline: this codec checkpoint, with robot_neural")] = None,
    robot: Annotated[str, typer.Option(
        help="robot models/robot_ROBOT: paper | robust | jpeg_dynamic "
             "(the JPEG link: level v = the v-th DYNAMIC_PALETTE setting)")
    ] = "robust",
    observer: Annotated[Path | None, typer.Option(help="observer checkpoint (overrides level/beta)")] = None,
    episodes: Annotated[int, typer.Option(min=1, help="test episodes")] = 100,
    seed: Annotated[int, typer.Option(help="test seed (training seeds are < 1000)")] = 10_000,
    psnr: Annotated[bool, typer.Option(help="measure robot-side reconstruction PSNR")] = True,
    psnr_every: Annotated[int, typer.Option(
        min=1, help="PSNR on a random 1/N of the steps (fewer decodes; psnr_sem_db is its standard error)")] = 1,
    loss: Annotated[float, typer.Option(min=0.0, max=1.0, help="channel erasure probability per message")] = 0.0,
    feedback: Annotated[bool, typer.Option(
        help="the observer's copies of the robot side follow what the robot reports it received "
             "(--no-feedback: open loop, they assume every message arrived)")] = True,
    estimator: Annotated[str, typer.Option(
        help="Level B estimator for state_mse: general (models/estimator) | adapted (the one fine-tuned on "
             "this observer's or codebook's traffic, `dfc train estimator --adapt-to`) | a checkpoint path")
    ] = "general",
    json_path: Annotated[Path | None, typer.Option("--json", help="write the metrics here")] = None,
    models: Annotated[Path | None, typer.Option(
        exists=True, file_okay=False, help="folder of the VQ-VAE, robots, estimators and observers (default: the "
                                            "shipped models), e.g. a `dfc pipeline --out` folder")] = None,
):
    """Greedy evaluation: episode length, bits, PSNR, state MSE, RMSDs, level histogram."""
    from dfc_ros.eval.evaluate import EvalConfig, evaluate

    models = models or checkpoint.MODELS_DIR
    if jpeg is not None or neural_codec is not None:
        _eval_image_codec(jpeg, neural_codec, episodes, seed, json_path, models)  # type: ignore[arg-type]
        return
    cfg = EvalConfig(episodes=episodes, seed=seed, psnr=psnr, psnr_every=psnr_every, loss=loss, feedback=feedback,
                     robot=str(models_registry.model_path(models_registry.robot_name(robot), models)),
                     vqvae=str(models_registry.vqvae_path(models)),
                     estimator=str(models_registry.estimator_path(models)))
    if send_action is not None:
        cfg.send_action = send_action
    elif voi is not None:
        cfg.voi_threshold = voi
    elif distortion_rule is not None:
        cfg.distortion_lambda = distortion_rule
    elif estimate_rule is not None:
        reference = models_registry.model_path(models_registry.adapted_estimator_name(static_bits=6), models)
        if not checkpoint.exists(reference):
            raise typer.BadParameter(f"no reference estimator at {reference} (`dfc train estimator --adapt-static 6`)",
                                     param_hint="--estimate-rule")
        cfg.estimate_lambda, cfg.estimate_threshold = estimate_rule, estimate_threshold
        cfg.reference_estimator = str(reference)
    elif static is not None:
        cfg.static_bits = static
    else:
        if observer is None:
            if level is None or beta is None:
                raise typer.BadParameter("give --level and --beta, --observer, or --static")
            observer = models_registry.model_path(models_registry.observer_name(level, beta, robot), models)
        if not checkpoint.exists(observer):
            raise typer.BadParameter(f"no observer model at {observer} (see `dfc models`)")
        cfg.observer = str(observer)
    cfg.estimator = _estimator_for(estimator, cfg, models)
    if cfg.send_action and checkpoint.exists(cfg.robot) and \
            checkpoint.load_meta(Path(cfg.robot)).get("config", {}).get("variant") == "jpeg":
        raise typer.BadParameter("the action baselines drive a robot of the VQ-VAE link, not a JPEG one",
                                 param_hint="--send-action")
    try:
        result = evaluate(cfg)
    except checkpoint.CheckpointError as e:
        console.print(f"[red]error:[/red] {e}")
        raise typer.Exit(1) from None
    hist = result.pop("level_histogram")
    result.pop("config")
    table = _metrics_table(result)
    if hist is not None:
        table.add_row("levels 0..6", " ".join(f"{h:.2f}" for h in hist))
    console.print(table)
    if json_path:
        json_path.write_text(json.dumps({**result, "level_histogram": hist, "config": vars(cfg)}, indent=2) + "\n")


def _estimator_for(choice: str, cfg: EvalConfig, models: Path) -> str:
    """The ``--estimator`` choice as a checkpoint path for ``cfg``'s observer or codebook (an
    adapted one in the folder ``models``)."""
    if choice == "general":
        return cfg.estimator
    if choice == "adapted":
        if cfg.voi_threshold >= 0 or cfg.send_action:
            raise typer.BadParameter("no adapted estimator for the VoI or action baselines", param_hint="--estimator")
        path = models_registry.model_path(models_registry.adapted_estimator_name(cfg.observer, cfg.static_bits), models)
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


def _eval_image_codec(setting: JpegSetting | None, neural_codec: Path | None, episodes: int, seed: int,
                      json_path: Path | None, models: Path) -> None:
    from dfc_ros.eval.image_codecs import ImageEvalConfig, evaluate_image_codec

    if setting is not None and neural_codec is not None:
        raise typer.BadParameter("give one of --jpeg and --neural-codec", param_hint="--neural-codec")
    vqvae = str(models_registry.vqvae_path(models))
    if neural_codec is not None:
        if not checkpoint.exists(neural_codec):
            raise typer.BadParameter(f"no neural codec at {neural_codec} (`dfc train neural-codec`)",
                                     param_hint="--neural-codec")
        cfg = ImageEvalConfig(neural_codec=str(neural_codec), episodes=episodes, seed=seed, vqvae=vqvae,
                              robot=str(models_registry.model_path(models_registry.robot_name("neural"), models)))
        hint, how = "--neural-codec", "`dfc train robot --variant jpeg --set neural_codecs=...` (docs/pipeline.md)"
    else:
        assert setting is not None
        cfg = ImageEvalConfig(setting.scale, setting.quality, setting.gray_levels, episodes=episodes, seed=seed,
                              vqvae=vqvae,
                              robot=str(models_registry.model_path(models_registry.robot_name("jpeg"), models)))
        hint, how = "--jpeg", "`dfc train robot --variant jpeg`"
    if not checkpoint.exists(cfg.robot):
        raise typer.BadParameter(f"no image-link robot at {cfg.robot} ({how})", param_hint=hint)
    result = evaluate_image_codec(cfg)
    console.print(_metrics_table({k: v for k, v in result.items() if k != "config"}))
    if json_path:
        json_path.write_text(json.dumps(result, indent=2) + "\n")


def report_cmd(
    results: Annotated[Path, typer.Option(help="results JSON written by `dfc pipeline`")] = Path("results/eval.json"),
    out: Annotated[Path, typer.Option(help="folder for the figures and the data behind them")] = Path("results"),
    readme: Annotated[Path, typer.Option(help="README whose results section is regenerated")] = Path("README.md"),
    quick: Annotated[bool, typer.Option(
        "--quick", help="CI-sized run: small policy maps, 3 episodes per observer for the AoI figure")] = False,
    no_maps: Annotated[bool, typer.Option(
        "--no-maps", help="skip the figures that run models (policy maps, AoI / entropy)")] = False,
    limit: Annotated[Path, typer.Option(
        help="Level A limit from bench/level_a_limit.py (drawn as 'limit' when the file exists)")] = Path(
        "results/level_a_limit.json"),
    vqvae: Annotated[list[str] | None, typer.Option(
        help="NAME=CHECKPOINT for the reconstructions figure, repeatable (default: the shipped VQ-VAE)")] = None,
):
    """Regenerate the paper's figures, the results table and the Pareto statements from a results file."""
    import torch

    from dfc_ros.eval.report import ResultsError, load_results, make_report

    torch.set_num_threads(1)
    ckpts = {}
    for item in vqvae or []:
        name, sep, path = item.partition("=")
        if not sep or not name or not path:
            typer.echo(f"error: --vqvae wants NAME=CHECKPOINT, got {item!r}", err=True)
            raise typer.Exit(2)
        ckpts[name] = path
    try:
        load_results(results)
    except ResultsError as e:
        typer.echo(f"error: {e}", err=True)
        raise typer.Exit(2) from None
    try:
        make_report(results, out, readme, quick=quick, maps=not no_maps, echo=typer.echo, limit_json=limit,
                    vqvae_checkpoints=ckpts or None)
    except (ResultsError, OSError) as e:
        typer.echo(f"error: {str(e).splitlines()[0]}", err=True)
        raise typer.Exit(2) from None


def _losses(value: str) -> list[float]:
    try:
        values = [float(x) for x in value.split(",") if x.strip()]
    except ValueError:
        raise typer.BadParameter(f"not a list of numbers: {value!r}") from None
    if not values or not all(0.0 <= x <= 1.0 for x in values):
        raise typer.BadParameter("each loss must be in 0..1")
    return values


def _levels(value: str) -> list[str]:
    levels = [x.strip().upper() for x in value.split(",") if x.strip()]
    if not levels or any(x not in ("A", "B", "C") for x in levels):
        raise typer.BadParameter(f"levels must be among A, B, C, got {value!r}")
    return levels


def channel_sweep_cmd(
    losses: Annotated[str, typer.Option(callback=_losses, help="comma-separated erasure probabilities, each 0..1")
                      ] = "0,0.05,0.1,0.3",
    episodes: Annotated[int, typer.Option(min=1, help="episodes per point")] = 50,
    seed: Annotated[int, typer.Option(help="episode seed")] = 20_000,
    robot: Annotated[Literal["paper", "robust"], typer.Option(help="robot variant")] = "robust",
    levels: Annotated[str, typer.Option(callback=_levels, help="comma-separated levels to sweep (C, B, A)")
                      ] = "C,B,A",
    episodes_b: Annotated[int | None, typer.Option(min=1, help="episodes per Level B point (default: --episodes)")
                          ] = None,
    episodes_a: Annotated[int | None, typer.Option(
        min=1, help="episodes per Level A point (default: --episodes; each step decodes an image)")] = None,
    out: Annotated[Path, typer.Option(
        help="folder for channel_sweep.json / .md and channel_loss.png")] = Path("results"),
    update: Annotated[bool, typer.Option(
        help="keep the other levels of the channel_sweep.json in --out (same losses, seed, robot)")] = False,
    models: Annotated[Path | None, typer.Option(
        exists=True, file_okay=False,
        help="folder of the models to sweep (default: the shipped models), e.g. a `dfc pipeline --out` folder")
                      ] = None,
):
    """Mean episode length and bits vs channel erasure probability, static and dynamic schemes."""
    from dfc_ros.checkpoint import CheckpointError
    from dfc_ros.eval import channel_sweep

    values: list[float] = losses  # type: ignore[assignment]  # as _losses parsed it
    try:
        per_level = {"C": episodes, "B": episodes_b or episodes, "A": episodes_a or episodes}
        previous = None
        if update and (out / "channel_sweep.json").exists():
            previous = json.loads((out / "channel_sweep.json").read_text())
            channel_sweep.check_same_channel(previous, values, seed, robot)  # fail before sweeping
        result = channel_sweep.sweep(values, per_level, seed, robot, models or checkpoint.MODELS_DIR, levels,
                                     echo=typer.echo)
        if previous is not None:
            result = channel_sweep.merge(previous, result)
    except (CheckpointError, ValueError) as e:
        typer.echo(f"error: {e}", err=True)
        raise typer.Exit(2) from None
    js, png = channel_sweep.write(result, out)
    typer.echo(channel_sweep.markdown_table(result))
    typer.echo(f"wrote {js} and {png} ({result['seconds']:.0f} s)")


def register(app: typer.Typer) -> None:
    app.command("eval")(eval_cmd)
    app.command("report")(report_cmd)
    app.command("channel-sweep")(channel_sweep_cmd)
