"""``run_pretrain``: train the detector with random partial reception, write the features cache, evaluate AP.

Artifacts under ``<cache>/<dataset>/``:
  detector/checkpoint.pt    every epoch (atomic): weights, optimiser, schedule, history (for an exact --resume:
                            every random stream is derived from the seed, the epoch and the step)
  detector/detector.pt      the trained detector (weights + config + anchors), what later stages load
  features-<hash>.h5        F_j, tau_j^0, selection orders, targets, GT and the 2^N subset tables
  results/pretrain.json     AP@0.5 / AP@0.7 for no / full / partial_30 collaboration, timings, provenance
"""

from __future__ import annotations

import contextlib
import dataclasses
import json
import math
import os
import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Iterator

import h5py
import numpy as np
import torch
from rich.console import Console
from rich.progress import (BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn,
                           TimeRemainingColumn)

from .. import __version__
from ..data.frames import FRAMES_SCHEMA_VERSION, SPLIT_CODES, FramesCache
from ..errors import CacheError, SchedcpError
from ..io import atomic_path, sha256_file, sha256_json, write_json
from .anchors import BevGrid, assign_targets
from .checkpoint import (DetectorBundle, build_detector, bundle_from_payload, detector_payload, load_payload,
                         save_payload)
from .config import DetectorConfig, PretrainConfig, training_signature, validate_pretrain_config
from .dataset import FrameSample, TrainFrame, load_samples, sample_symmetry, to_train_frame
from .evaluation import evaluate_features
from .features import (FEATURES_SCHEMA_VERSION, FeaturesCache, FeaturesWriter, FrameRecord, encode_agents,
                       selection_order, selection_priority, subset_tables, targets_to_tensors, zero_undecodable)
from .losses import TargetTensors, detection_loss
from .model import PillarTensors, batch_pillars, confidence_map, transform_boxes

RESULTS_SCHEMA_VERSION = 1
FRAMES_REL_PATH = "frames.h5"  # the frames cache, relative to the dataset folder (what payloads record)
DEFAULT_ANCHOR = ((1.9, 4.5, 1.6), 0.8)  # (w, l, h), z centre: used only when the training split has no GT


@dataclass
class PretrainResult:
    dataset_dir: Path
    detector_path: Path
    checkpoint_path: Path
    features_path: Path | None
    results_path: Path
    ap: dict[str, dict[str, float]]
    device: str
    epochs_run: int
    train_frames: int
    test_frames: int
    train_fps: float | None
    features_fps: float | None
    timings: dict[str, float]
    history: list[dict[str, float]] = field(default_factory=list)
    resumed_from_epoch: int | None = None
    summary: dict[str, Any] = field(default_factory=dict)


# --------------------------------------------------------------------------------------------------------------------
def _preprocess_hint(cfg: PretrainConfig) -> str:
    if cfg.dataset == f"synthetic-{cfg.preset}":
        return f"run `schedcp preprocess --preset {cfg.preset}` first"
    return f"run `schedcp preprocess` for dataset '{cfg.dataset}' first"


def _fresh_hint(cfg: PretrainConfig) -> str:
    return f"start afresh with `schedcp pretrain --preset {cfg.preset}` (without --resume)"


def resolve_device(name: str) -> torch.device:
    """``auto``: CUDA when present, else CPU; ``cuda`` requires CUDA; ``cpu`` always works."""
    name = (name or "auto").lower()
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    if name == "cpu":
        return torch.device("cpu")
    if name.startswith("cuda"):
        if not torch.cuda.is_available():
            raise SchedcpError(f"--device {name}: CUDA is not available here", hint="use --device auto or cpu")
        return torch.device(name)
    raise SchedcpError(f"--device '{name}': expected auto, cpu or cuda")


def open_frames(cfg: PretrainConfig) -> FramesCache:
    path = Path(cfg.cache_root) / cfg.dataset / "frames.h5"
    if not path.is_file():
        raise CacheError(f"{path}: frames cache not found", hint=_preprocess_hint(cfg))
    return FramesCache(path)


def anchor_from_gt(samples: list[FrameSample]) -> tuple[tuple[float, float, float], float]:
    """Anchor (w, l, h) and z: medians of the observable training GT boxes."""
    boxes = [s.boxes[~s.ignore] for s in samples if len(s.boxes)]
    b = np.concatenate(boxes) if boxes else np.zeros((0, 7), np.float32)
    if len(b) == 0:
        return DEFAULT_ANCHOR
    med = np.median(b, axis=0)
    return (round(float(med[3]), 3), round(float(med[4]), 3), round(float(med[5]), 3)), round(float(med[2]), 3)


# --------------------------------------------------------------------------------------------------------------------
# Training
# --------------------------------------------------------------------------------------------------------------------
def sample_reception(rng: np.random.Generator, cfg: PretrainConfig, present: np.ndarray) -> list[tuple[str, float]]:
    """Per collaborator: ("none" | "all" | "random" | "priority", kept fraction)."""
    r = cfg.reception
    modes = []
    for j in range(1, len(present)):
        u = rng.random()
        if not present[j] or u < r.p_none:
            modes.append(("none", 0.0))
        elif u < r.p_none + r.p_all:
            modes.append(("all", 1.0))
        else:
            rate = float(rng.uniform(r.min_rate, 1.0))
            modes.append(("priority" if rng.random() < r.p_priority else "random", rate))
    return modes


def priority_mask(tau_collab: np.ndarray, tau_ego: np.ndarray, rate: float) -> np.ndarray:
    """(H, W) mask of a collaborator's top ``rate`` H W cells by the selection priority tau_j^0^2 (1 - tau_e^0)
    (eq. Mask), from the current network's confidence maps of the collaborator and the ego alone."""
    h, w = tau_ego.shape
    k = int(round(rate * h * w))
    flat = np.zeros(h * w, dtype=bool)
    flat[selection_order(selection_priority(tau_collab[None], tau_ego))[0, :k]] = True
    return flat.reshape(h, w)


@dataclass
class StepBatch:
    """Everything a training step needs that does not depend on the network, drawn from the step's own RNG
    (:func:`step_rng`), so that it can be prepared ahead of the step (``PretrainConfig.prefetch``) without
    changing a bit of the result."""

    num_frames: int
    num_agents: int
    modes: list[list[tuple[str, float]]]  # per frame and collaborator: ("none" | "all" | "random" | "priority", rate)
    random_cells: np.ndarray  # (B, N, H, W) bool: the cells received from "random"-mode collaborators
    images: list[tuple[int, int]]  # (frame, agent slot) of every encoded sweep, in pseudo-image order
    pillars: PillarTensors
    targets: TargetTensors


def step_rng(seed: int, epoch: int, step: int) -> np.random.Generator:
    """The RNG of one training step: symmetries, reception modes and random cells of its batch."""
    return np.random.default_rng([seed, epoch, step])


def prepare_step(frames: list[TrainFrame], cfg: PretrainConfig, rng: np.random.Generator, grid: BevGrid,
                 anchors: np.ndarray, det_cfg: DetectorConfig, device: torch.device | str = "cpu") -> StepBatch:
    """A step's inputs: per frame a grid symmetry (augmentation) and a reception mode per collaborator, the
    "random"-mode cells, the pillars of the ego and of every collaborator that sends anything (under the frame's
    symmetry) and the anchor targets of the transformed GT."""
    nb, a, h = len(frames), len(frames[0].sweeps), grid.cells
    symmetries = [sample_symmetry(rng, cfg.augment) for _ in frames]
    modes = [sample_reception(rng, cfg, f.present) for f in frames]
    random_cells = np.zeros((nb, a - 1, h, h), dtype=bool)
    for b in range(nb):
        for j, (mode, rate) in enumerate(modes[b]):
            if mode == "random":
                random_cells[b, j] = rng.random((h, h)) < rate
    images = [(b, 0) for b in range(nb)]
    images += [(b, j) for b in range(nb) for j in range(1, a) if modes[b][j - 1][0] != "none"]
    pillars = batch_pillars([frames[b].sweeps[j] for b, j in images], grid, [symmetries[b] for b, _ in images],
                            device)
    targets = targets_to_tensors([assign_targets(anchors, transform_boxes(f.boxes, t), f.ignore, det_cfg)
                                  for f, t in zip(frames, symmetries)], device)
    return StepBatch(nb, a, modes, random_cells, images, pillars, targets)


def scatter_features(batch: StepBatch, f_img: torch.Tensor) -> torch.Tensor:
    """The encoded sweeps (n, D, H, W) into their (frame, agent) slots: (B, A, D, H, W), zeros where not encoded."""
    dev = f_img.device
    bi = torch.tensor([b for b, _ in batch.images], device=dev)
    ai = torch.tensor([j for _, j in batch.images], device=dev)
    feats = torch.zeros(batch.num_frames, batch.num_agents, *f_img.shape[1:], device=dev, dtype=f_img.dtype)
    return feats.index_put((bi, ai), f_img)


def received_cells(bundle: DetectorBundle, batch: StepBatch, feats: torch.Tensor) -> torch.Tensor:
    """(B, A, H, W) received cells of a step: the ego everywhere, per collaborator its mode's cells; "priority"
    uses the current network's single-agent confidence maps (no gradient)."""
    nb, a, h = batch.num_frames, batch.num_agents, bundle.grid.cells
    received = np.zeros((nb, a, h, h), dtype=bool)
    received[:, 0] = True
    received[:, 1:] = batch.random_cells
    if any(m == "priority" for ms in batch.modes for m, _ in ms):
        with torch.no_grad():
            cls_single = bundle.model.heads(feats.detach().reshape(-1, *feats.shape[2:]))[0]
            tau = confidence_map(cls_single).reshape(nb, a, h, h).cpu().numpy()
    for b in range(nb):
        for j, (mode, rate) in enumerate(batch.modes[b]):
            if mode == "all":
                received[b, j + 1] = True
            elif mode == "priority":
                received[b, j + 1] = priority_mask(tau[b, j + 1], tau[b, 0], rate)
    return torch.from_numpy(received).to(feats.device)


def train_step(bundle: DetectorBundle, batch: StepBatch) -> tuple[torch.Tensor, dict[str, float]]:
    """One forward pass on a prepared batch with random partial reception: L_det and its terms."""
    model = bundle.model
    feats = scatter_features(batch, model.encode(batch.pillars))
    cls, reg, dr = model.predict(feats, received_cells(bundle, batch, feats))
    loss, parts = detection_loss(cls, reg, dr, batch.targets, bundle.cfg)
    parts["sweeps"] = float(len(batch.images))
    return loss, parts


def iterate_steps(prepare: Callable[[int], StepBatch], steps: int, prefetch: bool) -> Iterator[StepBatch]:
    """``prepare(0), prepare(1), ...``: in this thread, or (``prefetch``) each one prepared in a worker thread while
    the previous step computes. Both give the very same batches (each step has its own RNG)."""
    if not prefetch or steps <= 1:
        for k in range(steps):
            yield prepare(k)
        return
    with ThreadPoolExecutor(max_workers=1, thread_name_prefix="pretrain-data") as pool:
        nxt = pool.submit(prepare, 0)
        for k in range(steps):
            cur = nxt.result()
            if k + 1 < steps:
                nxt = pool.submit(prepare, k + 1)
            yield cur


def _make_scheduler(opt: torch.optim.Optimizer, cfg: PretrainConfig, total_steps: int):
    if cfg.schedule == "onecycle":
        return torch.optim.lr_scheduler.OneCycleLR(opt, max_lr=cfg.lr, total_steps=max(total_steps, 1),
                                                   pct_start=0.3, div_factor=10.0, final_div_factor=100.0)
    if cfg.schedule == "cosine":
        return torch.optim.lr_scheduler.CosineAnnealingLR(opt, T_max=max(total_steps, 1), eta_min=cfg.lr * 0.01)
    if cfg.schedule == "constant":
        return torch.optim.lr_scheduler.LambdaLR(opt, lambda _: 1.0)
    raise SchedcpError(f"unknown schedule '{cfg.schedule}'", hint="choose onecycle, cosine or constant")


@contextlib.contextmanager
def _progress(console: Console | None, enabled: bool) -> Iterator[Progress]:
    prog = Progress(
        TextColumn("[bold]{task.description}"), BarColumn(), MofNCompleteColumn(),
        TextColumn("loss {task.fields[loss]}"), TextColumn("{task.fields[fps]} frames/s"),
        TimeElapsedColumn(), TextColumn("ETA"), TimeRemainingColumn(),
        console=console or Console(stderr=True), disable=not enabled, transient=False,
    )
    with prog:
        yield prog


def _diff_keys(a: Any, b: Any, prefix: str = "") -> list[str]:
    if isinstance(a, dict) and isinstance(b, dict):
        out = []
        for k in sorted(set(a) | set(b)):
            out += _diff_keys(a.get(k), b.get(k), f"{prefix}{k}.")
        return out
    return [] if a == b else [prefix.rstrip(".")]


class ThreadTuner:
    """Torch CPU threads: fixed, or (``requested == 0``) the faster of 1 and all cores, measured as it runs.

    On a shared machine two OpenMP threads competing with other processes can be several times slower than one (the
    threads wait for each other at every layer); on an idle one two are nearly twice as fast. So every epoch starts
    with ``probe`` steps per candidate, and every ``every`` steps one more step per candidate re-checks the choice;
    steps are compared by time per unit of work (encoded sweeps)."""

    def __init__(self, requested: int, device: torch.device, probe: int = 2, every: int = 20):
        cores = os.cpu_count() or 1
        if requested > 0 or device.type != "cpu" or cores == 1:
            self.candidates = [requested if requested > 0 else torch.get_num_threads()]
        else:
            self.candidates = [cores, 1]
        self.probe = probe
        self.every = every
        self.best = self.candidates[0]
        self._plan: list[int] = []
        self._times: dict[int, list[float]] = {}
        self._since = 0
        torch.set_num_threads(self.best)

    def _start_round(self, steps_each: int) -> None:
        self._times = {c: [] for c in self.candidates}
        others = [c for c in self.candidates if c != self.best]
        self._plan = [c for c in others + [self.best] for _ in range(steps_each)]
        self._since = 0

    def start_epoch(self, steps: int) -> None:
        self._plan = []
        if len(self.candidates) > 1 and steps >= 2 * self.probe * len(self.candidates):
            self._start_round(self.probe)

    def before_step(self) -> None:
        if not self._plan and len(self.candidates) > 1 and self._since >= self.every:
            self._start_round(1)
        n = self._plan[0] if self._plan else self.best
        if torch.get_num_threads() != n:
            torch.set_num_threads(n)

    def after_step(self, seconds: float, work: float = 1.0) -> None:
        self._since += 1
        if not self._plan:
            return
        n = self._plan.pop(0)
        self._times[n].append(seconds / max(work, 1e-9))
        if not self._plan:
            self.best = min(self.candidates, key=lambda c: min(self._times[c]) if self._times[c] else float("inf"))

    def probe_times(self) -> dict[str, float]:
        """Best time per unit of work per candidate in the last probe round (seconds)."""
        return {str(c): round(min(t), 4) for c, t in self._times.items() if t}


def _set_seeds(seed: int, epoch: int) -> np.random.Generator:
    torch.manual_seed(seed * 100003 + epoch)
    return np.random.default_rng([seed, epoch])


# --------------------------------------------------------------------------------------------------------------------
# Features cache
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
    tau0 = confidence_map(model.heads(feats)[0])  # Phi_gen(F_j) of each agent alone: tau_j^0 (eq. confmap_gen)
    tau0 = torch.where(torch.as_tensor(s.present, device=tau0.device)[:, None, None], tau0, 0.0).cpu().numpy()
    prio = selection_priority(tau0[1:], tau0[0])
    targets = assign_targets(bundle.anchors, s.boxes, s.ignore, bundle.cfg)
    tables = None
    if with_tables:
        tables = zero_undecodable(subset_tables(model, feats, s.present, targets_to_tensors([targets], feats.device)),
                                  bundle.cfg.score_threshold)
    return FrameRecord(index=s.index, split=split, present=s.present, feats=feats.cpu().numpy().astype(np.float16),
                       tau0=tau0.astype(np.float32), priority=prio, order=selection_order(prio), targets=targets,
                       boxes=s.boxes, ignore=s.ignore, tables=tables)


def _detector_matches(path: Path, sig_hash: str, frames_hash: str, epochs: int) -> bool:
    if not path.is_file():
        return False
    try:
        p = load_payload(path, fix="")
    except CacheError:
        return False
    return (p.get("signature_hash") == sig_hash and p.get("frames_input_hash") == frames_hash
            and p.get("epochs") == epochs)


def _remove_stale_features(dataset_dir: Path, keep: Path) -> None:
    """Features caches of a detector that has been replaced are dead weight (hundreds of MB): remove them."""
    for other in dataset_dir.glob("features-*.h5"):
        if other != keep:
            other.unlink(missing_ok=True)


def _valid_features(path: Path, detector_sha: str) -> bool:
    try:
        with FeaturesCache(path) as fc:
            return fc.attrs.get("detector_sha256") == detector_sha
    except (CacheError, OSError, KeyError):
        return False


# --------------------------------------------------------------------------------------------------------------------
def _portable(cfg: PretrainConfig) -> dict[str, Any]:
    """The config as recorded in the cache: without the cache root (a cache stands on its own when moved)."""
    return {k: v for k, v in dataclasses.asdict(cfg).items() if k != "cache_root"}


def run_pretrain(cfg: PretrainConfig, console: Console | None = None, progress: bool = True, *,
                 wait: bool = False) -> PretrainResult:
    """Train the detector on the cached training frames, write detector + features cache + results/pretrain.json.

    The options are checked first; the dataset's detector, features and results are locked while it runs (a second
    run fails at once, or waits with ``wait``). The torch thread count is ``cfg.num_threads`` (fixed, the default)
    or chosen by timing (0, "auto"); the process's own setting is restored afterwards."""
    from ..config import validate_name
    from ..locks import artifact_lock

    validate_pretrain_config(cfg)
    validate_name(cfg.dataset, "--dataset")
    ddir = Path(cfg.cache_root) / cfg.dataset
    on_wait = (lambda m: console.print(m, highlight=False)) if console is not None else None
    threads_before = torch.get_num_threads()
    try:
        with artifact_lock(ddir, "pretrain", f"{ddir / 'detector'} and its features cache", wait=wait,
                           on_wait=on_wait):
            return _run_pretrain(cfg, console, progress)
    finally:
        torch.set_num_threads(threads_before)


def _run_pretrain(cfg: PretrainConfig, console: Console | None, progress: bool) -> PretrainResult:
    t_start = time.perf_counter()
    timings: dict[str, float] = {}
    frames = open_frames(cfg)
    dataset_dir = Path(cfg.cache_root) / cfg.dataset
    device = resolve_device(cfg.device)
    det_dir = dataset_dir / "detector"
    ckpt_path = det_dir / "checkpoint.pt"
    detector_path = det_dir / "detector.pt"
    results_path = dataset_dir / "results" / "pretrain.json"
    frames_hash = str(frames.attrs.get("input_hash", ""))
    signature = training_signature(cfg)
    sig_hash = sha256_json(signature)

    train_idx = frames.split_indices("train")
    if cfg.max_train_frames is not None:
        train_idx = train_idx[:cfg.max_train_frames]
    if len(train_idx) == 0:
        raise CacheError(f"{frames.path}: the training split is empty",
                         hint="rebuild it with training scenes: `schedcp preprocess --force`")
    test_idx = frames.split_indices("test")

    # --resume: validate everything before anything is touched
    resume_payload = None
    if cfg.resume:
        resume_payload = load_payload(ckpt_path, fix=_fresh_hint(cfg))
        if resume_payload.get("signature_hash") != sig_hash:
            diff = _diff_keys(json.loads(json.dumps(resume_payload.get("signature", {}))),
                              json.loads(json.dumps(signature)))
            raise CacheError(f"{ckpt_path}: --resume with another config (differs in: {', '.join(diff) or '?'})",
                             hint=f"rerun with the checkpoint's options or {_fresh_hint(cfg)}")
        if resume_payload.get("frames_input_hash") != frames_hash:
            raise CacheError(f"{ckpt_path}: the frames cache changed since this checkpoint was written",
                             hint=_fresh_hint(cfg))

    t0 = time.perf_counter()
    samples = load_samples(frames, train_idx, cfg.detector.min_points_gt)
    timings["load_s"] = time.perf_counter() - t0

    if resume_payload is not None:
        bundle = bundle_from_payload(resume_payload, ckpt_path, fix=_fresh_hint(cfg), device=device)
        bundle.model.train()
    else:
        dcfg = dataclasses.replace(cfg.detector)
        if dcfg.anchor_size is None or dcfg.anchor_z is None:
            size, z = anchor_from_gt(samples)
            dcfg.anchor_size = dcfg.anchor_size or size
            dcfg.anchor_z = z if dcfg.anchor_z is None else dcfg.anchor_z
        z_range = tuple(json.loads(frames.attrs["z_range_m"])) if isinstance(frames.attrs.get("z_range_m"), str) \
            else tuple(np.asarray(frames.attrs.get("z_range_m", (-1.0, 4.0)), dtype=float).tolist())
        torch.manual_seed(cfg.seed)  # the initial weights
        try:
            bundle = build_detector(dcfg, frames.bev_range_m, z_range, device)
        except ValueError as exc:
            raise SchedcpError(f"detector config: {exc}") from None
        bundle.model.to(device)
    model = bundle.model
    if device.type == "cpu":
        model.to(memory_format=torch.channels_last)
    t0 = time.perf_counter()
    train_frames = [to_train_frame(s, model) for s in samples]
    timings["voxelize_s"] = time.perf_counter() - t0
    n_train = len(train_frames)
    del samples  # the pillars are all training needs

    steps_per_epoch = math.ceil(n_train / cfg.batch_size)
    if cfg.max_steps_per_epoch is not None:
        steps_per_epoch = min(steps_per_epoch, cfg.max_steps_per_epoch)
    opt = torch.optim.Adam(model.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay)
    sched = _make_scheduler(opt, cfg, cfg.epochs * steps_per_epoch)
    start_epoch = 0
    history: list[dict[str, float]] = []
    epoch_times: list[dict[str, Any]] = []
    train_time = 0.0
    if resume_payload is not None:
        try:
            opt.load_state_dict(resume_payload["optimizer"])
            sched.load_state_dict(resume_payload["scheduler"])
        except Exception as exc:
            raise CacheError(f"{ckpt_path}: corrupt optimiser state ({type(exc).__name__})",
                             hint=_fresh_hint(cfg)) from None
        start_epoch = int(resume_payload["epoch"])
        history = list(resume_payload.get("history", []))
        epoch_times = list(resume_payload.get("epoch_times", []))
        train_time = float(resume_payload.get("train_time_s", 0.0))

    tuner = ThreadTuner(cfg.num_threads, device)
    frames_trained = 0
    t_train = time.perf_counter()
    with _progress(console, progress) as prog:
        if start_epoch < cfg.epochs:
            task = prog.add_task("pretrain", total=(cfg.epochs - start_epoch) * steps_per_epoch, loss="-", fps="-")
        for epoch in range(start_epoch, cfg.epochs):
            model.train()
            rng = _set_seeds(cfg.seed, epoch)
            perm = rng.permutation(n_train)
            sums = {"loss": 0.0, "cls": 0.0, "loc": 0.0, "dir": 0.0}
            t_ep = time.perf_counter()
            n_ep = frames_ep = 0
            tuner.start_epoch(steps_per_epoch)
            n_steps = min(steps_per_epoch, math.ceil(n_train / cfg.batch_size))

            def prepare(k: int, perm: np.ndarray = perm, epoch: int = epoch) -> StepBatch:
                ids = perm[k * cfg.batch_size:(k + 1) * cfg.batch_size]
                return prepare_step([train_frames[i] for i in ids], cfg, step_rng(cfg.seed, epoch, k), bundle.grid,
                                    bundle.anchors, bundle.cfg, device)

            for step, batch in enumerate(iterate_steps(prepare, n_steps, cfg.prefetch and device.type == "cpu")):
                tuner.before_step()
                t_step = time.perf_counter()
                loss, parts = train_step(bundle, batch)
                if not torch.isfinite(loss):
                    raise SchedcpError(f"pretrain: the loss diverged at epoch {epoch + 1} step {step + 1}",
                                       hint="lower --lr and run `schedcp pretrain` again")
                opt.zero_grad(set_to_none=True)
                loss.backward()
                if cfg.grad_clip:
                    torch.nn.utils.clip_grad_norm_(model.parameters(), cfg.grad_clip)
                opt.step()
                sched.step()
                tuner.after_step(time.perf_counter() - t_step, parts["sweeps"])
                sums["loss"] += float(loss.detach())
                for k in ("cls", "loc", "dir"):
                    sums[k] += parts[k]
                n_ep += 1
                frames_trained += batch.num_frames
                frames_ep += batch.num_frames
                fps = frames_trained / max(time.perf_counter() - t_train, 1e-9)
                prog.update(task, advance=1, loss=f"{sums['loss'] / n_ep:.3f}", fps=f"{fps:.1f}",
                            description=f"pretrain epoch {epoch + 1}/{cfg.epochs}")
            ep_time = time.perf_counter() - t_ep
            train_time += ep_time
            # what was learnt (in every payload) apart from how long it took (checkpoint and results only), so
            # that the detector file is a function of the config, the data and the thread count alone
            history.append({"epoch": epoch + 1, **{k: round(v / max(n_ep, 1), 5) for k, v in sums.items()},
                            "lr": float(opt.param_groups[0]["lr"])})
            epoch_times.append({"epoch": epoch + 1, "seconds": round(ep_time, 2), "threads": tuner.best,
                                "probe_s": tuner.probe_times()})
            if not progress and console is not None:
                h = history[-1]
                console.print(f"epoch {epoch + 1}/{cfg.epochs}: loss {h['loss']:.4f} (cls {h['cls']:.4f} loc "
                              f"{h['loc']:.4f} dir {h['dir']:.4f}), {frames_ep / ep_time:.1f} frames/s, "
                              f"{tuner.best} thread(s)", highlight=False, soft_wrap=True)
            save_payload(ckpt_path, detector_payload(
                bundle, optimizer=opt.state_dict(), scheduler=sched.state_dict(), epoch=epoch + 1,
                history=history, signature=signature, signature_hash=sig_hash, frames_input_hash=frames_hash,
                frames_path=FRAMES_REL_PATH, train_time_s=train_time, epoch_times=epoch_times,
                threads=torch.get_num_threads()))
        timings["train_s"] = time.perf_counter() - t_train
        train_fps = frames_trained / timings["train_s"] if frames_trained else None

        # the trained detector (kept as is when a --resume had nothing left to train and it matches)
        if frames_trained or not _detector_matches(detector_path, sig_hash, frames_hash, cfg.epochs):
            save_payload(detector_path, detector_payload(
                bundle, epochs=cfg.epochs, history=history, signature=signature, signature_hash=sig_hash,
                frames_input_hash=frames_hash, frames_path=FRAMES_REL_PATH))
        bundle.path = detector_path
        bundle.sha256 = sha256_file(detector_path)
        model.eval()

        # features cache (reused when it is there for this very detector and frames cache)
        n = frames.num_collaborators
        with_tables = n <= cfg.max_table_collaborators
        features_path = None
        features_fps = None
        t0 = time.perf_counter()
        if cfg.build_features:
            features_path = dataset_dir / f"features-{features_hash(bundle.sha256, frames_hash, with_tables)}.h5"
            if not _valid_features(features_path, bundle.sha256):
                features_fps = build_features_cache(bundle, frames, features_path, cfg, with_tables, prog, device,
                                                    tuner=tuner)
            _remove_stale_features(dataset_dir, keep=features_path)
        timings["features_s"] = time.perf_counter() - t0

        # AP on the test split
        t0 = time.perf_counter()
        if features_path is not None and len(test_idx):
            with FeaturesCache(features_path) as fc:
                rows = fc.rows(SPLIT_CODES["test"])
                etask = prog.add_task("AP (test)", total=len(rows), loss="-", fps="-")
                ev = evaluate_features(fc, rows, bundle.cfg, bundle.anchors, cfg.partial_fraction, model,
                                       on_frame=lambda: prog.update(etask, advance=1))
        else:
            ev = {"ap50": {}, "ap70": {}, "num_frames": 0, "num_gt": 0,
                  "note": "no test frames" if not len(test_idx) else "features cache not built"}
        timings["eval_s"] = time.perf_counter() - t0
    timings["total_s"] = time.perf_counter() - t_start

    summary = {
        "schema_version": RESULTS_SCHEMA_VERSION,
        "dataset": cfg.dataset,
        "ap50": ev["ap50"],
        "ap70": ev["ap70"],
        "test": {k: v for k, v in ev.items() if k not in ("ap50", "ap70")},
        "ap_rule": {"iou": "rotated BEV (exact convex-quad intersection)", "interpolation": "all-point", "score_threshold":
                    bundle.cfg.score_threshold, "nms_iou": bundle.cfg.nms_iou,
                    "max_detections": bundle.cfg.max_detections, "partial_fraction": cfg.partial_fraction,
                    "min_points_gt": bundle.cfg.min_points_gt},
        "train": {"epochs": cfg.epochs, "frames": int(n_train), "frames_per_s": train_fps,
                  "resumed_from_epoch": start_epoch if cfg.resume else None,
                  "final": history[-1] if history else None, "epoch_times": epoch_times,
                  "precision": bundle.cfg.precision, "prefetch": bool(cfg.prefetch)},
        "features_path": features_path.name if features_path else None,  # relative to the dataset folder
        "detector_path": "detector/detector.pt",
        "features": {"path": features_path.name if features_path else None, "frames_per_s": features_fps,
                     "subset_tables": with_tables},
        "timings_s": {k: round(v, 2) for k, v in timings.items()},
        "device": str(device),
        "torch_threads": torch.get_num_threads(),
        "threads_requested": cfg.num_threads or "auto",
        "detector": {"path": "detector/detector.pt", "sha256": bundle.sha256,
                     "anchor_size": list(bundle.cfg.anchor_size), "anchor_z": bundle.cfg.anchor_z},
        "provenance": {"config": _portable(cfg), "frames_input_hash": frames_hash,
                       "frames_path": "frames.h5", "package_version": __version__},
    }
    write_json(results_path, summary)
    frames.close()
    return PretrainResult(
        dataset_dir=dataset_dir, detector_path=detector_path, checkpoint_path=ckpt_path, features_path=features_path,
        results_path=results_path, ap={"ap50": ev["ap50"], "ap70": ev["ap70"]}, device=str(device),
        epochs_run=cfg.epochs - start_epoch, train_frames=n_train, test_frames=int(len(test_idx)),
        train_fps=train_fps, features_fps=features_fps, timings=timings, history=history,
        resumed_from_epoch=start_epoch if cfg.resume else None, summary=summary)


def pretrained_is_current(cfg: PretrainConfig) -> bool:
    """True when ``detector.pt``, its features cache and ``results/pretrain.json`` are there for this very config
    and frames cache (what `schedcp demo` skips)."""
    dataset_dir = Path(cfg.cache_root) / cfg.dataset
    detector_path = dataset_dir / "detector" / "detector.pt"
    results = dataset_dir / "results" / "pretrain.json"
    frames_path = dataset_dir / "frames.h5"
    if not (detector_path.is_file() and results.is_file() and frames_path.is_file()):
        return False
    try:
        with FramesCache(frames_path) as frames:
            frames_hash = str(frames.attrs.get("input_hash", ""))
        summary = json.loads(results.read_text())
    except (CacheError, OSError, json.JSONDecodeError):
        return False
    if not _detector_matches(detector_path, sha256_json(training_signature(cfg)), frames_hash, cfg.epochs):
        return False
    fpath = summary.get("features_path")  # a name in the dataset folder (an older record: an absolute path)
    return isinstance(fpath, str) and bool(fpath) and _valid_features(dataset_dir / Path(fpath).name,
                                                                       sha256_file(detector_path))
