"""``schedcp eval --subchannels 1,2,4``: the regime map at each number K of subchannels per slot, at equal total
bandwidth, and what splitting the band gains (scheduling/subchannels.py; docs/scheduling.md, "Subchannels").

Each K is one evaluation (``results/eval.json`` at K = 1, ``results/eval_k<K>.json`` otherwise), with its own
paired verdicts between methods. Then, on the same test frames, channel draws and scene resamples:

- the gain of every scheduler at K over the same scheduler at the smallest K evaluated (K = 1 in the study),
  AP@0.5 and AP@0.7 per bandwidth: the paired interval of study/significance.py (the between-seed variance added
  where a method is trained), Holm-adjusted over the whole family of gains;
- whether each learned agent trained at K beats every built-in heuristic at K (the evaluation's group verdict),
  Holm-adjusted over its K x bandwidth family.

A trained agent is paired across K by its default name (``schedcp`` at K = 1, ``schedcp_k2`` at K = 2): the same
reward and options, trained at each K. Written to ``results/subchannels[_<interval>].json`` and
``figures/subchannels[_<interval>].png``.
"""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path
from typing import Any

from ..errors import SchedcpError
from ..io import committed_together, sha256_file, write_json, written
from ..paths import AGENT_CONFIG, DatasetDir
from ..progress import NullProgress
from ..scheduling.policies import BOUNDS, split_alias
from ..scheduling.subchannels import stored_subchannels
from .evaluate import EvalConfig, EvalResult, run_eval
from .evaluate_names import AP_METRICS, HEURISTICS, finite_or_none, role_of
from .significance import LEVEL, UNTESTED, holm_adjust, paired_difference


def agent_trained_subchannels(agents_dir: Path, name: str) -> int | None:
    """The K an agent under ``agents/<name>/`` was trained at, from its first seed's stored config (None: no agent)."""
    seeds = sorted(p for p in (agents_dir / name).glob("seed_*") if (p / AGENT_CONFIG).is_file())
    if not seeds:
        return None
    try:
        stored = json.loads((seeds[0] / AGENT_CONFIG).read_text())["config"]
    except (OSError, ValueError, KeyError, TypeError):
        return None
    return stored_subchannels(stored) if isinstance(stored, dict) else None


def methods_at(requested: list[str] | None, agents_dir: Path, k: int) -> list[str] | None:
    """The requested methods that apply at K: every built-in, reference and plug-in; a trained agent at the K it was
    trained at. None (the defaults of each K) stays None."""
    if requested is None:
        return None
    out = []
    for m in requested:
        if split_alias(m)[0] is None and ":" not in m:
            trained_at = agent_trained_subchannels(agents_dir, m)
            if trained_at is not None and trained_at != k:
                continue
        out.append(m)
    return out


def run_subchannel_eval(cfg: EvalConfig, subchannels: list[int], cache_root: str | Path = "cache", progress=None, *,
                        wait: bool = False, on_wait=None) -> tuple[dict[int, EvalResult], dict[str, Any], list[Path]]:
    """One evaluation per K (:func:`~schedcp_cli.study.evaluate.run_eval`, each writing its own eval file), then the
    gains over the smallest K and the learned agents' verdicts at each K (module docstring). Returns (the evaluation
    of each K, the summary written to ``results/subchannels*.json``, the paths written)."""
    if len(subchannels) < 2:
        raise SchedcpError("--subchannels: a comparison needs two or more values of K, e.g. 1,2,4")
    d = DatasetDir(cache_root, cfg.dataset)
    progress = progress or NullProgress()
    results: dict[int, EvalResult] = {}
    for k in subchannels:
        methods = methods_at(cfg.methods, d.agents, k)
        if methods is not None and not methods:
            raise SchedcpError(f"--methods: none of them runs with --subchannels {k}")
        results[k] = run_eval(dataclasses.replace(cfg, subchannels=k, methods=methods), cache_root, progress,
                              wait=wait, on_wait=on_wait)
    summary = subchannel_summary(results, cfg)

    suffix = "" if cfg.interval_ms == 200 else f"_{cfg.interval_ms:g}ms"
    split = "" if cfg.split == "test" else f"_{cfg.split}"
    from .plots import plot_subchannels  # matplotlib only where a figure is drawn

    with committed_together():  # the figure and the record replace the old pair together, or neither does
        fig = plot_subchannels(summary, d.figures / f"subchannels{split}{suffix}.png")
        summary["figures"] = {fig.name: sha256_file(written(fig))}  # by content, as every record lists its figures
        out = write_json(d.result(f"subchannels{split}{suffix}"), summary)
    return results, summary, [out, fig]


def subchannel_summary(results: dict[int, EvalResult], cfg: EvalConfig) -> dict[str, Any]:
    """The JSON of a subchannel comparison: per K the AP of every method; the Holm-adjusted gains over the smallest K;
    each learned agent against the best heuristic at each K."""
    ks = sorted(results)
    base = ks[0]
    bws = list(cfg.bandwidths_khz)
    first = results[base]
    scenes = int(first.summary["scenes"])
    for k in ks[1:]:
        if results[k].summary["frames"] != first.summary["frames"]:  # pragma: no cover - same config, same frames
            raise SchedcpError("--subchannels: the evaluations of different K saw different frames")
    per_k: dict[str, Any] = {}
    for k in ks:
        s = results[k].summary
        per_k[str(k)] = {m: {a: s["methods"][m][a] for a in AP_METRICS} | {f"{a}_interval": s["methods"][m][f"{a}_interval"]
                                                                          for a in AP_METRICS}
                         for m in s["methods"]}
    gains: list[dict[str, Any]] = []
    for k in ks[1:]:
        rk = results[k]
        roles = {role_of(m, k): m for m in rk.summary["methods"] if m not in BOUNDS}
        for role, m in roles.items():
            if role not in first.summary["methods"]:
                continue
            trained = rk.summary["paired"]["kinds"].get(m) == "trained" or \
                first.summary["paired"]["kinds"].get(role) == "trained"
            for a in AP_METRICS:
                for b, bw in enumerate(bws):
                    iv = paired_difference(rk.replicates[(m, a, b)], first.replicates[(role, a, b)],
                                           rk.per_seed[m][a][:, b], first.per_seed[role][a][:, b],
                                           trained=trained, scenes=scenes)
                    gains.append({"subchannels": k, "method": m, "vs": f"{role} at K={base}", "metric": a,
                                  "bandwidth_khz": bw, **iv.as_dict()})
    _holm(gains)
    learned = []
    for k in ks:
        s = results[k].summary
        for m, kind in s["paired"]["kinds"].items():
            if kind != "trained":
                continue
            for a in AP_METRICS:
                for row in s["paired"]["methods"][m][a].get("best_heuristic", []):
                    learned.append({"subchannels": k, "method": m, "metric": a, "bandwidth_khz": row["bandwidth_khz"],
                                    "vs": row["vs"], "delta": row["delta"], "lo": row["lo"], "hi": row["hi"],
                                    "p": row["p"], "verdict_unadjusted": row["verdict"]})
    _holm(learned)
    return {"dataset": cfg.dataset, "subchannels": ks, "base_subchannels": base, "bandwidths_khz": bws,
            "interval_ms": cfg.interval_ms, "split": cfg.split, "seeds": cfg.seeds, "scenes": scenes,
            "frames": first.summary["frames"], "level": LEVEL,
            "model": "W split into K subchannels of W/K; a collaborator taking m of them spreads its power over "
                     "m W/K; flat fading over W (docs/scheduling.md, Subchannels)",
            "heuristics": [m for m in HEURISTICS if m in first.summary["methods"]],
            "ap": per_k, "gains": gains, "learned_vs_best_heuristic": learned,
            "adjustment": "Holm over each family (all gains; all learned-agent verdicts): verdict better / worse "
                          "where the adjusted p is below 1 - level, else tie"}


def _holm(rows: list[dict[str, Any]]) -> None:
    """Each row's Holm-adjusted p over the family ``rows`` and its verdict (better / worse / tie) from it."""
    ps = [1.0 if r["p"] is None else float(r["p"]) for r in rows]
    reject, adjusted = holm_adjust(ps)
    for r, rej, p in zip(rows, reject, adjusted, strict=True):
        r["p_adjusted"] = finite_or_none(float(p))
        delta = r["delta"] if r["delta"] is not None else 0.0
        if r["p"] is None and r.get("verdict_unadjusted", r.get("verdict")) == UNTESTED:
            r["verdict"] = UNTESTED  # a trained method with one seed: in the family with p = 1, never a verdict
            continue
        r["verdict"] = ("better" if delta > 0 else "worse") if rej and delta != 0 else "tie"
