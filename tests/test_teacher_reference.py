"""The label-free reference (``teacher``): the label-aware reference's search with full collaboration's detections in
place of the labels, evaluated beside the schedulers with its share of the label-aware reference's headroom."""

from __future__ import annotations

import json

import numpy as np
import pytest
from _helpers import one_line_error
from typer.testing import CliRunner

from schedcp_cli.cli import app

runner = CliRunner()


@pytest.fixture
def features(tiny_pipeline):
    from schedcp_cli.paths import DatasetDir
    from schedcp_cli.perception.features import FeaturesCache

    f = FeaturesCache(DatasetDir(tiny_pipeline, "synthetic-tiny").features())
    yield f
    f.close()


def test_teacher_tables_are_the_labelled_ones_with_full_collaborations_detections_as_labels(features, monkeypatch):
    from schedcp_cli.perception.anchors import assign_targets
    from schedcp_cli.perception.config import detector_config_from_dict
    from schedcp_cli.perception.decode import decode_detections
    from schedcp_cli.scheduling.data import teacher_box_tables, vehicle_box_tables

    rows = np.arange(min(6, len(features.index)))
    labelled = vehicle_box_tables(features, rows)
    s = 1 << features.num_collaborators
    # the tiny preset's briefly trained detector is unsure: a threshold below its top full-collaboration scores
    # gives it vehicles to find
    top = max(float(np.asarray(features.tables(int(r), ("cls",))["cls"]).reshape(s, -1)[s - 1].max()) for r in rows)
    low = 1.0 / (1.0 + np.exp(-(top - 1.0)))
    monkeypatch.setattr(features, "detector_config", {**features.detector_config, "score_threshold": low})
    cfg = detector_config_from_dict(features.detector_config)

    def detections(r):
        t = features.tables(r, ("cls", "reg", "dir"))
        return decode_detections(*(np.asarray(t[k], np.float32).reshape(s, -1)[s - 1] for k in ("cls", "reg", "dir")),
                                 features.anchors, cfg).boxes

    def no_labels(*_):
        raise AssertionError("the label-free reference read a label")

    with monkeypatch.context() as m:  # the teacher reads no label
        m.setattr(features, "targets", no_labels)
        m.setattr(features, "gt", no_labels)
        teacher = teacher_box_tables(features, rows)
    with monkeypatch.context() as m:  # the labelled tables of "labels" that are full collaboration's detections
        m.setattr(features, "targets", lambda r: assign_targets(features.anchors, detections(r), None, cfg))
        m.setattr(features, "gt", lambda r: (detections(r), np.zeros(len(detections(r)), bool)))
        as_labels = vehicle_box_tables(features, rows)
    for a, b in zip(teacher, as_labels, strict=True):
        assert np.array_equal(a, b)
    assert (teacher[0] >= 0).any()  # the detector finds vehicles, and they are not exactly the labelled ones' cells
    assert not np.array_equal(teacher[0], labelled[0])


def test_eval_with_both_references_reports_the_label_free_share(tiny_pipeline):
    r = runner.invoke(app, ["eval", "--bandwidth", "50,300kHz", "--seeds", "2", "--methods",
                            "round_robin,greedy,max_rate,teacher,oracle", "--cache", str(tiny_pipeline),
                            "--dataset", "synthetic-tiny"])
    assert r.exit_code == 0, r.output
    s = json.loads((tiny_pipeline / "synthetic-tiny" / "results" / "eval.json").read_text())
    assert {"teacher", "oracle"} <= set(s["methods"])
    assert "gain_vs_bandwidth.png" in s["figures"]  # the references' gains over the best heuristic, drawn
    r = runner.invoke(app, ["report", "--cache", str(tiny_pipeline), "--dataset", "synthetic-tiny"])
    assert r.exit_code == 0, r.output
    page = (tiny_pipeline / "synthetic-tiny" / "report.md").read_text()
    assert "The label-free reference" in page and "gain_vs_bandwidth.png" in page
    t = s["teacher"]
    assert [row["bandwidth_khz"] for row in t["headroom"]["ap70"]] == [50.0, 300.0]
    for k in ("ap50", "ap70"):
        ms = s["methods"]
        for b, row in enumerate(t["share_of_headroom"][k]):
            best = row["best_heuristic"]
            assert best in ("round_robin", "greedy", "max_rate")
            assert ms[best][k][b] == max(ms[h][k][b] for h in ("round_robin", "greedy", "max_rate"))
            gap = ms["oracle"][k][b] - ms[best][k][b]
            if row["share"] is not None:  # the share of the means (rounded in eval.json)
                assert row["share"] == pytest.approx((ms["teacher"][k][b] - ms[best][k][b]) / gap, abs=1e-4)
            else:
                assert gap <= 1e-6
            d = row["oracle_minus_teacher"]
            assert d["delta"] == pytest.approx(ms["oracle"][k][b] - ms["teacher"][k][b], abs=2e-6)
            assert d["lo"] <= d["delta"] <= d["hi"]


def test_the_label_free_reference_alone_needs_no_label_aware_one(tiny_pipeline):
    from schedcp_cli.study.evaluate import EvalConfig, evaluate_methods

    s = evaluate_methods(EvalConfig(dataset="synthetic-tiny", bandwidths_khz=[50.0], seeds=1,
                                    methods=["greedy", "teacher"]), tiny_pipeline).summary
    assert "teacher" in s["methods"] and "oracle" not in s and s["teacher"]["share_of_headroom"] == {}


def test_case_study_refuses_the_references(tiny_pipeline):
    r = runner.invoke(app, ["case-study", "--methods", "teacher", "--dataset", "synthetic-tiny", "--cache",
                            str(tiny_pipeline)])
    one_line_error(r, "--methods teacher", "`schedcp eval` only")


def _teacher_problem(free_term="teacher", **rewards):
    from envdata import random_scheduling_data

    from schedcp_cli.scheduling.channel import ChannelConfig
    from schedcp_cli.scheduling.env import EnvConfig, SchedulingEnv
    from schedcp_cli.scheduling.rewards import RewardConfig

    data = random_scheduling_data(frames=6, n=3, hw=(8, 8), seed=2)
    rng = np.random.default_rng(2)
    veh = np.full((6, data.num_cells), -2)  # background, with vehicles of 1-3 cells
    for i in range(6):
        for o, st in enumerate(np.sort(rng.choice(data.num_cells - 3, 4, replace=False))):
            veh[i, st:st + int(rng.integers(1, 4))] = o
    data.teacher_vehicle_of_cell = veh
    data.teacher_box_iou = rng.uniform(0.3, 1.0, data.tau_e.shape).astype(np.float32)
    cfg = EnvConfig(interval_ms=50.0, channel=ChannelConfig(bits_per_cell=512.0),
                    rewards=RewardConfig(free_term=free_term, **rewards))
    return data, SchedulingEnv(data, cfg)


@pytest.mark.parametrize("free_term", ["teacher", "utility+teacher"])
def test_the_teacher_term_is_the_change_of_the_label_free_references_proxy(free_term):
    """r^t = lambda_{r,nl} C_r^t + lambda_teacher (P(mask^t) - P(mask^{t-1})) (+ eq. (reward2)'s utility term with
    "utility+teacher"), P the label-free reference's proxy on the teacher tables; over an interval the teacher term
    sums to P(final) - P(nothing received)."""
    from schedcp_cli.scheduling.oracle import OracleConfig, proxy_tables

    data, env = _teacher_problem(free_term, lambda_teacher=2.5, lambda_u=0.7)
    util_weight = 0.7 if free_term == "utility+teacher" else 0.0
    tables = proxy_tables(data.tau_e, data.teacher_vehicle_of_cell, env.zeta, OracleConfig(), data.teacher_box_iou)
    frames = np.array([0, 1, 2, 3, 4, 5, 0])
    env.reset(frames)
    prev = tables.take(frames).value(env.mask)
    start = prev.copy()
    rng = np.random.default_rng(0)
    total = np.zeros(len(frames))
    done = False
    while not done:
        util_before = env.utility.copy()
        _, r, done, info = env.step(rng.integers(0, env.n, len(frames)))
        now = tables.take(frames).value(env.mask)
        rate = env.rates_mbps[:, env.t - 1]
        util = util_weight * (env.utility - util_before)
        assert np.allclose(r, 0.04 * rate + util + 2.5 * (now - prev), rtol=1e-5, atol=1e-5)
        total += r - 0.04 * rate - util
        prev = now
    assert np.allclose(total, 2.5 * (prev - start), rtol=1e-5, atol=1e-5)
    assert np.abs(prev - start).max() > 0  # the schedule found something
    assert util_weight == 0.0 or env.utility.max() > 0  # and with "utility+teacher" the utility term counted


def test_the_running_proxy_is_the_full_recompute_bit_for_bit():
    """RunningProxy rewrites only the arrived cells' terms; every value equals ProxyTables.value of the whole masks
    exactly (the reward it feeds must not drift from the plain form by float rounding)."""
    from schedcp_cli.scheduling.oracle import OracleConfig, proxy_tables

    data, _ = _teacher_problem()
    tables = proxy_tables(data.tau_e, data.teacher_vehicle_of_cell, 0.2, OracleConfig(), data.teacher_box_iou)
    frames = np.array([0, 3, 3, 5, 1])
    t = tables.take(frames)
    rng = np.random.default_rng(4)
    masks = np.zeros((len(frames), data.num_cells), np.int64)
    runs = [t.running(masks), tables.running(masks, rows=frames)]  # on the taken tables, and on all of them
    for run in runs:
        assert np.array_equal(run.value(masks), t.value(masks))
    for _ in range(12):
        k = int(rng.integers(1, 9))
        ev = np.repeat(np.arange(len(frames)), k)
        cv = rng.integers(0, data.num_cells, ev.size)  # repeats within a slot allowed
        masks[ev, cv] |= 1 << rng.integers(0, 3, ev.size)
        for run in runs:
            run.arrive(ev, cv, masks)
            assert np.array_equal(run.value(masks), t.value(masks))
    assert t.value(masks).max() != t.value(np.zeros_like(masks)).max()  # the masks moved the proxy


@pytest.mark.parametrize("subchannels", [1, 2])
def test_the_teacher_reward_is_exactly_the_plain_proxys_change(subchannels):
    """Each slot's reward is the reward function of the plain proxy's change, P(mask^t) - P(mask^{t-1}) recomputed
    from the whole masks, to the last bit, with one link per slot and with K = 2 subchannels."""
    import dataclasses

    from schedcp_cli.scheduling.env import SchedulingEnv
    from schedcp_cli.scheduling.oracle import OracleConfig, proxy_tables
    from schedcp_cli.scheduling.rewards import SlotOutcome

    data, env = _teacher_problem(lambda_teacher=3.0)
    env = SchedulingEnv(data, dataclasses.replace(env.cfg, subchannels=subchannels))
    tables = proxy_tables(data.tau_e, data.teacher_vehicle_of_cell, env.zeta, OracleConfig(), data.teacher_box_iou)
    frames = np.array([5, 4, 3, 2, 1, 0, 2])
    env.reset(frames)
    prev = tables.take(frames).value(env.mask)
    rng = np.random.default_rng(1)
    done = False
    while not done:
        _, r, done, _ = env.step(rng.integers(0, env.num_actions, len(frames)))
        now = tables.take(frames).value(env.mask)
        rate = env.rates_mbps[:, env.t - 1]
        zero = np.zeros(len(frames))
        want = env.reward_fn(SlotOutcome(rate_mbps=rate, utility=zero, l_det_before=zero, l_det_after=zero,
                                         object_flips=zero, teacher_gain=now - prev)).astype(np.float32)
        assert np.array_equal(r, want)
        prev = now


def test_the_teacher_term_needs_the_teacher_tables():
    from schedcp_cli.errors import SchedcpError
    from schedcp_cli.scheduling.env import EnvConfig, SchedulingEnv

    data, env = _teacher_problem()
    data.teacher_vehicle_of_cell = None
    with pytest.raises(SchedcpError, match="needs the label-free reference's tables"):
        SchedulingEnv(data, EnvConfig(rewards=env.cfg.rewards))


def test_schedcp_train_with_the_teacher_term_from_a_config_file(tiny_pipeline, tmp_path):
    cfg = tmp_path / "teacher.toml"
    cfg.write_text('[train]\nepisodes = 60\nval_every = 20\nval_frames = 4\n[ddqn]\nwarmup_transitions = 50\n'
                   'batch_size = 16\n[reward]\nfree_term = "teacher"\nlambda_teacher = 2.0\n')
    r = runner.invoke(app, ["train", "--config", str(cfg), "--name", "teach", "--cache", str(tiny_pipeline),
                            "--dataset", "synthetic-tiny"])
    assert r.exit_code == 0, r.output
    agent = tiny_pipeline / "synthetic-tiny" / "agents" / "teach" / "seed_0"
    stored = json.loads((agent / "config.json").read_text())
    assert stored["config"]["rewards"]["free_term"] == "teacher" and stored["config"]["rewards"]["lambda_teacher"] == 2.0
    # deployable: evaluation schedules with it on data without the teacher tables
    r = runner.invoke(app, ["eval", "--bandwidth", "300kHz", "--methods", "greedy,teach", "--cache", str(tiny_pipeline),
                            "--dataset", "synthetic-tiny"])
    assert r.exit_code == 0, r.output
    assert "teach" in json.loads((tiny_pipeline / "synthetic-tiny" / "results" / "eval.json").read_text())["methods"]
    bad = tmp_path / "bad.toml"
    bad.write_text('[reward]\nfree_term = "labels"\n')
    one_line_error(runner.invoke(app, ["train", "--config", str(bad), "--cache", str(tiny_pipeline), "--dataset",
                                       "synthetic-tiny"]), "free_term", "utility, teacher, utility+teacher")


def test_the_shipped_schedcp_plus_configs_build():
    from pathlib import Path

    from schedcp_cli.commands.train import _read_config_file
    from schedcp_cli.rl.train_config import build_train_config
    from schedcp_cli.scheduling.env import reads_teacher_tables

    root = Path(__file__).resolve().parents[1] / "examples"
    runs = {n: build_train_config("synthetic-quick", _read_config_file(root / f"{n}.toml"), name=n)
            for n in ("schedcp_plus", "schedcp_plus_teacher", "schedcp_wl_plus")}
    plus, teach = runs["schedcp_plus"], runs["schedcp_plus_teacher"]
    assert plus.train.ddqn.fused and plus.train.ddqn.dueling and not reads_teacher_tables(plus.env)
    assert teach.env.rewards.free_term == "utility+teacher" and reads_teacher_tables(teach.env)
    # the teacher config is SchedCP+'s but for the reward's term and how validation scores
    assert (teach.train.ddqn, teach.env.bandwidth_mix_khz, teach.env.rewards.lambda_u) == (
        plus.train.ddqn, plus.env.bandwidth_mix_khz, plus.env.rewards.lambda_u)
    assert teach.train.val_reward_weights == "run" and plus.train.val_reward_weights == "paper"
    assert runs["schedcp_wl_plus"].env.reward == "label"
