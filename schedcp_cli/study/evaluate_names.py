"""File names of an evaluation's artifacts, and finding them (shared by the evaluation, its figures, the claims, the
report and the demo)."""

from __future__ import annotations

from pathlib import Path


def eval_suffix(interval_ms: float, split: str = "test") -> str:
    """``results/eval<suffix>.json``: none at the paper's 200 ms on the test split, ``_50ms`` at 50 ms, ``_val`` /
    ``_train`` for the other splits (so a choice made on validation frames never replaces the study's results)."""
    return ("" if split == "test" else f"_{split}") + ("" if interval_ms == 200 else f"_{interval_ms:g}ms")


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
