"""Phi_fus: the fusion of the received BEV features, and the registry of fusions the detector can be built with.

A fusion turns the agents' features ``feats`` (B, A, D, H, W) (slot 0 the ego) and the received-cell flags
``received`` (B, A, H, W) into the ego's fused map (B, D, H, W). The scheduling stage precomputes the detector's
outputs for every received set at every cell (``features.subset_tables``), which is exact only when the fusion is
**cell-wise**: its output at a cell reads the features and flags at that cell alone. Every fusion registered here is
one; :func:`register_fusion` refuses a class that does not say so.

A new fusion is one class plus one :func:`register_fusion` call (``DetectorConfig.fusion`` then names it): subclass
:class:`CellwiseFusion`, implement :meth:`~CellwiseFusion.forward`, and, if it pays, a faster
:meth:`~CellwiseFusion.fuse_sets` tested equal to the default.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import TYPE_CHECKING

import torch
from torch import nn

from ..errors import SchedcpError

if TYPE_CHECKING:
    from .config import DetectorConfig


def zero_unreceived(feats: torch.Tensor, received: torch.Tensor) -> torch.Tensor:
    """``feats`` (..., A, D, H, W) with 0 wherever ``received`` (..., A, H, W) is False (``where``, so not even a NaN
    or inf there is read)."""
    return torch.where(received[..., None, :, :], feats, torch.zeros((), dtype=feats.dtype, device=feats.device))


class CellwiseFusion(nn.Module):
    """The interface of a fusion whose output at a cell depends only on that cell's features and flags."""

    cellwise = True  # what the exact subset tables need (module docstring)

    def forward(self, feats: torch.Tensor, received: torch.Tensor) -> torch.Tensor:  # pragma: no cover - interface
        """``feats`` (B, A, D, H, W), ``received`` (B, A, H, W) bool (slot 0 True everywhere) -> (B, D, H, W)."""
        raise NotImplementedError

    def fuse_sets(self, feats: torch.Tensor, received: torch.Tensor, fast: bool = False) -> torch.Tensor:
        """One frame's fused map for S received sets: ``feats`` (A, D, H, W), zero where an agent is absent,
        ``received`` (S, A, H, W) -> (S, D, H, W). The plain form: :meth:`forward` on the expanded inputs; a fusion
        may override it with a faster form (``fast``), equal to float round-off."""
        s = received.shape[0]
        return self(feats.unsqueeze(0).expand(s, *feats.shape), received)


class PixelWeightedFusion(CellwiseFusion):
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
        """F_f(x,y) = sum_j W_j(x,y) F_j(x,y), W = softmax over the received slots, eq. (12) (fusion, Sec. III-A).

        ``received`` (B, A, H, W) bool; slot 0 (the ego) must be True everywhere. Unreceived slots get weight 0 and
        their features are never read (``where``, not multiplication), so they cannot leak even as NaN or inf."""
        masked = logits.masked_fill(~received, float("-inf"))
        weights = torch.softmax(masked, dim=1)  # (B, A, H, W)
        contrib = torch.where(received[:, :, None], weights[:, :, None] * feats, torch.zeros((), dtype=feats.dtype,
                                                                                              device=feats.device))
        return contrib.sum(dim=1)

    def forward(self, feats: torch.Tensor, received: torch.Tensor) -> torch.Tensor:
        safe = zero_unreceived(feats, received)
        return self.combine(safe, self.pair_logits(safe), received)

    def fuse_sets(self, feats: torch.Tensor, received: torch.Tensor, fast: bool = False) -> torch.Tensor:
        """The pair logits once for the frame (they do not depend on the received set), then the weighted sum for
        every set: with ``fast`` and finite features as one contraction (:func:`softmax_weighted_sum`), else the
        plain masked sum (:meth:`combine`) on the expanded inputs."""
        logits = self.pair_logits(feats.unsqueeze(0))
        if fast and bool(torch.isfinite(feats).all()):
            return softmax_weighted_sum(feats, logits, received)
        s = received.shape[0]
        return self.combine(feats.unsqueeze(0).expand(s, *feats.shape), logits.expand(s, *logits.shape[1:]),
                            received)


def softmax_weighted_sum(feats: torch.Tensor, logits: torch.Tensor, received: torch.Tensor) -> torch.Tensor:
    """Eq. (12) for several received sets at once, as one contraction over the agents: ``feats`` (A, D, H, W) finite,
    ``logits`` (1, A, H, W), ``received`` (S, A, H, W) -> (S, D, H, W). Equal (to float round-off) to
    :meth:`PixelWeightedFusion.combine` on the expanded inputs, without materialising (S, A, D, H, W): a weighted sum
    over the A agents in (S, H, W, D) layout."""
    masked = logits.expand_as(received).masked_fill(~received, float("-inf"))
    weights = torch.softmax(masked, dim=1).permute(0, 2, 3, 1)  # (S, H, W, A), exactly 0 where not received
    f = feats.permute(0, 2, 3, 1).contiguous()  # (A, H, W, D)
    out = weights[..., 0, None] * f[0]
    for a in range(1, f.shape[0]):
        out.addcmul_(weights[..., a, None], f[a])
    return out.permute(0, 3, 1, 2)  # (S, D, H, W) in channels-last memory, as the heads' convolutions like it


FUSIONS: dict[str, Callable[[DetectorConfig], CellwiseFusion]] = {}


def register_fusion(name: str, build: Callable[[DetectorConfig], CellwiseFusion]) -> None:
    """Make ``DetectorConfig.fusion = name`` build the detector's fusion with ``build(cfg)`` (a
    :class:`CellwiseFusion` subclass, or a function returning one)."""
    if isinstance(build, type) and not (issubclass(build, CellwiseFusion) and build.cellwise):
        raise TypeError(f"fusion '{name}': {build.__name__} is not a cell-wise fusion (subclass CellwiseFusion)")
    FUSIONS[name] = build


def build_fusion(cfg: DetectorConfig) -> CellwiseFusion:
    """The fusion ``cfg.fusion`` names, built for ``cfg``."""
    if cfg.fusion not in FUSIONS:
        raise SchedcpError(f"detector fusion '{cfg.fusion}': unknown", hint=f"known: {', '.join(sorted(FUSIONS))}")
    fusion = FUSIONS[cfg.fusion](cfg)
    if not (isinstance(fusion, CellwiseFusion) and fusion.cellwise):
        raise SchedcpError(f"detector fusion '{cfg.fusion}': not a cell-wise fusion",
                           hint="the exact subset tables need a fusion that reads each cell alone (CellwiseFusion)")
    return fusion


register_fusion("disconet", PixelWeightedFusion)
