"""The fusion registry: a new fusion is one class and one registry entry, and the subset tables follow it."""

import numpy as np
import pytest
import torch
from torch import nn

from schedcp_cli.errors import SchedcpError
from schedcp_cli.perception import fusion as fusion_mod
from schedcp_cli.perception.checkpoint import build_detector, detector_payload, load_detector, save_payload
from schedcp_cli.perception.config import detector_config_dict, pretrain_preset
from schedcp_cli.perception.features import (
    fuse_and_predict_direct,
    gather_subset_tables,
    received_subset_index,
    subset_tables,
)


class MeanFusion(fusion_mod.CellwiseFusion):
    """The mean of the received features per cell, scaled by a learned gain (a fusion the package does not ship)."""

    def __init__(self, cfg):
        super().__init__()
        self.gain = nn.Parameter(torch.tensor(1.5))

    def forward(self, feats, received):
        safe = fusion_mod.zero_unreceived(feats, received)
        return self.gain * safe.sum(dim=1) / received.sum(dim=1, keepdim=True).float()


class Smoothing(nn.Module):
    cellwise = False


@pytest.fixture
def registered_mean():
    fusion_mod.register_fusion("mean_test", MeanFusion)
    yield "mean_test"
    fusion_mod.FUSIONS.pop("mean_test", None)


def _cfg(**kw):
    cfg = pretrain_preset("tiny").detector
    cfg.anchor_size, cfg.anchor_z = (1.9, 4.5, 1.6), 0.8
    for k, v in kw.items():
        setattr(cfg, k, v)
    return cfg


def test_a_registered_fusion_is_built_and_its_subset_tables_equal_its_direct_mode(registered_mean):
    torch.manual_seed(0)
    bundle = build_detector(_cfg(fusion=registered_mean), 32.0, (-1.0, 4.0))
    m = bundle.model.eval()
    assert isinstance(m.fusion, MeanFusion)
    a, d, h = 4, m.cfg.feature_channels, 40
    feats = torch.rand(a, d, h, h, generator=torch.Generator().manual_seed(1)).to(torch.float16).float()
    present = np.array([True, True, False, True])
    tables = subset_tables(m, feats, present)
    rng = np.random.default_rng(2)
    received = rng.random((a - 1, h, h)) < 0.5
    direct = fuse_and_predict_direct(m, feats, received, present)
    gathered = gather_subset_tables(tables, received_subset_index(received))
    for k in direct:
        np.testing.assert_allclose(direct[k], gathered[k], atol=1e-5)
    # the ego alone: the mean of one map times the gain
    fused = m.fusion(feats[None], torch.tensor([True, False, False, False])[None, :, None, None].expand(1, a, h, h))
    np.testing.assert_allclose(fused[0].detach().numpy(), 1.5 * feats[0].numpy(), rtol=1e-6)


def test_the_fusion_name_travels_with_the_checkpoint_and_the_default_is_not_written(registered_mean, tmp_path):
    torch.manual_seed(0)
    bundle = build_detector(_cfg(fusion=registered_mean), 32.0, (-1.0, 4.0))
    path = save_payload(tmp_path / "det.pt", detector_payload(bundle))
    again = load_detector(path)
    assert again.cfg.fusion == registered_mean and isinstance(again.model.fusion, MeanFusion)
    # DiscoNet, the default, is left out of what is stored, so detectors written before the field keep their bytes
    assert "fusion" not in detector_config_dict(_cfg()) and detector_config_dict(again.cfg)["fusion"] == "mean_test"


def test_unknown_and_non_cellwise_fusions_are_refused():
    with pytest.raises(SchedcpError, match="detector fusion 'nope': unknown"):
        build_detector(_cfg(fusion="nope"), 32.0, (-1.0, 4.0))
    with pytest.raises(TypeError, match="not a cell-wise fusion"):
        fusion_mod.register_fusion("smooth", Smoothing)
    assert "smooth" not in fusion_mod.FUSIONS


def test_disconet_fast_and_plain_subset_fusion_agree():
    cfg = _cfg()
    torch.manual_seed(0)
    fz = fusion_mod.PixelWeightedFusion(cfg)
    with torch.no_grad():
        for p in fz.parameters():
            p.normal_(0, 0.3)
    a, d, h = 4, cfg.feature_channels, 6
    feats = torch.rand(a, d, h, h, generator=torch.Generator().manual_seed(3))
    rec = torch.rand(5, a, h, h, generator=torch.Generator().manual_seed(4)) < 0.5
    rec[:, 0] = True
    with torch.no_grad():
        plain = fz.fuse_sets(feats, rec, fast=False)
        fast = fz.fuse_sets(feats, rec, fast=True)
        forward = fz(feats.unsqueeze(0).expand(5, *feats.shape), rec)
    torch.testing.assert_close(fast, plain, rtol=1e-5, atol=1e-6)
    torch.testing.assert_close(forward, plain, rtol=1e-5, atol=1e-6)
