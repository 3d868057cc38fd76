"""From the caches to the scheduling environment: the subset tables, link geometry and channel inputs of a split,
and the labelled vehicles and box IoUs the oracle reads."""

from __future__ import annotations

import contextlib
import dataclasses
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import numpy as np

from ..data.frames import SPLIT_CODES, FramesCache
from ..errors import CacheError
from ..io import sha256_file
from ..paths import DatasetDir
from ..perception.anchors import apply_direction, assign_targets, background_cells, decode_boxes, object_cells
from ..perception.config import detector_config_from_dict
from ..perception.decode import decode_detections
from ..perception.geometry import box_corners_bev, quad_intersection_area
from ..perception.ldet import detection_loss_weights, weighted_detection_loss
from .channel import ChannelConfig, update_shadowing_db
from .env import SchedulingData


def link_geometry(frames: FramesCache, indices: np.ndarray, channel: ChannelConfig
                  ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Per frame and collaborator: distance to the ego (m), relative speed |v_j - v_e| (m/s), antenna height, present."""
    with frames:
        pose = frames.read("agents/pose")[indices]
        vel = frames.read("agents/velocity")[indices]
    present = frames.present[indices][:, 1:]
    dist = np.hypot(pose[:, 1:, 0], pose[:, 1:, 1])
    rel = np.linalg.norm(vel[:, 1:, :2] - vel[:, :1, :2], axis=-1)
    kinds = np.array([k == "rsu" for k in frames.agent_kinds[1:]])
    height = np.where(kinds, channel.rsu_antenna_m, channel.vehicle_antenna_m)[None].repeat(len(indices), 0)
    return dist, rel, height, present


def scene_shadowing(frames: FramesCache, indices: np.ndarray, channel: ChannelConfig, seed: int) -> np.ndarray:
    """Log-normal shadowing of every link, correlated along each scene by the distance moved (10 m decorrelation).

    The chain of a scene starts at its first keyframe from a generator keyed by (seed, scene), so a frame's
    shadowing does not depend on which other frames are loaded."""
    with frames:
        gpose = frames.read("agents/global_pose")
    n = frames.num_collaborators
    out = np.zeros((len(indices), n))
    scenes = frames.scene
    cache: dict[int, dict[int, np.ndarray]] = {}
    for row, idx in enumerate(indices):
        s = int(scenes[idx])
        if s not in cache:
            members = np.flatnonzero(scenes == s)
            members = members[np.argsort(frames.keyframe[members], kind="stable")]
            rng = np.random.default_rng([int(seed), s, 0x5D])
            sh = rng.normal(0.0, channel.shadowing_std_db, n)
            chain = {}
            prev = None
            for m in members:
                if prev is not None:
                    # a link's shadowing decorrelates with the distance its two ends moved relative to each other
                    rel_prev = gpose[prev, 1:, :2] - gpose[prev, :1, :2]
                    rel_now = gpose[m, 1:, :2] - gpose[m, :1, :2]
                    moved = np.linalg.norm(rel_now - rel_prev, axis=-1)
                    sh = update_shadowing_db(sh, moved, channel.shadowing_std_db, channel.shadowing_decorrelation_m,
                                             rng)
                chain[int(m)] = sh.copy()
                prev = m
            cache[s] = chain
        out[row] = cache[s][int(idx)]
    return out


def load_scheduling_data(features, frames: FramesCache, split: str, channel: ChannelConfig, seed: int = 0,
                         max_frames: int | None = None, rows: np.ndarray | None = None,
                         teacher: bool = False) -> SchedulingData:
    """Everything the environment needs for the frames of ``split``: the subset tables from the features cache
    (tau_e, L_det by :func:`weighted_detection_loss`, L_cls), tau_j^0, the selection orders, and link
    geometry from frames.h5. ``rows`` (features-cache rows) overrides ``split``. ``teacher``: also the label-free
    reference's tables (:func:`teacher_box_tables`; the label-free reward's "teacher" term reads them)."""
    if features.num_collaborators < 1:
        raise CacheError(f"{features.path}: the dataset has no collaborators (its only LiDAR is the ego's): "
                         "there is nobody to schedule",
                         hint="preprocess a dataset with other agents' LiDAR sweeps (max_collaborators >= 1)")
    if not features.has_tables:
        raise CacheError(f"{features.path}: features cache has no subset tables",
                         hint="the scheduler needs them: rerun `schedcp pretrain` with "
                         "[pretrain] max_table_collaborators at least the dataset's collaborators")
    rows = features.rows(SPLIT_CODES[split]) if rows is None else np.asarray(rows, dtype=np.int64)
    if max_frames is not None:
        rows = rows[:max_frames]
    det = features.detector_config
    weights = detection_loss_weights(det)
    n = features.num_collaborators
    h = int(features.shape("features/tau0")[-1])
    c = h * h
    s = 1 << n
    tau0 = np.zeros((len(rows), n + 1, c), np.float32)
    order = np.zeros((len(rows), n, c), np.int32)
    tau_e = np.zeros((len(rows), s, c), np.float32)
    l_det = np.zeros((len(rows), s, c), np.float32)
    l_cls = np.zeros((len(rows), s, c), np.float32)
    objects = np.zeros((len(rows), c), bool)
    for i, r in enumerate(rows):
        tau0[i] = features.read("features/tau0", r).reshape(n + 1, c)
        order[i] = features.order(r)
        t = features.tables(r, ("tau_e", "l_cls", "l_loc", "l_dir"))
        tau_e[i] = t["tau_e"].reshape(s, c)
        l_cls[i] = t["l_cls"].reshape(s, c)
        l_det[i] = weighted_detection_loss(t["l_cls"], t["l_loc"], t["l_dir"], weights).reshape(s, c)
        objects[i] = object_cells(features.targets(r).labels)
    idx = features.index[rows]
    dist, rel, height, present = link_geometry(frames, idx, channel)
    shadow = scene_shadowing(frames, idx, channel, seed)
    data = SchedulingData(frame_ids=idx, tau0=tau0, order=order, tau_e=tau_e, l_det=l_det, l_cls=l_cls,
                          distance_m=dist, relative_speed_mps=rel, tx_height_m=height, present=present,
                          shadowing_db=shadow, score_threshold=float(det["score_threshold"]), grid_shape=(h, h),
                          objects=objects, is_rsu=np.array([k == "rsu" for k in frames.agent_kinds[1:]]))
    if teacher:
        data.teacher_vehicle_of_cell, data.teacher_box_iou = teacher_box_tables(features, rows)
    return data


def with_channel_seed(data: SchedulingData, frames: FramesCache, channel: ChannelConfig, seed: int) -> SchedulingData:
    """``data`` (from :func:`load_scheduling_data`) as it loads for channel seed ``seed``: the seed draws only the
    links' shadowing, so that is drawn again and every table, with what is derived from them, is shared."""
    out = dataclasses.replace(data, shadowing_db=scene_shadowing(frames, data.frame_ids, channel, seed))
    out._derived = data._derived  # rank, initial statistics, teacher tables: the same for every seed
    return out


def check_features_match(features: Any, frames: FramesCache, detector: Path) -> None:
    """The features must come from this frames cache and from the detector now in ``detector/detector.pt`` (every
    stage that reads both checks it: a features cache of another frames cache or detector is a one-line error)."""
    fh = features.attrs.get("frames_input_hash")
    if fh is not None and fh != frames.attrs.get("input_hash"):
        raise CacheError(f"{features.path}: features were built from another frames cache",
                         hint="rerun `schedcp pretrain`")
    want = features.attrs.get("detector_sha256")
    if want is not None and detector.is_file() and sha256_file(detector) != want:
        raise CacheError(f"{features.path}: features were built by another detector than {detector}",
                         hint="rerun `schedcp pretrain` to rebuild the features")


def inputs_fingerprint(d: DatasetDir) -> dict[str, tuple[int, int, int] | str | None]:
    """What identifies the frames cache, the current features cache and the detector on disk now (inode, size,
    modification time; None where absent): a stage takes it when it starts and compares before it writes
    (:func:`check_inputs_unchanged`), so that a ``preprocess --force`` or ``pretrain`` meanwhile is never mixed
    into its results."""
    out: dict[str, tuple[int, int, int] | str | None] = {}  # (inode, size, mtime) per input, and its file name
    try:
        features = d.features()
    except CacheError:
        features = None
    for key, path in (("frames", d.frames), ("features", features), ("detector", d.detector)):
        try:
            st = path.stat() if path is not None else None
        except OSError:
            st = None
        out[key] = None if st is None else (st.st_ino, st.st_size, st.st_mtime_ns)
        out[f"{key}_name"] = None if path is None else path.name
    return out


def check_inputs_unchanged(d: DatasetDir, before: dict[str, Any], what: str) -> None:
    """A one-line error (nothing written) if the inputs changed since ``before`` (:func:`inputs_fingerprint`)."""
    now = inputs_fingerprint(d)
    changed = [k for k in ("frames", "features", "detector") if now[k] != before[k]
               or now[f"{k}_name"] != before[f"{k}_name"]]
    if changed:
        names = {"frames": "frames.h5", "features": "the features cache", "detector": "detector/detector.pt"}
        raise CacheError(f"{d.path}: {' and '.join(names[k] for k in changed)} changed while {what} ran (another "
                         "preprocess or pretrain); nothing was written", hint="rerun the command")


def open_dataset_caches(d: DatasetDir) -> tuple[FramesCache, Any]:
    """The frames cache and the current features cache of the dataset folder ``d``, checked to belong together
    (:func:`check_features_match`); one-line errors when either is missing. The caller closes the features."""
    from ..perception.features import FeaturesCache

    frames = FramesCache(d.require_frames())
    features = FeaturesCache(d.features())
    try:
        check_features_match(features, frames, d.detector)
    except BaseException:
        features.close()
        raise
    return frames, features


@contextlib.contextmanager
def open_scheduling_caches(cache_root: str | Path, dataset: str) -> Iterator[tuple[FramesCache, Any]]:
    """The frames cache and the current features cache of ``dataset`` (:func:`open_dataset_caches`); the
    features cache is closed on leaving."""
    frames, features = open_dataset_caches(DatasetDir(cache_root, dataset))
    try:
        yield frames, features
    finally:
        features.close()


def open_split(cache_root: str | Path, dataset: str, split: str, channel: ChannelConfig | None = None, *,
               seed: int = 0, max_frames: int | None = None) -> SchedulingData:
    """:func:`load_scheduling_data` of ``split`` straight from the cache: what the environment needs, in memory."""
    with open_scheduling_caches(cache_root, dataset) as (frames, features):
        return load_scheduling_data(features, frames, split, channel or ChannelConfig(), seed=seed,
                                    max_frames=max_frames)


def vehicle_box_tables(features, rows: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Per frame: the labelled vehicle of each cell (F, C) int: -1 where the cell holds no positive anchor, -2 where
    every anchor of the cell is a negative (background: a detection there is a false one); and per received subset
    and cell the BEV IoU with its vehicle of the box the cell's best positive anchor predicts at that subset
    (F, S, C) float32 (0 where no positive anchor).

    A positive anchor's GT box is its regression target decoded (the labelled box nearest to it identifies the
    vehicle); its prediction is the subset's regression output decoded, with the direction bin
    applied to both, so the IoU is the localisation AP@0.5 / AP@0.7 checks."""
    return _box_tables(features, rows, lambda r, t: (features.targets(r), features.gt(r)[0]))


def teacher_box_tables(features, rows: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """:func:`vehicle_box_tables` with full collaboration's detections in place of the labels (the label-free
    reference, ``teacher``): each frame's vehicles are the boxes the detector keeps on every collaborator's features
    (decoded and suppressed as in evaluation), its anchors labelled against them by the training rule
    (:func:`~schedcp_cli.perception.anchors.assign_targets`). Reads no label: only the features cache's head
    outputs."""
    cfg = detector_config_from_dict(features.detector_config)
    anchors = features.anchors

    def pseudo_labels(r: int, t: dict[str, np.ndarray]) -> tuple[Any, np.ndarray]:
        s = 1 << features.num_collaborators
        full = s - 1  # the subset of every collaborator
        cls, reg, dr = (np.asarray(t[k], np.float32).reshape(s, -1)[full] for k in ("cls", "reg", "dir"))
        det = decode_detections(cls, reg, dr, anchors, cfg)
        return assign_targets(anchors, det.boxes, None, cfg), det.boxes

    return _box_tables(features, rows, pseudo_labels)


def _box_tables(features, rows: np.ndarray, labels_of: Callable[[int, dict[str, np.ndarray]], tuple[Any, np.ndarray]]
                ) -> tuple[np.ndarray, np.ndarray]:
    """The tables of :func:`vehicle_box_tables` from ``labels_of(row, head outputs) -> (anchor targets, boxes
    (G, 7))``: the labels or full collaboration's detections."""
    cfg = detector_config_from_dict(features.detector_config)
    anchors = features.anchors  # (H, W, A, 7)
    h, w, a = anchors.shape[:3]
    c = h * w
    s = 1 << features.num_collaborators
    out = np.zeros((len(rows), s, c), np.float32)
    vehicle = np.full((len(rows), c), -1, np.int64)
    for i, r in enumerate(np.asarray(rows, np.int64)):
        t = features.tables(int(r), ("cls", "reg", "dir"))
        tg, boxes = labels_of(int(r), t)
        vehicle[i, background_cells(tg.labels)] = -2
        pos = np.flatnonzero(tg.labels.reshape(-1) == 1)  # positive anchors, flat over (H, W, A)
        if len(pos) == 0:
            continue
        flat_anchors = anchors.reshape(-1, 7)[pos]
        gt = decode_boxes(tg.reg.reshape(-1, 7)[pos], flat_anchors)
        gt[:, 6] = apply_direction(gt[:, 6], tg.dir.reshape(-1)[pos], cfg.dir_offset)
        # the vehicle of each positive anchor: the labelled box its decoded target lies on
        d = np.hypot(gt[:, None, 0] - boxes[None, :, 0], gt[:, None, 1] - boxes[None, :, 1])
        veh = np.argmin(d, axis=1) if len(boxes) else np.zeros(len(pos), np.int64)
        reg = np.asarray(t["reg"], np.float32).reshape(s, -1, 7)[:, pos]  # (S, P, 7)
        dr = np.asarray(t["dir"], np.float32).reshape(s, -1, 2)[:, pos]
        pred = decode_boxes(reg, flat_anchors[None])
        pred[..., 6] = apply_direction(pred[..., 6], (dr[..., 1] > dr[..., 0]).astype(np.int64), cfg.dir_offset)
        pa = pred.reshape(-1, 7)
        gb = np.broadcast_to(gt[None], pred.shape).reshape(-1, 7)
        inter = quad_intersection_area(box_corners_bev(pa), box_corners_bev(gb))
        union = pa[:, 3] * pa[:, 4] + gb[:, 3] * gb[:, 4] - inter
        iou = np.where(union > 0, inter / np.maximum(union, 1e-9), 0.0).reshape(s, len(pos))
        # per cell: the positive anchor the detector scores highest at that subset
        score = np.asarray(t["cls"], np.float32).reshape(s, -1)[:, pos]  # (S, P) logits
        cell = pos // a
        best = np.full((s, c), -np.inf, np.float32)
        # ufunc.at takes a tuple index; numpy's stubs do not list one (the two ignores below)
        np.maximum.at(best, (slice(None), cell), score)  # type: ignore[arg-type]
        is_best = score >= best[:, cell]
        q = np.zeros((s, c), np.float32)
        np.maximum.at(q, (slice(None), cell), np.where(is_best, iou, 0.0).astype(np.float32))  # type: ignore[arg-type]
        out[i] = q
        vehicle[i, cell[::-1]] = veh[::-1]  # a cell with anchors of two vehicles keeps its first anchor's
    return vehicle, out
