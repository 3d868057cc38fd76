"""``schedcp report``: report.md + a self-contained report.html from every stage's results."""

from __future__ import annotations

from pathlib import Path
from typing import Optional

import typer

from ..config import resolve_cache_root
from ._common import CacheOption, console, handle_errors


def register(app: typer.Typer) -> None:
    @app.command("report")
    @handle_errors
    def report_cmd(
        dataset: str = typer.Option("synthetic-quick", "--dataset", help="Dataset folder under the cache."),
        cache: Optional[Path] = CacheOption,
    ) -> None:
        """Gather every figure and table, beside the paper's numbers, into report.md and report.html."""
        from ..report import write_report

        md, page = write_report(resolve_cache_root(cache) / dataset)
        console.print(f"report: [bold]{md}[/] and [bold]{page}[/] (figures embedded)")
