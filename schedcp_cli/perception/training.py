"""One training step of the detector with random partial reception (docs/perception.md, Training): the step's inputs
drawn from its own RNG (:func:`prepare_step`, so that they can be prepared ahead in a worker thread,
:func:`iterate_steps`), the received cells of every collaborator, and L_det of a forward pass (:func:`train_step`).
The loop around it, checkpoints and results are :mod:`schedcp_cli.perception.pretrain`'s."""

from __future__ import annotations

from collections.abc import Callable, Iterator
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass

import numpy as np
import torch

from ..errors import SchedcpError
from .anchors import BevGrid, assign_targets
from .checkpoint import DetectorBundle
from .config import DetectorConfig, PretrainConfig
from .dataset import FrameSample, TrainFrame, sample_symmetry
from .features import selection_order, selection_priority, targets_to_tensors
from .losses import TargetTensors, detection_loss
from .model import confidence_map
from .pillars import PillarTensors, batch_pillars, transform_boxes

DEFAULT_ANCHOR = ((1.9, 4.5, 1.6), 0.8)  # (w, l, h), z centre: used only when the training split has no GT


def anchor_from_gt(samples: list[FrameSample]) -> tuple[tuple[float, float, float], float]:
    """Anchor (w, l, h) and z: medians of the observable training GT boxes."""
    boxes = [s.boxes[~s.ignore] for s in samples if len(s.boxes)]
    b = np.concatenate(boxes) if boxes else np.zeros((0, 7), np.float32)
    if len(b) == 0:
        return DEFAULT_ANCHOR
    med = np.median(b, axis=0)
    return (round(float(med[3]), 3), round(float(med[4]), 3), round(float(med[5]), 3)), round(float(med[2]), 3)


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
                                  for f, t in zip(frames, symmetries, strict=True)], device)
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


def make_scheduler(opt: torch.optim.Optimizer, cfg: PretrainConfig, total_steps: int):
    if cfg.schedule == "onecycle":
        return torch.optim.lr_scheduler.OneCycleLR(opt, max_lr=cfg.lr, total_steps=max(total_steps, 1),
                                                   pct_start=0.3, div_factor=10.0, final_div_factor=100.0)
    if cfg.schedule == "cosine":
        return torch.optim.lr_scheduler.CosineAnnealingLR(opt, T_max=max(total_steps, 1), eta_min=cfg.lr * 0.01)
    if cfg.schedule == "constant":
        return torch.optim.lr_scheduler.LambdaLR(opt, lambda _: 1.0)
    raise SchedcpError(f"unknown schedule '{cfg.schedule}'", hint="choose onecycle, cosine or constant")
