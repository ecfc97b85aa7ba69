"""``dfc report``: figures, table, Pareto statements and the README results section."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer


def report_cmd(
    results: Annotated[Path, typer.Option(help="results JSON written by `dfc pipeline`")] = Path("results/eval.json"),
    out: Annotated[Path, typer.Option(help="folder for the figures and the data behind them")] = Path("results"),
    readme: Annotated[Path, typer.Option(help="README whose results section is regenerated")] = Path("README.md"),
    quick: Annotated[bool, typer.Option("--quick", help="CI-sized run: small policy maps, 3 episodes per observer for the AoI figure")] = False,
    no_maps: Annotated[bool, typer.Option("--no-maps", help="skip the figures that run models (policy maps, AoI / entropy)")] = False,
):
    """Regenerate the paper's figures, the results table and the Pareto statements from a results file."""
    import torch

    from dfc_ros.eval.report import ResultsError, load_results, make_report

    torch.set_num_threads(1)
    try:
        load_results(results)
    except ResultsError as e:
        typer.echo(f"error: {e}", err=True)
        raise typer.Exit(2) from None
    try:
        make_report(results, out, readme, quick=quick, maps=not no_maps, echo=typer.echo)
    except (ResultsError, OSError) as e:
        typer.echo(f"error: {str(e).splitlines()[0]}", err=True)
        raise typer.Exit(2) from None


def channel_sweep_cmd(
    losses: Annotated[str, typer.Option(help="comma-separated erasure probabilities")] = "0,0.05,0.1,0.3",
    episodes: Annotated[int, typer.Option(help="episodes per point")] = 50,
    seed: Annotated[int, typer.Option(help="episode seed")] = 20_000,
    robot: Annotated[str, typer.Option(help="robot variant paper | robust")] = "robust",
    out: Annotated[Path, typer.Option(help="folder for channel_sweep.json / .md and channel_loss.png")] = Path("results"),
):
    """Mean episode length and bits vs channel erasure probability, static and dynamic schemes."""
    from dfc_ros.checkpoint import CheckpointError
    from dfc_ros.eval import channel_sweep

    try:
        values = [float(x) for x in losses.split(",") if x.strip()]
    except ValueError:
        raise typer.BadParameter(f"not a list of numbers: {losses!r}", param_hint="--losses") from None
    if not values or not all(0.0 <= x <= 1.0 for x in values):
        raise typer.BadParameter("each loss must be in 0..1", param_hint="--losses")
    if episodes <= 0:
        raise typer.BadParameter("must be > 0", param_hint="--episodes")
    try:
        result = channel_sweep.sweep(values, episodes, seed, robot, echo=typer.echo)
    except CheckpointError as e:
        typer.echo(f"error: {e}", err=True)
        raise typer.Exit(2) from None
    js, png = channel_sweep.write(result, out)
    typer.echo(channel_sweep.markdown_table(result))
    typer.echo(f"wrote {js} and {png} ({result['seconds']:.0f} s)")


def register(app: typer.Typer) -> None:
    app.command("report")(report_cmd)
    app.command("channel-sweep")(channel_sweep_cmd)
