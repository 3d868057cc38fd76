"""``schedcp eval --bandwidth 200-600kHz``: AP@0.5/0.7, rate, losses and utility of every method vs bandwidth."""

from __future__ import annotations

import csv
import io
from pathlib import Path
from typing import Optional

import typer
from rich.table import Table

from ..config import parse_bandwidths_khz, parse_duration_ms, resolve_cache_root
from ._common import CacheOption, console, handle_errors


def write_eval_outputs(summary: dict, ddir: Path) -> list[Path]:
    """results/eval[_<interval>].json + .csv and the figures; returns the paths written."""
    from ..io import atomic_path, write_json
    from ..evaluate import METRICS
    from ..plots import plot_eval

    suffix = "" if summary["interval_ms"] == 200 else f"_{summary['interval_ms']:g}ms"
    res = ddir / "results"
    paths = [write_json(res / f"eval{suffix}.json", summary)]
    buf = io.StringIO()
    w = csv.writer(buf)
    w.writerow(["method", "bandwidth_khz", "metric", "mean", "ci95", "seeds", "frames", "interval_ms"])
    for name, m in summary["methods"].items():
        for metric in METRICS:
            for bw, v, c in zip(summary["bandwidths_khz"], m[metric], m[f"{metric}_ci95"]):
                w.writerow([name, bw, metric, "" if v is None else v, "" if c is None else c, summary["seeds"],
                            summary["frames"], summary["interval_ms"]])
    with atomic_path(res / f"eval{suffix}.csv") as tmp:
        tmp.write_text(buf.getvalue())
    paths.append(res / f"eval{suffix}.csv")
    paths += plot_eval(summary, ddir / "figures")
    return paths


def render_eval(summary: dict) -> None:
    """One compact table per figure of merit: a row per method, a column per bandwidth, the best scheduler in bold."""
    bws = summary["bandwidths_khz"]
    k = summary["seeds"]
    for metric, title, fmt in (("ap50", "AP@0.5", "{:.3f}"), ("ap70", "AP@0.7", "{:.3f}"),
                               ("rate_mbps", "average rate (Mbps)", "{:.2f}")):
        t = Table(title=f"{title}: {summary['frames']} {summary.get('split', 'test')} frames, {k} seed(s)"
                        + (" (mean ± 95% CI)" if k > 1 else "") + f", {summary['interval_ms']:g} ms interval",
                  title_justify="left")
        t.add_column("method")
        for bw in bws:
            t.add_column(f"{bw:g} kHz", justify="right")
        best = []
        for b in range(len(bws)):
            vals = [m[metric][b] for n, m in summary["methods"].items()
                    if n not in ("full_collab", "no_collab") and m[metric][b] is not None]
            best.append(max(vals) if vals else None)
        for name, m in summary["methods"].items():
            cells = []
            for b in range(len(bws)):
                v, c = m[metric][b], m[f"{metric}_ci95"][b]
                if v is None:
                    cells.append("-")
                    continue
                txt = fmt.format(v) + (f"±{fmt.format(c)}" if k > 1 and c is not None else "")
                if metric != "rate_mbps" and best[b] is not None and name not in ("full_collab", "no_collab") \
                        and abs(v - best[b]) < 1e-12:
                    txt = f"[bold green]{txt}[/]"
                cells.append(txt)
            t.add_row(name, *cells)
        console.print(t)


def register(app: typer.Typer) -> None:
    @app.command("eval")
    @handle_errors
    def eval_cmd(
        bandwidth: str = typer.Option("200-600kHz", "--bandwidth", help="e.g. 200-600kHz, 300kHz, 0.2-0.6MHz, 200,300,600kHz."),
        step: float = typer.Option(100.0, "--step", help="Step of a bandwidth range, kHz."),
        methods: Optional[str] = typer.Option(None, "--methods", metavar="<method,...>", help="Comma-separated: built-in names, trained agent names, or a plug-in module:Class (NAME=module:Class names it)."),
        method_option: Optional[list[str]] = typer.Option(None, "--method-option", metavar="<name.key=value>", help="A keyword argument for method NAME (repeatable); VALUE is a TOML value or plain text, {seed} becomes the evaluation seed."),
        interval: str = typer.Option("200ms", "--interval", help="Sensor interval (a multiple of the 5 ms slot)."),
        frames: Optional[int] = typer.Option(None, "--frames", help="Evaluate on at most this many test frames."),
        seeds: int = typer.Option(1, "--seeds", help="Channel (and agent) seeds; K > 1 gives 95% confidence intervals."),
        dataset: str = typer.Option("synthetic-quick", "--dataset", help="Dataset folder under the cache."),
        bits_per_cell: Optional[float] = typer.Option(None, "--bits-per-cell", help="D: feature bits per BEV cell."),
        cache: Optional[Path] = CacheOption,
    ) -> None:
        """Evaluate every scheduler at every bandwidth on the test frames (paired channel draws)."""
        from ..evaluate import EvalConfig, run_eval
        from ..policies import parse_method_options
        from ..progress import RichProgress

        cfg = EvalConfig(dataset=dataset, bandwidths_khz=parse_bandwidths_khz(bandwidth, step),
                         methods=[m.strip() for m in methods.split(",") if m.strip()] if methods else None,
                         interval_ms=parse_duration_ms(interval), frames=frames, seeds=seeds,
                         method_options=parse_method_options(method_option))
        if bits_per_cell is not None:
            cfg.channel.bits_per_cell = bits_per_cell
        root = resolve_cache_root(cache)
        with RichProgress(console) as progress:
            result = run_eval(cfg, root, progress)
        render_eval(result.summary)
        paths = write_eval_outputs(result.summary, root / dataset)
        console.print(f"results: [bold]{paths[0]}[/], figures under {root / dataset / 'figures'}  "
                      f"({result.summary['elapsed_s']:.1f} s)")
