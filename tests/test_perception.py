"""Unit tests of the perception modules on small generated tensors and boxes."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from schedcp_cli.perception.anchors import (
    BevGrid,
    apply_direction,
    assign_targets,
    decode_boxes,
    direction_target,
    encode_boxes,
    make_anchors,
)
from schedcp_cli.perception.ap import average_precision, evaluate_ap, match_frame
from schedcp_cli.perception.checkpoint import build_detector
from schedcp_cli.perception.config import DetectorConfig, pretrain_preset
from schedcp_cli.perception.decode import decode_detections, rotated_nms
from schedcp_cli.perception.features import (
    cells_sent_mask,
    fuse_and_predict_direct,
    gather_subset_tables,
    received_subset_index,
    selection_order,
    selection_priority,
    subset_membership,
    subset_tables,
    targets_to_tensors,
    top_fraction_mask,
)
from schedcp_cli.perception.geometry import limit_period, nearest_bev_iou, rotated_iou_bev
from schedcp_cli.perception.losses import detection_loss, loss_maps


def box(x=0.0, y=0.0, w=2.0, l=4.0, yaw=0.0, z=0.8, h=1.6):
    return np.array([x, y, z, w, l, h, yaw], dtype=np.float64)


def tiny_cfg(**kw) -> DetectorConfig:
    cfg = pretrain_preset("tiny").detector
    cfg.anchor_size = (1.9, 4.5, 1.6)
    cfg.anchor_z = 0.8
    for k, v in kw.items():
        setattr(cfg, k, v)
    return cfg


# ------------------------------------------------------------------------------------------------ IoU
def test_rotated_iou_hand_values():
    a = box()
    assert rotated_iou_bev(a[None], a[None])[0, 0] == pytest.approx(1.0)
    # shifted 1 m along the length: intersection 3 x 2 = 6, union 16 - 6 = 10
    assert rotated_iou_bev(a[None], box(x=1.0)[None])[0, 0] == pytest.approx(0.6)
    # the same rectangle turned 90 degrees: intersection 2 x 2 = 4, union 12
    assert rotated_iou_bev(a[None], box(yaw=math.pi / 2)[None])[0, 0] == pytest.approx(1 / 3)
    # a square and itself turned 45 degrees: a regular octagon, IoU = 1 / sqrt(2)
    sq = box(w=2.0, l=2.0)
    assert rotated_iou_bev(sq[None], box(w=2.0, l=2.0, yaw=math.pi / 4)[None])[0, 0] == pytest.approx(
        1 / math.sqrt(2), abs=1e-9)
    # turning by pi changes nothing; far apart gives 0
    assert rotated_iou_bev(a[None], box(yaw=math.pi)[None])[0, 0] == pytest.approx(1.0)
    assert rotated_iou_bev(a[None], box(x=10.0)[None])[0, 0] == 0.0
    assert rotated_iou_bev(np.zeros((0, 7)), a[None]).shape == (0, 1)


def test_nearest_iou_equals_rotated_for_axis_aligned_boxes():
    rng = np.random.default_rng(0)
    a = np.stack([box(rng.uniform(-2, 2), rng.uniform(-2, 2), rng.uniform(1, 3), rng.uniform(3, 5),
                      rng.choice([0.0, math.pi / 2])) for _ in range(20)])
    b = np.stack([box(rng.uniform(-2, 2), rng.uniform(-2, 2), rng.uniform(1, 3), rng.uniform(3, 5),
                      rng.choice([0.0, math.pi / 2])) for _ in range(15)])
    np.testing.assert_allclose(nearest_bev_iou(a, b), rotated_iou_bev(a, b), atol=1e-5)


# ------------------------------------------------------------------------------------------------ box coding
def test_box_encode_decode_round_trip():
    rng = np.random.default_rng(1)
    anchors = make_anchors(BevGrid(32.0, 0.4, 4), (1.9, 4.5, 1.6), 0.8, (0.0, math.pi / 2)).reshape(-1, 7)[:50]
    gt = anchors.copy()
    gt[:, :3] += rng.normal(0, 1.0, (50, 3))
    gt[:, 3:6] *= rng.uniform(0.6, 2.5, (50, 3))
    gt[:, 6] = rng.uniform(-math.pi, math.pi, 50)
    np.testing.assert_allclose(decode_boxes(encode_boxes(gt, anchors), anchors), gt, atol=1e-5)


def test_direction_resolves_the_pi_ambiguity():
    yaw = np.linspace(-math.pi + 1e-3, math.pi - 1e-3, 37)
    for shift in (0.0, math.pi, -math.pi):  # the regressed yaw only knows yaw modulo pi
        rec = apply_direction(yaw + shift, direction_target(yaw, math.pi / 4), math.pi / 4)
        np.testing.assert_allclose(limit_period(rec - yaw, 0.5, 2 * math.pi), 0.0, atol=1e-9)


def test_target_assignment_positive_negative_ignored():
    cfg = tiny_cfg()
    grid = BevGrid(32.0, 0.4, 4)
    anchors = make_anchors(grid, cfg.anchor_size, cfg.anchor_z, cfg.anchor_yaws)
    a = anchors[10, 20, 0]  # an anchor's exact box, yaw 0
    hidden = anchors[30, 5, 1].copy()
    t = assign_targets(anchors, np.stack([a, hidden]), np.array([False, True]), cfg)
    assert t.labels[10, 20, 0] == 1 and t.num_pos >= 1
    np.testing.assert_allclose(t.reg[10, 20, 0], 0.0, atol=1e-6)
    assert t.labels[30, 5, 1] == -1  # the unobservable box: ignored, not negative
    assert t.labels[0, 0, 0] == 0
    # no GT at all: everything negative
    t0 = assign_targets(anchors, np.zeros((0, 7)), None, cfg)
    assert t0.num_pos == 0 and (t0.labels == 0).all()


# ------------------------------------------------------------------------------------------------ AP
def test_ap_perfect_detections_give_one():
    gts = [np.stack([box(0, 0), box(10, 5, yaw=0.3)]), np.stack([box(-8, 3, yaw=1.0)])]
    dets = [(g.copy(), np.linspace(0.9, 0.8, len(g))) for g in gts]
    assert average_precision(dets, gts, 0.5) == pytest.approx(1.0)
    assert average_precision(dets, gts, 0.7) == pytest.approx(1.0)


def test_ap_iou_just_under_and_over_threshold():
    gt = box()[None]
    # shift along the length: IoU = 2(4 - d) / (16 - 2(4 - d)); 0.5 at d = 4/3
    over, under = box(x=1.30)[None], box(x=1.36)[None]
    assert 0.5 < rotated_iou_bev(over, gt)[0, 0] < 0.51
    assert 0.49 < rotated_iou_bev(under, gt)[0, 0] < 0.5
    assert average_precision([(over, np.array([0.9]))], [gt], 0.5) == pytest.approx(1.0)
    assert average_precision([(under, np.array([0.9]))], [gt], 0.5) == 0.0
    assert average_precision([(over, np.array([0.9]))], [gt], 0.7) == 0.0


def test_ap_duplicates_are_false_positives():
    gts = [np.stack([box(0, 0), box(10, 0)])]
    dets = [(np.stack([box(0, 0), box(0.05, 0), box(10, 0)]), np.array([0.9, 0.8, 0.7]))]
    # TP, FP (duplicate), TP: precision 1 at recall 0.5, 2/3 at recall 1
    assert average_precision(dets, gts, 0.5) == pytest.approx(0.5 * 1.0 + 0.5 * 2 / 3)
    s, tp, n = match_frame(dets[0][0], dets[0][1], gts[0], 0.5)
    assert tp.tolist() == [True, False, True] and n == 2


def test_ap_empty_predictions_give_zero_and_frames_without_gt_count():
    gts = [box()[None], np.zeros((0, 7))]
    assert average_precision([(np.zeros((0, 7)), np.zeros(0)), (np.zeros((0, 7)), np.zeros(0))], gts, 0.5) == 0.0
    # a confident false positive in a frame without GT halves the precision at full recall
    dets = [(box()[None], np.array([0.5])), (box(5, 5)[None], np.array([0.9]))]
    assert average_precision(dets, gts, 0.5) == pytest.approx(0.5)
    # no GT anywhere: 0
    assert average_precision([(box()[None], np.array([0.5]))], [np.zeros((0, 7))], 0.5) == 0.0


def test_ap_ignored_gt_neither_counts_nor_penalises():
    gts = [np.stack([box(0, 0), box(10, 0)])]
    ign = [np.array([False, True])]
    dets = [(np.stack([box(0, 0), box(10, 0)]), np.array([0.9, 0.95]))]
    assert average_precision(dets, gts, 0.5, ign) == pytest.approx(1.0)
    res = evaluate_ap(dets, gts, ign)
    assert res[0.5] == pytest.approx(1.0) and res[0.7] == pytest.approx(1.0)


# ------------------------------------------------------------------------------------------------ decode / NMS
def test_rotated_nms_suppresses_overlaps():
    boxes = np.stack([box(0, 0), box(0.2, 0), box(10, 0), box(0, 0, yaw=math.pi / 2)]).astype(np.float32)
    scores = np.array([0.9, 0.8, 0.7, 0.6], np.float32)
    keep = rotated_nms(boxes, scores, 0.3)
    assert keep.tolist() == [0, 2]  # the 90-degree box has IoU 1/3 > 0.3 with the first
    keep = rotated_nms(boxes, scores, 0.4)
    assert keep.tolist() == [0, 2, 3]


def test_decode_detections_recovers_an_encoded_box():
    cfg = tiny_cfg(score_threshold=0.5)
    grid = BevGrid(32.0, 0.4, 4)
    anchors = make_anchors(grid, cfg.anchor_size, cfg.anchor_z, cfg.anchor_yaws)
    h = grid.cells
    cls = np.full((h, h, 2), -8.0, np.float32)
    reg = np.zeros((h, h, 2, 7), np.float32)
    dr = np.zeros((h, h, 2, 2), np.float32)
    gt = box(anchors[7, 9, 0, 0] + 0.3, anchors[7, 9, 0, 1] - 0.2, 1.8, 4.2, yaw=2.5)
    reg[7, 9, 0] = encode_boxes(gt, anchors[7, 9, 0])
    dr[7, 9, 0] = [0.0, 5.0] if direction_target(np.array([gt[6]]), cfg.dir_offset)[0] else [5.0, 0.0]
    cls[7, 9, 0] = 4.0
    cls[7, 9, 1] = 2.0  # a weaker overlapping duplicate at the same cell (default reg: the yaw-90 anchor)
    reg[7, 9, 1] = encode_boxes(gt, anchors[7, 9, 1])
    det = decode_detections(cls, reg, dr, anchors, cfg)
    assert len(det) == 1
    np.testing.assert_allclose(det.boxes[0, :6], gt[:6], atol=1e-4)
    assert abs(limit_period(det.boxes[0, 6] - gt[6], 0.5, 2 * math.pi)) < 1e-4


# ------------------------------------------------------------------------------------------------ model, fusion, tables
@pytest.fixture(scope="module")
def tiny_model():
    torch.manual_seed(0)
    bundle = build_detector(tiny_cfg(), 32.0, (-1.0, 4.0))
    bundle.model.eval()
    # make the fusion weights non-trivial
    with torch.no_grad():
        for p in bundle.model.fusion.parameters():
            p.normal_(0, 0.3)
        for p in bundle.model.heads.parameters():
            p.normal_(0, 0.3)
    return bundle


def _random_feats(a, d, h, seed=0):
    g = torch.Generator().manual_seed(seed)
    return torch.rand(a, d, h, h, generator=g).to(torch.float16).float()


def test_encoder_shapes_and_pillars(tiny_model):
    m = tiny_model.model
    rng = np.random.default_rng(0)
    sweeps = [np.concatenate([rng.uniform(-40, 40, (400, 2)), rng.uniform(-2, 5, (400, 1)), rng.random((400, 1))],
                             axis=1).astype(np.float32) for _ in range(3)]
    sweeps[1] = np.zeros((0, 4), np.float32)  # an empty sweep
    pil = m.voxelize(sweeps)
    assert int(pil.lengths.sum()) == pil.features.shape[0] and int(pil.lengths.max()) <= m.cfg.max_points_per_pillar
    inside = [(np.abs(s[:, 0]) < 32) & (np.abs(s[:, 1]) < 32) & (s[:, 2] >= -1) & (s[:, 2] <= 4) for s in sweeps]
    assert pil.features.shape[0] == sum(int(i.sum()) for i in inside)  # sparse points: no pillar is capped
    with torch.no_grad():
        f = m.encode(pil)
    assert f.shape == (3, m.cfg.feature_channels, 40, 40)
    assert (f >= 0).all()


def test_fusion_ignores_unreceived_cells(tiny_model):
    m = tiny_model.model
    a, d, h = 4, m.cfg.feature_channels, 40
    feats = _random_feats(a, d, h)
    rng = np.random.default_rng(0)
    received = rng.random((a - 1, h, h)) < 0.5
    present = np.ones(a, bool)
    base = fuse_and_predict_direct(m, feats, received, present)
    changed = feats.clone()
    not_rec = torch.from_numpy(~received)
    for j in range(1, a):
        changed[j][:, not_rec[j - 1]] = torch.randn(d, int(not_rec[j - 1].sum())) * 100
    changed[2][:, not_rec[1]] = float("nan")
    out = fuse_and_predict_direct(m, changed, received, present)
    for k in base:
        assert np.array_equal(base[k], out[k]), k
    # while a received cell does matter
    y, x = np.argwhere(received[0])[0]
    changed2 = feats.clone()
    changed2[1][:, y, x] += 5.0
    out2 = fuse_and_predict_direct(m, changed2, received, present)
    assert not np.array_equal(base["cls"][y, x], out2["cls"][y, x])
    # and nothing leaks across cells (no spatial op after fusion)
    mask = np.ones((h, h), bool)
    mask[y, x] = False
    assert np.array_equal(base["cls"][mask], out2["cls"][mask])


def test_subset_tables_equal_direct_mode(tiny_model):
    m = tiny_model.model
    cfg = tiny_model.cfg
    a, d, h = 4, m.cfg.feature_channels, 40
    feats = _random_feats(a, d, h, seed=3)
    present = np.array([True, True, False, True])  # an absent collaborator must behave as never received
    rng = np.random.default_rng(5)
    gt = np.stack([box(rng.uniform(-25, 25), rng.uniform(-25, 25), 1.9, 4.5, yaw=rng.uniform(-3, 3))
                   for _ in range(6)])
    targets = assign_targets(tiny_model.anchors, gt, None, cfg)
    tt = targets_to_tensors([targets])
    tables = subset_tables(m, feats, present, tt)
    assert tables["tau_e"].shape == (8, h, h) and tables["reg"].shape == (8, h, h, 2, 7)
    worst = 0.0
    for _ in range(4):
        received = rng.random((a - 1, h, h)) < rng.uniform(0.1, 0.9)
        direct = fuse_and_predict_direct(m, feats, received, present, tt)
        gathered = gather_subset_tables(tables, received_subset_index(received))
        for k in direct:
            worst = max(worst, float(np.abs(direct[k] - gathered[k]).max()))
    assert worst <= 1e-5
    # subset 0 = the ego alone; summing the per-cell losses of a pattern gives the frame loss
    none = fuse_and_predict_direct(m, feats, np.zeros((a - 1, h, h), bool), present, tt)
    np.testing.assert_allclose(tables["tau_e"][0], none["tau_e"], atol=1e-6)
    cls = torch.from_numpy(none["cls"])[None]
    reg = torch.from_numpy(none["reg"])[None]
    dr = torch.from_numpy(none["dir"])[None]
    total, parts = detection_loss(cls, reg, dr, tt, cfg)
    assert parts["cls"] == pytest.approx(float(tables["l_cls"][0].sum()), rel=1e-5)
    assert parts["loc"] == pytest.approx(float(tables["l_loc"][0].sum()), rel=1e-5, abs=1e-6)


def test_subset_bits_and_selection_order():
    mem = subset_membership(3)
    assert mem.shape == (8, 3) and mem[5].tolist() == [True, False, True]
    rec = np.zeros((3, 2, 2), bool)
    rec[0, 0, 0] = rec[2, 0, 0] = True
    rec[1, 1, 1] = True
    idx = received_subset_index(rec)
    assert idx[0, 0] == 5 and idx[1, 1] == 2 and idx[0, 1] == 0
    rng = np.random.default_rng(0)
    tau_c, tau_e = rng.random((3, 4, 4)), rng.random((4, 4))
    pr = selection_priority(tau_c, tau_e)
    np.testing.assert_allclose(pr, tau_c ** 2 * (1 - tau_e)[None], rtol=1e-6)
    order = selection_order(pr)
    for j in range(3):
        assert sorted(order[j].tolist()) == list(range(16))
        assert np.all(np.diff(pr[j].reshape(-1)[order[j]]) <= 0)
    m = cells_sent_mask(order, [3, 0, 16], (4, 4))
    assert m.sum(axis=(1, 2)).tolist() == [3, 0, 16]
    assert m[0].reshape(-1)[order[0, :3]].all()
    t = top_fraction_mask(order, 0.3, (4, 4), np.array([True, False, True]))
    assert t.sum(axis=(1, 2)).tolist() == [5, 0, 5]


def test_loss_maps_sum_to_loss_and_focal_matches_formula():
    cfg = tiny_cfg()
    g = torch.Generator().manual_seed(0)
    b, h, a = 2, 6, 2
    cls = torch.randn(b, h, h, a, generator=g)
    reg = torch.randn(b, h, h, a, 7, generator=g)
    dr = torch.randn(b, h, h, a, 2, generator=g)
    labels = torch.randint(-1, 2, (b, h, h, a), generator=g)
    num_pos = (labels == 1).sum((1, 2, 3)).float()
    from schedcp_cli.perception.losses import TargetTensors, sigmoid_focal_loss
    t = TargetTensors(labels, torch.randn(b, h, h, a, 7, generator=g), torch.randint(0, 2, (b, h, h, a), generator=g),
                      num_pos)
    l_cls, l_loc, l_dir = loss_maps(cls, reg, dr, t, cfg)
    total, parts = detection_loss(cls, reg, dr, t, cfg)
    expect = (cfg.w_cls * l_cls + cfg.w_loc * l_loc + cfg.w_dir * l_dir).sum((1, 2)).mean()
    assert float(total) == pytest.approx(float(expect), rel=1e-6)
    # eq. loss_cls: -alpha (1 - p)^gamma log p for a positive
    x = torch.tensor([0.3])
    p = torch.sigmoid(x)
    assert float(sigmoid_focal_loss(x, torch.ones(1), 0.25, 2.0)) == pytest.approx(
        float(-0.25 * (1 - p) ** 2 * torch.log(p)), rel=1e-6)
    assert float(sigmoid_focal_loss(x, torch.zeros(1), 0.25, 2.0)) == pytest.approx(
        float(-0.75 * p ** 2 * torch.log(1 - p)), rel=1e-6)


def test_grid_symmetries_move_pillars_and_boxes_together():
    from schedcp_cli.perception.pillars import DIHEDRAL, batch_pillars, transform_boxes, voxelize_sweep
    grid = BevGrid(32.0, 0.4, 4)
    rng = np.random.default_rng(2)
    b = box(10.3, -7.9, 2.0, 4.6, yaw=0.4)
    local = rng.uniform(-0.45, 0.45, (300, 2)) * np.array([4.6, 2.0])
    c, s = np.cos(0.4), np.sin(0.4)
    pts = np.stack([10.3 + local[:, 0] * c - local[:, 1] * s, -7.9 + local[:, 0] * s + local[:, 1] * c,
                    rng.uniform(0.2, 1.5, 300), np.full(300, 0.3)], axis=1).astype(np.float32)
    sweep = voxelize_sweep(pts, grid, (-1.0, 4.0), 64)
    n = grid.pillars
    for t in range(len(DIHEDRAL)):
        pil = batch_pillars([sweep], grid, [t])
        f = pil.features.numpy()
        seg = np.repeat(np.arange(len(pil.lengths)), pil.lengths.numpy())
        cell = pil.canvas_index.numpy()[seg]
        # every transformed point lies in its (transformed) pillar: centre + offset = point (float16 features)
        cx, cy = (cell % n + 0.5) * 0.4 - 32, (cell // n + 0.5) * 0.4 - 32
        np.testing.assert_allclose(cx + f[:, 7], f[:, 0], atol=2e-2)
        np.testing.assert_allclose(cy + f[:, 8], f[:, 1], atol=2e-2)
        assert np.abs(f[:, 7:9]).max() <= 0.2 + 2e-2
        # and inside the transformed box
        tb = transform_boxes(b[None], t)[0]
        d = f[:, :2] - tb[:2]
        u = d[:, 0] * np.cos(tb[6]) + d[:, 1] * np.sin(tb[6])
        v = -d[:, 0] * np.sin(tb[6]) + d[:, 1] * np.cos(tb[6])
        assert (np.abs(u) <= tb[4] / 2 + 0.05).all() and (np.abs(v) <= tb[3] / 2 + 0.05).all()


def test_quad_intersection_matches_shapely_including_degenerate_pairs():
    import shapely

    from schedcp_cli.perception.geometry import box_corners_bev, box_polygons, quad_intersection_area

    rng = np.random.default_rng(3)
    n = 4000
    def boxes():
        return np.c_[rng.uniform(-3, 3, (n, 2)), np.zeros(n), rng.uniform(0.3, 4, (n, 2)), np.ones(n),
                     rng.uniform(-np.pi, np.pi, n)]
    a, b = boxes(), boxes()
    b[:300] = a[:300]  # identical
    b[300:600, 6] = a[300:600, 6]  # parallel edges
    a[600:900, 6], b[600:900, 6] = 0.0, np.pi / 2  # axis-aligned, crossed
    b[900:1000] = a[900:1000]
    b[900:1000, 0] += a[900:1000, 4]  # touching along an edge
    ours = quad_intersection_area(box_corners_bev(a), box_corners_bev(b))
    ref = shapely.area(shapely.intersection(box_polygons(a), box_polygons(b)))
    assert np.abs(ours - ref).max() < 1e-9


def test_iou_pruning_keeps_every_value_above_the_threshold():
    from schedcp_cli.perception.geometry import rotated_iou_bev

    rng = np.random.default_rng(4)
    a = np.c_[rng.uniform(-4, 4, (60, 2)), np.zeros(60), rng.uniform(1, 2, 60), rng.uniform(3, 5, 60), np.ones(60),
              rng.uniform(-np.pi, np.pi, 60)]
    full = rotated_iou_bev(a, a)
    pruned = rotated_iou_bev(a, a, min_iou=0.3)
    assert np.array_equal(pruned[full >= 0.3], full[full >= 0.3])
    low_p, low_f = pruned[full < 0.3], full[full < 0.3]
    assert ((low_p == 0) | (low_p == low_f)).all()  # below the threshold: pruned to 0, or exact
    assert (low_p == 0).sum() > (low_f == 0).sum()  # and the bound did prune pairs the circle test kept
