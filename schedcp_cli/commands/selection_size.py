"""``schedcp selection-size``: whether the selection split can tell candidates a given AP difference apart."""

from __future__ import annotations

from pathlib import Path

import typer
from rich.table import Table

from ..config import parse_bandwidths_khz, resolve_cache_root
from ..errors import SchedcpError
from ..progress import RichProgress
from ..study.selection import SelectionSizeConfig, run_selection_size
from ._common import CacheOption, console, handle_errors, set_options, shown


def parse_pairs(values: list[str]) -> list[tuple[str, str]]:
    """``A:B`` per --pair (method names as ``schedcp eval --methods`` takes them)."""
    pairs = []
    for v in values:
        a, sep, b = v.partition(":")
        if not sep or not a.strip() or not b.strip() or a.strip() == b.strip():
            raise SchedcpError(f"--pair '{v}': expected two different methods as A:B, e.g. schedcp:schedcp-wl")
        pairs.append((a.strip(), b.strip()))
    return pairs


def parse_sizes(text: str) -> list[int]:
    try:
        sizes = [int(x) for x in text.split(",") if x.strip()]
    except ValueError:
        raise SchedcpError(f"--scenes '{text}': expected comma-separated whole numbers, e.g. 20,40,60") from None
    if not sizes:
        raise SchedcpError(f"--scenes '{text}': give at least one split size")
    return sizes


def render(out: dict) -> None:
    t = Table(title=f"Power to resolve {out['metric']} +{out['delta']:g} on splits drawn from the {out['split']} "
                    f"split ({out['split_scenes']} scenes, {out['split_frames']} frames)", title_justify="left")
    for col in ("pair", "kHz", "difference", "scenes", "power", "t-approx.", "false (no diff.)", "half-width"):
        t.add_column(col, justify="left" if col == "pair" else "right")
    for c in out["comparisons"]:
        for r in c["by_size"]:
            t.add_row(f"{c['a']} vs {c['b']}", f"{c['bandwidth_khz']:g}", f"{c['delta_on_split']:+.4f}",
                      str(r["scenes"]), f"{r['power']:.2f}", f"{r['normal_power']:.2f}", f"{r['false_verdicts']:.3f}",
                      f"{r['median_half_width']:.4f}")
        t.add_row("", "", "", f"[bold]{c['scenes_needed']}[/] needed", "", "", "", "", end_section=True)
    console.print(t)


@handle_errors
def selection_size_command(
    dataset: str = typer.Option("synthetic-quick", "--dataset", help="Dataset folder under the cache."),
    pair: list[str] = typer.Option([], "--pair", help="A:B, two methods (repeat for more pairs); trained agents at their seed 0."),
    bandwidth: str = typer.Option("25,50,100kHz", "--bandwidth", help="Bandwidths, e.g. 25,50,100kHz."),
    split: str = typer.Option("select", "--split", help="The split the candidates are chosen on."),
    metric: str = typer.Option("ap70", "--metric", help="ap50 or ap70."),
    delta: float = typer.Option(0.005, "--delta", help="The AP difference to resolve."),
    scenes: str = typer.Option("20,40,60", "--scenes", help="Split sizes (scenes) to measure."),
    draws: int = typer.Option(200, "--draws", help="Drawn splits per size."),
    replicates: int = typer.Option(400, "--replicates", help="Scene resamples per drawn split's interval."),
    seed: int = typer.Option(0, "--seed", help="Seed of the draws."),
    cache: Path | None = CacheOption,
) -> None:
    """Power of the paired verdicts to resolve --delta at each split size, measured on the split's own detections."""
    pairs = parse_pairs(pair)
    if not pairs:
        raise SchedcpError("--pair: give at least one pair A:B of methods to compare")
    cfg = set_options(SelectionSizeConfig(), {
        "dataset": ("--dataset", dataset), "pairs": ("--pair", pairs),
        "bandwidths_khz": ("--bandwidth", parse_bandwidths_khz(bandwidth)), "split": ("--split", split),
        "metric": ("--metric", metric), "delta": ("--delta", delta), "sizes": ("--scenes", parse_sizes(scenes)),
        "draws": ("--draws", draws), "replicates": ("--replicates", replicates), "seed": ("--seed", seed)})
    root = resolve_cache_root(cache)
    with RichProgress(console) as progress:
        out = run_selection_size(cfg, root, progress)
    render(out)
    console.print(f"results: [bold]{shown(out['path'])}[/]")


def register(app: typer.Typer) -> None:
    app.command("selection-size")(selection_size_command)
