"""``schedcp preprocess``: the synthetic world (default) or a V2X-Sim copy into ``cache/<dataset>/frames.h5``."""

from __future__ import annotations

from pathlib import Path

import typer
from rich.table import Table

from ..config import PRESETS, load_toml, preprocess_preset, resolve_cache_root
from ..data.preprocess import detect_format, run_preprocess
from ..progress import RichProgress
from ..settings import assign, overlay
from ._common import CacheOption, WaitOption, console, console_err, handle_errors, shown


@handle_errors
def preprocess_command(
    dataroot: Path | None = typer.Option(None, "--dataroot", help="A V2X-Sim 2.0 or OpenCOOD-layout copy (OPV2V, "
                                         "V2XSet, V2X-Real); omit for the synthetic world."),
    fmt: str | None = typer.Option(None, "--format", help="The layout: v2xsim, opencood or auto (detected; the "
                                   "synthetic world is written in the layout this names)."),
    ego: str | None = typer.Option(None, "--ego", help="The ego agent: id_<k> (v2xsim), an integer id (opencood), or "
                                   "auto (id_1; the lowest non-negative id)."),
    version: str = typer.Option("v2.0-mini", "--version", help="Metadata folder name of the V2X-Sim copy."),
    preset: str = typer.Option("quick", "--preset", help=f"Synthetic world preset: {', '.join(PRESETS)}."),
    dataset: str | None = typer.Option(None, "--dataset", help="Cache folder name (default synthetic-<preset> or v2xsim)."),
    seed: int | None = typer.Option(None, "--seed", help="Seed of the synthetic world."),
    config: Path | None = typer.Option(None, "--config", help="TOML file with a \\[preprocess] table."),
    force: bool = typer.Option(False, "--force/--no-force", help="Rebuild even if the cache is up to date."),
    wait: bool = WaitOption,
    cache: Path | None = CacheOption,
) -> None:
    """Build the frames cache: points per agent in the ego frame, poses, velocities, GT boxes, split."""
    cfg = preprocess_preset(preset)  # an unknown preset is a one-line error
    if config is not None:
        table = load_toml(config, sections=("preprocess",)).get("preprocess", {})
        cfg = overlay(cfg, table, f"{config} [preprocess]")  # onto the preset: a table changes what it names only
    if fmt is not None:
        assign(cfg, "format", fmt, "--format")
    if ego is not None:
        assign(cfg, "ego_agent", ego, "--ego")
    if dataroot is not None:
        cfg.dataroot = str(dataroot)
        assign(cfg, "version", version, "--version")
        named = dataset if dataset is not None else detect_format(dataroot, cfg.format, cfg.version)
        assign(cfg, "dataset", named, "--dataset")
    elif dataset is not None:
        assign(cfg, "dataset", dataset, "--dataset")
    if seed is not None:
        assign(cfg.world, "seed", seed, "--seed")
    root = resolve_cache_root(cache)
    with RichProgress(console) as progress:
        result = run_preprocess(cfg, root, force=force, progress=progress, wait=wait,
                                on_wait=lambda m: console_err.print(m, highlight=False, markup=False))
    render_summary(result.summary, reused=result.reused)
    console.print(f"frames cache: [bold]{shown(result.frames_path)}[/]"
                  + ("  (up to date, reused)" if result.reused else ""))


def register(app: typer.Typer) -> None:
    app.command("preprocess")(preprocess_command)


def render_summary(s: dict, reused: bool = False) -> None:
    t = Table(title=f"preprocess summary: {s.get('dataset')}", show_header=True)
    t.add_column("figure")
    t.add_column("value", justify="right")
    for split, n in s["frames"].items():
        t.add_row(f"frames ({split})", str(n))
    t.add_row("GT boxes per frame", f"{s['boxes_per_frame']:.2f}")
    for a in s["agents"]:
        t.add_row(f"points per frame, slot {a['slot']} ({a['name']}, {a['kind']})", f"{a['mean_points']:.0f}")
    t.add_row("ego_occluded_fraction", f"{s['ego_occluded_fraction']:.3f}")
    t.add_row("collaborator_recovered_fraction", f"{s['collaborator_recovered_fraction']:.3f}")
    warn = s.get("warnings", {})
    for k, v in warn.items():
        if v:
            t.add_row(f"[yellow]warning: {k}[/]", str(v))
    console.print(t)
