"""Shared CLI plumbing: consoles, the ``--cache`` option, and error rendering inside commands."""

from __future__ import annotations

import functools
import sys
import typing
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, TypeVar

import typer
from rich.console import Console
from rich.markup import escape
from rich.table import Table

from ..config import CACHE_ENV
from ..errors import SchedcpError
from ..io import hit_file_size_limit, is_disk_full

console = Console()
console_err = Console(stderr=True)


@dataclass
class _State:
    debug: bool = False


STATE = _State()

CacheOption = typer.Option(
    None, "--cache", envvar=CACHE_ENV, help="Artifact root (default ./cache).", show_default=False
)

WaitOption = typer.Option(False, "--wait", help="If another run is writing the same artifact, wait for it "
                          "instead of failing at once.")

F = TypeVar("F", bound=Callable[..., Any])
T = TypeVar("T")


def figures_table(title: str, columns: typing.Sequence[str], **options: Any) -> Table:
    """A table of figures: the first column (what a row is) left-aligned, the figures right-aligned."""
    t = Table(title=title, **options)
    for i, col in enumerate(columns):
        t.add_column(col, justify="left" if i == 0 else "right")
    return t


def shown(value: object) -> str:
    """``value`` as text for a rich print with markup: a path or name of the user's (``C/mk[/]x``) is shown as it
    is, never read as markup (which would fail on an unmatched tag, or restyle the line)."""
    return escape(str(value))


def print_error(exc: BaseException) -> None:
    console_err.print(f"[bold red]error:[/] {escape(str(exc))}", highlight=False, soft_wrap=True, emoji=False)


def handle_errors(fn: F) -> F:
    """Turn a SchedcpError raised inside a command into one red line and exit code 2 (traceback with --debug); a
    full disk, whatever raised it, is one line too."""

    @functools.wraps(fn)
    def wrapper(*args: Any, **kwargs: Any) -> Any:
        try:
            return fn(*args, **kwargs)
        except SchedcpError as exc:
            if STATE.debug:
                raise
            print_error(exc)
            raise typer.Exit(code=exc.exit_code) from None
        except OSError as exc:
            if STATE.debug:
                raise
            name = f"{exc.filename}: " if getattr(exc, "filename", None) else ""
            if hit_file_size_limit(exc):
                print_error(SchedcpError(f"{name}the file-size limit (ulimit -f) stopped a write (nothing "
                                         "half-written was kept)", hint="raise the limit and rerun the command"))
            elif is_disk_full(exc):
                print_error(SchedcpError(f"{name}no space left on device (nothing half-written was kept)",
                                         hint="free some disk space and rerun the command"))
            elif isinstance(exc, PermissionError) and name:
                print_error(SchedcpError(f"{name}permission denied", hint="check who owns the cache folder"))
            else:
                raise
            raise typer.Exit(code=2) from None
        except KeyboardInterrupt:
            console_err.print("[yellow]interrupted[/]: nothing half-written was kept")
            raise typer.Exit(code=130) from None

    return wrapper  # type: ignore[return-value]  # functools.wraps: the wrapper stands in for fn, as F


def is_tty() -> bool:
    return sys.stderr.isatty()


ConfigOption = typer.Option(None, "--config", help="TOML file with this command's table (its config's fields, nested "
                            "tables for nested configs); options given override its keys.")


def stage_config(default: T, config: Any, table: str) -> T:
    """``default`` (a stage's config, e.g. a preset's) with ``--config``'s ``[table]`` set on it: every key and value
    checked, an error naming the file, the table and the key."""
    from ..config import load_toml
    from ..settings import overlay

    if config is None:
        return default
    doc = load_toml(config, sections=(table,))
    return overlay(default, doc.get(table, {}), f"{config} [{table}]")


def set_options(cfg: T, options: dict[str, tuple[str, Any]]) -> T:
    """The options given (value not None) set on ``cfg``, in place: ``{"oracle.beam_width": ("--oracle-beam", 16)}``.
    The options on one (nested) config are set on it at once and checked as one config (a rule across fields sees
    them together, in any order); a bad value is a one-line error naming its option. Returns ``cfg``."""
    import dataclasses

    from ..settings import with_values

    groups: dict[tuple[str, ...], dict[str, tuple[str, Any]]] = {}
    for path, (option, value) in options.items():
        if value is not None:
            *owner_path, key = path.split(".")
            groups.setdefault(tuple(owner_path), {})[key] = (option, value)
    for parents in sorted(groups, key=len, reverse=True):  # the deepest first: a parent's rules see its new parts
        owner: Any = cfg
        for part in parents:
            owner = getattr(owner, part)
        new = with_values(owner, groups[parents])
        if parents:
            parent: Any = cfg
            for part in parents[:-1]:
                parent = getattr(parent, part)
            setattr(parent, parents[-1], new)
        else:
            for f in dataclasses.fields(typing.cast(Any, cfg)):  # checked as a whole just above
                object.__setattr__(cfg, f.name, getattr(new, f.name))
    return cfg
