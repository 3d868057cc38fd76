"""``schedcp observations``: the paper's Table I, the statistics behind Observations 2 and 3 (Section III-B).

Because fusion is per cell, what the ego predicts at a cell depends only on which collaborators' features have
arrived there: one of the 2^N subsets of the features cache's tables. Sequential reception adds one collaborator at
a time, so the estimator walks *reception chains*: every ordering of n distinct present collaborators of a frame
(all n!/(N-n)! of them, equally weighted, as a uniformly random arrival order would be), from the ego alone
(tau_e^0) through the n growing subsets.

- **True-to-False probability** (Observation 2), for n collaborators: a cell's prediction is *true* at step k when
  (tau_e^k - zeta)(O_cls - zeta) > 0 (zeta: the detector's score threshold, as in eq. (obj3)). Among the
  (chain, cell) pairs that are true at some step before the last, the fraction that is false at a later step.
  Also given: the per-step rate P(false at k+1 | true at k), and the rate over object cells only (O_cls = 1).
- **Violation probability** (Observation 3), for a threshold xi: over every step of the chains of all N
  collaborators, among the cell changes that move away from the label, (tau_e^k - tau_e^{k-1})(O_cls - tau_e^{k-1})
  < 0, the fraction with |tau_e^k - tau_e^{k-1}| >= sqrt(xi) (Observation 3 says it stays below sqrt(xi)). The
  unconditional rate (over all cell changes) is given too. The paper's Table I labels this threshold zeta; its text
  calls it xi (the G^t threshold of eq. (final_ques)), which is what it is here.

O_cls(cell) = 1 when any anchor of the cell is a positive target; cells whose anchors are ignored (GT that no agent
sees) and not positive are left out. Frames with fewer than n present collaborators do not count for n.
"""

from __future__ import annotations

import itertools
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Annotated, Any

import numpy as np
from pydantic import Field

from ..data.frames import SPLIT_CODES, SPLITS, FramesCache
from ..errors import CacheError, SchedcpError
from ..io import committed_together, sha256_file, write_json
from ..paths import DatasetDir
from ..perception.anchors import assign_targets, object_cells
from ..progress import NullProgress
from ..settings import Bool, Fraction, Int, Name, NonNegative, Str, one_of, settings

PAPER_TABLE_I: dict[str, dict[float, float]] = {
    "true_to_false_pct": {2: 0.80, 3: 0.78, 4: 0.78, 5: 0.71},
    "violation_pct": {0.001: 6.9, 0.005: 1.9, 0.01: 1.3, 0.05: 0.5},
}


@settings
class ObservationConfig:
    dataset: Name = "synthetic-quick"  # whose detector is used
    frames_from: Name | None = None  # dataset whose frames are scored (default: ``dataset``), e.g. a 5-collaborator world
    split: Annotated[Str, one_of(SPLITS)] = "test"
    max_frames: Annotated[Int, Field(ge=1)] | None = None
    zeta: Fraction | None = None  # prediction threshold; None: the detector's score threshold
    xis: Annotated[list[NonNegative], Field(min_length=1, max_length=64)] = field(
        default_factory=lambda: [0.001, 0.005, 0.01, 0.05])
    direct: Bool = False  # recompute the subset tables with the detector even when the features cache has them


@dataclass
class FrameTau:
    tau_e: np.ndarray  # (S, C) ego confidence for every received subset
    label: np.ndarray  # (C,) O_cls in {0, 1}
    valid: np.ndarray  # (C,) bool
    present: np.ndarray  # (N,) bool, collaborators


class ChainCounts:
    """Running counts of the estimator over frames."""

    def __init__(self, n_max: int, xis: list[float]):
        self.n_max = n_max
        self.xis = list(xis)
        z = lambda: np.zeros(n_max + 1, np.int64)  # noqa: E731
        self.eligible, self.broken, self.eligible_obj, self.broken_obj = z(), z(), z(), z()
        self.step_true, self.step_t2f, self.chains, self.frames = z(), z(), z(), z()
        self.changes = 0
        self.away = 0
        self.away_big = np.zeros(len(xis), np.int64)

    def add(self, ft: FrameTau, zeta: float) -> None:
        tau = ft.tau_e[:, ft.valid].astype(np.float64)
        lab = ft.label[ft.valid].astype(np.float64)
        obj = lab > 0.5
        collabs = np.flatnonzero(ft.present)
        for n in range(2, min(self.n_max, len(collabs)) + 1):
            self.frames[n] += 1
            for chain in itertools.permutations(collabs, n):
                bits = np.cumsum([0] + [1 << int(j) for j in chain])
                seq = tau[bits]  # (n+1, C)
                correct = (seq - zeta) * (lab - zeta) > 0
                before = np.logical_or.accumulate(correct, axis=0)[:-1]  # true at some step <= k
                broke = (~correct[1:] & before).any(0)
                elig = np.asarray(before.any(0))  # an array (numpy's stubs also allow a scalar)
                self.eligible[n] += int(elig.sum())
                self.broken[n] += int(broke.sum())
                self.eligible_obj[n] += int(elig[obj].sum())
                self.broken_obj[n] += int(broke[obj].sum())
                self.step_true[n] += int(correct[:-1].sum())
                self.step_t2f[n] += int((correct[:-1] & ~correct[1:]).sum())
                self.chains[n] += 1
                if n == len(collabs):  # Observation 3: the full chains of every present collaborator
                    self._obs3(seq, lab)

    def _obs3(self, seq: np.ndarray, lab: np.ndarray) -> None:
        prev, now = seq[:-1], seq[1:]
        delta = now - prev
        away = delta * (lab - prev) < 0
        changed = np.abs(delta) > 0
        self.changes += int(changed.sum())
        self.away += int(away.sum())
        for k, xi in enumerate(self.xis):
            big = np.abs(delta) >= np.sqrt(xi)
            self.away_big[k] += int((away & big).sum())

    def summary(self) -> dict[str, Any]:
        ns = [n for n in range(2, self.n_max + 1) if self.chains[n] > 0]
        pct = lambda a, b: None if b == 0 else round(100.0 * float(a) / float(b), 4)  # noqa: E731
        return {
            "true_to_false": {
                "collaborators": ns,
                "probability_pct": [pct(self.broken[n], self.eligible[n]) for n in ns],
                "object_cells_pct": [pct(self.broken_obj[n], self.eligible_obj[n]) for n in ns],
                "per_step_pct": [pct(self.step_t2f[n], self.step_true[n]) for n in ns],
                "eligible_cells": [int(self.eligible[n]) for n in ns],
                "chains": [int(self.chains[n]) for n in ns],
                "frames": [int(self.frames[n]) for n in ns],
            },
            "violation": {
                "xi": self.xis,
                "probability_pct": [pct(v, self.away) for v in self.away_big],
                "unconditional_pct": [pct(v, self.changes) for v in self.away_big],
                "away_changes": int(self.away), "changes": int(self.changes),
            },
        }


def _cell_labels(labels: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Anchor targets (H, W, A) -> per-cell O_cls and validity."""
    pos = object_cells(labels)
    ign = (labels == -1).any(-1).reshape(-1)
    return pos.astype(np.int8), pos | ~ign


def cached_frames(features, rows: np.ndarray) -> Iterator[FrameTau]:
    """From the features cache's subset tables."""
    for r in rows:
        tau = features.tables(int(r), ("tau_e",))["tau_e"]
        lab, valid = _cell_labels(np.asarray(features.targets(int(r)).labels))
        pres = np.asarray(features.present[int(r)], bool)[1:]
        yield FrameTau(tau.reshape(tau.shape[0], -1), lab, valid, pres)


def direct_frames(bundle, frames, indices: np.ndarray) -> Iterator[FrameTau]:
    """Encoded on the fly by ``bundle`` (frames of another dataset, e.g. with 5 collaborators)."""
    from ..perception.dataset import load_samples
    from ..perception.features import encode_agents, subset_tables

    for lo in range(0, len(indices), 16):
        for s in load_samples(frames, indices[lo:lo + 16], bundle.cfg.min_points_gt):
            feats = encode_agents(bundle.model, s.points, s.present)
            tau = subset_tables(bundle.model, feats, s.present)["tau_e"]
            targets = assign_targets(bundle.anchors, s.boxes, s.ignore, bundle.cfg)
            lab, valid = _cell_labels(np.asarray(targets.labels))
            yield FrameTau(tau.reshape(tau.shape[0], -1), lab, valid, np.asarray(s.present[1:], bool))


@dataclass
class ObservationsResult:
    summary: dict[str, Any]
    paths: list[Path]  # results/<name>.json, figures/<name>.png


def observations_name(cfg: ObservationConfig) -> str:
    """``observations``, or ``observations_<frames_from>`` when another dataset's frames are scored: the stem of
    the stage's result and figure."""
    return "observations" if not cfg.frames_from or cfg.frames_from == cfg.dataset else f"observations_{cfg.frames_from}"


def run_observations(cfg: ObservationConfig, cache_root: str | Path = "cache", progress=None, *, wait: bool = False,
                     on_wait=None) -> ObservationsResult:
    """The Table I stage: :func:`observation_statistics`, then ``results/<name>.json`` and ``figures/<name>.png``
    (:func:`observations_name`), with the result file locked while it runs."""
    from .plots import plot_observations

    d = DatasetDir(cache_root, cfg.dataset)
    name = observations_name(cfg)
    out = d.result(name)
    from ..scheduling.data import check_inputs_unchanged, inputs_fingerprint

    with d.lock(name, out, wait=wait, on_wait=on_wait):
        inputs = inputs_fingerprint(d)
        summary = observation_statistics(cfg, cache_root, progress)
        check_inputs_unchanged(d, inputs, "the observations")  # as eval: never a result of two caches
        from .provenance import cache_inputs

        summary["inputs"] = cache_inputs(d)  # what the report checks it against (marked stale when one changed)
        with committed_together():  # the figure and the JSON replace the old pair together, or neither does
            figure = plot_observations(summary, d.figure(name))
            paths = [write_json(out, summary), figure]
    return ObservationsResult(summary, paths)


def observation_statistics(cfg: ObservationConfig, cache_root: str | Path = "cache", progress=None
                           ) -> dict[str, Any]:
    """Table I on the frames of ``cfg.frames_from`` (default ``cfg.dataset``) with ``cfg.dataset``'s detector
    (nothing is written)."""
    from ..perception.checkpoint import load_detector
    from ..perception.features import FeaturesCache

    progress = progress or NullProgress()
    root = Path(cache_root)
    if cfg.split not in SPLIT_CODES:
        raise SchedcpError(f"--split {cfg.split}: choose one of {', '.join(SPLIT_CODES)}")
    bad = [x for x in cfg.xis if not x > 0]
    if bad:
        raise SchedcpError(f"--xi {bad[0]}: thresholds must be positive")
    det_path = DatasetDir(root, cfg.dataset).detector
    if not det_path.is_file():
        raise CacheError(f"{det_path}: no pretrained detector", hint=f"run `schedcp pretrain --dataset {cfg.dataset}`")
    source = cfg.frames_from or cfg.dataset
    fpath = DatasetDir(root, source, "--frames-from").frames
    if not fpath.is_file():
        raise CacheError(f"{fpath}: no frames cache", hint=f"run `schedcp preprocess --dataset {source}` first")
    frames = FramesCache(fpath)
    n = frames.num_collaborators
    if n < 2:
        raise SchedcpError(f"{fpath}: {n} collaborator(s); Table I needs at least 2")
    det_sha = sha256_file(det_path)
    mode = "direct"
    features = None
    if source == cfg.dataset and not cfg.direct:
        try:
            features = FeaturesCache(DatasetDir(root, cfg.dataset).features())
            if (features.has_tables and features.attrs.get("detector_sha256") == det_sha
                    and features.attrs.get("frames_input_hash") == frames.attrs.get("input_hash")):
                mode = "tables"
            else:
                features.close()
                features = None
        except CacheError:
            features = None
    if mode == "tables":
        assert features is not None  # mode "tables" only with the features cache open
        rows = features.rows(SPLIT_CODES[cfg.split])
        if cfg.max_frames is not None:
            rows = rows[:cfg.max_frames]
        bundle = None
        zeta = float(features.detector_config["score_threshold"]) if cfg.zeta is None else cfg.zeta
        it = cached_frames(features, rows)
        total = len(rows)
    else:
        bundle = load_detector(det_path)
        idx = frames.split_indices(cfg.split)
        if cfg.max_frames is not None:
            idx = idx[:cfg.max_frames]
        zeta = bundle.cfg.score_threshold if cfg.zeta is None else cfg.zeta
        it = direct_frames(bundle, frames, idx)
        total = len(idx)
    if total == 0:
        raise SchedcpError(f"the {cfg.split} split of {source} has no frames")
    counts = ChainCounts(n, cfg.xis)
    task = progress.add("Table I statistics", total)
    for ft in it:
        counts.add(ft, zeta)
        progress.advance(task, 1)
    if features is not None:
        features.close()
    frames.close()
    out = counts.summary()
    out.update(dataset=cfg.dataset, frames_from=source, split=cfg.split, frames=total, collaborators_available=n,
               zeta=zeta, mode=mode, detector_sha256=det_sha,
               paper={"true_to_false_pct": {str(k): v for k, v in PAPER_TABLE_I["true_to_false_pct"].items()},
                      "violation_pct": {str(k): v for k, v in PAPER_TABLE_I["violation_pct"].items()}},
               estimator="reception chains: every ordering of n present collaborators, per cell; see "
                         "schedcp_cli/study/observations.py and docs/paper-map.md")
    return out
