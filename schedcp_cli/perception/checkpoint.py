"""Detector checkpoints: atomic writes, validated loads (one-line errors naming the fixing command)."""

from __future__ import annotations

import dataclasses
import io
import json
import math
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch

from .. import __version__
from ..errors import CacheError
from ..io import atomic_path, read_checked_zip, sha256_file
from .anchors import BevGrid, make_anchors
from .config import DetectorConfig, detector_config_dict, detector_config_from_dict
from .model import CollaborativeDetector, resolve_precision

CHECKPOINT_FORMAT = "schedcp-detector"
CHECKPOINT_VERSION = 1


@dataclass
class DetectorBundle:
    """A loaded detector with everything needed to run it on frames.h5 data."""

    model: CollaborativeDetector
    cfg: DetectorConfig  # anchor size and z filled in
    grid: BevGrid
    anchors: np.ndarray  # (H, W, A, 7)
    z_range: tuple[float, float]
    meta: dict[str, Any]
    path: Path | None = None
    sha256: str | None = None


def build_detector(cfg: DetectorConfig, range_m: float, z_range: tuple[float, float],
                   device: torch.device | str = "cpu") -> DetectorBundle:
    """A freshly initialised detector (weights from torch's RNG); ``precision="auto"`` is resolved for ``device``."""
    cfg = dataclasses.replace(cfg, precision=resolve_precision(cfg.precision, device))
    grid = BevGrid.from_config(cfg, range_m)
    model = CollaborativeDetector(cfg, grid, z_range)
    if cfg.anchor_size is None or cfg.anchor_z is None:  # what tuple(None) / float(None) raised before the check
        raise TypeError("build_detector: the detector config's anchor_size and anchor_z are not filled in")
    anchors = make_anchors(grid, tuple(cfg.anchor_size), float(cfg.anchor_z), tuple(cfg.anchor_yaws))
    return DetectorBundle(model, cfg, grid, anchors, (float(z_range[0]), float(z_range[1])), {})


TENSOR_ENTRIES = ("state_dict", "optimizer", "scheduler")  # payload entries holding tensors; the rest is JSON


def detector_payload(bundle: DetectorBundle, **extra: Any) -> dict[str, Any]:
    """The plain-typed dict saved with ``torch.save`` (loadable with ``weights_only=True``): tensors in
    ``TENSOR_ENTRIES``, everything else JSON-able metadata, passed through one JSON round trip so that equal
    metadata always pickles to equal bytes (however its objects were built: fresh, or read from a checkpoint)."""
    meta = {
        "format": CHECKPOINT_FORMAT,
        "version": CHECKPOINT_VERSION,
        "package_version": __version__,
        "detector_config": _plain(detector_config_dict(bundle.cfg)),
        "range_m": bundle.grid.range_m,
        "z_range": list(bundle.z_range),
        **{k: v for k, v in extra.items() if k not in TENSOR_ENTRIES},
    }
    payload = json.loads(json.dumps(meta))
    payload["state_dict"] = bundle.model.state_dict()
    payload.update({k: extra[k] for k in TENSOR_ENTRIES[1:] if k in extra})
    return payload


def save_payload(path: Path, payload: dict[str, Any]) -> Path:
    buf = io.BytesIO()  # torch names the archive's folder after the file: a buffer keeps the temporary name out
    torch.save(payload, buf)
    with atomic_path(path) as tmp:
        Path(tmp).write_bytes(buf.getvalue())
        os.chmod(tmp, 0o644)  # mkstemp makes 0600 files; artifacts are meant to be shared
    return path


def load_payload(path: Path, *, fix: str) -> dict[str, Any]:
    """Load a checkpoint dict; any failure is a one-line CacheError whose hint is ``fix``."""
    if not path.is_file():
        raise CacheError(f"{path}: detector checkpoint not found", hint=fix)
    data = read_checked_zip(path, "detector checkpoint", fix)  # a changed bit is refused, not loaded
    try:
        payload = torch.load(io.BytesIO(data), map_location="cpu", weights_only=True)
    except Exception as exc:  # pickle garbage, wrong file type...
        raise CacheError(f"{path}: corrupt detector checkpoint ({type(exc).__name__})", hint=fix) from None
    if not isinstance(payload, dict) or payload.get("format") != CHECKPOINT_FORMAT:
        raise CacheError(f"{path}: not a schedcp detector checkpoint", hint=fix)
    if payload.get("version") != CHECKPOINT_VERSION:
        raise CacheError(f"{path}: detector checkpoint version {payload.get('version')}, this schedcp reads "
                         f"{CHECKPOINT_VERSION}", hint=fix)
    return payload


MAX_PSEUDO_IMAGE_CELLS = 4096  # per side: the quick detector's is 160; 0.0005 m pillars over 64 m would be 128,000


def check_pseudo_image(cfg, range_m: float, path: Path | None, fix: str) -> None:
    """A detector read from a file is held to a pseudo-image that fits (its pillar size and BEV range are values from
    a cache, not a config: 0.0005 m pillars would allocate more memory than any machine has)."""
    size = getattr(cfg, "pillar_size_m", None)
    if not (isinstance(size, (int, float)) and math.isfinite(size) and size > 0 and math.isfinite(range_m)
            and range_m > 0):
        raise CacheError(f"{path}: detector checkpoint with pillar_size_m {size!r} and range {range_m!r}", hint=fix)
    cells = 2 * range_m / size
    if cells > MAX_PSEUDO_IMAGE_CELLS:
        raise CacheError(f"{path}: detector checkpoint with a {cells:,.0f} x {cells:,.0f} pseudo-image (pillar_size_m "
                         f"{size:g} over +-{range_m:g} m; at most {MAX_PSEUDO_IMAGE_CELLS} cells a side)", hint=fix)


def bundle_from_payload(payload: dict[str, Any], path: Path | None = None, *, fix: str,
                        device: torch.device | str = "cpu") -> DetectorBundle:
    mismatch = f"{path}: detector checkpoint does not match this schedcp's detector"
    try:
        cfg = detector_config_from_dict(payload["detector_config"])
        range_m = float(payload["range_m"])
    except Exception as exc:
        raise CacheError(f"{mismatch} ({type(exc).__name__})", hint=fix) from None
    check_pseudo_image(cfg, range_m, path, fix)  # before anything is allocated
    try:
        bundle = build_detector(cfg, range_m, tuple(payload["z_range"]))
        bundle.model.load_state_dict(payload["state_dict"])
    except Exception as exc:
        raise CacheError(f"{mismatch} ({type(exc).__name__})", hint=fix) from None
    bundle.model.to(device).eval()
    bundle.meta = {k: v for k, v in payload.items() if k not in ("state_dict", "optimizer", "scheduler")}
    bundle.path = path
    if path is not None:
        bundle.sha256 = sha256_file(path)
    return bundle


def load_detector(path: str | Path, device: torch.device | str = "cpu") -> DetectorBundle:
    """Load ``detector.pt`` written by ``schedcp pretrain``."""
    path = Path(path)
    fix = "rebuild it with `schedcp pretrain`"
    return bundle_from_payload(load_payload(path, fix=fix), path, fix=fix, device=device)


def _plain(obj: Any) -> Any:
    if isinstance(obj, dict):
        return {k: _plain(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_plain(v) for v in obj]
    if isinstance(obj, np.generic):
        return obj.item()
    return obj
