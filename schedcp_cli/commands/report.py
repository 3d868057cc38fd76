"""``schedcp report``: report.md + a self-contained report.html from every stage's results."""

from __future__ import annotations

from pathlib import Path

import typer

from ..config import resolve_cache_root, validate_name
from ..locks import artifact_lock
from ..study.report import write_report
from ._common import CacheOption, WaitOption, console, console_err, handle_errors, shown


@handle_errors
def report_command(
    dataset: str = typer.Option("synthetic-quick", "--dataset", help="Dataset folder under the cache."),
    wait: bool = WaitOption,
    cache: Path | None = CacheOption,
) -> None:
    """Gather every figure and table, beside the paper's numbers, into report.md and report.html."""
    ddir = resolve_cache_root(cache) / validate_name(dataset, "--dataset")
    with artifact_lock(ddir, "report", str(ddir / "report.md"), wait=wait,
                       on_wait=lambda m: console_err.print(m, highlight=False, markup=False)):
        md, page = write_report(ddir)
    console.print(f"report: [bold]{shown(md)}[/] and [bold]{shown(page)}[/] (figures embedded)")


def register(app: typer.Typer) -> None:
    app.command("report")(report_command)
