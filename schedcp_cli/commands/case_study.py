"""``schedcp case-study``: the paper's occlusion case study (Figs. 11-13, Table V) on one channel draw."""

from __future__ import annotations

from pathlib import Path

import typer
from rich.table import Table

from ..config import parse_bandwidths_khz, parse_duration_ms, resolve_cache_root
from ..progress import RichProgress
from ..scheduling.subchannels import subchannel_agent_name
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

RICH_COLOURS = ["white", "red", "blue", "green", "magenta", "yellow", "cyan"]
SHADES = " ▁▂▃▄▅▆▇"


def slot_grid(summary: dict, method: str) -> Table:
    """A row per collaborator, a column per slot: the scheduled one marked █ (with K > 1 subchannels: the number it
    took, █ for all K), else its link's rate as a shade."""
    e = summary["methods"][method]
    rates = summary["rates_mbps"]
    top = max(max(r) for r in rates) or 1.0
    labels = summary["agents"][1:]
    k = int(summary["config"].get("subchannels", 1))
    counts = e["subchannel_counts"] if k > 1 else [[int(a == j) for j in range(len(labels))] for a in e["actions"]]
    per_collaborator = e["subchannel_slots_per_collaborator"] if k > 1 else e["slots_per_collaborator"]
    marks = "█ scheduled" if k == 1 else f"1..{k - 1} subchannels taken, █ all {k}"
    t = Table(title=f"{method}: decisions per {summary['config']['slot_ms']:g} ms slot "
                    f"({marks}; otherwise the link's rate, ▁ low to ▇ high)", title_justify="left")
    t.add_column("collaborator")
    t.add_column("slots 1.." + str(len(counts)), no_wrap=True)
    t.add_column("slots" if k == 1 else "subchannel-slots", justify="right")
    t.add_column("remaining conf. (start → end)", justify="right")
    for j, name in enumerate(labels):
        colour = RICH_COLOURS[(j + 1) % len(RICH_COLOURS)]
        cells = []
        for s, row in enumerate(counts):
            if row[j]:
                cells.append(f"[bold {colour}]{'█' if row[j] == k else row[j]}[/]")
            else:
                level = int(round(rates[s][j] / top * (len(SHADES) - 2))) + 1 if rates[s][j] > 0 else 0
                cells.append(f"[dim]{SHADES[min(level, len(SHADES) - 1)]}[/]")
        rem = e["remaining_confidence"]
        t.add_row(f"[{colour}]{name}[/]", "".join(cells), str(per_collaborator[name]),
                  f"{rem[0][j]:.1f} → {rem[-1][j]:.1f}")
    return t


def methods_table(summary: dict) -> Table:
    hidden = summary["hidden"]
    t = Table(title=f"{summary['source']}: {len(hidden)} vehicles hidden from the ego "
                    f"({', '.join(h['name'] + ' seen by ' + '/'.join(h['seen_by']) for h in hidden) or 'none'})",
              title_justify="left")
    for col in ("method", "hidden found", "AP@0.5", "AP@0.7", "rate (Mbps)", "first", "slots per collaborator"):
        t.add_column(col, justify="left" if col in ("method", "first", "slots per collaborator") else "right",
                     no_wrap=True)
    for m, e in summary["methods"].items():
        fmt = lambda v: "-" if v is None else f"{v:.3f}"  # noqa: E731
        per = e.get("slots_per_collaborator", e.get("subchannel_slots_per_collaborator"))
        t.add_row(m, f"{e['hidden_recovered_count']}/{e['hidden_total']}", fmt(e["ap50"]), fmt(e["ap70"]),
                  "-" if e.get("rate_mbps") is None else f"{e['rate_mbps']:.2f}", e.get("first_scheduled", "-"),
                  " ".join(f"{k}:{v}" for k, v in per.items()) if per else "-")
    return t


@handle_errors
def case_study_command(
    frame: int | None = typer.Option(None, "--frame", help="Replay this frame of the dataset's frames.h5 instead of the occlusion scene."),
    keyframe: int | None = typer.Option(None, "--keyframe", help="Keyframe of the occlusion scene (0, the default, 1, 2)."),
    bandwidth: str | None = typer.Option(None, "--bandwidth", help="Channel bandwidth (Table V: 200 kHz, the default)."),
    interval: str | None = typer.Option(None, "--interval", help="Sensor interval (default 200ms: 40 slots of 5 ms)."),
    subchannels: int | None = typer.Option(None, "--subchannels", help="K subchannels of W/K per slot (default 1, the paper's one link per slot); K > 1 writes case_study_k<K>.json."),
    methods: str | None = typer.Option(None, "--methods", help="Comma-separated methods (default: trained agents and the baselines)."),
    seed: int | None = typer.Option(None, "--seed", help="Channel seed (default 0)."),
    agent_seed: int | None = typer.Option(None, "--agent-seed", help="Which trained seed of each learned agent (default 0)."),
    score_threshold: float | None = typer.Option(None, "--score-threshold", help="Detections drawn and counted at or above this score (default 0.5)."),
    dataset: str | None = typer.Option(None, "--dataset", help="Dataset whose detector and agents are replayed (default synthetic-quick)."),
    config: Path | None = ConfigOption,
    wait: bool = WaitOption,
    cache: Path | None = CacheOption,
) -> None:
    """Replay the occlusion case study slot by slot for every method (Figs. 11-13)."""
    from ..study.case_study import CaseStudyConfig, run_case_study

    bw = None if bandwidth is None else \
        parse_bandwidths_khz(bandwidth, count=1, expected="the case study takes one bandwidth")[0]
    cfg = set_options(stage_config(CaseStudyConfig(), config, "case-study"), {
        "dataset": ("--dataset", dataset), "frame": ("--frame", frame), "keyframe": ("--keyframe", keyframe),
        "bandwidth_khz": ("--bandwidth", bw),
        "interval_ms": ("--interval", None if interval is None else parse_duration_ms(interval, "--interval")),
        "seed": ("--seed", seed), "agent_seed": ("--agent-seed", agent_seed),
        "methods": ("--methods", [m.strip() for m in methods.split(",") if m.strip()] if methods else None),
        "score_threshold": ("--score-threshold", score_threshold), "subchannels": ("--subchannels", subchannels)})
    subchannels = cfg.subchannels
    root = resolve_cache_root(cache)
    with RichProgress(console) as progress:
        result = run_case_study(cfg, root, progress, wait=wait,
                                on_wait=lambda m: console_err.print(m, highlight=False, markup=False))
    s = result.summary
    learned = [subchannel_agent_name(m, subchannels) for m in ("schedcp", "schedcp_wl")
               if subchannel_agent_name(m, subchannels) in s["methods"]]
    scheduled = [m for m, e in s["methods"].items() if "actions" in e or "subchannel_counts" in e]
    for m in learned or scheduled[:1]:
        console.print(slot_grid(s, m))
    console.print(methods_table(s))
    paths = result.paths
    console.print(f"results: [bold]{shown(paths[0])}[/], figures: {shown(', '.join(str(p) for p in paths[1:]))}")


def register(app: typer.Typer) -> None:
    app.command("case-study")(case_study_command)
