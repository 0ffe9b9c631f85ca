"""The `toolkit` command: a thin typer layer. Heavy modules are imported inside the commands."""

from __future__ import annotations

import importlib

import typer

app = typer.Typer(
    name="toolkit",
    help="Collaborative localization toolkit: Ford bags to MCAP, perception simulation, EKF fusion, evaluation.",
    no_args_is_help=True,
    pretty_exceptions_enable=False,
    add_completion=False,
)

# command name -> module under toolkit.cli that defines `command` (a thin function: parse, call, print)
COMMANDS = ("synth", "convert", "info", "localize", "fuse", "detect", "evaluate", "sweep")

for _name in COMMANDS:
    _mod = importlib.import_module(f"toolkit.cli.{_name}")
    app.command(_name, help=_mod.command.__doc__)(_mod.command)


def main() -> None:
    from toolkit.cli.common import terminate_like_interrupt

    terminate_like_interrupt()
    app()
