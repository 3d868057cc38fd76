"""Points to pillars: a sweep grouped into the pseudo-image's pillars once (:func:`voxelize_sweep`), sweeps stacked
for the encoder under a symmetry of the square grid (:func:`batch_pillars`), and the same symmetry applied to GT boxes
(:func:`transform_boxes`, the augmentation)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from .anchors import BevGrid

POINT_FEATURES = 9  # x, y, z, intensity, offsets to the pillar's point mean (3) and to the pillar centre (2)


@dataclass
class PillarTensors:
    """Points grouped by pillar: ``features`` (P, 9) sorted by pillar, ``lengths`` (Np,) points per pillar,
    ``canvas_index`` (Np,) = image * Hp * Wp + iy * Wp + ix of each pillar."""

    features: torch.Tensor
    lengths: torch.Tensor
    canvas_index: torch.Tensor
    num_images: int


@dataclass
class PillarSweep:
    """One agent sweep grouped into pillars once (sorted by pillar): ``features`` (P, 9) float16, ``lengths`` (Np,)
    points per pillar, pillar indices ``iy``, ``ix`` (Np,)."""

    features: np.ndarray
    lengths: np.ndarray
    iy: np.ndarray
    ix: np.ndarray


def voxelize_sweep(pts: np.ndarray, grid: BevGrid, z_range: tuple[float, float], max_points: int) -> PillarSweep:
    """Group a sweep's points (x, y, z, intensity) into pillars of the pseudo-image, keeping the first
    ``max_points`` of each pillar in stored order, and compute PointPillars' 9 point features: x, y, z, intensity,
    offsets to the pillar's point mean (3) and to the pillar centre (x, y)."""
    n_side = grid.pillars
    r, p = grid.range_m, grid.pillar_size_m
    pts = np.asarray(pts, dtype=np.float32).reshape(-1, 4)
    ix = np.floor((pts[:, 0] + r) / p).astype(np.int64)
    iy = np.floor((pts[:, 1] + r) / p).astype(np.int64)
    keep = (ix >= 0) & (ix < n_side) & (iy >= 0) & (iy < n_side) & (pts[:, 2] >= z_range[0]) & \
        (pts[:, 2] <= z_range[1])
    pts, pid = pts[keep], (iy * n_side + ix)[keep]
    if len(pts) == 0:
        e = np.zeros(0, np.int16)
        return PillarSweep(np.zeros((0, POINT_FEATURES), np.float16), np.zeros(0, np.int32), e, e)
    order = np.argsort(pid, kind="stable")
    pts, pid = pts[order], pid[order]
    uniq, starts, counts = np.unique(pid, return_index=True, return_counts=True)
    rank = np.arange(len(pid)) - np.repeat(starts, counts)
    sel = rank < max_points
    pts = pts[sel]
    counts = np.minimum(counts, max_points)
    starts = np.concatenate([[0], np.cumsum(counts)[:-1]])
    mean = np.add.reduceat(pts[:, :3], starts, axis=0) / counts[:, None]
    pix, piy = uniq % n_side, uniq // n_side
    f = np.empty((len(pts), POINT_FEATURES), dtype=np.float32)
    f[:, :4] = pts
    f[:, 4:7] = pts[:, :3] - np.repeat(mean, counts, axis=0)
    f[:, 7] = pts[:, 0] - np.repeat((pix + 0.5) * p - r, counts)
    f[:, 8] = pts[:, 1] - np.repeat((piy + 0.5) * p - r, counts)
    return PillarSweep(f.astype(np.float16), counts.astype(np.int32), piy.astype(np.int16), pix.astype(np.int16))


# Dihedral symmetries of the square grid: (swap x<->y, sign of x, sign of y), applied in that order. They map pillars
# and cells onto pillars and cells exactly (the grid is symmetric about the ego), so they cost no re-voxelisation.
DIHEDRAL = [(sw, sx, sy) for sw in (False, True) for sx in (1, -1) for sy in (1, -1)]
_XY_COLUMNS = ((0, 1), (4, 5), (7, 8))  # feature column pairs that are (x, y) vectors


def batch_pillars(sweeps: list[PillarSweep], grid: BevGrid, transforms: list[int] | None = None,
                  device: torch.device | str = "cpu") -> PillarTensors:
    """Stack sweeps (one pseudo-image each), optionally each under a dihedral symmetry ``DIHEDRAL[t]``."""
    n_side = grid.pillars
    feats, lengths, canvas = [], [], []
    for i, sw in enumerate(sweeps):
        if len(sw.lengths) == 0:
            continue
        f = sw.features.astype(np.float32)
        iy, ix = sw.iy.astype(np.int64), sw.ix.astype(np.int64)
        if transforms is not None and transforms[i]:
            swap, sx, sy = DIHEDRAL[transforms[i]]
            if swap:
                for cx, cy in _XY_COLUMNS:
                    f[:, [cx, cy]] = f[:, [cy, cx]]
                iy, ix = ix, iy
            if sx < 0:
                f[:, [c for c, _ in _XY_COLUMNS]] *= -1
                ix = n_side - 1 - ix
            if sy < 0:
                f[:, [c for _, c in _XY_COLUMNS]] *= -1
                iy = n_side - 1 - iy
        feats.append(f)
        lengths.append(sw.lengths.astype(np.int64))
        canvas.append(i * n_side * n_side + iy * n_side + ix)
    if feats:
        ft = torch.from_numpy(np.concatenate(feats))
        lt = torch.from_numpy(np.concatenate(lengths))
        ct = torch.from_numpy(np.concatenate(canvas))
    else:
        ft = torch.zeros(0, POINT_FEATURES)
        lt, ct = torch.zeros(0, dtype=torch.int64), torch.zeros(0, dtype=torch.int64)
    return PillarTensors(ft.to(device), lt.to(device), ct.to(device), len(sweeps))


def transform_boxes(boxes: np.ndarray, t: int) -> np.ndarray:
    """Boxes (G, 7) under the dihedral symmetry ``DIHEDRAL[t]`` (the same map as :func:`batch_pillars`)."""
    b = np.array(boxes, dtype=np.float32, copy=True).reshape(-1, 7)
    if t == 0 or len(b) == 0:
        return b
    swap, sx, sy = DIHEDRAL[t]
    yaw = b[:, 6].astype(np.float64)
    if swap:
        b[:, [0, 1]] = b[:, [1, 0]]
        b_yaw = np.pi / 2 - yaw
        yaw = b_yaw
    if sx < 0:
        b[:, 0] = -b[:, 0]
        yaw = np.pi - yaw
    if sy < 0:
        b[:, 1] = -b[:, 1]
        yaw = -yaw
    b[:, 6] = np.arctan2(np.sin(yaw), np.cos(yaw))
    return b
