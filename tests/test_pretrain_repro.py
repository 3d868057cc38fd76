"""Reproducible and resumable pretraining, the optimised paths beside the plain ones, and ``schedcp bench pretrain``."""

from __future__ import annotations

import json
from pathlib import Path

import h5py
import numpy as np
import pytest
import torch
from _helpers import one_line_error
from conftest_perception import write_frames_fixture
from typer.testing import CliRunner

from schedcp_cli.cli import app
from schedcp_cli.io import sha256_file
from schedcp_cli.perception.checkpoint import build_detector
from schedcp_cli.perception.config import detector_config_from_dict, pretrain_preset
from schedcp_cli.perception.dataset import load_samples, to_train_frame
from schedcp_cli.perception.features import encode_agents, subset_tables, targets_to_tensors
from schedcp_cli.perception.model import native_bfloat16, resolve_precision

runner = CliRunner()
DATASET = "synthetic-tiny"


def _cache(root: Path) -> Path:
    (root / DATASET).mkdir(parents=True)
    write_frames_fixture(root / DATASET / "frames.h5", num_frames=6, num_collaborators=2)
    return root


def _run(cache: Path, *args: str):
    return runner.invoke(app, ["pretrain", "--preset", "tiny", "--cache", str(cache), "--device", "cpu", *args])


def _weights(root: Path) -> dict[str, torch.Tensor]:
    return torch.load(root / DATASET / "detector" / "detector.pt", weights_only=True)["state_dict"]


def _features(root: Path) -> tuple[str, dict[str, bytes], dict[str, object]]:
    path = next((root / DATASET).glob("features-*.h5"))
    data: dict[str, bytes] = {}
    with h5py.File(path, "r") as h5:
        h5.visititems(lambda name, obj: data.__setitem__(name, obj[...].tobytes() + str(obj.dtype).encode())
                      if isinstance(obj, h5py.Dataset) else None)
        attrs = {k: (v.decode() if isinstance(v, bytes) else v) for k, v in h5.attrs.items()}
    return path.name, data, attrs


def _assert_same_artifacts(a: Path, b: Path) -> None:
    wa, wb = _weights(a), _weights(b)
    assert list(wa) == list(wb)
    for k in wa:
        assert wa[k].dtype == wb[k].dtype and wa[k].numpy().tobytes() == wb[k].numpy().tobytes(), k
    # the detector file is a function of config, data and thread count alone (no timings, no absolute paths)
    assert sha256_file(a / DATASET / "detector" / "detector.pt") == sha256_file(b / DATASET / "detector" / "detector.pt")
    name_a, data_a, attrs_a = _features(a)
    name_b, data_b, attrs_b = _features(b)
    assert name_a == name_b
    assert sorted(data_a) == sorted(data_b) and len(data_a) > 15
    for k in data_a:
        assert data_a[k] == data_b[k], k
    assert attrs_a == attrs_b


@pytest.mark.slow
def test_two_runs_with_one_seed_are_bit_identical(tmp_path):
    a, b = _cache(tmp_path / "a"), _cache(tmp_path / "b")
    for root in (a, b):
        res = _run(root, "--epochs", "2", "--threads", "2")
        assert res.exit_code == 0, res.output
    _assert_same_artifacts(a, b)
    summary = json.loads((a / DATASET / "results" / "pretrain.json").read_text())
    assert summary["torch_threads"] == 2 and summary["threads_requested"] == 2
    # another seed gives another detector (the comparison above can fail)
    c = _cache(tmp_path / "c")
    assert _run(c, "--epochs", "2", "--threads", "2", "--seed", "1").exit_code == 0
    assert any(not torch.equal(x, y) for x, y in zip(_weights(a).values(), _weights(c).values(), strict=True))


@pytest.mark.slow
def test_prefetching_the_batches_changes_no_bit(tmp_path):
    a, b = _cache(tmp_path / "a"), _cache(tmp_path / "b")
    assert _run(a, "--epochs", "2").exit_code == 0
    assert _run(b, "--epochs", "2", "--no-prefetch").exit_code == 0
    _assert_same_artifacts(a, b)


@pytest.mark.slow
def test_a_run_killed_after_an_epoch_and_resumed_equals_an_uninterrupted_one(tmp_path, monkeypatch):
    import schedcp_cli.perception.pretrain as pt

    whole, killed = _cache(tmp_path / "whole"), _cache(tmp_path / "killed")
    assert _run(whole, "--epochs", "3").exit_code == 0
    real_save = pt.save_payload
    calls = {"n": 0}

    def save_then_die(path, payload):
        real_save(path, payload)
        calls["n"] += 1
        if calls["n"] == 2:  # killed right after the second epoch's checkpoint
            raise KeyboardInterrupt

    monkeypatch.setattr(pt, "save_payload", save_then_die)
    res = _run(killed, "--epochs", "3")
    assert res.exit_code == 130
    ck = killed / DATASET / "detector" / "checkpoint.pt"
    payload = torch.load(ck, weights_only=True)  # tensors and plain metadata only: no pickled objects
    assert payload["epoch"] == 2
    monkeypatch.setattr(pt, "save_payload", real_save)
    res = _run(killed, "--epochs", "3", "--resume")
    assert res.exit_code == 0, res.output
    _assert_same_artifacts(whole, killed)


def test_threads_are_fixed_unless_auto_is_asked_for(tmp_path):
    cfg = pretrain_preset("quick")
    assert cfg.num_threads == 2  # the default: reproducible on a busy or an idle machine
    root = _cache(tmp_path)
    res = _run(root, "--threads", "auto")
    assert res.exit_code == 0, res.output
    summary = json.loads((root / DATASET / "results" / "pretrain.json").read_text())
    assert summary["threads_requested"] == "auto"
    for bad in ("0", "-1", "two"):
        res = _run(root, "--threads", bad)
        one_line_error(res, "--threads")


def test_bad_precision_is_one_line(tmp_path):
    res = _run(_cache(tmp_path), "--precision", "float8")
    one_line_error(res, "--precision = 'float8'", "expected one of auto, float32, bfloat16")


# ---------------------------------------------------------------------------------------------- precision
def _bundle(precision: str):
    cfg = pretrain_preset("tiny").detector
    cfg.anchor_size, cfg.anchor_z, cfg.precision = (1.9, 4.5, 1.6), 0.8, precision
    torch.manual_seed(0)
    return build_detector(cfg, 32.0, (-1.0, 4.0))


def test_precision_is_resolved_when_the_detector_is_built():
    assert _bundle("auto").cfg.precision == resolve_precision("auto")
    assert resolve_precision("auto") == ("bfloat16" if native_bfloat16() else "float32")
    assert _bundle("float32").cfg.precision == "float32"
    with pytest.raises(ValueError):
        resolve_precision("float8")
    # a checkpoint written before the field existed computes in float32
    assert detector_config_from_dict({"pfn_channels": 8}).precision == "float32"


def test_the_default_precision_is_float32_even_where_the_cpu_has_bfloat16(monkeypatch):
    """One detector on every CPU by default: the preset's precision stays float32 on a machine with native
    bfloat16 (here pretended), which only ``auto`` or ``bfloat16`` would use."""
    import schedcp_cli.perception.model as model

    monkeypatch.setattr(model, "native_bfloat16", lambda device="cpu": True)
    assert pretrain_preset("quick").detector.precision == "float32"
    cfg = pretrain_preset("tiny").detector
    cfg.anchor_size, cfg.anchor_z = (1.9, 4.5, 1.6), 0.8
    assert build_detector(cfg, 32.0, (-1.0, 4.0)).cfg.precision == "float32"
    assert _bundle("auto").cfg.precision == "bfloat16"  # the opt-in follows the CPU


def test_bfloat16_backbone_is_close_to_float32_on_the_same_weights(tmp_path):
    root = _cache(tmp_path)
    from schedcp_cli.data.frames import FramesCache

    with FramesCache(root / DATASET / "frames.h5") as frames:
        s = load_samples(frames, np.arange(2), 1)[1]
    f32, b16 = _bundle("float32"), _bundle("bfloat16")
    b16.model.load_state_dict(f32.model.state_dict())
    f32.model.eval()
    b16.model.eval()
    x = encode_agents(f32.model, s.points, s.present)
    y = encode_agents(b16.model, s.points, s.present)
    assert y.dtype == torch.float32 and x.shape == y.shape
    scale = float(x.abs().max())
    assert scale > 0
    err = float((x - y).abs().max()) / scale
    assert 0 < err < 0.05  # bfloat16 has an 8-bit mantissa: different, but close


def test_fast_subset_tables_equal_the_plain_ones():
    b = _bundle("float32")
    b.model.eval()
    g = torch.Generator().manual_seed(0)
    feats = torch.relu(torch.randn(3, b.cfg.feature_channels, 40, 40, generator=g))
    present = np.array([True, True, False])
    feats[2] = 0
    labels = np.zeros((40, 40, 2), np.int8)
    labels[5, 5, 0] = 1
    from schedcp_cli.perception.anchors import AnchorTargets

    t = targets_to_tensors([AnchorTargets(labels, np.zeros((40, 40, 2, 7), np.float32), np.zeros((40, 40, 2),
                                                                                                  np.int64), 1)])
    plain = subset_tables(b.model, feats, present, t, fast=False)
    fast = subset_tables(b.model, feats, present, t, fast=True)
    assert set(plain) == set(fast)
    for k in plain:
        np.testing.assert_allclose(fast[k], plain[k], rtol=0, atol=2e-6, err_msg=k)
    # a non-finite feature of an absent agent falls back to the plain form, which never reads it
    feats[2, 0, 0, 0] = float("inf")
    again = subset_tables(b.model, feats, present, t, fast=True)
    assert all(np.isfinite(v).all() for v in again.values())


def test_zeroing_undecodable_anchors_changes_no_detection():
    import dataclasses

    from schedcp_cli.perception.decode import decode_detections
    from schedcp_cli.perception.features import gather_subset_tables, received_subset_index, zero_undecodable

    b = _bundle("float32")
    b.model.eval()
    g = torch.Generator().manual_seed(1)
    feats = torch.relu(torch.randn(3, b.cfg.feature_channels, 40, 40, generator=g))
    tables = subset_tables(b.model, feats, np.array([True, True, True]))
    scores = 1 / (1 + np.exp(-tables["cls"]))
    cfg = dataclasses.replace(b.cfg, score_threshold=float(np.quantile(scores, 0.9)))  # 10 % of anchors decodable
    zeroed = zero_undecodable(tables, cfg.score_threshold)
    assert (zeroed["reg"] == 0).mean() > 0.8 and np.array_equal(zeroed["cls"], tables["cls"])
    rng = np.random.default_rng(0)
    for _ in range(5):
        s = received_subset_index(rng.random((2, 40, 40)) < 0.5)
        full, kept = gather_subset_tables(tables, s), gather_subset_tables(zeroed, s)
        d1 = decode_detections(full["cls"], full["reg"], full["dir"], b.anchors, cfg)
        d2 = decode_detections(kept["cls"], kept["reg"], kept["dir"], b.anchors, cfg)
        assert len(d1) > 0 and np.array_equal(d1.boxes, d2.boxes) and np.array_equal(d1.scores, d2.scores)


# ---------------------------------------------------------------------------------------------- the profile
def test_the_profiled_step_computes_the_training_step(tmp_path):
    from schedcp_cli.data.frames import FramesCache
    from schedcp_cli.perception.throughput import profile_train_step
    from schedcp_cli.perception.training import prepare_step, step_rng, train_step

    root = _cache(tmp_path)
    cfg = pretrain_preset("tiny")
    with FramesCache(root / DATASET / "frames.h5") as frames:
        samples = load_samples(frames, np.arange(4), 1)
    b = _bundle("float32")
    b.model.train()
    tfs = [to_train_frame(s, b.model) for s in samples]
    batch = prepare_step(tfs[:2], cfg, step_rng(0, 0, 0), b.grid, b.anchors, b.cfg)
    state = {k: v.clone() for k, v in b.model.state_dict().items()}
    loss, _ = train_step(b, batch)
    b.model.zero_grad(set_to_none=True)
    loss.backward()
    grads = {n: p.grad.clone() for n, p in b.model.named_parameters() if p.grad is not None}
    b.model.load_state_dict(state)
    opt = torch.optim.SGD(b.model.parameters(), lr=0.0)
    stages, loss2 = profile_train_step(b, batch, opt, grad_clip=0.0)
    assert float(loss2) == pytest.approx(float(loss.detach()), rel=1e-6)
    for n, p in b.model.named_parameters():
        if n in grads:
            torch.testing.assert_close(p.grad, grads[n], rtol=1e-5, atol=1e-7)
    assert {"backbone fwd", "backbone bwd", "PFN + scatter fwd", "losses fwd", "optimiser (clip + Adam)"} <= set(stages)
    assert all(v >= 0 for v in stages.values())


def test_bench_pretrain_prints_ratios_and_writes_json(tmp_path):
    root = _cache(tmp_path)
    res = runner.invoke(app, ["bench", "pretrain", "--preset", "tiny", "--dataset", DATASET, "--cache", str(root),
                              "--threads", "1", "--precision", "float32", "--repeats", "1", "--steps", "1",
                              "--train-frames", "2", "--feature-frames", "1", "--json"])
    assert res.exit_code == 0, res.output
    out = json.loads((root / DATASET / "results" / "bench_pretrain.json").read_text())
    assert [r["variant"] for r in out["train"]] == ["float32, inline, 1 thr", "float32, prefetch, 1 thr"]
    assert out["train"][0]["ratio"] == 1.0 and all(r["frames_per_s"] > 0 for r in out["train"] + out["features"])
    assert len(out["features"]) == 2 and out["profile"][0]["stages_s"]
    text = " ".join(res.output.split())
    assert "schedcp bench pretrain: training step" in text and "where a training step's time goes" in text
    assert all(r["best"] >= r["frames_per_s"] for r in out["train"]) and out["train"][0]["best_ratio"] == 1.0
    bad = runner.invoke(app, ["bench", "pretrain", "--dataset", DATASET, "--cache", str(root), "--data", "disk"])
    one_line_error(bad, "--data disk")
    one_line_error(runner.invoke(app, ["bench", "pretrain", "--dataset", DATASET, "--cache", str(root), "--load",
                                       "99"]), "--load 99")
    one_line_error(runner.invoke(app, ["bench", "pretrain", "--dataset", DATASET, "--cache", str(root), "--compile",
                                       "eager,jit"]), "--compile eager,jit")
    # idle and beside one niced CPU-bound process, side by side in one run
    res = runner.invoke(app, ["bench", "pretrain", "--preset", "tiny", "--dataset", DATASET, "--cache", str(root),
                              "--threads", "1", "--precision", "float32", "--data", "inline", "--tables", "fast",
                              "--repeats", "1", "--steps", "1", "--train-frames", "2", "--feature-frames", "1",
                              "--load", "1"])
    assert res.exit_code == 0, res.output
    out = json.loads((root / DATASET / "results" / "bench_pretrain.json").read_text())
    assert [r["variant"] for r in out["train"]] == ["float32, inline, 1 thr", "float32, inline, 1 thr, load 1"]
    (train,), (feat,) = out["load_ratios"]["train"], out["load_ratios"]["features"]
    assert train["ratio"] == pytest.approx(out["train"][1]["frames_per_s"] / out["train"][0]["frames_per_s"])
    assert feat["load"] == 1 and feat["ratio"] > 0 and "against idle" in res.output


def test_niced_load_runs_its_processes_at_the_lowest_priority_and_stops_them():
    import os

    from schedcp_cli.perception.throughput import niced_load

    def children() -> set[int]:
        return {int(p) for p in os.listdir("/proc") if p.isdigit() and _parent(int(p)) == os.getpid()}

    before = children()
    with niced_load(2):
        started = children() - before
        assert len(started) == 2 and all(os.getpriority(os.PRIO_PROCESS, c) == 19 for c in started)
    assert not started & children()  # stopped and reaped
    with pytest.raises(ValueError):
        with niced_load(100):
            pass


def _parent(pid: int) -> int:
    try:
        with open(f"/proc/{pid}/stat") as f:
            return int(f.read().rsplit(")", 1)[1].split()[1])
    except (OSError, ValueError, IndexError):
        return -1
