"""``schedcp report``: every result of the study in ``cache/<dataset>/report.md`` and a self-contained HTML page.

It only reads what the other stages wrote (``results/*.json``, ``figures/*.png``, ``agents/*/curve.json``), puts
each figure and table beside the paper's own numbers where the paper states them, and derives every sentence of the
reading from the numbers (nothing here is a fixed conclusion). A stage that has not run is listed with the command
that produces it.
"""

from __future__ import annotations

import base64
import contextlib
import html
import itertools
import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from ..errors import CacheError
from ..io import atomic_path, check_no_links, record_describes_detector, sha256_file
from ..paths import DatasetDir
from .evaluate_names import REFERENCES
from .provenance import agent_stale_reason, stale_reason

# The paper's stated numbers (V2X-Sim, DiscoNet backbone), for side-by-side reading only.
PAPER_RATES_MBPS = {  # Table IV
    "nearest": [3.82, 5.56, 7.25, 8.92, 10.54], "round_robin": [3.31, 4.80, 6.24, 7.65, 9.03],
    "max_rate": [4.05, 5.90, 7.72, 9.50, 11.23], "schedcp": [3.75, 5.45, 7.13, 8.77, 10.38],
    "schedcp_wl": [3.62, 5.28, 6.89, 8.48, 10.03]}
PAPER_RATE_BANDWIDTHS = [200.0, 300.0, 400.0, 500.0, 600.0]
PAPER_CLAIMS = [  # Section IV-B, at 300 kHz: (method, baseline, AP@0.5 gain %, AP@0.7 gain %)
    ("schedcp", "nearest", 12.9, 16.3), ("schedcp_wl", "max_rate", 2.9, 4.0)]
PAPER_ORDER = ["schedcp_wl", "schedcp", "max_rate", "round_robin", "nearest"]
NAMES = {"schedcp": "SchedCP", "schedcp_wl": "SchedCP-wl", "schedcp_plus": "SchedCP+", "schedcp_wl_plus": "SchedCP-wl+",
         "schedcp_plus_teacher": "SchedCP+ (teacher term)",
         "max_rate": "Max Rate", "round_robin": "RR",
         "nearest": "Nearest", "nearest_any": "Nearest (RSU incl.)", "random": "Random",
         "proportional_fair": "Prop. fair", "greedy": "Greedy",
         "no_collab": "No collab.", "full_collab": "Full collab.", "oracle": "Label-aware reference",
         "teacher": "Label-free reference"}


@dataclass
class Report:
    blocks: list[tuple]
    base: Path | None = None  # the dataset folder: a figure embedded from it may not pass through a link

    def h(self, level: int, text: str) -> None:
        self.blocks.append(("h", level, text))

    def p(self, text: str) -> None:
        self.blocks.append(("p", text))

    def table(self, header: list[str], rows: list[list[str]]) -> None:
        self.blocks.append(("table", header, rows))

    def img(self, path: Path, caption: str, record: dict | None = None) -> None:
        """A figure; with ``record`` (the JSON that lists the figures its run drew by content), only the figure that
        run drew: another is named as stale instead of shown."""
        if self.base is not None:  # a link would embed (and share) a file from outside the cache
            check_no_links(path, self.base)
        drawn = (record or {}).get("figures") if isinstance(record, dict) else None
        if isinstance(drawn, dict) and path.name in drawn and path.is_file():
            if sha256_file(path) != drawn[path.name]:
                self.blocks.append(("p", f"*(figure not shown: {path.name} was drawn by another run than the one "
                                         "these tables come from (stopped before it finished?); rerun the stage)*"))
                return
        if path.is_file():
            self.blocks.append(("img", path, caption))
        else:
            self.blocks.append(("p", f"*(figure missing: {path.name})*"))

    def markdown(self, base: Path) -> str:
        out = []
        for b in self.blocks:
            if b[0] == "h":
                out.append("#" * b[1] + " " + b[2])
            elif b[0] == "p":
                out.append(b[1])
            elif b[0] == "table":
                out.append("| " + " | ".join(b[1]) + " |")
                out.append("|" + "---|" * len(b[1]))
                out += ["| " + " | ".join(r) + " |" for r in b[2]]
            elif b[0] == "img":
                out.append(f"![{b[2]}]({_rel(b[1], base)})\n\n*{b[2]}*")
            out.append("")
        return "\n".join(out)

    def html(self, title: str) -> str:
        body = []
        for b in self.blocks:
            if b[0] == "h":
                body.append(f"<h{b[1]}>{html.escape(b[2])}</h{b[1]}>")
            elif b[0] == "p":
                body.append(f"<p>{_inline(b[1])}</p>")
            elif b[0] == "table":
                head = "".join(f"<th>{_inline(c)}</th>" for c in b[1])
                rows = "".join("<tr>" + "".join(f"<td>{_inline(c)}</td>" for c in r) + "</tr>" for r in b[2])
                body.append(f"<table><thead><tr>{head}</tr></thead><tbody>{rows}</tbody></table>")
            elif b[0] == "img":
                data = base64.b64encode(b[1].read_bytes()).decode()  # img() refused links when it was added
                body.append(f"<figure><img src=\"data:image/png;base64,{data}\" alt=\"{html.escape(b[2])}\">"
                            f"<figcaption>{_inline(b[2])}</figcaption></figure>")
        css = ("body{font-family:system-ui,sans-serif;max-width:1000px;margin:2em auto;padding:0 1em;color:#222}"
               "table{border-collapse:collapse;margin:1em 0;font-size:0.9em}td,th{border:1px solid #ccc;"
               "padding:3px 8px;text-align:right}th{background:#f3f3f3}td:first-child{text-align:left}"
               "img{max-width:100%}figcaption{font-size:0.85em;color:#555}code{background:#f3f3f3;padding:0 3px}")
        return (f"<!DOCTYPE html><html><head><meta charset=\"utf-8\"><title>{html.escape(title)}</title>"
                f"<style>{css}</style></head><body>{''.join(body)}</body></html>")


def _inline(text: str) -> str:
    """Escape, then the two markdown inlines the report uses: `code` and **bold**."""
    import re

    t = html.escape(text)
    t = re.sub(r"`([^`]+)`", r"<code>\1</code>", t)
    t = re.sub(r"\*\*([^*]+)\*\*", r"<b>\1</b>", t)
    return re.sub(r"\*([^*]+)\*", r"<i>\1</i>", t)


def _rel(path: Path, base: Path) -> str:
    try:
        return str(path.resolve().relative_to(base.resolve()))
    except ValueError:
        return str(path)


def _load(path: Path) -> dict[str, Any] | None:
    if not path.is_file():
        return None
    try:
        value = json.loads(path.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError, RecursionError):
        raise CacheError(f"{path}: not valid JSON", hint="rerun the stage that writes it") from None
    if not isinstance(value, dict):
        raise CacheError(f"{path}: not a schedcp record (a JSON object was expected, not {type(value).__name__})",
                         hint="rerun the stage that writes it, or delete the file")
    return value


def _load_listed(path: Path) -> dict[str, Any]:
    """:func:`_load` of a path a glob listed. Gone since (or not a file), it is the TypeError the section's first
    read of None raised before this check, which :func:`_reading` reports as a record of an unexpected shape."""
    rec = _load(path)
    if rec is None:
        raise TypeError(f"{path.name}: not a file")
    return rec


@contextlib.contextmanager
def _reading(*paths: Path):
    """A section of the report built from ``paths``: a record of an unexpected shape (a key missing, a value of
    the wrong type) is a one-line error naming them, never a traceback."""
    try:
        yield
    except (KeyError, TypeError, AttributeError, ValueError, IndexError) as exc:
        names = " or ".join(str(p) for p in paths)
        raise CacheError(f"{names}: a record of an unexpected shape ({type(exc).__name__}: {exc})",
                         hint="rerun the stage that writes it, or delete the file") from None


def _f(v: Any, nd: int = 3) -> str:
    return "-" if v is None else f"{v:.{nd}f}"


def _mci(m: dict, key: str, b: int, nd: int = 3) -> str:
    v, c = m[key][b], (m.get(f"{key}_ci95") or [None] * len(m[key]))[b]
    if v is None:
        return "-"
    return f"{v:.{nd}f}" + (f" ± {c:.{nd}f}" if c else "")


def _bw_index(summary: dict, bw: float) -> int | None:
    for i, b in enumerate(summary["bandwidths_khz"]):
        if abs(b - bw) < 1e-9:
            return i
    return None


def _gain(a: float | None, b: float | None) -> tuple[str, str]:
    if a is None or b is None or b == 0:
        return "-", "-"
    return f"{100 * (a - b) / b:+.1f}%", f"{a - b:+.3f}"


# --------------------------------------------------------------------------------------------------------------------
def build_report(ddir: Path) -> Report:
    """Assemble the report's blocks from the artifacts under ``ddir`` (cache/<dataset>)."""
    r = Report([], base=ddir)
    res, fig = ddir / "results", ddir / "figures"
    pre, pt, ev = _load(res / "preprocess.json"), _load(res / "pretrain.json"), _load(res / "eval.json")
    stale_pretrain = False
    if pt:
        stale_pretrain = not record_describes_detector(pt, ddir / "detector" / "detector.pt")
    demo = _load(res / "demo.json")
    stale_eval = _stale_features(ddir, ev)
    if stale_eval:  # computed on features that are no longer the dataset's: never shown as current
        ev = None
    r.h(1, f"SchedCP study on `{ddir.name}`")
    r.p("Every number below was measured by this toolkit on this dataset; the paper's numbers (V2X-Sim, DiscoNet) "
        "are given beside ours where the paper states them. Reproduction is *in kind*: our world, detector and "
        "channel differ from the paper's, so trends are comparable, absolute values are not.")
    _demo_section(r, res, demo)

    # ---- verdicts first
    with _reading(res / "eval.json", res / "claims.json"):
        r.h(2, "The paper's claims on this data")
        if stale_eval:
            r.p(f"**Stale:** {stale_eval}")
        else:
            _verdict_section(r, ddir, ev)

    _setup_section(r, res, pre, pt, stale_pretrain)

    _convergence_section(r, ddir)

    # ---- Fig. 7-9, Table IV
    with _reading(res / "eval.json", res / "claims.json"):
        r.h(2, "AP vs bandwidth (Fig. 7), losses (Fig. 8), utility (Fig. 9), rates (Table IV)")
        if ev:
            _eval_section(r, ev, fig, _load(res / "claims.json"))
        elif stale_eval:
            r.p(f"**Stale:** {stale_eval}")
        else:
            r.p("Not run yet: `schedcp eval --bandwidth 200-600kHz`.")

    # ---- Fig. 10
    with _reading(res / "intervals.json"):
        r.h(2, "Short sensor intervals (Fig. 10)")
        _interval_section(r, ddir)

    # ---- K subchannels per slot (schedcp eval --subchannels 1,2,4), when it ran
    with _reading(res / "subchannels.json"):
        sub = _load(res / "subchannels.json")
        if sub:
            r.h(2, "More than one link per slot: K subchannels (not in the paper)")
            _subchannel_section(r, sub, fig / "subchannels.png")

    _observations_part(r, res, fig)  # Table I
    _sweeps_part(r, res, fig)
    _case_study_part(r, res, fig)
    return r


def _observations_part(r: Report, res: Path, fig: Path) -> None:
    """Table I (Observations 2 and 3), one block per ``results/observations*.json`` (a stale one named, not shown)."""
    with _reading(*res.glob("observations*.json")):
        r.h(2, "Observations 2 and 3 (Table I)")
        obs = sorted(res.glob("observations*.json"))
        if obs:
            for path in obs:
                record = _load_listed(path)
                why = _stale(res.parent, record, f"results/{path.name}", "schedcp observations")
                if why:
                    r.p(f"**Stale:** {why}")
                else:
                    _observation_section(r, record, fig / f"{path.stem}.png")
        else:
            r.p("Not run yet: `schedcp observations`.")


def _sweeps_part(r: Report, res: Path, fig: Path) -> None:
    """Every ``schedcp sweep`` that ran, when any did."""
    with _reading(*res.glob("sweep_*.json")):
        sweeps = sorted(res.glob("sweep_*.json"))
        if sweeps:
            r.h(2, "Sweeps (`schedcp sweep`)")
            for path in sweeps:
                _sweep_section(r, _load_listed(path), fig / f"{path.stem}.png")


def _case_study_part(r: Report, res: Path, fig: Path) -> None:
    """The case study (Figs. 11-13, Table V)."""
    with _reading(res / "case_study.json"):
        r.h(2, "Case study (Figs. 11-13, Table V)")
        cs = _load(res / "case_study.json")
        why = _stale(res.parent, cs, "results/case_study.json", "schedcp case-study")
        if why:
            r.p(f"**Stale:** {why}")
        elif cs:
            _case_section(r, cs, fig)
        else:
            r.p("Not run yet: `schedcp case-study`.")


def _demo_section(r: Report, res: Path, demo: dict | None) -> None:
    """The demo's stage table: seconds per stage in the last run and what computing each took."""
    with _reading(res / "demo.json"):
        if demo:
            r.p(f"`schedcp demo` ({demo.get('seeds')} training seeds, {demo.get('jobs', 1)} job(s) at a time): seconds "
                "per stage in the last run, and what computing each stage took when it last ran.")
            r.table(["stage", "status", "seconds (last run)", "seconds to compute"],
                    [[s["stage"], s["status"], _f(s["seconds"], 1), _f(s.get("computed_s"), 1)]
                     for s in demo.get("stages", [])]
                    + [["total (wall clock of the last run; sum over stages)", "", _f(demo.get("total_s"), 1),
                        _f(demo.get("computed_total_s"), 1)]])
            budget, computed = demo.get("budget_s"), demo.get("computed_total_s")
            if budget and computed is not None:
                r.p(f"Against the {budget / 60:g}-minute budget of the quick study: computing every stage took "
                    f"{computed / 60:.1f} minutes, " + ("within it." if computed <= budget else
                                                        f"{(computed - budget) / 60:.1f} minutes over it."))


def _setup_section(r: Report, res: Path, pre: dict | None, pt: dict | None, stale_pretrain: bool) -> None:
    """Data and detector: the frames per split, the occlusion statistics, the detector's AP per reception mode."""
    with _reading(res / "preprocess.json", res / "pretrain.json"):
        r.h(2, "Data and detector")
        if pre:
            fr = pre.get("frames", {})
            r.p(f"Frames: train {fr.get('train', '-')}, val {fr.get('val', '-')}, test {fr.get('test', '-')}, "
                f"select {fr.get('select', '-')}; "
                f"collaborators {max(len(pre.get('agents') or []) - 1, 0) or '-'}; "
                f"GT vehicles hidden from the ego: {_f(pre.get('ego_occluded_fraction'))} of those visible to someone, "
                f"of which a collaborator sees {_f(pre.get('collaborator_recovered_fraction'))}.")
        else:
            r.p("Not run yet: `schedcp preprocess`.")
        if pt and stale_pretrain:
            r.p("**Stale:** `results/pretrain.json` describes another detector than `detector/detector.pt` (a pretrain "
                "stopped before it finished?); its AP is not shown. Rerun `schedcp pretrain`.")
        elif pt:
            rows = [[k, _f(pt["ap50"].get(k)), _f(pt["ap70"].get(k))] for k in pt.get("ap50", {})]
            r.table(["reception", "AP@0.5", "AP@0.7"], rows)
        else:
            r.p("Not run yet: `schedcp pretrain`.")


def _convergence_section(r: Report, ddir: Path) -> None:
    """Fig. 6: each agent's validation curve and its final validation return over seeds."""
    with _reading(ddir / "agents"):
        r.h(2, "Convergence (Fig. 6)")
        agents = sorted(p for p in (ddir / "agents").glob("*") if p.is_dir()) if (ddir / "agents").is_dir() else []
        if agents:
            rows = []
            d = DatasetDir(ddir.parent, ddir.name)
            for a in agents:
                loaded = [_load(c) for c in sorted(a.glob("seed_*/curve.json"))]
                curves = [c for c in loaded if c and c.get("val_return")]
                if not curves:
                    continue
                why = agent_stale_reason(d, a)
                if why:  # trained on features the dataset no longer has: named, not shown as current
                    r.p(f"**Stale:** {why}")
                    continue
                finals = [c["val_return"][-1] for c in curves]
                rows.append([a.name, curves[0].get("reward", "-"), str(len(curves)), str(curves[0]["episodes"][-1]),
                             f"{sum(finals) / len(finals):.3f}"])
                r.img(a / "figures" / "return_curve.png", f"Fig. 6: validation return of {a.name} every 100 episodes")
            r.table(["agent", "reward", "seeds", "episodes", "final validation return (mean)"], rows)
        else:
            r.p("Not run yet: `schedcp train --reward label-free` and `--reward label`.")


def _stale(ddir: Path, record: dict | None, what: str, command: str) -> str | None:
    """Why ``record`` (``what``, written by ``command``) no longer describes the cache, or None
    (:func:`~schedcp_cli.study.provenance.stale_reason`: the frames, features, detector or an agent it read changed)."""
    why = stale_reason(DatasetDir(ddir.parent, ddir.name), record, what)
    return f"{why}; not shown. Rerun `{command}`." if why else None


def _stale_features(ddir: Path, record: dict | None) -> str | None:
    """Why ``record`` (``results/eval.json``) is stale, or None: any input it was computed from (frames, detector,
    features, an agent's weights) changed since (:func:`~schedcp_cli.study.provenance.stale_reason`)."""
    why = stale_reason(DatasetDir(ddir.parent, ddir.name), record, "results/eval.json")
    return f"{why}; its tables and verdicts are not shown. Rerun `schedcp eval`." if why else None


def _eval_section(r: Report, ev: dict, fig: Path, claims: dict | None = None) -> None:
    bws = ev["bandwidths_khz"]
    ms = ev["methods"]
    r.p(f"{ev['frames']} test frames, {ev['seeds']} seed(s) (each seed: its own channel draw and, for learned "
        f"agents, its own training seed); mean ± 95% Student-t interval; interval {ev['interval_ms']:g} ms.")
    unfinished = ev.get("unfinished_agents") or []
    if unfinished:
        r.p("**Unfinished training:** " + "; ".join(
            f"{NAMES.get(u['method'], u['method'])} seed {u['seed']} stopped at episode {u['episodes']:,} of "
            f"{u['planned_episodes']:,}" for u in unfinished) + ". These agents are evaluated as they are; "
            "`schedcp train --resume` finishes them.")
    for metric, label in (("ap50", "AP@0.5"), ("ap70", "AP@0.7")):
        r.table([label] + [f"{b:g} kHz" for b in bws],
                [[NAMES.get(m, m)] + [_mci(e, metric, b) for b in range(len(bws))] for m, e in ms.items()])
    r.img(fig / "ap_vs_bandwidth.png", "Fig. 7: AP@0.5 and AP@0.7 vs bandwidth", ev)
    if "gain_vs_bandwidth.png" in ((ev or {}).get("figures") or {}):  # drawn where there are references or agents
        r.img(fig / "gain_vs_bandwidth.png", "Gain over the best heuristic: the references and the learned agents", ev)
    _label_free_section(r, ev)
    # the paper's claims at 300 kHz
    b300 = _bw_index(ev, 300.0)
    rows = []
    for m, base, p50, p70 in PAPER_CLAIMS:
        if b300 is None or m not in ms or base not in ms:
            rows.append([f"{NAMES[m]} vs {NAMES[base]}", f"+{p50}% / +{p70}%", "not measured", "-"])
            continue
        g50, d50 = _gain(ms[m]["ap50"][b300], ms[base]["ap50"][b300])
        g70, d70 = _gain(ms[m]["ap70"][b300], ms[base]["ap70"][b300])
        paired = [_claim_cell(claims, _paired_row(ev, m, metric, base, b300)) for metric in ("ap50", "ap70")]
        rows.append([f"{NAMES[m]} vs {NAMES[base]}", f"+{p50}% / +{p70}%", f"{g50} / {g70}", f"{d50} / {d70}",
                     " / ".join(paired)])
    r.table(["at 300 kHz", "paper (AP@0.5 / AP@0.7)", "ours, relative", "ours, AP points",
             "paired 95% interval, Holm-adjusted verdict (AP@0.5 / AP@0.7)"], rows)
    _paired_section(r, ev)
    # the paper's ordering, checked per bandwidth
    order_rows = []
    for b, bw in enumerate(bws):
        present = [m for m in PAPER_ORDER if m in ms and ms[m]["ap70"][b] is not None]
        ranked = sorted(present, key=lambda m: -ms[m]["ap70"][b])
        sched = [m for m, e in ms.items() if m not in REFERENCES
                 and e["ap70"][b] is not None]
        best = max(sched, key=lambda m: ms[m]["ap70"][b]) if sched else None
        text = NAMES.get(ranked[0], ranked[0]) if ranked else "-"
        for prev, m in itertools.pairwise(ranked):
            text += (" = " if abs(ms[prev]["ap70"][b] - ms[m]["ap70"][b]) < 5e-4 else " > ") + NAMES.get(m, m)
        order_rows.append([f"{bw:g} kHz", text,
                           "yes" if ranked == present else "no",
                           "-" if best is None else NAMES.get(best, best or "-")])
    r.table(["bandwidth", "our order by AP@0.7 (paper's methods)", "same as paper's", "best scheduler overall"],
            order_rows)
    r.p("Paper's order: " + " ≥ ".join(NAMES[m] for m in PAPER_ORDER) + " (Fig. 7, roughly).")
    r.img(fig / "losses_vs_bandwidth.png", "Fig. 8: detection and classification loss vs bandwidth", ev)
    r.img(fig / "utility_vs_bandwidth.png", "Fig. 9: label-free utility vs bandwidth", ev)
    rows = []
    for m in ms:
        if all(v is None for v in ms[m]["rate_mbps"]):
            continue
        ours = [_mci(ms[m], "rate_mbps", b, 2) for b in range(len(bws))]
        paper = []
        for bw in bws:
            pv = PAPER_RATES_MBPS.get(m)
            idx = next((i for i, x in enumerate(PAPER_RATE_BANDWIDTHS) if abs(x - bw) < 1e-9), None)
            paper.append(f"{pv[idx]:.2f}" if pv and idx is not None else "-")
        rows.append([NAMES.get(m, m)] + [f"{o} ({p})" for o, p in zip(ours, paper, strict=True)])
    r.table(["Mbps: ours (paper)"] + [f"{b:g} kHz" for b in bws], rows)
    if ev["bandwidths_khz"]:
        rank = sorted([m for m in ms if m in PAPER_RATES_MBPS and ms[m]["rate_mbps"][0] is not None],
                      key=lambda m: -ms[m]["rate_mbps"][0])
        r.p(f"Rate order at {bws[0]:g} kHz, ours: " + " > ".join(NAMES[m] for m in rank) + "; paper's (Table IV): "
            "Max Rate > Nearest > SchedCP > SchedCP-wl > RR.")
    r.img(fig / "rate_vs_bandwidth.png", "Table IV as a plot: average rate of the scheduled links", ev)


def _verdict_section(r: Report, ddir: Path, ev: dict | None) -> None:
    """The declared claims of the paper (``results/claims.json``): the measurement and the Holm-adjusted verdict of
    each, then the reference's headroom and any cell where a method's AP exceeds the reference's."""
    table = _load(ddir / "results" / "claims.json")
    if not table or not table.get("measured"):
        r.p("Not measured yet: `schedcp eval` (with the trained agents) writes `results/claims.json`, the paper's "
            "claims with their adjusted verdicts.")
        return
    bt = (ev or {}).get("paired", {}).get("bootstrap", {})
    tally = table["tally"]
    seeds = bt.get("seeds", "-")
    untested = tally.get("untested (1 seed)", 0)
    r.p(f"The paper's claims, declared in advance (`study/claims.py`): {table['declared']} comparisons, of which "
        f"{table['measured']} are measured here. Each is the paired difference in AP on the same test frames and "
        f"channel draws, mean over {seeds} seed(s), with a 95% interval that resamples the "
        f"{bt.get('scenes', '-')} test scenes"
        + (" and adds the between-seed variance where a method is trained" if seeds != 1 else
           "; with one seed a trained method's interval covers that one training run only, so no claim on it holds "
           "or fails (untested)")
        + ". Verdicts are Holm-adjusted over the whole declared family (a claim not measured, or untested, enters "
          "with p = 1; the intervals shown are not adjusted): **holds** where the adjusted p-value is below 0.05 and "
          "the difference positive, **reversed** where it is below and negative, **tie** otherwise. Tally: holds "
        f"{tally['holds']}, tie {tally['tie']}, reversed {tally['reversed']}"
        + (f", untested (1 seed) {untested}" if untested else "") + ". Every other comparison in this report is "
        "exploratory (unadjusted).")
    rows = []
    for c in table["claims"]:
        if not c["measured"]:
            continue
        p = "-" if c.get("p") is None else f"{c['p']:.2g}"
        rows.append([c["text"], f"{c['delta']:+.3f} [{c['lo']:+.3f}, {c['hi']:+.3f}]", p,
                     f"{c['p_adjusted']:.2g}", f"**{c['outcome']}**" if c["outcome"] == "holds" else c["outcome"]])
    r.table(["claim", "difference [95% interval]", "p", "p (Holm)", "verdict"], rows)
    missing = [c for c in table["claims"] if not c["measured"]]
    if missing:
        r.p(f"Not measured ({len(missing)}, each in the family with p = 1): "
            + "; ".join(sorted({_missing_reason(c) for c in missing})) + ".")
    _plus_family_section(r, table.get("schedcp_plus"))
    head = (ev or {}).get("headroom")
    if head:
        cells = []
        for metric, label in (("ap50", "AP@0.5"), ("ap70", "AP@0.7")):
            cells.append(label + ": " + ", ".join(
                f"{row['bandwidth_khz']:g} kHz {row['delta']:+.3f}" for row in head[metric]
                if row.get("delta") is not None))
        r.p("Headroom (the label-aware reference minus the best heuristic, in AP points; what a scheduler with labels "
            "could still gain on this data): " + "; ".join(cells) + ".")
    _exceeded_section(r, ev)


def _plus_family_section(r: Report, fam: dict | None) -> None:
    """The SchedCP+ family of ``claims.json`` (declared before its test evaluation, adjusted on its own)."""
    if not fam or not fam.get("measured"):
        return
    t = fam["tally"]
    r.p(f"SchedCP+'s own claims, declared before its test evaluation (`study/claims.py`) and Holm-adjusted as a "
        f"family of their own ({fam['declared']} claims, {fam['measured']} measured): better than the best heuristic "
        "at 25, 50 and 100 kHz, no worse from 200 kHz (a no-worse claim fails only where the adjusted verdict is "
        f"worse; its interval's lower end shows how much worse it could be). Tally: holds {t['holds']}, tie "
        f"{t['tie']}, reversed {t['reversed']}.")
    rows = [[c["text"], f"{c['delta']:+.3f} [{c['lo']:+.3f}, {c['hi']:+.3f}]",
             "-" if c.get("p") is None else f"{c['p']:.2g}", f"{c['p_adjusted']:.2g}",
             f"**{c['outcome']}**" if c["outcome"] == "holds" else c["outcome"]]
            for c in fam["claims"] if c["measured"]]
    r.table(["claim", "difference [95% interval]", "p", "p (Holm, this family)", "verdict"], rows)


def _label_free_section(r: Report, ev: dict | None) -> None:
    """The label-free reference (``teacher``): its gain over the best heuristic and its share of the label-aware
    reference's headroom, and the figure of every reference's and agent's gain."""
    teacher = (ev or {}).get("teacher")
    if not teacher:
        return
    cells = []
    for metric, label in (("ap50", "AP@0.5"), ("ap70", "AP@0.7")):
        shares = {row["bandwidth_khz"]: row["share"] for row in teacher.get("share_of_headroom", {}).get(metric, [])}
        cells.append(label + ": " + ", ".join(
            f"{row['bandwidth_khz']:g} kHz {row['delta']:+.3f} ({row['verdict']}"
            + (f", {shares[row['bandwidth_khz']]:.2f} of the headroom" if shares.get(row["bandwidth_khz"]) is not None
               and shares[row["bandwidth_khz"]] > 0 else "") + ")"
            for row in teacher["headroom"][metric] if row.get("delta") is not None))
    r.p("The label-free reference (the same search with full collaboration's detections in place of the labels; it "
        "knows the channel in advance, reads no label) against the best heuristic, and its share of the label-aware "
        "reference's headroom: " + "; ".join(cells) + ".")


def _missing_reason(c: dict) -> str:
    where = "eval.json" if c["interval_ms"] == 200 else f"eval_{c['interval_ms']:g}ms.json"
    return f"{NAMES.get(c['method'], c['method'])} vs {NAMES.get(c['vs'], c['vs'])} in {where}"


def _exceeded_section(r: Report, ev: dict | None) -> None:
    """Cells where a scheduler's AP exceeds the label-aware reference's (which bounds every method on its proxy,
    not on AP)."""
    if not ev or "oracle" not in ev.get("methods", {}):
        return
    cells = ev.get("reference_exceeded") or []
    if not cells:
        r.p("No scheduler's mean AP exceeds the label-aware reference's at any bandwidth of this evaluation.")
        return
    r.p("The label-aware reference is at least every evaluated method on its own proxy (their schedules are among "
        "its candidates), not on AP. Cells where a scheduler's mean AP exceeds it: " + "; ".join(
            f"{NAMES.get(c['method'], c['method'])} at {c['bandwidth_khz']:g} kHz, "
            f"{'AP@0.5' if c['metric'] == 'ap50' else 'AP@0.7'} {c['ap']:.3f} vs {c['reference_ap']:.3f} "
            f"({c['seeds_above']} of {c['seeds']} seeds)" for c in cells) + ".")


def _claim_cell(claims: dict | None, row: dict | None) -> str:
    """A declared claim's paired row with its adjusted outcome from ``claims.json`` (never the unadjusted verdict)."""
    if not row or row.get("verdict") is None:
        return "-"
    outcome = next((c["outcome"] for c in (claims or {}).get("claims", []) if c["id"] == row.get("claim")), None)
    return f"{row['delta']:+.3f} [{row['lo']:+.3f}, {row['hi']:+.3f}] " + (
        f"**{outcome}**" if outcome else "(not in claims.json: rerun `schedcp eval`)")


def _paired_row(ev: dict, method: str, metric: str, reference: str, b: int | None) -> dict | None:
    """The paired comparison of ``method`` with ``reference`` (a method or a best-of group) at bandwidth index b."""
    if b is None:
        return None
    rows = (((ev.get("paired") or {}).get("methods") or {}).get(method) or {}).get(metric, {}).get(reference)
    return rows[b] if rows else None


def _paired_cell(row: dict | None, with_vs: bool = True) -> str:
    if not row or row.get("verdict") is None:
        return "-"
    vs = f" vs {NAMES.get(row['vs'], row['vs'])}" if with_vs and row.get("vs") else ""
    return f"{row['delta']:+.3f} [{row['lo']:+.3f}, {row['hi']:+.3f}] **{row['verdict']}**{vs}"


def _paired_section(r: Report, ev: dict) -> None:
    """Every scheduler against the best paper baseline and the best heuristic, with paired intervals."""
    p = ev.get("paired")
    if not p:
        r.p("No paired comparisons in this eval.json (it predates them): rerun `schedcp eval`.")
        return
    bts = p["bootstrap"]
    bws = ev["bandwidths_khz"]
    r.p(f"Exploratory, unadjusted: paired differences in AP, the mean over seeds of AP(method) - AP(reference), on "
        f"the same test frames and channel draws, with a 95% interval from {bts['replicates']} bootstrap replicates "
        f"of the {bts['scenes']} test scenes (the between-seed variance of the {bts['seeds']} seed(s) added where a "
        "method is trained). A method is **better** than a group only where it is better than each member, "
        "**worse** where it is worse than at least one (Bonferroni over the members), and a **tie** otherwise; "
        "\"vs\" names the member with the highest mean AP.")
    sched = [m for m in ev["methods"] if m not in ("no_collab", "full_collab")]
    for ref, label in (("best_paper_baseline", "best of Nearest / RR / Max Rate"),
                       ("best_heuristic", "best heuristic (every built-in scheduler)")):
        for metric, mlabel in (("ap50", "AP@0.5"), ("ap70", "AP@0.7")):
            rows = [[NAMES.get(m, m)] + [_paired_cell(_paired_row(ev, m, metric, ref, b)) for b in range(len(bws))]
                    for m in sched]
            r.table([f"{mlabel} vs {label}"] + [f"{b:g} kHz" for b in bws], rows)
    trained = [m for m, kind in (p.get("kinds") or {}).items() if kind == "trained"]
    pairs = [(a, b) for i, a in enumerate(trained) for b in trained[i + 1:]]
    if pairs:
        r.p("Trained methods against each other (exploratory): the paired difference and, in parentheses, the "
            "probability of improvement over seeds as rliable defines it (the chance that a seed of the first beats "
            "a seed of the second).")
        for metric, mlabel in (("ap50", "AP@0.5"), ("ap70", "AP@0.7")):
            rows = []
            for a, b in pairs:
                cells = []
                for row in (p["methods"][a][metric].get(b) or []):
                    poi = row.get("probability_of_improvement")
                    cells.append(_paired_cell(row, with_vs=False) + ("" if poi is None else f" ({poi:.2f})"))
                rows.append([f"{NAMES.get(a, a)} vs {NAMES.get(b, b)}"] + cells)
            r.table([mlabel] + [f"{b:g} kHz" for b in bws], rows)


def _interval_section(r: Report, ddir: Path) -> None:
    """Fig. 10 from ``results/intervals.json``, which ``schedcp eval`` writes once two sensor intervals are
    evaluated."""
    table = _load(ddir / "results" / "intervals.json")
    if not table:
        r.p("Not run yet: `schedcp eval --interval 20ms` (and 50ms, 100ms).")
        return
    bw = table["bandwidth_khz"]
    intervals = table["intervals_ms"]
    for metric, label in (("ap50", "AP@0.5"), ("ap70", "AP@0.7")):
        rows = [[NAMES.get(m, m)] + [_mci(e, metric, i) for i in range(len(intervals))]
                for m, e in table["methods"].items()]
        r.table([f"{label} at {bw:g} kHz"] + [f"{iv:g} ms" for iv in intervals], rows)
    r.img(ddir / "figures" / "ap_vs_interval.png", f"Fig. 10: AP vs sensor interval at {bw:g} kHz")


def _subchannel_section(r: Report, s: dict, figure: Path) -> None:
    """``results/subchannels.json``: AP@0.7 at each K, each scheduler's gain over the smallest K with its
    Holm-adjusted verdict, and the learned agents against the best heuristic at each K."""
    bws = s["bandwidths_khz"]
    base = s["base_subchannels"]
    r.p(f"The total bandwidth W split into K subchannels of W/K, each slot every subchannel to one collaborator "
        f"(docs/scheduling.md, \"Subchannels\"); {s['frames']} {s['split']} frames, {s['seeds']} seed(s). "
        f"Gains are paired (same frames, channel draws and scene resamples) against the same scheduler at "
        f"K = {base}, Holm-adjusted over all {len(s['gains'])} of them; '=' marks a tie.")
    head = [f"AP@0.7 at K = {k}" for k in s["subchannels"]]
    for k, label in zip(s["subchannels"], head, strict=True):
        rows = [[NAMES.get(m, m)] + [_f(v) for v in e["ap70"]] for m, e in s["ap"][str(k)].items()]
        r.table([label] + [f"{b:g} kHz" for b in bws], rows)
    gains: dict[tuple[int, str], list[str]] = {}
    for g in s["gains"]:
        if g["metric"] == "ap70":
            cells = gains.setdefault((g["subchannels"], g["method"]), ["-"] * len(bws))
            mark = {"better": "better", "worse": "worse", "tie": "=", "untested": "untested"}[g["verdict"]]
            cells[bws.index(g["bandwidth_khz"])] = f"{_f(g['delta'])} {mark}"
    r.table([f"AP@0.7 gain over K = {base}"] + [f"{b:g} kHz" for b in bws],
            [[f"{NAMES.get(m, m)} (K = {k})"] + cells for (k, m), cells in gains.items()])
    learned: dict[tuple[int, str], list[str]] = {}
    for row in s["learned_vs_best_heuristic"]:
        if row["metric"] == "ap70":
            cells = learned.setdefault((row["subchannels"], row["method"]), ["-"] * len(bws))
            cells[bws.index(row["bandwidth_khz"])] = f"{_f(row['delta'])} {row['verdict']} (vs {row['vs']})"
    if learned:
        r.table(["learned agent vs the best heuristic at its K, AP@0.7 (Holm)"] + [f"{b:g} kHz" for b in bws],
                [[f"{NAMES.get(m, m)} (K = {k})"] + cells for (k, m), cells in learned.items()])
    r.img(figure, "AP@0.7 vs total bandwidth at each K, and the gain over the smallest K", s)


def _observation_section(r: Report, s: dict, figure: Path) -> None:
    t2f, vio, paper = s["true_to_false"], s["violation"], s["paper"]
    r.p(f"{s['frames']} {s['split']} frames of `{s['frames_from']}` scored with `{s['dataset']}`'s detector "
        f"({s['mode']}), zeta = {s['zeta']:g}. Estimator: every arrival order of n collaborators, per BEV cell "
        "(docs/paper-map.md).")
    r.table(["collaborators"] + [str(n) for n in t2f["collaborators"]],
            [["True-to-False, ours: false at any later step (%)"] + [_f(v, 2) for v in t2f["probability_pct"]],
             ["  per step, P(false at step k+1 given true at k) (%)"] + [_f(v, 2) for v in t2f["per_step_pct"]],
             ["  object cells only (%)"] + [_f(v, 2) for v in t2f["object_cells_pct"]],
             ["paper (%)"] + [_f(paper["true_to_false_pct"].get(str(n)), 2) for n in t2f["collaborators"]]])
    r.table(["threshold xi"] + [f"{x:g}" for x in vio["xi"]],
            [["violation, ours (%)"] + [_f(v, 2) for v in vio["probability_pct"]],
             ["  of all changes (%)"] + [_f(v, 2) for v in vio["unconditional_pct"]],
             ["paper (%)"] + [_f(paper["violation_pct"].get(str(x)), 2) for x in vio["xi"]]])
    def trend(values: list) -> str:
        v = [x for x in values if x is not None]
        if len(v) < 2:
            return "-"
        steps = list(itertools.pairwise(v))
        return ("falls" if all(b < a for a, b in steps) else
                "rises" if all(b > a for a, b in steps) else "is not monotonic")

    ns = t2f["collaborators"]
    if len(ns) >= 2:
        r.p(f"From {ns[0]} to {ns[-1]} collaborators our any-later-step rate {trend(t2f['probability_pct'])} "
            f"({_f(t2f['probability_pct'][0], 2)}% to {_f(t2f['probability_pct'][-1], 2)}%: a longer chain has more "
            f"chances to break) and the per-step rate {trend(t2f['per_step_pct'])} "
            f"({_f(t2f['per_step_pct'][0], 2)}% to {_f(t2f['per_step_pct'][-1], 2)}%); the paper's falls, "
            "0.80% to 0.71%, and does not say which of the two it counts. Both stay around 1% or below, as "
            "Observation 2 needs.")
    r.img(figure, "Table I: ours beside the paper's")


def _sweep_section(r: Report, s: dict, figure: Path) -> None:
    r.h(3, f"sweep `{s['sweep']}`")
    r.p(f"{s['finished']} of {s['trials']} trial(s) finished; grid: "
        + ", ".join(f"`{k}` = {v}" for k, v in s["grid"].items())
        + "; mean ± 95% interval over `train.seed` per group.")
    keys = s["group_by"]
    rows = [[", ".join(f"{k.split('.', 1)[1]}={g[k]}" for k in keys) or "all", f"{g['bandwidth_khz']:g}",
             f"{g['interval_ms']:g}", str(g["n"]), _gmci(g, "ap50"), _gmci(g, "ap70")] for g in s["groups"]]
    r.table(["group", "kHz", "ms", "seeds", "AP@0.5", "AP@0.7"], rows)
    r.img(figure, f"sweep {s['sweep']}: AP vs bandwidth per group")


def _gmci(g: dict, key: str) -> str:
    v, c = g.get(key), g.get(f"{key}_ci95")
    return "-" if v is None else f"{v:.3f}" + (f" ± {c:.3f}" if c else "")


def _case_section(r: Report, cs: dict, fig: Path) -> None:
    c = cs["config"]
    r.p(f"{cs['source']}: {c['collaborators']} collaborators, {c['bandwidth_khz']:g} kHz, {c['slot_ms']:g} ms "
        f"slots, {c['slots']} slots (Table V), channel seed {c['seed']}. Hidden from the ego: "
        + (", ".join(f"{h['name']} (seen by {'/'.join(h['seen_by'])})" for h in cs["hidden"]) or "none") + ".")
    r.img(fig / "case_study_scene.png", "Fig. 11: the scene in bird's-eye view; red: vehicles the ego cannot see", cs)
    r.img(fig / "case_study_slots.png", "Fig. 12: per-slot rates, remaining confidence and decisions", cs)
    rows = []
    for m, e in cs["methods"].items():
        rd = e.get("reading") or {}
        at = e.get("hidden_recovered_at_score") or {}
        rows.append([NAMES.get(m, m), f"{e['hidden_recovered_count']}/{e['hidden_total']}",
                     " / ".join(str(v) for v in at.values()) or "-", _f(e["ap50"]),
                     _f(e["ap70"]), e.get("first_scheduled", "-"),
                     " ".join(f"{k}:{v}" for k, v in (e.get("slots_per_collaborator") or {}).items()) or "-",
                     _f(rd.get("agrees_with_richest_while_high"), 2), _f(rd.get("agrees_with_max_rate_while_low"), 2)])
    score_levels = (next(iter(cs["methods"].values())).get("hidden_recovered_at_score") or {}).keys()
    r.table(["method", f"hidden found (score >= {c['score_threshold']:g})",
             "found at score >= " + " / ".join(score_levels),
             "AP@0.5", "AP@0.7", "first", "slots", "richest while semantics high",
             "best link once low"], rows)
    r.img(fig / "case_study_detections.png", "Fig. 13: final detections of each method against GT", cs)
    main = next((m for m in ("schedcp", "schedcp_wl") if m in cs["methods"]), None)
    if main:
        e = cs["methods"][main]
        rd = e["reading"]
        holders: dict[str, int] = {}  # collaborator: hidden vehicles it sees
        for h in cs["hidden"]:
            for a in h["seen_by"]:
                holders[a] = holders.get(a, 0) + 1
        top = max(holders, key=holders.__getitem__) if holders else "-"
        base = [m for m in ("nearest", "round_robin", "max_rate") if m in cs["methods"]]
        best_base = max((cs["methods"][m]["hidden_recovered_count"] for m in base), default=None)
        phases = e.get("phases") or []
        runs = "; ".join(f"slots {p['from_slot']}-{p['to_slot']}: {p['collaborator']} (link #{p['rate_rank']}, "
                         f"remaining confidence #{p['remaining_rank']})" for p in phases[:8])
        low = rd.get("agrees_with_max_rate_while_low")
        low_txt = (f"once it is low it picks the best link in {_f(low, 2)} of the slots" if low is not None else
                   "the remaining confidence never falls below 10% of its start within the interval, so there is "
                   "no rate-only phase")
        r.p(f"Reading ({NAMES[main]}): {runs}{' ...' if len(phases) > 8 else ''}. The collaborator that sees most "
            f"hidden vehicles is {top} ({holders.get(top, 0)} of {len(cs['hidden'])}). While the remaining "
            f"confidence is high it picks the richest collaborator in {_f(rd['agrees_with_richest_while_high'], 2)} "
            f"of the slots; {low_txt}. It finds {e['hidden_recovered_count']} of {e['hidden_total']} hidden "
            f"vehicles at score >= {c['score_threshold']:g}; the best of Nearest / RR / Max Rate finds {best_base}. "
            "The paper: CAV3 first (the car behind it), then mostly CAV1 (it sees all six), rate-driven once the "
            "confidence is low; SchedCP finds all targets, the baselines part of them.")


def write_report(ddir: Path) -> tuple[Path, Path]:
    """Write report.md and report.html under ``ddir`` atomically, as a pair; returns both paths."""
    if not ddir.is_dir():
        raise CacheError(f"{ddir}: no such dataset in the cache", hint="run `schedcp demo` or the stages first")
    rep = build_report(ddir)
    md, page = ddir / "report.md", ddir / "report.html"
    # both written in full before either is renamed into place: a run stopped while writing leaves the previous
    # pair; only the two renames themselves lie between the old pair and the new one
    with atomic_path(md) as tmp_md, atomic_path(page) as tmp_page:
        tmp_md.write_text(rep.markdown(ddir))
        tmp_page.write_text(rep.html(f"SchedCP study: {ddir.name}"))
    return md, page
