"""The vectorised decode / NMS / matching of many frames at once equals the plain per-frame path, bit for bit."""

import numpy as np
import pytest

from schedcp_cli.perception.ap import match_frame_thresholds, match_frames_thresholds
from schedcp_cli.perception.config import DetectorConfig
from schedcp_cli.perception.decode import decode_detections, decode_detections_batch, greedy_suppression
from schedcp_cli.perception.geometry import grouped_pair_iou, rotated_iou_bev


def random_boxes(rng, n, spread=20.0):
    return np.c_[rng.uniform(0, spread, (n, 2)), rng.normal(0, 1, n), rng.uniform(1.5, 2.0, (n, 1)),
                 rng.uniform(4.0, 5.0, (n, 1)), rng.uniform(1.0, 2.0, (n, 1)), rng.uniform(-4, 4, n)]


@pytest.mark.parametrize("min_iou", [0.0, 0.15, 0.5])
def test_grouped_pair_iou_is_rotated_iou_entry_by_entry(min_iou):
    rng = np.random.default_rng(0)
    for _ in range(20):
        a, b = random_boxes(rng, int(rng.integers(0, 25)), 12.0), random_boxes(rng, int(rng.integers(0, 25)), 12.0)
        ii, jj = (x.ravel() for x in np.meshgrid(np.arange(len(a)), np.arange(len(b)), indexing="ij"))
        got = grouped_pair_iou(a, b, ii, jj, min_iou).reshape(len(a), len(b))
        assert np.array_equal(got, rotated_iou_bev(a, b, min_iou=min_iou))
    assert (got > 0).any()  # the draws overlap somewhere: the check compared intersections, not only zeros


def test_greedy_suppression_on_a_hand_example():
    # one group of four boxes by rank: 0 overlaps 1, 1 overlaps 2 (but 1 is suppressed, so 2 survives), 0 overlaps 3;
    # a second group of two boxes that overlap
    rank = np.array([0, 1, 2, 3, 0, 1])
    group = np.array([0, 0, 0, 0, 1, 1])
    ii = np.array([0, 1, 0, 4, 0])
    jj = np.array([1, 2, 3, 5, 2])
    over = np.array([True, True, True, True, False])
    assert greedy_suppression(rank, group, ii, jj, over).tolist() == [True, False, True, False, True, False]


def head_outputs(rng, h=12, w=12, a=2):
    cls = rng.normal(-2.0, 1.5, (h, w, a)).astype(np.float32)
    cls[rng.integers(0, h), rng.integers(0, w)] = 0.0  # a tie of scores in one frame
    return cls, rng.normal(0, 0.3, (h, w, a, 7)).astype(np.float32), rng.normal(0, 1, (h, w, a, 2)).astype(np.float32)


@pytest.mark.parametrize("cfg", [DetectorConfig(), DetectorConfig(pre_nms_top_k=15, max_detections=4, nms_iou=0.05)])
def test_decode_batch_equals_decode_frame_by_frame(cfg):
    rng = np.random.default_rng(1)
    h, w, a = 12, 12, 2
    anchors = np.zeros((h, w, a, 7), np.float32)
    anchors[..., 0] = 2.0 * np.arange(w)[None, :, None]
    anchors[..., 1] = 2.0 * np.arange(h)[:, None, None]
    anchors[..., 3:6] = (1.8, 4.5, 1.6)
    anchors[..., 6] = (0.0, np.pi / 2)
    frames = [head_outputs(rng, h, w, a) for _ in range(40)]
    frames.append((np.full((h, w, a), -9.0, np.float32), *frames[0][1:]))  # nothing passes the threshold
    items = [(c.reshape(h * w, a), r.reshape(h * w, a, 7), d.reshape(h * w, a, 2), anchors.reshape(h * w, a, 7))
             for c, r, d in frames]
    got = decode_detections_batch(items, cfg)
    kept = 0
    for (c, r, d), g in zip(frames, got, strict=True):
        want = decode_detections(c, r, d, anchors, cfg)
        assert np.array_equal(want.boxes, g.boxes) and np.array_equal(want.scores, g.scores)
        assert want.boxes.dtype == g.boxes.dtype and want.scores.dtype == g.scores.dtype
        kept += len(g)
    assert len(got[-1]) == 0 and kept > 40  # frames with detections, and one without
    assert decode_detections_batch([], cfg) == []


def test_match_batch_equals_match_frame_by_frame():
    rng = np.random.default_rng(2)
    dets, gts, ignores = [], [], []
    for f in range(60):
        gt = random_boxes(rng, int(rng.integers(0, 12)))
        n = int(rng.integers(0, 20))
        if len(gt) and n:  # detections near GT boxes (true positives, duplicates), with some jitter
            boxes = gt[rng.integers(0, len(gt), n)] + np.c_[rng.normal(0, 0.4, (n, 2)), np.zeros((n, 4)),
                                                             rng.normal(0, 0.1, n)]
        else:
            boxes = random_boxes(rng, n)
        scores = rng.random(n).astype(np.float32)
        scores[: n // 3] = 0.5  # tied scores
        dets.append((boxes.astype(np.float32), scores))
        gts.append(gt)
        ignores.append(rng.random(len(gt)) < 0.2 if f % 2 else None)
    got = match_frames_thresholds(dets, gts, (0.5, 0.7), ignores)
    tps = 0
    for (boxes, scores), gt, ign, g in zip(dets, gts, ignores, got, strict=True):
        want = match_frame_thresholds(boxes, scores, gt, (0.5, 0.7), ign)
        for t in (0.5, 0.7):
            for x, y in zip(want[t][:2], g[t][:2], strict=True):
                assert np.array_equal(x, y) and np.asarray(x).dtype == np.asarray(y).dtype
            assert want[t][2] == g[t][2]
            tps += int(g[t][1].sum())
    assert tps > 50 and match_frames_thresholds([], [], (0.5,), []) == []


def test_batch_frame_matcher_equals_frame_matcher(tiny_pipeline):
    """matches_many over masks of several frames (repeats within one call included) gives each mask's matches as
    FrameMatcher.matches does, and decodes each distinct firing pattern once."""
    from schedcp_cli.paths import DatasetDir
    from schedcp_cli.perception.features import FeaturesCache
    from schedcp_cli.study.detections import BatchFrameMatcher, FrameMatcher

    with FeaturesCache(DatasetDir(tiny_pipeline, "synthetic-tiny").features()) as f:
        rows = {int(fid): r for r, fid in enumerate(f.index)}
        plain, batch = FrameMatcher(f, rows), BatchFrameMatcher(f, rows)
        rng = np.random.default_rng(3)
        s = 1 << f.num_collaborators
        c = int(f.h5["features/tau0"].shape[-1]) ** 2
        fids = np.array(list(rows)[:4])
        for _ in range(3):
            frame_ids = np.r_[fids, fids[:2]]
            masks = [rng.integers(0, s, c) for _ in fids] + [np.full(c, s - 1), np.zeros(c, np.int64)]
            masks[-2:] = [np.full(c, s - 1), np.full(c, s - 1)]
            got = batch.matches_many(frame_ids, np.stack(masks))
            for fid, mask, g in zip(frame_ids, masks, got, strict=True):
                want = plain.matches(fid, mask)
                for t in (0.5, 0.7):
                    assert np.array_equal(want[t][0], g[t][0]) and np.array_equal(want[t][1], g[t][1])
                    assert want[t][2] == g[t][2]
        assert batch.lookups == plain.lookups == 18 and batch.decodes == plain.decodes < 18


def test_decode_batch_of_inputs_where_nothing_passes_the_threshold():
    """No candidate in any input (the tiny world's first slots): empty detections, no pairs to intersect."""
    cfg = DetectorConfig()
    empty = (np.full((4, 2), -9.0, np.float32), np.zeros((4, 2, 7), np.float32), np.zeros((4, 2, 2), np.float32),
             np.zeros((4, 2, 7), np.float32))
    got = decode_detections_batch([empty, empty], cfg)
    assert [len(d) for d in got] == [0, 0] and got[0].boxes.shape == (0, 7)
