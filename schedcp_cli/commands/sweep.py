"""``schedcp sweep --config examples/sweep_*.toml`` and ``schedcp tune``: Ray Tune trials over the plain stage
functions (optional extra: ``pip install -e ".[ray]"``)."""

from __future__ import annotations

from pathlib import Path

import typer
from rich.table import Table

from ..config import resolve_cache_root
from ..errors import SchedcpError
from ..scale.sweep import load_sweep_toml, require_ray, run_sweep
from ..scale.tune import TuneConfig, load_tune_toml, run_tune
from ._common import STATE, CacheOption, WaitOption, console, console_err, handle_errors, set_options, shown


def render_sweep(s: dict) -> None:
    t = Table(title=f"sweep {s['sweep']}: {s['finished']}/{s['trials']} trial(s) done; ran {len(s['ran'])}, "
                    f"skipped {len(s['skipped'])} already finished ({s['elapsed_s']:.1f} s)", title_justify="left")
    for k in s["group_by"]:
        t.add_column(k)
    for col in ("kHz", "ms", "seeds", "AP@0.5", "AP@0.7", "rate (Mbps)"):
        t.add_column(col, justify="right")
    fmt = lambda v, c: "-" if v is None else (f"{v:.3f}" + (f"±{c:.3f}" if c else ""))  # noqa: E731
    for g in s["groups"]:
        t.add_row(*[str(g[k]) for k in s["group_by"]], f"{g['bandwidth_khz']:g}", f"{g['interval_ms']:g}",
                  str(g["n"]), fmt(g["ap50"], g["ap50_ci95"]), fmt(g["ap70"], g["ap70_ci95"]),
                  "-" if g["rate_mbps"] is None else f"{g['rate_mbps']:.2f}")
    console.print(t)


@handle_errors
def sweep_command(
    config: Path = typer.Option(..., "--config", help="TOML with \\[sweep], \\[sweep.grid] and base \\[train], \\[ddqn], \\[reward], \\[channel] and \\[eval] tables."),
    cpus_per_trial: float | None = typer.Option(None, "--cpus-per-trial", help="CPUs Ray reserves per trial (default 1)."),
    gpus_per_trial: float | None = typer.Option(None, "--gpus-per-trial", help="GPUs Ray reserves per trial (default 0)."),
    address: str | None = typer.Option(None, "--address", help="Ray cluster: auto or ray://host:10001 (default: a local Ray)."),
    sequential: bool = typer.Option(False, "--sequential/--no-sequential", help="Run the trials one after another in this process (no Ray)."),
    dataset: str | None = typer.Option(None, "--dataset", help="Override the config's dataset."),
    wait: bool = WaitOption,
    cache: Path | None = CacheOption,
) -> None:
    """Run a grid of train/eval configurations as Ray Tune trials; finished trials are skipped on rerun."""
    if not config.is_file():
        raise SchedcpError(f"--config {config}: no such file")
    cfg = set_options(load_sweep_toml(config), {
        "cpus_per_trial": ("--cpus-per-trial", cpus_per_trial), "gpus_per_trial": ("--gpus-per-trial", gpus_per_trial),
        "address": ("--address", address), "dataset": ("--dataset", dataset)})
    if not sequential:
        require_ray()
    root = resolve_cache_root(cache)
    s = run_sweep(cfg, root, backend="sequential" if sequential else "ray", wait=wait, ray_log=STATE.debug,
                  on_wait=lambda m: console_err.print(m, highlight=False, markup=False))
    render_sweep(s)
    console.print(f"results: [bold]{shown(root / cfg.dataset / 'results' / ('sweep_' + cfg.name + '.json'))}[/] "
                  f"(+ .csv), figure: {root / cfg.dataset / 'figures' / ('sweep_' + cfg.name + '.png')}")


@handle_errors
def tune_command(
    config: Path | None = typer.Option(None, "--config", help="TOML with a \\[tune] table and \\[tune.space]."),
    reward: str | None = typer.Option(None, "--reward", help="label-free or label."),
    samples: int | None = typer.Option(None, "--samples", help="Trials to sample (default 8)."),
    episodes: int | None = typer.Option(None, "--episodes", help="Episodes per trial (default 10,000)."),
    scheduler: str | None = typer.Option(None, "--scheduler", help="asha (early stopping) or random."),
    address: str | None = typer.Option(None, "--address", help="Ray cluster: auto or ray://host:10001."),
    dataset: str | None = typer.Option(None, "--dataset", help="Dataset folder under the cache."),
    wait: bool = WaitOption,
    cache: Path | None = CacheOption,
) -> None:
    """Search the DDQN hyperparameters (Ray Tune, ASHA) on the validation return; write the best as TOML."""
    if config is not None and not config.is_file():
        raise SchedcpError(f"--config {config}: no such file")
    cfg = set_options(load_tune_toml(config) if config is not None else TuneConfig(), {
        "reward": ("--reward", reward), "num_samples": ("--samples", samples), "episodes": ("--episodes", episodes),
        "scheduler": ("--scheduler", scheduler), "address": ("--address", address), "dataset": ("--dataset", dataset)})
    require_ray()
    s = run_tune(cfg, resolve_cache_root(cache), wait=wait, ray_log=STATE.debug,
                 on_wait=lambda m: console_err.print(m, highlight=False, markup=False))
    t = Table(title=f"schedcp tune {cfg.name}: {len(s['trials'])} trial(s), {cfg.scheduler}", title_justify="left")
    keys = list(cfg.space)
    for k in keys + ["episodes", "val return"]:
        t.add_column(k, justify="right")
    for tr in sorted(s["trials"], key=lambda x: -(x.get("val_return") or -1e9)):
        t.add_row(*[f"{tr['params'][k]:.4g}" if isinstance(tr["params"][k], float) else str(tr["params"][k])
                    for k in keys], str(tr.get("episodes", "-")),
                  "failed" if "error" in tr else f"{tr['val_return']:.3f}")
    console.print(t)
    console.print(f"best config: [bold]{shown(s['toml'])}[/]  (schedcp train --reward {cfg.reward} --config {shown(s['toml'])})")


def register(app: typer.Typer) -> None:
    app.command("sweep")(sweep_command)
    app.command("tune")(tune_command)
