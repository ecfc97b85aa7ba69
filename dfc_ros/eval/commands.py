"""``dfc report``: figures, table, Pareto statements and the README results section."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer


def report_cmd(
    results: Annotated[Path, typer.Option(help="results JSON written by `dfc pipeline`")] = Path("results/eval.json"),
    out: Annotated[Path, typer.Option(help="folder for the figures and the data behind them")] = Path("results"),
    readme: Annotated[Path, typer.Option(help="README whose results section is regenerated")] = Path("README.md"),
    quick: Annotated[bool, typer.Option("--quick", help="CI-sized run: small policy maps")] = False,
    no_maps: Annotated[bool, typer.Option("--no-maps", help="skip the policy maps")] = False,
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


def register(app: typer.Typer) -> None:
    app.command("report")(report_cmd)
