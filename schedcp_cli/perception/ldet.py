"""L_det, the detector's loss, from its three terms: eq. (17), L_det = l_cls L_cls + l_loc L_loc + l_dir L_dir.

Torch-free, so that the training loss (``losses.detection_loss``, on tensors) and the scheduling stage's per-cell
L_det tables (``scheduling/data.py``, on numpy arrays) compute it with the one function."""

from __future__ import annotations

from typing import Any, TypeVar

T = TypeVar("T")


def detection_loss_weights(detector_config: Any) -> tuple[float, float, float]:
    """(w_cls, w_loc, w_dir) of a detector: its :class:`~schedcp_cli.perception.config.DetectorConfig`, or the dict
    of it a features cache stores."""
    get = detector_config.__getitem__ if isinstance(detector_config, dict) else detector_config.__getattribute__
    return float(get("w_cls")), float(get("w_loc")), float(get("w_dir"))


def weighted_detection_loss(l_cls: T, l_loc: T, l_dir: T, weights: tuple[float, float, float]) -> T:
    """L_det = w_cls L_cls + w_loc L_loc + w_dir L_dir, eq. (17), elementwise (arrays or tensors): per cell for the
    subset tables, per frame for the training loss."""
    w_cls, w_loc, w_dir = weights
    return w_cls * l_cls + w_loc * l_loc + w_dir * l_dir  # type: ignore[operator, return-value]
