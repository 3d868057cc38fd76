"""The ``schedcp`` command line: one thin command per stage, each wrapping a plain ``run_<stage>(config)`` function.

Commands live in ``schedcp_cli/commands/<name>.py``, each exposing ``register(app)``; this module only assembles them.
A :class:`~schedcp_cli.errors.SchedcpError` becomes one line and a non-zero exit (a traceback only with ``--debug``),
rendered by :func:`~schedcp_cli.commands._common.print_error` wherever it is raised.
"""

from __future__ import annotations

import importlib
import sys

import typer

from . import __version__
from .commands import COMMAND_MODULES
from .commands._common import STATE, print_error
from .errors import SchedcpError

app = typer.Typer(
    name="schedcp",
    help="SchedCP: deep-RL V2X user scheduling for collaborative perception, every stage cached.",
    no_args_is_help=True,
    add_completion=False,
    pretty_exceptions_enable=False,
    rich_markup_mode="rich",
)


def _version(value: bool) -> None:
    if value:
        typer.echo(f"schedcp {__version__}")
        raise typer.Exit()


@app.callback()
def _root(
    debug: bool = typer.Option(False, "--debug", help="Show full tracebacks on errors."),
    version: bool = typer.Option(False, "--version", callback=_version, is_eager=True, help="Print the version."),
) -> None:
    STATE.debug = debug


for _name in COMMAND_MODULES:
    importlib.import_module(f"{__package__}.commands.{_name}").register(app)


def main(argv: list[str] | None = None) -> None:
    """Console-script entry point."""
    args = sys.argv[1:] if argv is None else argv
    debug = "--debug" in args
    for stream in (sys.stdout, sys.stderr):  # a terminal that cannot show a character gets a replacement, not a
        try:  # traceback (PYTHONIOENCODING=ascii, LANG=C): "±" in a table, a path with "é"
            stream.reconfigure(errors="backslashreplace")  # type: ignore[union-attr]
        except (AttributeError, ValueError):  # not a text stream of its own (captured, detached)
            pass
    try:
        app(args=args, prog_name="schedcp", standalone_mode=True)
    except SchedcpError as exc:  # raised outside a command (commands render their own through handle_errors)
        if debug:
            raise
        print_error(exc)
        sys.exit(exc.exit_code)


if __name__ == "__main__":  # pragma: no cover
    main()
