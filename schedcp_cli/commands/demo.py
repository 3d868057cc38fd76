"""``schedcp demo``: every stage on the quick preset, end to end, skipping what is cached."""

from __future__ import annotations

from pathlib import Path

import typer
from rich.table import Table

from ..config import resolve_cache_root
from ..progress import RichProgress
from ..study.demo import DemoConfig, run_demo
from ._common import CacheOption, WaitOption, console, handle_errors, set_options, shown


@handle_errors
def demo_command(
    preset: str = typer.Option("quick", "--preset", help="World preset: quick (the README gives its measured time) or paper."),
    seeds: int = typer.Option(3, "--seeds", help="Training seeds per agent (confidence intervals need >= 2)."),
    five: bool = typer.Option(True, "--five-collaborators/--no-five-collaborators", help="Also build a small 5-collaborator test world for Table I."),
    threads: int = typer.Option(1, "--threads", help="Torch CPU threads for training (1 is fastest for the DDQN; 0: torch's default)."),
    jobs: int = typer.Option(0, "--jobs", help="Trainings / evaluations at once in worker processes (0: one per core, at most 4)."),
    wait: bool = WaitOption,
    cache: Path | None = CacheOption,
) -> None:
    """Run the whole study (preprocess, pretrain, train, eval, case study, Table I, report)."""
    cfg = set_options(DemoConfig(), {"preset": ("--preset", preset), "seeds": ("--seeds", seeds),
                                     "five_collaborators": ("--five-collaborators", five),
                                     "threads": ("--threads", threads), "jobs": ("--jobs", jobs)})
    root = resolve_cache_root(cache)

    def said(rec) -> None:
        colour = "green" if rec.status == "ran" else "dim"
        console.print(f"[{colour}]{rec.status:>6}[/] {rec.stage:<28} {rec.seconds:8.1f} s  {rec.detail}",
                      highlight=False)

    import time

    t0 = time.perf_counter()
    with RichProgress(console) as progress:
        records = run_demo(cfg, root, progress, on_stage=said, console=console, wait=wait)
    wall = time.perf_counter() - t0
    t = Table(title=f"schedcp demo ({preset}): time per stage", title_justify="left")
    t.add_column("stage")
    t.add_column("status")
    t.add_column("seconds", justify="right")
    for r in records:
        t.add_row(r.stage, r.status, f"{r.seconds:.1f}")
    t.add_row("[bold]total (wall clock; trainings and evaluations overlap)[/]", "", f"[bold]{wall:.1f}[/]")
    console.print(t)
    ddir = root / cfg.dataset
    console.print(f"report: [bold]{shown(ddir / 'report.md')}[/]  (self-contained page: {shown(ddir / 'report.html')})")


def register(app: typer.Typer) -> None:
    app.command("demo")(demo_command)
