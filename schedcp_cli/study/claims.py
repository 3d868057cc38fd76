"""The paper's claims, declared before any result is read, with Holm-Bonferroni adjusted verdicts over that family.

``schedcp eval`` makes several hundred paired comparisons per evaluation; read as independent claims, some would be
"better" by chance alone. The claims below are the paper's own (Section IV-B, Fig. 7 and Fig. 10), fixed here and not
chosen from the results: every other comparison in ``eval.json`` is marked exploratory. After each test-split
evaluation, :func:`write_claims_table` reads every declared claim's row from the evaluations on disk (the 200 ms
``eval.json`` and the short-interval ``eval_<interval>ms.json``), adjusts the p-values of the whole declared family
together (Holm, statsmodels), and writes ``results/claims.json``, which the report reads.

The declared family:

- Fig. 7, "SchedCP-wl and SchedCP generally outperform baselines in terms of both AP@0.50 and AP@0.70": SchedCP and
  SchedCP-wl against each of Nearest, RR and Max Rate, at each of the paper's bandwidths (200-600 kHz), both metrics.
- Section IV-B, "the perceptual performance gap between the Max Rate and SchedCP method becomes even larger in high
  bandwidth regimes": SchedCP's lead over Max Rate at 600 kHz minus that at 200 kHz, both metrics.
- Fig. 10, "SchedCP-wl still demonstrates performance improvement over the baseline methods" at 20, 50 and 100 ms:
  SchedCP-wl against each paper baseline at 300 kHz (the paper's training bandwidth), both metrics.

A second family, declared before the test evaluation of the SchedCP+ it is about and adjusted on its own
(``schedcp_plus`` in ``claims.json``): the shipped label-free SchedCP+ (method ``schedcp_plus``, one agent for the
grid) against the best heuristic on AP@0.7, **better** at 25, 50 and 100 kHz (where bandwidth binds) and **no
worse** at 200-600 kHz. A "no worse" claim fails only where the adjusted verdict is "worse" (it is reported with
its interval's lower end, so a tie of low power can be seen for what it is).

Each family is fixed: it is its declared list, whatever has been evaluated. A claim that no evaluation on disk
measures enters the Holm adjustment with p = 1 and is shown as "not measured"; so is a claim measured on a trained
method with one seed, whose interval cannot cover training variation ("untested (1 seed)"). A claim **holds** where
its adjusted p-value is below 1 - level and the difference is positive, is **reversed** where it is below and
negative, and is a **tie** otherwise.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

from ..io import write_json
from ..paths import DatasetDir
from .evaluate_names import load_test_evaluations
from .significance import LEVEL, holm_adjust

PAPER_BANDWIDTHS_KHZ = (200.0, 300.0, 400.0, 500.0, 600.0)
PAPER_BASELINE_NAMES = ("nearest", "round_robin", "max_rate")
SHORT_INTERVALS_MS = (20.0, 50.0, 100.0)
FIG10_BANDWIDTH_KHZ = 300.0
MAIN_INTERVAL_MS = 200.0
METRIC_LABELS = {"ap50": "AP@0.5", "ap70": "AP@0.7"}
NAMES = {"schedcp": "SchedCP", "schedcp_wl": "SchedCP-wl", "nearest": "Nearest", "round_robin": "RR",
         "max_rate": "Max Rate"}
OUTCOME = {"better": "holds", "tie": "tie", "worse": "reversed"}
NO_WORSE_OUTCOME = {"better": "holds", "tie": "holds", "worse": "reversed"}  # a "no worse" claim fails only if worse
PLUS_METHOD = "schedcp_plus"
PLUS_BETTER_KHZ = (25.0, 50.0, 100.0)
BEST_HEURISTIC = "best_heuristic"
UNTESTED_OUTCOME = "untested (1 seed)"  # a trained method evaluated with one seed: no claim holds or fails on it


@dataclass(frozen=True)
class Claim:
    id: str
    text: str
    method: str
    vs: str
    metric: str
    bandwidth_khz: float
    interval_ms: float = MAIN_INTERVAL_MS
    kind: str = "pairwise"  # "gap_growth" (the lead at 600 kHz minus the lead at 200 kHz), "no_worse"


def declared_claims() -> list[Claim]:
    """The family, in a fixed order (module docstring)."""
    out: list[Claim] = []
    for m in ("schedcp", "schedcp_wl"):
        for ref in PAPER_BASELINE_NAMES:
            for bw in PAPER_BANDWIDTHS_KHZ:
                for metric, label in METRIC_LABELS.items():
                    out.append(Claim(f"fig7/{m}>{ref}/{bw:g}kHz/{metric}",
                                     f"{NAMES[m]} beats {NAMES[ref]} at {bw:g} kHz ({label})", m, ref, metric, bw))
    for metric, label in METRIC_LABELS.items():
        out.append(Claim(f"gap/schedcp>max_rate/200-600kHz/{metric}",
                         f"SchedCP's lead over Max Rate grows from 200 to 600 kHz ({label})", "schedcp", "max_rate",
                         metric, 600.0, kind="gap_growth"))
    for iv in SHORT_INTERVALS_MS:
        for ref in PAPER_BASELINE_NAMES:
            for metric, label in METRIC_LABELS.items():
                out.append(Claim(f"fig10/schedcp_wl>{ref}/{iv:g}ms/{metric}",
                                 f"SchedCP-wl beats {NAMES[ref]} at {iv:g} ms, {FIG10_BANDWIDTH_KHZ:g} kHz ({label})",
                                 "schedcp_wl", ref, metric, FIG10_BANDWIDTH_KHZ, iv))
    return out


def declared_plus_claims() -> list[Claim]:
    """The SchedCP+ family, in a fixed order (module docstring)."""
    out = [Claim(f"plus/{PLUS_METHOD}>{BEST_HEURISTIC}/{bw:g}kHz/ap70",
                 f"SchedCP+ beats the best heuristic at {bw:g} kHz (AP@0.7)", PLUS_METHOD, BEST_HEURISTIC, "ap70", bw)
           for bw in PLUS_BETTER_KHZ]
    out += [Claim(f"plus/{PLUS_METHOD}>={BEST_HEURISTIC}/{bw:g}kHz/ap70",
                  f"SchedCP+ is no worse than the best heuristic at {bw:g} kHz (AP@0.7)", PLUS_METHOD, BEST_HEURISTIC,
                  "ap70", bw, kind="no_worse") for bw in PAPER_BANDWIDTHS_KHZ]
    return out


def claim_id(method: str, vs: str, metric: str, bandwidth_khz: float, interval_ms: float,
             kind: str = "pairwise") -> str | None:
    """The id of the declared claim this comparison is, or None (exploratory); a "no worse" claim is a pairwise
    comparison's row."""
    for c in (*_CLAIMS, *_PLUS_CLAIMS):
        if (c.method, c.vs, c.metric, "pairwise" if c.kind == "no_worse" else c.kind) == (method, vs, metric, kind) \
                and \
                abs(c.bandwidth_khz - bandwidth_khz) < 1e-9 and abs(c.interval_ms - interval_ms) < 1e-9:
            return c.id
    return None


def _row_of(ev: dict, c: Claim) -> dict | None:
    """The paired row of ``eval.json`` that measures claim ``c``, or None."""
    paired = ev.get("paired") or {}
    if c.kind == "gap_growth":
        return (((paired.get("gap_growth") or {}).get("methods") or {}).get(c.method) or {}).get(c.metric, {}).get(c.vs)
    rows = (((paired.get("methods") or {}).get(c.method) or {}).get(c.metric) or {}).get(c.vs)
    if not rows:
        return None
    return next((r for r in rows if r.get("bandwidth_khz") is not None
                 and abs(r["bandwidth_khz"] - c.bandwidth_khz) < 1e-9), None)


def claims_table(evaluations: dict[float, dict], level: float = LEVEL) -> dict[str, Any]:
    """The paper's family (:func:`family_table`), with the SchedCP+ family under ``schedcp_plus``."""
    return {**family_table(_CLAIMS, evaluations, level), "schedcp_plus": family_table(_PLUS_CLAIMS, evaluations, level)}


def family_table(claims: list[Claim], evaluations: dict[float, dict], level: float = LEVEL) -> dict[str, Any]:
    """Every claim of a declared family with its measurement (from the evaluation at its interval, keyed by
    interval in ms) and its Holm-adjusted verdict over the whole family.

    The family is the declared list, always, never the claims that happen to be measured: a claim without a row
    (its evaluation not run, a method not evaluated) or whose row has no verdict (a trained method with one seed,
    ``untested``) enters with p = 1, so what was run cannot change another claim's adjusted p-value."""
    rows: list[dict[str, Any]] = []
    for c in claims:
        ev = evaluations.get(c.interval_ms)
        row = _row_of(ev, c) if ev else None
        entry: dict[str, Any] = {**asdict(c), "measured": bool(row and row.get("delta") is not None)}
        if entry["measured"]:
            assert row is not None  # measured only with a row
            entry.update({k: row.get(k) for k in ("delta", "lo", "hi", "p", "kind", "seed_variance")})
            entry["kind_of_method"] = entry.pop("kind")
            entry["kind"] = c.kind
            entry["unadjusted_verdict"] = row["verdict"]
            entry["source"] = _source_name(c.interval_ms)
        entry["tested"] = bool(entry["measured"] and entry.get("p") is not None)
        rows.append(entry)
    reject, adjusted = holm_adjust([r["p"] if r["tested"] else 1.0 for r in rows], level)
    for r, rej, pa in zip(rows, reject, adjusted, strict=True):
        r["p_adjusted"] = float(f"{float(pa):.4g}")
        if r["tested"]:
            r["verdict"] = ("better" if r["delta"] > 0 else "worse") if rej else "tie"
            r["outcome"] = (NO_WORSE_OUTCOME if r["kind"] == "no_worse" else OUTCOME)[r["verdict"]]
        else:
            r["verdict"] = None
            r["outcome"] = UNTESTED_OUTCOME if r["measured"] else "not measured"
    tally = {k: sum(1 for r in rows if r["outcome"] == k) for k in (*OUTCOME.values(), UNTESTED_OUTCOME,
                                                                      "not measured")}
    return {"level": level, "adjustment": "holm (statsmodels.stats.multitest.multipletests)",
            "family": "declared: every claim of the family in study/claims.py, an unmeasured or untested one "
                      "with p = 1",
            "family_ids": [r["id"] for r in rows],
            "declared": len(rows), "measured": sum(1 for r in rows if r["measured"]),
            "tested": sum(1 for r in rows if r["tested"]), "tally": tally,
            "sources": {f"{iv:g}": _source_name(iv) for iv in sorted(evaluations)}, "claims": rows}


def _source_name(interval_ms: float) -> str:
    return "eval.json" if abs(interval_ms - MAIN_INTERVAL_MS) < 1e-9 else f"eval_{interval_ms:g}ms.json"


def write_claims_table(d: DatasetDir) -> list[Path]:
    """``results/claims.json`` from the test evaluations on disk, under its own lock (evaluations at several
    intervals may finish at once); nothing when there is no test evaluation."""
    out = d.result("claims")
    with d.lock("claims", out, wait=True):  # a short wait for another evaluation finishing at once
        evaluations = load_test_evaluations(d.results)
        if not evaluations:
            return []
        return [write_json(out, claims_table(evaluations))]


_CLAIMS = declared_claims()
_PLUS_CLAIMS = declared_plus_claims()
