"""Per-frame features, confidence maps, selection orders and the exact per-cell subset tables (docs/perception.md).

Because fusion and heads are strictly per cell, the ego's outputs at a cell depend only on which collaborators' cells
have arrived *there*: one of 2^N subsets (bit j-1 of the subset index for collaborator slot j). For every frame we
precompute, for every subset and cell, tau_e, the per-cell losses and the head outputs; an environment step is then
a gather (:func:`gather_subset_tables`), equal to running the network (:func:`fuse_and_predict_direct`).

All downstream computations use F rounded to float16 (what is stored and transmitted), so the direct mode on the
stored features reproduces the tables to float32 round-off.
"""

from __future__ import annotations

import contextlib
import dataclasses
import json
import os
import time
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import h5py
import numpy as np
import torch

from .. import __version__
from ..data.frames import FRAMES_SCHEMA_VERSION, FramesCache
from ..errors import CacheError, cache_read_errors
from ..io import (
    ATTRS_DIGEST,
    HEADROOM_BYTES,
    atomic_path,
    attrs_digest,
    check_attrs_digest,
    check_free_space,
    sha256_json,
)
from .anchors import AnchorTargets, assign_targets
from .checkpoint import DetectorBundle
from .config import PretrainConfig, training_signature
from .dataset import FrameSample, load_samples
from .decode import sigmoid
from .losses import TargetTensors, loss_maps
from .model import CollaborativeDetector, confidence_map
from .threads import ThreadTuner

if TYPE_CHECKING:
    from rich.progress import Progress

FEATURES_SCHEMA_VERSION = 1


# --------------------------------------------------------------------------------------------------------------------
# Subsets, priorities, masks
# --------------------------------------------------------------------------------------------------------------------
def subset_membership(num_collaborators: int) -> np.ndarray:
    """(2^N, N) bool: subset s contains collaborator slot j (1-based) iff bit j-1 of s is set."""
    s = np.arange(2 ** num_collaborators)[:, None]
    return ((s >> np.arange(num_collaborators)[None, :]) & 1).astype(bool)


def received_subset_index(received: np.ndarray) -> np.ndarray:
    """(N, H, W) bool received-cell masks of the collaborators -> (H, W) subset index sum_j received_j << (j-1)."""
    received = np.asarray(received, dtype=bool)
    weights = (1 << np.arange(received.shape[0], dtype=np.int64))[:, None, None]
    return (received.astype(np.int64) * weights).sum(axis=0)


def selection_priority(tau_collab: np.ndarray, tau_ego: np.ndarray) -> np.ndarray:
    """Eq. (Mask) priority tau_j^0(x,y)^2 (1 - tau_e^0(x,y)); (N, H, W), (H, W) -> (N, H, W) float32."""
    return (np.asarray(tau_collab, np.float32) ** 2 * (1.0 - np.asarray(tau_ego, np.float32))[None]).astype(np.float32)


def selection_order(priority: np.ndarray) -> np.ndarray:
    """TOPK order of eq. (Mask): per collaborator the flat cell indices (iy * W + ix) by descending priority (ties by
    cell index); (N, H, W) -> (N, H*W) int32. The first k entries are the cells sent after k cells."""
    n = priority.shape[0]
    flat = priority.reshape(n, int(np.prod(priority.shape[1:])))
    return np.argsort(-flat, axis=1, kind="stable").astype(np.int32)


def cells_sent_mask(order: np.ndarray, sent: np.ndarray | list[int], shape: tuple[int, int]) -> np.ndarray:
    """(N, H*W) orders and cells sent per collaborator (N,) -> (N, H, W) received masks."""
    n, hw = order.shape
    mask = np.zeros((n, hw), dtype=bool)
    for j in range(n):
        k = int(min(max(sent[j], 0), hw))
        mask[j, order[j, :k]] = True
    return mask.reshape(n, *shape)


def top_fraction_mask(order: np.ndarray, fraction: float, shape: tuple[int, int], present: np.ndarray) -> np.ndarray:
    """Every present collaborator's top ``fraction`` of cells by its own selection priority (partial_30 uses 0.3)."""
    k = int(round(fraction * order.shape[1]))
    sent = [k if present[j] else 0 for j in range(order.shape[0])]
    return cells_sent_mask(order, sent, shape)


# --------------------------------------------------------------------------------------------------------------------
# Targets as tensors
# --------------------------------------------------------------------------------------------------------------------
def targets_to_tensors(targets: list[AnchorTargets], device: torch.device | str = "cpu") -> TargetTensors:
    return TargetTensors(
        labels=torch.from_numpy(np.stack([t.labels for t in targets]).astype(np.int64)).to(device),
        reg=torch.from_numpy(np.stack([t.reg for t in targets])).to(device),
        dir=torch.from_numpy(np.stack([t.dir for t in targets]).astype(np.int64)).to(device),
        num_pos=torch.tensor([float(t.num_pos) for t in targets], device=device),
    )


def _repeat_targets(t: TargetTensors, n: int) -> TargetTensors:
    return TargetTensors(t.labels.expand(n, *t.labels.shape[1:]), t.reg.expand(n, *t.reg.shape[1:]),
                         t.dir.expand(n, *t.dir.shape[1:]), t.num_pos.expand(n))


# --------------------------------------------------------------------------------------------------------------------
# Direct mode and tables
# --------------------------------------------------------------------------------------------------------------------
def round_features(feats: torch.Tensor) -> torch.Tensor:
    """F as stored and transmitted: float16 values, computed on in float32."""
    return feats.to(torch.float16).to(torch.float32)


@torch.no_grad()
def encode_agents(model: CollaborativeDetector, points: list[np.ndarray], present: np.ndarray,
                  device: torch.device | str = "cpu") -> torch.Tensor:
    """Phi_enc for every agent slot of one frame -> (A, D, H, W) float32 holding float16 values (absent: zeros)."""
    a = len(points)
    slots = [i for i in range(a) if present[i]]
    g = model.grid
    d = model.cfg.feature_channels
    out = torch.zeros(a, d, g.cells, g.cells, device=device)
    if slots:
        out[slots] = model.encode(model.voxelize([points[i] for i in slots])).float()
    return round_features(out)


def _received_slots(received_collab: torch.Tensor, present: torch.Tensor) -> torch.Tensor:
    """(S, N, H, W) collaborator masks -> (S, A, H, W) with the ego always received and absent agents never."""
    s, n, h, w = received_collab.shape
    ego = torch.ones(s, 1, h, w, dtype=torch.bool, device=received_collab.device)
    rec = torch.cat([ego, received_collab], dim=1)
    return rec & present.view(1, -1, 1, 1)


def _outputs(model: CollaborativeDetector, feats: torch.Tensor, rec: torch.Tensor, targets: TargetTensors | None,
             fast: bool = False) -> dict[str, torch.Tensor]:
    """The heads' outputs (and, with targets, the per-cell losses) of one frame for the received sets ``rec``
    (S, A, H, W); ``feats`` (A, D, H, W) zero where an agent is absent (the fusion's ``fuse_sets``)."""
    s = rec.shape[0]
    fused = model.fusion.fuse_sets(feats, rec, fast=fast)
    cls, reg, dr = model.heads(fused)
    out = {"cls": cls, "reg": reg, "dir": dr, "tau_e": confidence_map(cls)}
    if targets is not None:
        l_cls, l_loc, l_dir = loss_maps(cls, reg, dr, _repeat_targets(targets, s), model.cfg)
        out.update(l_cls=l_cls, l_loc=l_loc, l_dir=l_dir)
    return out


@torch.no_grad()
def fuse_and_predict_direct(model: CollaborativeDetector, feats: torch.Tensor, received: np.ndarray | torch.Tensor,
                            present: np.ndarray, targets: TargetTensors | None = None) -> dict[str, np.ndarray]:
    """Direct mode: Phi_fus + heads on arbitrary per-collaborator received-cell masks (fusion eq. of Sec. III-A).

    ``feats`` (A, D, H, W) (slot 0 the ego), ``received`` (N, H, W) bool, ``present`` (A,) bool, ``targets`` a batch of
    one frame. Returns per-cell cls (H, W, A), reg (H, W, A, 7), dir (H, W, A, 2), tau_e (H, W) and, with targets,
    l_cls / l_loc / l_dir (H, W), all float32 numpy."""
    dev = feats.device
    rec_c = torch.as_tensor(np.asarray(received, dtype=bool), device=dev).unsqueeze(0)
    pres = torch.as_tensor(np.asarray(present, dtype=bool), device=dev)
    rec = _received_slots(rec_c, pres)
    safe = torch.where(rec[0][:, None], feats, torch.zeros((), device=dev))
    out = _outputs(model, safe, rec, targets)
    return {k: v[0].float().cpu().numpy() for k, v in out.items()}


@torch.no_grad()
def subset_tables(model: CollaborativeDetector, feats: torch.Tensor, present: np.ndarray,
                  targets: TargetTensors | None = None, fast: bool = True) -> dict[str, np.ndarray]:
    """Exact per-cell subset tables of one frame: for all 2^N received sets at once, the direct mode's outputs,
    shapes (S, H, W[, A[, k]]), float32. Entry [s, y, x] equals the direct mode at cell (y, x) for any masks whose
    received set at (y, x) is s. ``fast``: the fusion's fast form of ``fuse_sets`` (DiscoNet's: one contraction,
    ``fusion.softmax_weighted_sum``) rather than its plain one; equal to float round-off (tested)."""
    dev = feats.device
    n = feats.shape[0] - 1
    member = torch.as_tensor(subset_membership(n), device=dev)  # (S, N)
    h, w = feats.shape[-2:]
    rec_c = member[:, :, None, None].expand(-1, -1, h, w)
    pres = torch.as_tensor(np.asarray(present, dtype=bool), device=dev)
    rec = _received_slots(rec_c, pres)
    safe = torch.where(pres.view(-1, 1, 1, 1), feats, torch.zeros((), device=dev))
    out = _outputs(model, safe, rec, targets, fast=fast)
    return {k: v.float().cpu().numpy() for k, v in out.items()}


def zero_undecodable(tables: dict[str, np.ndarray], score_threshold: float) -> dict[str, np.ndarray]:
    """The tables with ``reg`` and ``dir`` set to 0 at every (subset, cell, anchor) whose stored class logit is below
    the score threshold. Decoding (:func:`decode.decode_detections`) only ever reads anchors at or above it, so
    detections and AP are unchanged bit for bit, and the zeros compress to almost nothing: the two tables were
    about half of the cache."""
    keep = sigmoid(np.asarray(tables["cls"], np.float32)) >= score_threshold  # (S, H, W, A), as decode computes it
    out = dict(tables)
    for key in ("reg", "dir"):
        if key in tables:
            out[key] = np.where(keep[..., None], tables[key], np.zeros((), dtype=tables[key].dtype))
    return out


def gather_subset_tables(tables: dict[str, np.ndarray], subset_index: np.ndarray) -> dict[str, np.ndarray]:
    """Per-cell lookup: ``tables[k]`` (S, H, W, ...) and ``subset_index`` (H, W) -> (H, W, ...) per key."""
    h, w = subset_index.shape
    iy, ix = np.meshgrid(np.arange(h), np.arange(w), indexing="ij")
    return {k: np.asarray(v)[subset_index, iy, ix] for k, v in tables.items()}


# --------------------------------------------------------------------------------------------------------------------
# The features cache file
# --------------------------------------------------------------------------------------------------------------------
TABLE_DTYPES = {"tau_e": "float32", "l_cls": "float32", "l_loc": "float32", "l_dir": "float32",
                "cls": "float32", "reg": "float16", "dir": "float16"}


@dataclass
class FrameRecord:
    """Everything the features cache stores for one frame."""

    index: int
    split: int
    present: np.ndarray  # (A,)
    feats: np.ndarray  # (A, D, H, W) float16
    tau0: np.ndarray  # (A, H, W) float32
    priority: np.ndarray  # (N, H, W)
    order: np.ndarray  # (N, H*W)
    targets: AnchorTargets
    boxes: np.ndarray  # (G, 7)
    ignore: np.ndarray  # (G,)
    tables: dict[str, np.ndarray] | None


class FeaturesWriter:
    """Writes a features cache frame by frame into an open HDF5 file (the caller makes the write atomic)."""

    def __init__(self, h5: h5py.File, num_frames: int, num_agents: int, feature_channels: int, cells: int,
                 num_anchors: int, with_tables: bool, attrs: dict[str, Any]):
        self.h5 = h5
        fr, a, d, h, n = num_frames, num_agents, feature_channels, cells, num_agents - 1
        s = 2 ** n
        self.with_tables = with_tables
        # the subset tables (uncompressed) dominate: refuse at once when they cannot fit, and keep room while writing
        k = num_anchors
        self._frame_bytes = 4 * (a * h * h + n * h * h * 2 + s * h * h * 4 + s * h * h * k) + 2 * s * h * h * k * 9 \
            if with_tables else 4 * (a * h * h + n * h * h * 2) + 2 * a * d * h * h
        check_free_space(h5.filename, fr * self._frame_bytes)
        self.gt_boxes: list[np.ndarray] = []
        self.gt_ignore: list[np.ndarray] = []
        for key, v in attrs.items():
            h5.attrs[key] = v
        h5.attrs[ATTRS_DIGEST] = attrs_digest(h5.attrs)

        def ds(name: str, shape: tuple[int, ...], dtype: str, chunks: tuple[int, ...] | None = None,
               compression: str | None = None, shuffle: bool = False) -> None:
            ok = all(x > 0 for x in shape)  # HDF5 cannot chunk an empty dimension (N = 0 collaborators)
            create_dataset(h5, name, shape=shape, dtype=dtype, chunks=chunks if ok else None,
                           compression=compression if ok else None, shuffle=shuffle and ok)
        ds("frames/index", (fr,), "int64")
        ds("frames/split", (fr,), "uint8")
        ds("frames/present", (fr, a), "bool")
        ds("features/F", (fr, a, d, h, h), "float16", chunks=(1, a, d, h, h), compression="lzf")
        ds("features/tau0", (fr, a, h, h), "float32", chunks=(1, a, h, h), compression="lzf", shuffle=True)
        ds("selection/priority", (fr, n, h, h), "float32", chunks=(1, n, h, h), compression="lzf", shuffle=True)
        ds("selection/order", (fr, n, h * h), "int32", chunks=(1, n, h * h))
        ds("targets/labels", (fr, h, h, num_anchors), "int8", chunks=(1, h, h, num_anchors), compression="lzf")
        ds("targets/reg", (fr, h, h, num_anchors, 7), "float32", chunks=(1, h, h, num_anchors, 7),
           compression="lzf")
        ds("targets/dir", (fr, h, h, num_anchors), "int8", chunks=(1, h, h, num_anchors), compression="lzf")
        ds("targets/num_pos", (fr,), "int32")
        if with_tables:
            # all lossless: lzf, with the byte shuffle where it helps (dense float32 maps; not the mostly-zero loss
            # maps, nor reg / dir, zero wherever no detection can be decoded: see zero_undecodable)
            for key in ("tau_e", "l_cls", "l_loc", "l_dir"):
                ds(f"tables/{key}", (fr, s, h, h), TABLE_DTYPES[key], chunks=(1, s, h, h), compression="lzf",
                   shuffle=key in ("tau_e", "l_cls"))
            ds("tables/cls", (fr, s, h, h, num_anchors), TABLE_DTYPES["cls"], chunks=(1, s, h, h, num_anchors),
               compression="lzf", shuffle=True)
            ds("tables/reg", (fr, s, h, h, num_anchors, 7), TABLE_DTYPES["reg"], chunks=(1, s, h, h, num_anchors, 7),
               compression="lzf")
            ds("tables/dir", (fr, s, h, h, num_anchors, 2), TABLE_DTYPES["dir"], chunks=(1, s, h, h, num_anchors, 2),
               compression="lzf")

    def write(self, i: int, rec: FrameRecord) -> None:
        h5 = self.h5
        check_free_space(h5.filename, 2 * self._frame_bytes + HEADROOM_BYTES)
        h5["frames/index"][i] = rec.index
        h5["frames/split"][i] = rec.split
        h5["frames/present"][i] = rec.present
        h5["features/F"][i] = rec.feats
        h5["features/tau0"][i] = rec.tau0
        h5["selection/priority"][i] = rec.priority
        h5["selection/order"][i] = rec.order
        h5["targets/labels"][i] = rec.targets.labels
        h5["targets/reg"][i] = rec.targets.reg
        h5["targets/dir"][i] = rec.targets.dir.astype(np.int8)
        h5["targets/num_pos"][i] = rec.targets.num_pos
        if self.with_tables and rec.tables is not None:
            for key, dt in TABLE_DTYPES.items():
                h5[f"tables/{key}"][i] = rec.tables[key].astype(dt)
        self.gt_boxes.append(np.asarray(rec.boxes, np.float32).reshape(-1, 7))
        self.gt_ignore.append(np.asarray(rec.ignore, bool))

    def finish(self, anchors: np.ndarray) -> None:
        boxes = np.concatenate(self.gt_boxes) if self.gt_boxes else np.zeros((0, 7), np.float32)
        ign = np.concatenate(self.gt_ignore) if self.gt_ignore else np.zeros(0, bool)
        offs = np.concatenate([[0], np.cumsum([len(b) for b in self.gt_boxes])]).astype(np.int64)
        create_dataset(self.h5, "gt/boxes", data=boxes.astype(np.float32))
        create_dataset(self.h5, "gt/ignore", data=ign)
        create_dataset(self.h5, "gt/offsets", data=offs)
        create_dataset(self.h5, "anchors", data=anchors.astype(np.float32))


def create_dataset(h5: h5py.File, name: str, **kw: Any) -> h5py.Dataset:
    """Every dataset of a features cache, with a fletcher32 checksum per chunk where it can be chunked (not an empty
    one): in-place corruption fails to read instead of reading wrong numbers."""
    shape = kw["data"].shape if "data" in kw else kw["shape"]
    return h5.create_dataset(name, fletcher32=all(x > 0 for x in shape), **kw)


class FeaturesCache:
    """Read-only view of a ``features-<hash>.h5`` file (layout in docs/perception.md). A read error (a chunk that
    fails its checksum, a damaged file) is a one-line :class:`CacheError` naming the file."""

    def __init__(self, path: str | Path):
        self.path = Path(path)
        if not self.path.is_file():
            raise CacheError(f"{self.path}: features cache not found", hint="run `schedcp pretrain` first")
        try:
            self.h5 = h5py.File(self.path, "r")
        except OSError as exc:
            raise CacheError(f"{self.path}: unreadable features cache ({exc})",
                             hint="delete it and run `schedcp pretrain --resume`") from None
        try:
            self.attrs = {k: (v.decode("utf-8", "replace") if isinstance(v, bytes) else v)
                          for k, v in self.h5.attrs.items()}
            check_attrs_digest(self.h5.attrs, self.path, "delete it and run `schedcp pretrain`")
            try:
                version = int(self.attrs.get("schema_version", -1))
            except (TypeError, ValueError):
                version = -1
            if version != FEATURES_SCHEMA_VERSION:
                raise CacheError(f"{self.path}: features cache schema version {self.attrs.get('schema_version')}, "
                                 f"this schedcp reads {FEATURES_SCHEMA_VERSION}",
                                 hint="rebuild it with `schedcp pretrain`")
            with self.reading("its index"):
                self.index = self.h5["frames/index"][...]
                self.split = self.h5["frames/split"][...]
                self.present = self.h5["frames/present"][...]
                self.gt_offsets = self.h5["gt/offsets"][...]
                self.anchors = self.h5["anchors"][...]
                self.num_collaborators = int(self.attrs["num_collaborators"])
                self.has_tables = "tables" in self.h5
                self.detector_config = json.loads(self.attrs["detector_config"])
                if not isinstance(self.detector_config, dict):
                    raise ValueError("detector_config is not a JSON object")
        except BaseException:
            self.h5.close()
            raise

    def __len__(self) -> int:
        return len(self.index)

    def close(self) -> None:
        self.h5.close()

    def __enter__(self) -> FeaturesCache:
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()

    def reading(self, what: str) -> contextlib.AbstractContextManager[None]:
        """Read errors inside the block become one-line CacheErrors naming the file and ``what``."""
        return cache_read_errors(self.path, what, "delete it and rerun `schedcp pretrain --resume`")

    def read(self, name: str, sel: Any = Ellipsis) -> np.ndarray:
        with self.reading(f"'{name}'"):
            return self.h5[name][sel]

    def shape(self, name: str) -> tuple[int, ...]:
        with self.reading(f"'{name}'"):
            return tuple(self.h5[name].shape)

    def rows(self, split_code: int) -> np.ndarray:
        """Rows (not frames.h5 indices) of the frames of a split (0 train, 1 val, 2 test)."""
        return np.flatnonzero(self.split == split_code)

    def features(self, row: int) -> np.ndarray:
        return self.read("features/F", row)

    def tables(self, row: int, keys: tuple[str, ...] = tuple(TABLE_DTYPES)) -> dict[str, np.ndarray]:
        return {k: self.read(f"tables/{k}", row).astype(np.float32) for k in keys}

    def gt(self, row: int) -> tuple[np.ndarray, np.ndarray]:
        lo, hi = self.gt_offsets[row], self.gt_offsets[row + 1]
        return self.read("gt/boxes", slice(lo, hi)), self.read("gt/ignore", slice(lo, hi))

    def targets(self, row: int) -> AnchorTargets:
        with self.reading(f"the targets of row {row}"):
            return AnchorTargets(self.h5["targets/labels"][row], self.h5["targets/reg"][row],
                                 self.h5["targets/dir"][row].astype(np.int64), int(self.h5["targets/num_pos"][row]))

    def order(self, row: int) -> np.ndarray:
        return self.read("selection/order", row)


# --------------------------------------------------------------------------------------------------------------------
# Building the features cache (the detector run over every frame, through the writer above)
# --------------------------------------------------------------------------------------------------------------------
def features_hash(detector_sha: str, frames_input_hash: str, with_tables: bool) -> str:
    return sha256_json({"detector": detector_sha, "frames": frames_input_hash, "tables": with_tables,
                        "schema": FEATURES_SCHEMA_VERSION})[:12]


def build_features_cache(bundle: DetectorBundle, frames: FramesCache, path: Path, cfg: PretrainConfig,
                         with_tables: bool, prog: Progress | None = None, device: torch.device | str = "cpu",
                         chunk: int = 32, tuner: ThreadTuner | None = None) -> float:
    """Encode every frame of ``frames`` and write the features cache atomically; returns frames/s."""
    n_frames = len(frames)
    a = frames.num_agents
    g = bundle.grid
    attrs = {
        "schema_version": FEATURES_SCHEMA_VERSION,
        "config": json.dumps(training_signature(cfg), sort_keys=True),
        "input_hash": sha256_json({"detector": bundle.sha256, "frames": frames.attrs.get("input_hash", "")}),
        "package_version": __version__,
        "dataset": cfg.dataset,
        "detector_path": "detector/detector.pt",  # paths in a cache are relative to its dataset folder
        "detector_sha256": str(bundle.sha256),
        "frames_path": "frames.h5",
        "frames_input_hash": str(frames.attrs.get("input_hash", "")),
        "frames_schema_version": FRAMES_SCHEMA_VERSION,
        "detector_config": json.dumps(dataclasses.asdict(bundle.cfg), sort_keys=True),
        "agent_names": json.dumps(frames.agent_names),
        "agent_kinds": json.dumps(frames.agent_kinds),
        "num_collaborators": a - 1,
        "num_anchors": len(bundle.cfg.anchor_yaws),
        "feature_channels": bundle.cfg.feature_channels,
        "grid_cells": g.cells,
        "cell_size_m": g.cell_size_m,
        "bev_range_m": g.range_m,
        "subset_tables": bool(with_tables),
        "score_threshold": bundle.cfg.score_threshold,
        "loss_weights": json.dumps({"cls": bundle.cfg.w_cls, "loc": bundle.cfg.w_loc, "dir": bundle.cfg.w_dir}),
    }
    task = prog.add_task("features", total=n_frames, loss="-", fps="-") if prog is not None else None
    if tuner is not None:
        tuner.start_epoch(n_frames)
    t0 = time.perf_counter()
    bundle.model.eval()
    with atomic_path(path) as tmp:
        with h5py.File(tmp, "w") as h5:
            writer = FeaturesWriter(h5, n_frames, a, bundle.cfg.feature_channels, g.cells,
                                    len(bundle.cfg.anchor_yaws), with_tables, attrs)
            for lo in range(0, n_frames, chunk):
                idx = np.arange(lo, min(lo + chunk, n_frames))
                for s in load_samples(frames, idx, bundle.cfg.min_points_gt):
                    if tuner is not None:
                        tuner.before_step()
                    t_frame = time.perf_counter()
                    writer.write(s.index, frame_record(bundle, s, int(frames.split_code[s.index]), with_tables,
                                                       device))
                    if tuner is not None:
                        tuner.after_step(time.perf_counter() - t_frame, float(s.present.sum()))
                    if task is not None:
                        assert prog is not None  # task is only set with prog
                        done = s.index + 1
                        prog.update(task, completed=done, fps=f"{done / (time.perf_counter() - t0):.1f}")
            writer.finish(bundle.anchors)
        os.chmod(tmp, 0o644)
    return n_frames / max(time.perf_counter() - t0, 1e-9)


@torch.no_grad()
def frame_record(bundle: DetectorBundle, s: FrameSample, split: int, with_tables: bool,
                 device: torch.device | str = "cpu") -> FrameRecord:
    """Everything the features cache holds for one frame."""
    model = bundle.model
    feats = encode_agents(model, s.points, s.present, device)  # (A, D, H, W), float16 values
    tau0_t = confidence_map(model.heads(feats)[0])  # Phi_gen(F_j) of each agent alone: tau_j^0 (eq. confmap_gen)
    tau0 = torch.where(torch.as_tensor(s.present, device=tau0_t.device)[:, None, None], tau0_t, 0.0).cpu().numpy()
    prio = selection_priority(tau0[1:], tau0[0])
    targets = assign_targets(bundle.anchors, s.boxes, s.ignore, bundle.cfg)
    tables = None
    if with_tables:
        tables = zero_undecodable(subset_tables(model, feats, s.present, targets_to_tensors([targets], feats.device)),
                                  bundle.cfg.score_threshold)
    return FrameRecord(index=s.index, split=split, present=s.present, feats=feats.cpu().numpy().astype(np.float16),
                       tau0=tau0.astype(np.float32), priority=prio, order=selection_order(prio), targets=targets,
                       boxes=s.boxes, ignore=s.ignore, tables=tables)


def remove_stale_features(dataset_dir: Path, keep: Path) -> None:
    """Features caches of a detector that has been replaced are dead weight (hundreds of MB): remove them."""
    for other in dataset_dir.glob("features-*.h5"):
        if other != keep:
            other.unlink(missing_ok=True)


def features_match_detector(path: Path, detector_sha: str) -> bool:
    try:
        with FeaturesCache(path) as fc:
            return fc.attrs.get("detector_sha256") == detector_sha
    except (CacheError, OSError, KeyError):
        return False
