"""The names an evaluation uses: its method groups and metrics, its artifacts' file names and finding them (shared
by the evaluation, its outputs and comparisons, its figures, the claims, the report and the demo)."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from ..scheduling.policies import BOUNDS, BUILTIN, ORACLE, PAPER_BASELINES, TEACHER

DEFAULT_METHODS = ("nearest", "round_robin", "max_rate", "random", "proportional_fair", "greedy",
                   *BOUNDS, ORACLE)
REFERENCES = (*BOUNDS, TEACHER, ORACLE)  # evaluated beside the schedulers, never one of them
SEARCHES = (TEACHER, ORACLE)  # the references that search schedules, in the order they run (last of all methods)
METRICS = ("ap50", "ap70", "rate_mbps", "loss_det", "loss_cls", "utility", "objects_detected", "cells_delivered")
AP_METRICS = {"ap50": 0.5, "ap70": 0.7}
HEURISTICS = tuple(BUILTIN)  # every built-in scheduler (the paper's baselines and ours)
PAIRWISE = (*PAPER_BASELINES, "greedy")  # references compared one by one as well as through the best of a group


def finite_or_none(x: float) -> float | None:
    """``x`` as a JSON number, rounded to 6 decimals, or None where it is NaN or infinite (JSON has no NaN)."""
    return None if not np.isfinite(x) else round(float(x), 6)


def finite_array(values: list[float | None]) -> np.ndarray:
    """JSON numbers (None for a missing value) as a float array with NaN for None (for the figure)."""
    return np.array([np.nan if v is None else v for v in values], np.float64)


def role_of(method: str, k: int) -> str:
    """The name a method is paired by across K: a default agent's K = 1 name (``schedcp_k2`` at K = 2 ->
    ``schedcp``), every other method its own."""
    suffix = f"_k{k}"
    return method[: -len(suffix)] if k > 1 and method.endswith(suffix) else method


def eval_suffix(interval_ms: float, split: str = "test", subchannels: int = 1) -> str:
    """``results/eval<suffix>.json``: none at the paper's 200 ms on the test split with one link per slot, ``_50ms``
    at 50 ms, ``_val`` / ``_train`` for the other splits (so a choice made on validation frames never replaces the
    study's results), ``_k2`` with 2 subchannels per slot (scheduling/subchannels.py)."""
    return (("" if split == "test" else f"_{split}") + ("" if subchannels == 1 else f"_k{subchannels}")
            + ("" if interval_ms == 200 else f"_{interval_ms:g}ms"))


def load_test_evaluations(results: Path) -> dict[float, dict]:
    """The test split's evaluations in ``results/``, keyed by sensor interval (ms): ``eval.json`` (200 ms) and
    ``eval_<interval>ms.json``; never ``eval_val*.json`` or another split's; unreadable files are skipped."""
    import json

    out: dict[float, dict] = {}
    for p in [results / "eval.json", *sorted(results.glob("eval_*ms.json"))]:
        if p.stem != "eval" and not _is_number(p.stem[5:-2]):
            continue
        try:
            ev = json.loads(p.read_text()) if p.is_file() else None
        except (OSError, ValueError):
            ev = None
        if isinstance(ev, dict) and ev.get("split", "test") == "test" and "interval_ms" in ev:
            out[float(ev["interval_ms"])] = ev
    return out


def _is_number(text: str) -> bool:
    try:
        float(text)
    except ValueError:
        return False
    return True
