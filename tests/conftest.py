"""Shared test fixtures. Network safety: every test process and child stays on localhost."""

from __future__ import annotations

import itertools
import os
import sys
from collections.abc import Iterator
from pathlib import Path

import pytest

# Before anything imports rclpy: DDS discovery must never leave the machine.
os.environ.setdefault("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")

REPO_ROOT: Path = Path(__file__).resolve().parents[1]

# Domains 10..99: pytest's pid spreads concurrent test runs on one host apart, the counter
# gives each test in a run its own domain (DDS ports of a domain linger briefly after use).
_DOMAIN_BASE: int = os.getpid() % 90
_domain_counter = itertools.count()


def next_domain_id() -> int:
    """A fresh ROS_DOMAIN_ID in 10..99 for this test process."""
    return 10 + (_DOMAIN_BASE + next(_domain_counter)) % 90


@pytest.fixture
def ros_domain(monkeypatch: pytest.MonkeyPatch) -> Iterator[int]:
    """A unique ROS_DOMAIN_ID for this test, exported (with LOCALHOST discovery) to the
    environment so that rclpy contexts and child processes of the test use it."""
    domain = next_domain_id()
    monkeypatch.setenv("ROS_DOMAIN_ID", str(domain))
    monkeypatch.setenv("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")
    yield domain


@pytest.fixture(scope="session")
def quick_pipeline(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """``dfc pipeline --quick --baselines --threads 1`` run once per session on a local Ray instance
    (the real CLI process): its output folder, every stage group in it. Tests read it; one that
    changes it works on a copy."""
    import subprocess

    out = tmp_path_factory.mktemp("quick_pipeline") / "local"
    p = subprocess.run([sys.executable, "-m", "dfc_ros.cli", "pipeline", "--quick", "--baselines", "--threads", "1",
                        "--cpus", "2",
                        "--out", str(out)], env={**os.environ, "RAY_USAGE_STATS_ENABLED": "0"},
                       capture_output=True, text=True, timeout=1800)
    assert p.returncode == 0, p.stdout[-3000:] + p.stderr[-3000:]
    return out


@pytest.fixture
def repo_root() -> Path:
    """The checkout's root directory."""
    return REPO_ROOT


@pytest.fixture
def python_exe() -> str:
    """The interpreter running the tests (the project venv's), for child node processes."""
    return sys.executable


def invoke_dfc(args: list[str]) -> tuple[int, str]:
    """The ``dfc`` command line (every subcommand, as ``dfc_ros/cli.py`` registers them) run
    in this process: exit code and output (stdout and stderr). For argument checks, where a
    child process would spend seconds importing; tests that need the real process spawn it."""
    import typer
    from typer.testing import CliRunner

    from dfc_ros.eval import commands as eval_commands
    from dfc_ros.nodes import commands as node_commands
    from dfc_ros.train import commands as train_commands

    app = typer.Typer(pretty_exceptions_enable=False)
    for module in (train_commands, node_commands, eval_commands):
        module.register(app)
    res = CliRunner().invoke(app, args, env={"COLUMNS": "400"})
    assert res.exception is None or isinstance(res.exception, SystemExit), (args, repr(res.exception))
    return res.exit_code, res.output
