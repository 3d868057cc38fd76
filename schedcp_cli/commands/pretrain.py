"""``schedcp pretrain``: train the collaborative detector, write the features cache, report AP (thin wrapper)."""

from __future__ import annotations

from pathlib import Path

import typer
from rich.table import Table

from ..config import resolve_cache_root
from ..errors import SchedcpError
from ..perception.config import PRETRAIN_PRESETS, pretrain_preset
from ..perception.pretrain import PretrainResult, run_pretrain
from ._common import (
    CacheOption,
    ConfigOption,
    WaitOption,
    console,
    console_err,
    handle_errors,
    is_tty,
    set_options,
    shown,
    stage_config,
)

MODE_LABELS = {"no_collab": "no collaboration", "full_collab": "full collaboration",
               "partial_30": "partial (top 30% cells)"}


def render(result: PretrainResult) -> None:
    table = Table(title=f"Detector AP on the test split ({result.test_frames} frames)")
    table.add_column("collaboration")
    table.add_column("AP@0.5", justify="right")
    table.add_column("AP@0.7", justify="right")
    for mode, label in MODE_LABELS.items():
        a50 = result.ap["ap50"].get(mode)
        a70 = result.ap["ap70"].get(mode)
        table.add_row(label, "-" if a50 is None else f"{a50:.3f}", "-" if a70 is None else f"{a70:.3f}")
    console.print(table)
    t = result.timings
    tr = f"{result.train_fps:.1f} frames/s" if result.train_fps else "skipped"
    fe = f"{result.features_fps:.1f} frames/s" if result.features_fps else "reused"
    console.print(f"training: {result.epochs_run} epoch(s) on {result.train_frames} frames, {tr}, "
                  f"{t.get('train_s', 0):.0f} s on {result.device}; features: {fe}, {t.get('features_s', 0):.0f} s; "
                  f"total {t.get('total_s', 0):.0f} s", highlight=False)
    console.print(f"detector  {shown(result.detector_path)}")
    if result.features_path:
        console.print(f"features  {shown(result.features_path)}")
    console.print(f"results   {shown(result.results_path)}")


def parse_threads(value: str) -> int:
    """``--threads``: a positive integer, or ``auto`` (0 in the config: chosen by timing)."""
    if value.strip().lower() == "auto":
        return 0
    try:
        n = int(value)
    except ValueError:
        n = -1
    if n < 1:
        raise SchedcpError(f"--threads {value}: expected a positive integer or auto")
    return n


@handle_errors
def pretrain_command(
    preset: str = typer.Option("quick", "--preset", help=f"One of: {', '.join(PRETRAIN_PRESETS)}."),
    dataset: str | None = typer.Option(None, "--dataset", help="Dataset folder (default synthetic-<preset>)."),
    cache: str | None = CacheOption,
    epochs: int | None = typer.Option(None, "--epochs", min=1, help="Training epochs (preset default)."),
    batch_size: int | None = typer.Option(None, "--batch-size", min=1, help="Frames per step."),
    lr: float | None = typer.Option(None, "--lr", help="Peak Adam learning rate."),
    seed: int | None = typer.Option(None, "--seed", help="Random seed."),
    device: str | None = typer.Option(None, "--device", help="auto (the default: CUDA when present) | cpu | cuda."),
    resume: bool | None = typer.Option(None, "--resume/--no-resume", help="Continue from detector/checkpoint.pt."),
    threads: str | None = typer.Option(None, "--threads",
                                          help="Torch CPU threads, fixed (reproducible; default 2), or auto: the "
                                               "faster of 1 and all cores, re-measured as it runs (not "
                                               "reproducible)."),
    precision: str | None = typer.Option(None, "--precision",
                                  help="Backbone convolutions: float32 (the default: the same detector on every CPU), bfloat16, "
                                       "or auto (bfloat16 where the CPU/GPU has it natively: about 2x faster there, "
                                       "and a detector that depends on the CPU)."),
    prefetch: bool | None = typer.Option(None, "--prefetch/--no-prefetch",
                                  help="Prepare the next batch in a worker thread (same result either way)."),
    max_steps: int | None = typer.Option(None, "--max-steps", min=1,
                                            help="Cap on steps per epoch (smoke tests)."),
    config: Path | None = ConfigOption,
    wait: bool = WaitOption,
) -> None:
    """Train PointPillars + per-cell fusion with random partial reception; write the features cache and AP."""
    n_threads = None if threads is None else parse_threads(threads)
    cfg = set_options(stage_config(pretrain_preset(preset), config, "pretrain"), {
        "dataset": ("--dataset", dataset), "epochs": ("--epochs", epochs), "batch_size": ("--batch-size", batch_size),
        "lr": ("--lr", lr), "seed": ("--seed", seed), "device": ("--device", device), "resume": ("--resume", resume),
        "num_threads": ("--threads", n_threads), "max_steps_per_epoch": ("--max-steps", max_steps),
        "prefetch": ("--prefetch", prefetch), "detector.precision": ("--precision", precision),
        "cache_root": ("--cache", str(resolve_cache_root(cache)))})
    result = run_pretrain(cfg, console=console_err, progress=is_tty(), wait=wait)
    render(result)


def register(app: typer.Typer) -> None:
    app.command("pretrain")(pretrain_command)
