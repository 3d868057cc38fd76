"""Frames from ``frames.h5`` held in memory for training and feature extraction: points per agent, GT, augmentation."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..data.frames import FramesCache
from .config import AugmentConfig
from .model import CollaborativeDetector
from .pillars import DIHEDRAL, PillarSweep


@dataclass
class FrameSample:
    """One frame, everything in the ego frame; agent slot 0 is the ego."""

    index: int  # frame index in frames.h5
    points: list[np.ndarray]  # by agent slot: (P_a, 4) x, y, z, intensity (float16 as cached, float32 after augment)
    present: np.ndarray  # (A,) bool
    boxes: np.ndarray  # (G, 7) GT boxes with centres inside the BEV range
    ignore: np.ndarray  # (G,) bool: too few points from every agent to be observable


def gt_ignore_mask(box_num_points: np.ndarray, present: np.ndarray, min_points: int) -> np.ndarray:
    """A GT box is unobservable (ignored) when all present agents together have fewer than ``min_points`` on it."""
    if box_num_points.size == 0:
        return np.zeros(len(box_num_points), dtype=bool)
    seen = (box_num_points * present[None, :].astype(box_num_points.dtype)).sum(axis=1)
    return seen < min_points


def load_samples(cache: FramesCache, indices: np.ndarray, min_points_gt: int) -> list[FrameSample]:
    """Read frames ``indices`` of ``cache`` into memory (a corrupt file is a one-line CacheError naming it)."""
    with cache.reading("the frames"):
        return _load_samples(cache, indices, min_points_gt)


def _load_samples(cache: FramesCache, indices: np.ndarray, min_points_gt: int) -> list[FrameSample]:
    f5 = cache._file()
    data = f5["points/data"]
    box_data = f5["boxes/data"][...]
    box_np = f5["boxes/num_points"][...]
    a = cache.num_agents
    r = cache.bev_range_m
    out = []
    for f in np.asarray(indices, dtype=np.int64):
        plo, phi = cache.point_offsets[f * a], cache.point_offsets[(f + 1) * a]
        block = data[plo:phi]
        offs = cache.point_offsets[f * a:(f + 1) * a + 1] - plo
        present = cache.present[f].astype(bool)
        pts = [block[offs[i]:offs[i + 1]] if present[i] else np.zeros((0, 4), np.float16) for i in range(a)]
        blo, bhi = cache.box_offsets[f], cache.box_offsets[f + 1]
        boxes = box_data[blo:bhi].astype(np.float32)
        nump = box_np[blo:bhi]
        inside = (np.abs(boxes[:, 0]) < r) & (np.abs(boxes[:, 1]) < r)
        boxes, nump = boxes[inside], nump[inside]
        out.append(FrameSample(int(f), pts, present, boxes, gt_ignore_mask(nump, present, min_points_gt)))
    return out


@dataclass
class TrainFrame:
    """A training frame with every agent's sweep already grouped into pillars (the points are not kept)."""

    index: int
    sweeps: list[PillarSweep]
    present: np.ndarray
    boxes: np.ndarray
    ignore: np.ndarray


def to_train_frame(s: FrameSample, model: CollaborativeDetector) -> TrainFrame:
    return TrainFrame(s.index, [model.sweep(p) for p in s.points], s.present, s.boxes, s.ignore)


def sample_symmetry(rng: np.random.Generator, cfg: AugmentConfig) -> int:
    """Augmentation: a random symmetry of the square BEV grid (identity, mirrors, quarter turns: ``DIHEDRAL``)."""
    return int(rng.integers(len(DIHEDRAL))) if cfg.dihedral else 0
