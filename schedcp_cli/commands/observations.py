"""``schedcp observations``: the paper's Table I (Observations 2 and 3) from the subset tables."""

from __future__ import annotations

from pathlib import Path

import typer
from rich.table import Table

from ..config import resolve_cache_root
from ..errors import SchedcpError
from ..progress import RichProgress
from ..study.observations import ObservationConfig, run_observations
from ._common import (
    CacheOption,
    ConfigOption,
    WaitOption,
    console,
    console_err,
    handle_errors,
    set_options,
    shown,
    stage_config,
)


def render_observations(s: dict) -> None:
    t2f, vio, paper = s["true_to_false"], s["violation"], s["paper"]
    fmt = lambda v: "-" if v is None else f"{v:.2f}"  # noqa: E731
    t = Table(title=f"Table I on {s['frames']} {s['split']} frames of {s['frames_from']} "
                    f"(zeta = {s['zeta']:g}, {s['mode']})", title_justify="left")
    t.add_column("collaborators")
    for n in t2f["collaborators"]:
        t.add_column(str(n), justify="right")
    t.add_row("True-to-False (%)", *[fmt(v) for v in t2f["probability_pct"]])
    t.add_row("  object cells (%)", *[fmt(v) for v in t2f["object_cells_pct"]])
    t.add_row("  per step (%)", *[fmt(v) for v in t2f["per_step_pct"]])
    t.add_row("[dim]paper (%)[/]", *[fmt(paper["true_to_false_pct"].get(str(n))) for n in t2f["collaborators"]])
    console.print(t)
    v = Table(title="Observation 3 violation: |change| >= sqrt(xi) among changes away from the label",
              title_justify="left")
    v.add_column("threshold xi")
    for xi in vio["xi"]:
        v.add_column(f"{xi:g}", justify="right")
    v.add_row("violation (%)", *[fmt(x) for x in vio["probability_pct"]])
    v.add_row("  of all changes (%)", *[fmt(x) for x in vio["unconditional_pct"]])
    v.add_row("[dim]paper (%)[/]", *[fmt(paper["violation_pct"].get(str(xi))) for xi in vio["xi"]])
    console.print(v)


@handle_errors
def observations_command(
    dataset: str | None = typer.Option(None, "--dataset", help="Dataset whose detector is used (default synthetic-quick)."),
    frames_from: str | None = typer.Option(None, "--frames-from", help="Score the frames of this dataset (e.g. a 5-collaborator world) with --dataset's detector."),
    split: str | None = typer.Option(None, "--split", help="train, val, test (the default) or select."),
    frames: int | None = typer.Option(None, "--frames", help="At most this many frames."),
    xi: str | None = typer.Option(None, "--xi", help="Comma-separated Observation 3 thresholds (default 0.001,0.005,0.01,0.05)."),
    config: Path | None = ConfigOption,
    wait: bool = WaitOption,
    cache: Path | None = CacheOption,
) -> None:
    """Table I: True-to-False probability by collaborator count and the Observation 3 violation probability."""
    try:
        xis = None if xi is None else [float(x) for x in xi.split(",") if x.strip()]
    except ValueError:
        raise SchedcpError(f"--xi {xi}: expected comma-separated numbers, e.g. 0.001,0.01") from None
    cfg = set_options(stage_config(ObservationConfig(), config, "observations"), {
        "dataset": ("--dataset", dataset), "frames_from": ("--frames-from", frames_from), "split": ("--split", split),
        "max_frames": ("--frames", frames), "xis": ("--xi", xis)})
    with RichProgress(console) as progress:
        result = run_observations(cfg, resolve_cache_root(cache), progress, wait=wait,
                                  on_wait=lambda m: console_err.print(m, highlight=False, markup=False))
    render_observations(result.summary)
    console.print(f"results: [bold]{shown(result.paths[0])}[/], figure: {shown(result.paths[1])}")


def register(app: typer.Typer) -> None:
    app.command("observations")(observations_command)
