"""AP of the ego under no / full / partial collaboration, read from the features cache's subset tables."""

from __future__ import annotations

from collections.abc import Callable

import numpy as np
import torch

from .ap import evaluate_ap
from .config import DetectorConfig
from .decode import Detections, decode_detections
from .features import (
    FeaturesCache,
    fuse_and_predict_direct,
    gather_subset_tables,
    received_subset_index,
    top_fraction_mask,
)
from .model import CollaborativeDetector

MODES = ("no_collab", "full_collab", "partial_30")


def mode_masks(mode: str, present: np.ndarray, order: np.ndarray, shape: tuple[int, int],
               partial_fraction: float) -> np.ndarray:
    """(N, H, W) received-cell masks of an evaluation mode. ``partial_30``: each present collaborator's top
    ``partial_fraction`` cells by its own selection priority tau_j^0^2 (1 - tau_e^0) (eq. Mask)."""
    n = len(present) - 1
    if mode == "no_collab":
        return np.zeros((n, *shape), dtype=bool)
    if mode == "full_collab":
        return np.broadcast_to(np.asarray(present[1:], bool)[:, None, None], (n, *shape)).copy()
    if mode == "partial_30":
        return top_fraction_mask(order, partial_fraction, shape, present[1:])
    raise ValueError(f"unknown mode {mode}")


def evaluate_features(fc: FeaturesCache, rows: np.ndarray, cfg: DetectorConfig, anchors: np.ndarray,
                      partial_fraction: float = 0.3, model: CollaborativeDetector | None = None,
                      on_frame: Callable[[], None] | None = None) -> dict:
    """AP@0.5 / AP@0.7 per mode over ``rows`` of a features cache; the tables when present, else the direct mode
    (``model`` required then). Returns ``{"ap50": {mode: ap}, "ap70": {...}, "num_frames", "num_gt"}``."""
    dets: dict[str, list[Detections]] = {m: [] for m in MODES}
    gts, ignores = [], []
    h = anchors.shape[0]
    for row in rows:
        present = fc.present[row].astype(bool)
        order = fc.order(row)
        boxes, ign = fc.gt(row)
        gts.append(boxes)
        ignores.append(ign)
        tables = fc.tables(row, ("cls", "reg", "dir")) if fc.has_tables else None
        feats = None
        for mode in MODES:
            rec = mode_masks(mode, present, order, (h, h), partial_fraction)
            if tables is not None:
                out = gather_subset_tables(tables, received_subset_index(rec))
            else:
                if model is None:
                    raise ValueError("features cache without subset tables: pass the model for the direct mode")
                if feats is None:
                    dev = next(model.parameters()).device
                    feats = torch.from_numpy(fc.features(row).astype(np.float32)).to(dev)
                out = fuse_and_predict_direct(model, feats, rec, present)
            dets[mode].append(decode_detections(out["cls"], out["reg"], out["dir"], anchors, cfg))
        if on_frame is not None:
            on_frame()
    res: dict = {"ap50": {}, "ap70": {}}
    for mode in MODES:
        ap = evaluate_ap(dets[mode], gts, ignores, (0.5, 0.7))
        res["ap50"][mode] = round(ap[0.5], 4)
        res["ap70"][mode] = round(ap[0.7], 4)
    res["num_frames"] = int(len(rows))
    res["num_gt"] = int(sum(int((~i).sum()) for i in ignores))
    res["num_gt_ignored"] = int(sum(int(i.sum()) for i in ignores))
    res["mean_detections"] = {m: round(float(np.mean([len(d) for d in dets[m]])) if dets[m] else 0.0, 2)
                              for m in MODES}
    return res
