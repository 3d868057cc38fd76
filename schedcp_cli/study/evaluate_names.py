"""File names of an evaluation's artifacts (shared by the evaluation, its figures, the report and the demo)."""

from __future__ import annotations


def eval_suffix(interval_ms: float, split: str = "test") -> str:
    """``results/eval<suffix>.json``: none at the paper's 200 ms on the test split, ``_50ms`` at 50 ms, ``_val`` /
    ``_train`` for the other splits (so a choice made on validation frames never replaces the study's results)."""
    return ("" if split == "test" else f"_{split}") + ("" if interval_ms == 200 else f"_{interval_ms:g}ms")
