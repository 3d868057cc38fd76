"""The collaborative detector: Phi_enc (PointPillars + strided CNN), Phi_fus (per-cell softmax fusion), per-cell heads.

Everything after the encoder is strictly per cell (1x1 convolutions and a per-cell softmax), so the ego's output at a
cell depends only on the features at that cell and on which collaborators' cells have arrived there: the property
the exact subset tables (features.py) rest on.
"""

from __future__ import annotations

import contextlib
import math
import warnings
from dataclasses import dataclass

import numpy as np
import torch
from torch import nn

from .anchors import BevGrid
from .config import DetectorConfig

POINT_FEATURES = 9  # x, y, z, intensity, offsets to the pillar's point mean (3) and to the pillar centre (2)


class PillarFeatureNet(nn.Module):
    """PointPillars' pillar feature net: per-point linear + BN + ReLU, max over the points of each pillar, scattered
    to a dense (n, C, Hp, Wp) pseudo-image (empty pillars are 0). Pillars are built by :func:`voxelize`."""

    def __init__(self, grid: BevGrid, channels: int):
        super().__init__()
        self.grid = grid
        self.channels = channels
        self.linear = nn.Linear(POINT_FEATURES, channels, bias=False)
        self.norm = nn.BatchNorm1d(channels, eps=1e-3, momentum=0.01)

    def forward(self, pillars: "PillarTensors") -> torch.Tensor:
        n_side = self.grid.pillars
        n = pillars.num_images
        dev = pillars.features.device
        if pillars.features.shape[0]:
            x = torch.relu(self.norm(self.linear(pillars.features)))
            pooled = _segment_max(x, pillars.lengths)
            out = torch.zeros(n * n_side * n_side, self.channels, dtype=pooled.dtype, device=dev)
            out.index_put_((pillars.canvas_index,), pooled)  # in place: no copy of the (mostly empty) canvas
        else:
            out = torch.zeros(n * n_side * n_side, self.channels, dtype=torch.float32, device=dev)
        # (n, Hp, Wp, C) viewed as (n, C, Hp, Wp): a channels-last tensor, as the convolutions like it
        return out.view(n, n_side, n_side, self.channels).permute(0, 3, 1, 2)


def _segment_max(x: torch.Tensor, lengths: torch.Tensor) -> torch.Tensor:
    """Max over consecutive segments of rows (points sorted by pillar)."""
    if hasattr(torch, "segment_reduce"):
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            return torch.segment_reduce(x, "max", lengths=lengths, axis=0)
    seg = torch.repeat_interleave(torch.arange(len(lengths), device=x.device), lengths)  # pragma: no cover
    out = torch.zeros(len(lengths), x.shape[1], dtype=x.dtype, device=x.device)  # pragma: no cover
    return out.scatter_reduce(0, seg[:, None].expand_as(x), x, reduce="amax", include_self=True)  # pragma: no cover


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


def _conv_bn_relu(ci: int, co: int, k: int = 3, s: int = 1, inplace: bool = True) -> nn.Sequential:
    return nn.Sequential(nn.Conv2d(ci, co, k, s, padding=k // 2 if k % 2 else 0, bias=False),
                         nn.BatchNorm2d(co, eps=1e-3, momentum=0.01), nn.ReLU(inplace=inplace))


class Backbone(nn.Module):
    """PointPillars-style RPN: blocks at strides 2, 4, 8 of the pseudo-image, each brought to the fusion stride and
    concatenated, then a 3x3 conv to the D-channel BEV feature F (non-negative, after ReLU)."""

    def __init__(self, cfg: DetectorConfig):
        super().__init__()
        # an in-place ReLU on a bfloat16 channels-last tensor takes a slow path in torch 2.x on the CPU (about 5x
        # the out-of-place one); the values are the same either way
        ip = cfg.precision != "bfloat16"

        def _conv(ci: int, co: int, k: int = 3, s: int = 1) -> nn.Sequential:
            return _conv_bn_relu(ci, co, k, s, inplace=ip)
        self.blocks = nn.ModuleList()
        self.resample = nn.ModuleList()
        ci = cfg.pfn_channels
        stride = 1
        for co, n in zip(cfg.block_channels, cfg.block_layers):
            stride *= 2
            layers = [_conv(ci, co, 3, 2)] + [_conv(co, co) for _ in range(n)]
            self.blocks.append(nn.Sequential(*layers))
            if stride < cfg.stride:
                k = cfg.stride // stride
                self.resample.append(_conv(co, cfg.up_channels, k, k))
            elif stride > cfg.stride:
                k = stride // cfg.stride
                self.resample.append(nn.Sequential(
                    nn.ConvTranspose2d(co, cfg.up_channels, k, k, bias=False),
                    nn.BatchNorm2d(cfg.up_channels, eps=1e-3, momentum=0.01), nn.ReLU(inplace=ip)))
            else:
                self.resample.append(_conv(co, cfg.up_channels, 1, 1))
            ci = co
        self.out = _conv(cfg.up_channels * len(cfg.block_channels), cfg.feature_channels, cfg.out_kernel, 1)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        ups = []
        for block, res in zip(self.blocks, self.resample):
            x = block(x)
            ups.append(res(x))
        return self.out(torch.cat(ups, dim=1))


class PixelWeightedFusion(nn.Module):
    """DiscoNet's PixelWeightedFusionSoftmax: per-cell logits from 1x1 convs on concat[F_e, F_j] (2D -> 128 -> 32
    -> 8 -> 1); a softmax over the ego and the collaborators whose cell arrived (others excluded, not zero-filled)."""

    def __init__(self, cfg: DetectorConfig):
        super().__init__()
        layers: list[nn.Module] = []
        ci = 2 * cfg.feature_channels
        for co in cfg.fusion_hidden:
            layers += [nn.Conv2d(ci, co, 1), nn.ReLU(inplace=True)]
            ci = co
        layers.append(nn.Conv2d(ci, 1, 1))
        self.net = nn.Sequential(*layers)

    def pair_logits(self, feats: torch.Tensor) -> torch.Tensor:
        """``feats`` (B, A, D, H, W) with slot 0 the ego -> (B, A, H, W) logits of concat[F_e, F_j] per cell."""
        b, a, d, h, w = feats.shape
        ego = feats[:, :1].expand(b, a, d, h, w)
        pair = torch.cat([ego, feats], dim=2).reshape(b * a, 2 * d, h, w)
        return self.net(pair).reshape(b, a, h, w)

    @staticmethod
    def combine(feats: torch.Tensor, logits: torch.Tensor, received: torch.Tensor) -> torch.Tensor:
        """F_f(x,y) = sum_j W_j(x,y) F_j(x,y), W = softmax over the received slots (paper, fusion form of Sec. III-A).

        ``received`` (B, A, H, W) bool; slot 0 (the ego) must be True everywhere. Unreceived slots get weight 0 and
        their features are never read (``where``, not multiplication), so they cannot leak even as NaN or inf."""
        masked = logits.masked_fill(~received, float("-inf"))
        weights = torch.softmax(masked, dim=1)  # (B, A, H, W)
        contrib = torch.where(received[:, :, None], weights[:, :, None] * feats, torch.zeros((), dtype=feats.dtype,
                                                                                              device=feats.device))
        return contrib.sum(dim=1)

    def forward(self, feats: torch.Tensor, received: torch.Tensor) -> torch.Tensor:
        safe = torch.where(received[:, :, None], feats, torch.zeros((), dtype=feats.dtype, device=feats.device))
        return self.combine(safe, self.pair_logits(safe), received)


class DetectionHeads(nn.Module):
    """Per-cell heads: a shared hidden 1x1 conv, then 1x1 convs for anchor classification (A logits), box regression
    (7A) and direction (2A)."""

    def __init__(self, cfg: DetectorConfig, num_anchors: int):
        super().__init__()
        self.num_anchors = num_anchors
        self.shared = nn.Sequential(nn.Conv2d(cfg.feature_channels, cfg.head_hidden, 1), nn.ReLU(inplace=True))
        self.cls = nn.Conv2d(cfg.head_hidden, num_anchors, 1)
        self.reg = nn.Conv2d(cfg.head_hidden, 7 * num_anchors, 1)
        self.dir = nn.Conv2d(cfg.head_hidden, 2 * num_anchors, 1)
        nn.init.constant_(self.cls.bias, -math.log((1 - 0.01) / 0.01))  # prior 0.01 (RetinaNet)
        nn.init.normal_(self.reg.weight, std=0.01)
        nn.init.zeros_(self.reg.bias)

    def forward(self, fused: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """(B, D, H, W) -> cls (B, H, W, A), reg (B, H, W, A, 7), dir (B, H, W, A, 2)."""
        b, _, h, w = fused.shape
        a = self.num_anchors
        x = self.shared(fused)
        cls = self.cls(x).permute(0, 2, 3, 1)
        reg = self.reg(x).permute(0, 2, 3, 1).reshape(b, h, w, a, 7)
        dr = self.dir(x).permute(0, 2, 3, 1).reshape(b, h, w, a, 2)
        return cls, reg, dr


def native_bfloat16(device: torch.device | str = "cpu") -> bool:
    """Whether ``device`` computes bfloat16 convolutions natively (CPU: AVX512-BF16 or AMX via oneDNN; CUDA:
    compute capability 8.0+). Elsewhere bfloat16 is emulated and slower than float32."""
    device = torch.device(device)
    if device.type == "cuda":
        return bool(torch.cuda.is_available() and torch.cuda.is_bf16_supported())
    if device.type != "cpu":
        return False
    try:
        return bool(torch.ops.mkldnn._is_mkldnn_bf16_supported())
    except (AttributeError, RuntimeError):  # pragma: no cover - builds without oneDNN
        return False


def resolve_precision(name: str, device: torch.device | str = "cpu") -> str:
    """``auto`` -> ``bfloat16`` where :func:`native_bfloat16`, else ``float32``; others are returned as they are."""
    if name == "auto":
        return "bfloat16" if native_bfloat16(device) else "float32"
    if name not in ("float32", "bfloat16"):
        raise ValueError(f"precision '{name}': expected auto, float32 or bfloat16")
    return name


def confidence_map(cls_logits: torch.Tensor) -> torch.Tensor:
    """Phi_gen (eq. confmap_gen): tau(x, y) = max over the cell's anchors of sigmoid(cls logits); (..., A) -> (...)."""
    return torch.sigmoid(cls_logits).amax(dim=-1)


class CollaborativeDetector(nn.Module):
    """Phi_enc + Phi_fus + heads; see the module docstring."""

    def __init__(self, cfg: DetectorConfig, grid: BevGrid, z_range: tuple[float, float]):
        super().__init__()
        self.cfg = cfg
        self.grid = grid
        self.z_range = (float(z_range[0]), float(z_range[1]))
        self.pfn = PillarFeatureNet(grid, cfg.pfn_channels)
        self.backbone = Backbone(cfg)
        self.fusion = PixelWeightedFusion(cfg)
        self.heads = DetectionHeads(cfg, len(cfg.anchor_yaws))

    def sweep(self, points: np.ndarray) -> PillarSweep:
        return voxelize_sweep(points, self.grid, self.z_range, self.cfg.max_points_per_pillar)

    def voxelize(self, points: list[np.ndarray], transforms: list[int] | None = None) -> PillarTensors:
        """Pillars of several sweeps (one pseudo-image each) on the model's device."""
        dev = next(self.parameters()).device
        return batch_pillars([self.sweep(p) for p in points], self.grid, transforms, dev)

    def encode(self, pillars: PillarTensors) -> torch.Tensor:
        """Phi_enc (eq. F_j = Phi_enc(chi_{j->e})): the pillars of ``num_images`` agent sweeps -> (n, D, H, W)
        float32. The backbone's convolutions run in ``cfg.precision`` (bfloat16 under autocast, or float32)."""
        image = self.pfn(pillars)
        with self._backbone_precision(image.device):
            return self.backbone(image).float()

    def _backbone_precision(self, device: torch.device):
        if self.cfg.precision == "bfloat16":
            return torch.autocast(device.type, dtype=torch.bfloat16)
        if self.cfg.precision != "float32":
            raise ValueError(f"detector precision '{self.cfg.precision}' must be resolved before use")
        return contextlib.nullcontext()

    def predict(self, feats: torch.Tensor, received: torch.Tensor):
        """Fusion + heads: ``feats`` (B, A, D, H, W), ``received`` (B, A, H, W) -> cls, reg, dir."""
        return self.heads(self.fusion(feats, received))
