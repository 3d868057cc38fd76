"""The evaluation's outputs: eval.json's body (:func:`eval_summary`), its CSV and figures (:func:`write_eval_outputs`),
and Fig. 10's table of AP over sensor intervals (:func:`interval_table`)."""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from ..io import atomic_path, committed_together, sha256_file, write_json, written
from ..paths import DatasetDir
from .evaluate_names import AP_METRICS, METRICS, eval_suffix, finite_or_none, load_test_evaluations

if TYPE_CHECKING:
    from .eval_config import EvalConfig


def mean_ci95(values: np.ndarray) -> tuple[float, float]:
    """Mean and the half-width of a 95% Student-t confidence interval (0 for one value)."""
    v = np.asarray(values, dtype=np.float64)
    v = v[np.isfinite(v)]
    if len(v) == 0:
        return float("nan"), float("nan")
    if len(v) == 1:
        return float(v[0]), 0.0
    from scipy.stats import t

    return float(v.mean()), float(t.ppf(0.975, len(v) - 1) * v.std(ddof=1) / np.sqrt(len(v)))


def eval_summary(cfg: EvalConfig, methods: list[str], per_seed: dict, paired: dict, scene_intervals: dict,
                 n_frames: int, scenes: int, features_name: str) -> dict[str, Any]:
    """eval.json's body: the run's settings and, per method, each metric's mean and 95 % interval over seeds per
    bandwidth and the AP interval over what varies; with the paired verdicts."""
    summary: dict[str, Any] = {
        "dataset": cfg.dataset, "bandwidths_khz": list(cfg.bandwidths_khz), "interval_ms": cfg.interval_ms,
        "frames": n_frames, "scenes": scenes, "seeds": cfg.seeds,
        "first_seed": cfg.first_seed, "split": cfg.split, "agent_weights": cfg.agent_weights,
        "features_path": features_name, "bits_per_cell": cfg.channel.bits_per_cell, "methods": {},
    }
    if cfg.subchannels != 1:  # K subchannels per slot (absent: 1, the paper's one link per slot)
        summary["subchannels"] = cfg.subchannels
    for m in methods:
        entry: dict[str, Any] = {}
        for k in METRICS:
            stats = [mean_ci95(per_seed[m][k][:, b]) for b in range(len(cfg.bandwidths_khz))]
            entry[k] = [finite_or_none(s[0]) for s in stats]
            entry[f"{k}_ci95"] = [finite_or_none(s[1]) for s in stats]
        for k in AP_METRICS:  # the interval of the mean AP over what varies (scenes; and seeds if trained)
            entry[f"{k}_interval"] = [[finite_or_none(iv.lo), finite_or_none(iv.hi)] for iv in scene_intervals[m][k]]
        summary["methods"][m] = entry
    summary["paired"] = paired
    return summary


def write_eval_outputs(summary: dict, d: DatasetDir) -> list[Path]:
    """results/eval[_<interval>].json + .csv, the figures, and the interval table when two or more intervals have
    been evaluated (:func:`write_interval_table`); returns the paths written (eval.json first)."""
    import csv
    import io

    from .plots import plot_eval

    stem = f"eval{eval_suffix(summary['interval_ms'], summary.get('split', 'test'), summary.get('subchannels', 1))}"
    with committed_together():  # the figures, the record and its table replace the old ones together, or none does
        figures = plot_eval(summary, d.figures)  # the JSON, which marks the evaluation done, is written after them
        buf = io.StringIO()
        w = csv.writer(buf)
        w.writerow(["method", "bandwidth_khz", "metric", "mean", "ci95", "seeds", "frames", "interval_ms"])
        for name, m in summary["methods"].items():
            for metric in METRICS:
                for bw, v, c in zip(summary["bandwidths_khz"], m[metric], m[f"{metric}_ci95"], strict=True):
                    w.writerow([name, bw, metric, "" if v is None else v, "" if c is None else c, summary["seeds"],
                                summary["frames"], summary["interval_ms"]])
        # the figures this evaluation drew, by content: a reader shows a figure beside this record only if it is one
        # of them (a record of another run beside them shows none)
        summary["figures"] = {p.name: sha256_file(written(p)) for p in figures}
        record = write_json(d.result(stem), summary)
        with atomic_path(d.result(stem, ".csv")) as tmp:
            tmp.write_text(buf.getvalue())
    paths = [record, d.result(stem, ".csv"), *figures]
    from .claims import write_claims_table

    return paths + write_interval_table(d) + (write_claims_table(d) if summary.get("split", "test") == "test" else [])


INTERVAL_TABLE_KHZ = 300.0  # Fig. 10 reads every interval at the paper's training bandwidth


def interval_table(d: DatasetDir, bandwidth_khz: float = INTERVAL_TABLE_KHZ) -> dict[str, Any] | None:
    """Fig. 10's table: AP@0.5 / AP@0.7 (mean and 95 % interval) of every method evaluated at every sensor interval,
    at ``bandwidth_khz``, from ``results/eval.json`` and ``results/eval_<interval>ms.json``; None with fewer than
    two intervals."""
    runs = sorted(load_test_evaluations(d.results).items())
    if len(runs) < 2:
        return None
    methods = [m for m in runs[0][1]["methods"] if all(m in s["methods"] for _, s in runs)]
    table: dict[str, Any] = {"bandwidth_khz": bandwidth_khz, "intervals_ms": [iv for iv, _ in runs], "methods": {}}
    for m in methods:
        entry = table["methods"].setdefault(m, {})
        for metric in ("ap50", "ap70"):
            vals, cis = [], []
            for _, s in runs:
                b = next((i for i, x in enumerate(s["bandwidths_khz"]) if abs(x - bandwidth_khz) < 1e-9), None)
                vals.append(None if b is None else s["methods"][m][metric][b])
                cis.append(None if b is None else (s["methods"][m].get(f"{metric}_ci95") or [None] * 9)[b])
            entry[metric], entry[f"{metric}_ci95"] = vals, cis
    return table


def write_interval_table(d: DatasetDir) -> list[Path]:
    """``results/intervals.json`` and ``figures/ap_vs_interval.png`` (Fig. 10) from the evaluations written so far,
    under their own lock (evaluations at several intervals may finish at once); nothing with fewer than two."""
    from .plots import plot_ap_vs_interval

    out = d.result("intervals")
    with d.lock("intervals", out, wait=True):  # several evaluations may finish at once: a short wait
        table = interval_table(d)
        if table is None:
            return []
        return [write_json(out, table), plot_ap_vs_interval(table, d.figure("ap_vs_interval"))]
