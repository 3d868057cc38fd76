"""The collaborative detector: Phi_enc (PointPillars + strided CNN), Phi_fus (a cell-wise fusion of fusion.py, by
default DiscoNet's per-cell softmax), per-cell heads.

Everything after the encoder is strictly per cell (a cell-wise fusion, 1x1 convolutions), so the ego's output at a
cell depends only on the features at that cell and on which collaborators' cells have arrived there: the property
the exact subset tables (features.py) rest on.
"""

from __future__ import annotations

import contextlib
import math
import warnings

import numpy as np
import torch
from torch import nn

from .anchors import BevGrid
from .config import DetectorConfig
from .fusion import build_fusion
from .pillars import POINT_FEATURES, PillarSweep, PillarTensors, batch_pillars, voxelize_sweep


class PillarFeatureNet(nn.Module):
    """PointPillars' pillar feature net: per-point linear + BN + ReLU, max over the points of each pillar, scattered
    to a dense (n, C, Hp, Wp) pseudo-image (empty pillars are 0). Pillars are built by :func:`voxelize`."""

    def __init__(self, grid: BevGrid, channels: int):
        super().__init__()
        self.grid = grid
        self.channels = channels
        self.linear = nn.Linear(POINT_FEATURES, channels, bias=False)
        self.norm = nn.BatchNorm1d(channels, eps=1e-3, momentum=0.01)

    def forward(self, pillars: PillarTensors) -> torch.Tensor:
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


def _conv_bn_relu(ci: int, co: int, k: int = 3, s: int = 1, inplace: bool = True) -> nn.Sequential:
    return nn.Sequential(nn.Conv2d(ci, co, k, s, padding=k // 2 if k % 2 else 0, bias=False),
                         nn.BatchNorm2d(co, eps=1e-3, momentum=0.01), nn.ReLU(inplace=inplace))


class Backbone(nn.Module):
    """PointPillars-style RPN: blocks at strides 2, 4, 8 of the pseudo-image, each brought to the fusion stride and
    concatenated, then a 3x3 conv to the D-channel BEV feature F (non-negative, after ReLU)."""

    def __init__(self, cfg: DetectorConfig):
        super().__init__()
        # an in-place ReLU on a bfloat16 channels-last tensor takes a slow path in torch 2.x on the CPU (several
        # times the out-of-place one's time); the values are the same either way
        ip = cfg.precision != "bfloat16"

        def _conv(ci: int, co: int, k: int = 3, s: int = 1) -> nn.Sequential:
            return _conv_bn_relu(ci, co, k, s, inplace=ip)
        self.blocks = nn.ModuleList()
        self.resample = nn.ModuleList()
        ci = cfg.pfn_channels
        stride = 1
        for co, n in zip(cfg.block_channels, cfg.block_layers, strict=True):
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
        for block, res in zip(self.blocks, self.resample, strict=True):
            x = block(x)
            ups.append(res(x))
        return self.out(torch.cat(ups, dim=1))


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
        assert self.cls.bias is not None and self.reg.bias is not None  # nn.Conv2d's bias=True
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
        self.fusion = build_fusion(cfg)  # DetectorConfig.fusion, from fusion.FUSIONS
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
