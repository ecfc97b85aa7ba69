"""The ``dfc`` command."""

from __future__ import annotations

import os
import sys

# Network safety: everything dfc starts stays on this machine unless the user says otherwise.
os.environ.setdefault("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")

import typer  # noqa: E402

app = typer.Typer(help="dfc_ros: dynamic feature compression for effective communication over ROS 2.",
                  no_args_is_help=True, pretty_exceptions_enable=False, add_completion=False)


def _register() -> None:
    from dfc_ros.eval import commands as eval_commands
    from dfc_ros.nodes import commands as node_commands
    from dfc_ros.train import commands as train_commands

    train_commands.register(app)
    node_commands.register(app)
    eval_commands.register(app)


def main(argv: list[str] | None = None) -> int:
    _register()
    try:
        app(args=argv, prog_name="dfc")
    except SystemExit as e:
        return int(e.code or 0) if isinstance(e.code, int) or e.code is None else 1
    except KeyboardInterrupt:
        return 130
    return 0


if __name__ == "__main__":
    sys.exit(main())
