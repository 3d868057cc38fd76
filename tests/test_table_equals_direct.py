"""The fast paths give what a direct computation gives, on the real features of the tiny pipeline: the table-driven
environment against the direct one (fusion and heads run on the received features), and memoised frame matches
against a fresh decode and match of every received-set pattern."""

from __future__ import annotations

import numpy as np


def test_table_env_equals_direct_mode(tiny_pipeline):
    from schedcp_cli.data.frames import FramesCache
    from schedcp_cli.paths import DatasetDir
    from schedcp_cli.perception.checkpoint import load_detector
    from schedcp_cli.perception.features import FeaturesCache
    from schedcp_cli.scheduling.channel import ChannelConfig
    from schedcp_cli.scheduling.data import load_scheduling_data
    from schedcp_cli.scheduling.direct import DirectSchedulingEnv
    from schedcp_cli.scheduling.env import EnvConfig, SchedulingEnv

    ddir = tiny_pipeline / "synthetic-tiny"
    frames = FramesCache(ddir / "frames.h5")
    with FeaturesCache(DatasetDir(tiny_pipeline, "synthetic-tiny").features()) as fc:
        data = load_scheduling_data(fc, frames, "train", ChannelConfig(bits_per_cell=256.0))
        rows = {int(f): r for r, f in enumerate(fc.index)}
        model = load_detector(ddir / "detector" / "detector.pt").model
        cfg = EnvConfig(interval_ms=40.0, channel=ChannelConfig(bits_per_cell=256.0))
        table, direct = SchedulingEnv(data, cfg), DirectSchedulingEnv(data, cfg, model, fc, rows)
        frames_ = np.arange(data.num_frames)
        o1, _ = table.reset(frames_)
        o2, _ = direct.reset(frames_)
        rng = np.random.default_rng(0)
        worst = 0.0
        for _ in range(table.slots):
            a = rng.integers(0, table.n, len(frames_))
            o1, r1, _, _ = table.step(a)
            o2, r2, _, _ = direct.step(a)
            worst = max(worst, float(np.abs(table.tau_e - direct.tau_e).max()), float(np.abs(o1 - o2).max()),
                        float(np.abs(table.l_det - direct.l_det).max()), float(np.abs(r1 - r2).max()))
        assert (table.mask != 0).mean() > 0.05  # a real share of cells was received
        assert worst <= 1e-5


def test_frame_matcher_equals_a_fresh_decode_for_every_mask(tiny_pipeline):
    """Memoised matches (keyed by the cells where the detector fires and their subsets) equal a fresh decode and
    match of every received-set pattern, including patterns that differ only where nothing fires."""
    from schedcp_cli.paths import DatasetDir
    from schedcp_cli.perception.ap import match_frame_thresholds
    from schedcp_cli.perception.features import FeaturesCache
    from schedcp_cli.study.detections import FrameMatcher, decode_final

    with FeaturesCache(DatasetDir(tiny_pipeline, "synthetic-tiny").features()) as f:
        rows = {int(fid): r for r, fid in enumerate(f.index)}
        matcher = FrameMatcher(f, rows)
        rng = np.random.default_rng(0)
        s = 1 << f.num_collaborators
        c = int(f.h5["features/tau0"].shape[-1]) ** 2
        for fid in list(rows)[:3]:
            base = rng.integers(0, s, c)
            variants = [base, rng.integers(0, s, c), np.zeros(c, np.int64), np.full(c, s - 1)]
            # cells where no anchor fires at any subset: changing their subsets cannot change the detections
            cls = f.tables(rows[fid], ("cls",))["cls"].reshape(s, c, -1)
            never = np.flatnonzero((cls < matcher.logit_threshold).all(axis=(0, 2)))
            again = base.copy()
            pick = rng.choice(never, min(50, len(never)), replace=False)
            again[pick] = (again[pick] + 1) % s
            assert not np.array_equal(again, base)
            for mask in [*variants, again, base]:
                got = matcher.matches(fid, mask)
                out = decode_final(f, rows, np.array([fid]), mask[None])
                d = out.detections[0]
                want = match_frame_thresholds(d.boxes, d.scores, out.gts[0], (0.5, 0.7), out.ignores[0])
                for t in (0.5, 0.7):
                    assert np.array_equal(got[t][0], want[t][0]) and np.array_equal(got[t][1], want[t][1])
                    assert got[t][2] == want[t][2]
        assert matcher.decodes <= matcher.lookups - 2 * 3  # `again` and the repeated base came from the memo


def test_data_for_another_channel_seed_is_what_loading_it_gives(tiny_pipeline):
    """Evaluation loads a split once and redraws only the shadowing for every further seed (with_channel_seed):
    every array must be what load_scheduling_data gives for that seed."""
    import dataclasses

    from schedcp_cli.data.frames import FramesCache
    from schedcp_cli.paths import DatasetDir
    from schedcp_cli.perception.features import FeaturesCache
    from schedcp_cli.scheduling.channel import ChannelConfig
    from schedcp_cli.scheduling.data import load_scheduling_data, with_channel_seed

    frames = FramesCache(tiny_pipeline / "synthetic-tiny" / "frames.h5")
    ch = ChannelConfig(bits_per_cell=256.0)
    with FeaturesCache(DatasetDir(tiny_pipeline, "synthetic-tiny").features()) as fc:
        first = load_scheduling_data(fc, frames, "test", ch, seed=0)
        first.rank()  # something derived, shared with the copies
        for seed in (1, 7):
            want = load_scheduling_data(fc, frames, "test", ch, seed=seed)
            got = with_channel_seed(first, frames, ch, seed)
            for f in dataclasses.fields(want):
                a, b = getattr(want, f.name), getattr(got, f.name)
                if isinstance(a, np.ndarray):
                    assert np.array_equal(a, b), f.name
                elif f.name != "_derived":
                    assert a == b, f.name
            assert np.array_equal(got.rank(), want.rank())
        assert not np.array_equal(with_channel_seed(first, frames, ch, 1).shadowing_db, first.shadowing_db)
