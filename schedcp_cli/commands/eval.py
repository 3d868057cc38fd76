"""``schedcp eval --bandwidth 200-600kHz``: AP@0.5/0.7, rate, losses and utility of every method vs bandwidth."""

from __future__ import annotations

from pathlib import Path

import typer
from rich.table import Table

from ..config import DEFAULT_BANDWIDTHS, parse_bandwidths_khz, parse_duration_ms, resolve_cache_root
from ..errors import SchedcpError
from ..progress import RichProgress
from ._common import (
    CacheOption,
    ConfigOption,
    WaitOption,
    console,
    console_err,
    figures_table,
    handle_errors,
    set_options,
    shown,
    stage_config,
)


def render_eval(summary: dict) -> None:
    """One compact table per figure of merit: a row per method, a column per bandwidth, the best scheduler in bold."""
    from ..study.evaluate_names import REFERENCES
    bws = summary["bandwidths_khz"]
    k = summary["seeds"]
    for u in summary.get("unfinished_agents", []):
        console_err.print(f"warning: agent {u['method']} seed {u['seed']} stopped at episode {u['episodes']:,} of "
                          f"{u['planned_episodes']:,} (a run killed or interrupted, not resumed): evaluated as it is; "
                          f"`schedcp train --name {u['method']} --resume` finishes it", style="yellow",
                          highlight=False, markup=False)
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
                    if n not in REFERENCES and m[metric][b] is not None]
            best.append(max(vals) if vals else None)
        for name, m in summary["methods"].items():
            cells = []
            for b in range(len(bws)):
                v, c = m[metric][b], m[f"{metric}_ci95"][b]
                if v is None:
                    cells.append("-")
                    continue
                txt = fmt.format(v) + (f"±{fmt.format(c)}" if k > 1 and c is not None else "")
                if metric != "rate_mbps" and best[b] is not None and name not in REFERENCES \
                        and abs(v - best[b]) < 1e-12:
                    txt = f"[bold green]{txt}[/]"
                cells.append(txt)
            t.add_row(name, *cells)
        console.print(t)
    render_paired(summary)


VERDICT_STYLE = {"better": "bold green", "worse": "red", "tie": "dim", "untested": "yellow"}


def render_paired(summary: dict) -> None:
    """Per AP metric: each scheduler's paired difference to the best paper baseline and to the best heuristic, with
    the verdict of its 95 % interval (eval.json's ``paired`` block has the intervals). Exploratory: the declared
    claims, adjusted together, are :func:`render_claims`'s."""
    from ..scheduling.policies import BOUNDS

    p = summary.get("paired")
    if not p:
        return
    bws = summary["bandwidths_khz"]
    bt = p["bootstrap"]

    def cell(row: dict) -> str:
        if row.get("verdict") is None:
            return "-"
        return f"{row['delta']:+.3f} [{VERDICT_STYLE[row['verdict']]}]{row['verdict']}[/]"

    for metric, title in (("ap50", "AP@0.5"), ("ap70", "AP@0.7")):
        t = Table(title=f"{title} paired difference vs the best paper baseline / vs the best heuristic (95% interval: "
                        f"{bt['scenes']} scenes resampled, between-seed variance added for trained methods; "
                        "better than a group = better than each member; exploratory, unadjusted)",
                  title_justify="left")
        t.add_column("method")
        for bw in bws:
            t.add_column(f"{bw:g} kHz", justify="right")
        for name, entry in p["methods"].items():
            if name in BOUNDS:
                continue
            rows = entry[metric]
            t.add_row(name, *[f"{cell(a)} / {cell(h)}" for a, h in zip(rows["best_paper_baseline"],
                                                                          rows["best_heuristic"], strict=True)])
        console.print(t)


OUTCOME_STYLE = {"holds": "bold green", "reversed": "red", "tie": "dim", "not measured": "dim",
                 "untested (1 seed)": "yellow"}


def render_claims(table: dict) -> None:
    """The declared claims measured so far, with their Holm-adjusted verdicts (``results/claims.json``)."""
    rows = [c for c in table["claims"] if c["measured"]]
    if not rows:
        return
    tally = table["tally"]
    untested = tally.get("untested (1 seed)", 0)
    t = figures_table(f"The paper's claims: {table['measured']} of {table['declared']} measured, Holm-adjusted at "
                      f"{table['level']:.0%} over all {table['declared']} (holds {tally['holds']}, tie "
                      f"{tally['tie']}, reversed {tally['reversed']}"
                      + (f", untested with one seed {untested}" if untested else "") + ")",
                      ("claim", "difference [95% interval]", "p adjusted", "verdict"), title_justify="left")
    for c in rows:
        t.add_row(c["text"], f"{c['delta']:+.3f} [{c['lo']:+.3f}, {c['hi']:+.3f}]", f"{c['p_adjusted']:.3g}",
                  f"[{OUTCOME_STYLE[c['outcome']]}]{c['outcome']}[/]")
    console.print(t)


def render_subchannel_gains(summary: dict) -> None:
    """AP@0.7 gain of each scheduler at each K over the smallest K, per bandwidth, coloured by its Holm-adjusted
    verdict (green better, red worse, dim a tie)."""
    bws = summary["bandwidths_khz"]
    t = Table(title=f"AP@0.70 gain over K = {summary['base_subchannels']} (Holm-adjusted: [green]better[/], "
                    f"[red]worse[/], [dim]tie[/])", pad_edge=False)
    t.add_column("method")
    t.add_column("K", justify="right")
    for bw in bws:
        t.add_column(f"{bw:g}", justify="right")
    rows: dict[tuple[int, str], list[str]] = {}
    style = {"better": "green", "worse": "red", "tie": "dim", "untested": "yellow"}
    for r in summary["gains"]:
        if r["metric"] != "ap70":
            continue
        cells = rows.setdefault((r["subchannels"], r["method"]), [""] * len(bws))
        cells[bws.index(r["bandwidth_khz"])] = "" if r["delta"] is None else \
            f"[{style[r['verdict']]}]{r['delta']:+.3f}[/]"
    for (k, m), cells in rows.items():
        t.add_row(m, str(k), *cells)
    console.print(t)
    console.print("columns: total bandwidth W in kHz", style="dim")


@handle_errors
def eval_command(
    bandwidth: str | None = typer.Option(None, "--bandwidth", help=f"e.g. 200-600kHz, 300kHz, 0.2-0.6MHz, 25,50,100,200-600kHz (default {DEFAULT_BANDWIDTHS}: the regime map)."),
    step: float = typer.Option(100.0, "--step", help="Step of a bandwidth range, kHz."),
    methods: str | None = typer.Option(None, "--methods", metavar="<method,...>", help="Comma-separated: built-in names, trained agent names, or a plug-in module:Class (NAME=module:Class names it)."),
    method_option: list[str] | None = typer.Option(None, "--method-option", metavar="<name.key=value>", help="A keyword argument for method NAME (repeatable); VALUE is a TOML value or plain text, {seed} becomes the evaluation seed."),
    interval: str | None = typer.Option(None, "--interval", help="Sensor interval (a multiple of the 5 ms slot; default 200ms)."),
    frames: int | None = typer.Option(None, "--frames", help="Evaluate on at most this many test frames."),
    seeds: int | None = typer.Option(None, "--seeds", help="Channel (and agent) seeds 0..K-1 (default 1); with K = 1 a trained method's verdicts are 'untested' (one training run says nothing of training variation), K >= 2 adds the between-seed variance."),
    first_seed: int | None = typer.Option(None, "--first-seed", help="Seeds first..first+K-1 (default 0): channel seed k meets agent seed k."),
    dataset: str | None = typer.Option(None, "--dataset", help="Dataset folder under the cache (default synthetic-quick)."),
    bits_per_cell: float | None = typer.Option(None, "--bits-per-cell", help="D: feature bits per BEV cell."),
    oracle_beam: int | None = typer.Option(None, "--oracle-beam", help="Beam width of the label-aware reference's (oracle's) schedule search (default 16)."),
    oracle_proxy: str | None = typer.Option(None, "--oracle-proxy", help="The label-aware reference's proxy of AP: scored (the default), localised or detected."),
    oracle_fp_weight: float | None = typer.Option(None, "--oracle-fp-weight", help="The label-aware reference's charge per background detection (default 0.1)."),
    split: str | None = typer.Option(None, "--split", help="Frames to evaluate: test (the study, the default), select (choosing between finished candidates), val or train."),
    agent_weights: str | None = typer.Option(None, "--agent-weights", help="Trained agents: best (highest validation return, the default) or final weights."),
    workers: int | None = typer.Option(None, "--workers", help="Processes for the seeds (0, the default: one per core, at most one per seed), each dealt an even share of the (seed, bandwidth) cells; results do not depend on it."),
    subchannels: str = typer.Option("1", "--subchannels", help="K subchannels of W/K per slot (default 1, the paper's one link per slot); a list such as 1,2,4 evaluates each K at equal total bandwidth and the gains over the smallest."),
    plugins_in_process: bool | None = typer.Option(None, "--plugins-in-process/--plugins-in-worker", help="Run plug-ins in this process (a debugger, an in-memory record); by default one from outside schedcp runs in a worker process, so that its threads, forks or exit cannot hang or end the command. Results are the same."),
    config: Path | None = ConfigOption,
    wait: bool = WaitOption,
    cache: Path | None = CacheOption,
) -> None:
    """Evaluate every scheduler at every bandwidth on the test frames (paired channel draws)."""
    from ..scheduling.policies import parse_method_options
    from ..scheduling.subchannels import parse_subchannels
    from ..study.evaluate import EvalConfig, run_eval
    from ..study.subchannel_study import run_subchannel_eval

    ks = parse_subchannels(subchannels)
    if methods is not None and not [m for m in methods.split(",") if m.strip()]:
        raise SchedcpError(f"--methods '{methods}': no method given")
    cfg = set_options(stage_config(EvalConfig(), config, "eval"), {
        "dataset": ("--dataset", dataset),
        "bandwidths_khz": ("--bandwidth", None if bandwidth is None else parse_bandwidths_khz(bandwidth, step)),
        "methods": ("--methods", [m.strip() for m in methods.split(",") if m.strip()] if methods else None),
        "method_options": ("--method-option", parse_method_options(method_option) if method_option else None),
        "interval_ms": ("--interval", None if interval is None else parse_duration_ms(interval, "--interval")),
        "frames": ("--frames", frames), "seeds": ("--seeds", seeds), "first_seed": ("--first-seed", first_seed),
        "channel.bits_per_cell": ("--bits-per-cell", bits_per_cell),
        "oracle.beam_width": ("--oracle-beam", oracle_beam), "oracle.proxy": ("--oracle-proxy", oracle_proxy),
        "oracle.fp_weight": ("--oracle-fp-weight", oracle_fp_weight), "split": ("--split", split),
        "agent_weights": ("--agent-weights", agent_weights), "workers": ("--workers", workers),
        "plugins_in_process": ("--plugins-in-process", plugins_in_process)})
    root = resolve_cache_root(cache)
    if len(ks) > 1:
        with RichProgress(console) as progress:
            results, summary, paths = run_subchannel_eval(cfg, ks, root, progress, wait=wait,
                                                          on_wait=lambda m: console_err.print(m, highlight=False, markup=False))
        for k, res in results.items():
            console.print(f"[bold]K = {k}[/] subchannel(s) per slot: {shown(res.paths[0])}", highlight=False)
            render_eval(res.summary)
        render_subchannel_gains(summary)
        console.print(f"results: [bold]{shown(paths[0])}[/], figure {shown(paths[1])}")
        return
    set_options(cfg, {"subchannels": ("--subchannels", ks[0])})
    with RichProgress(console) as progress:
        result = run_eval(cfg, root, progress, wait=wait, on_wait=lambda m: console_err.print(m, highlight=False, markup=False))
    render_eval(result.summary)
    claims = next((p for p in result.paths if p.name == "claims.json"), None)
    if claims is not None:
        import json

        render_claims(json.loads(claims.read_text()))
    console.print(f"results: [bold]{shown(result.paths[0])}[/], figures under {shown(root / cfg.dataset / 'figures')}  "
                  f"({result.summary['elapsed_s']:.1f} s)")


def register(app: typer.Typer) -> None:
    app.command("eval")(eval_command)
