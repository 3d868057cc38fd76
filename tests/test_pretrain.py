"""``schedcp pretrain`` end to end on a tiny frames.h5 fixture, and its one-line errors."""

from __future__ import annotations

import json
from pathlib import Path

import h5py
import numpy as np
import pytest
import torch
from conftest_perception import write_frames_fixture
from typer.testing import CliRunner

from schedcp_cli.cli import app
from schedcp_cli.io import sha256_file
from schedcp_cli.perception.checkpoint import load_detector
from schedcp_cli.perception.decode import sigmoid
from schedcp_cli.perception.features import (
    FeaturesCache,
    fuse_and_predict_direct,
    gather_subset_tables,
    received_subset_index,
    targets_to_tensors,
)

runner = CliRunner()
DATASET = "synthetic-tiny"


def _run(cache: Path, *args: str):
    return runner.invoke(app, ["pretrain", "--preset", "tiny", "--cache", str(cache), "--device", "cpu", *args])


def _assert_one_line_error(res, *needles: str):
    assert res.exit_code != 0, res.output
    text = res.output.strip()  # stdout and stderr together
    assert "Traceback" not in text
    lines = [ln for ln in text.splitlines() if ln.strip()]
    err = [ln for ln in lines if ln.startswith("error:")]
    assert len(err) == 1, text
    for n in needles:
        assert n in err[0], err[0]


@pytest.fixture(scope="module")
def trained(tmp_path_factory):
    root = tmp_path_factory.mktemp("cache")
    (root / DATASET).mkdir()
    write_frames_fixture(root / DATASET / "frames.h5", num_frames=6, num_collaborators=2)
    res = _run(root)
    assert res.exit_code == 0, res.output
    return root, res


def test_pretrain_writes_every_artifact(trained):
    root, res = trained
    d = root / DATASET
    assert (d / "detector" / "checkpoint.pt").is_file()
    assert (d / "detector" / "detector.pt").is_file()
    feats = sorted(d.glob("features-*.h5"))
    assert len(feats) == 1
    summary = json.loads((d / "results" / "pretrain.json").read_text())
    for key in ("ap50", "ap70"):
        assert set(summary[key]) == {"no_collab", "full_collab", "partial_30"}
        assert all(0.0 <= v <= 1.0 for v in summary[key].values())
    assert summary["features"]["path"] == summary["features_path"] == feats[0].name  # relative to the dataset
    assert "AP@0.5" in res.output and "full collaboration" in res.output
    with h5py.File(feats[0], "r") as h5:
        assert h5["features/F"].dtype == np.float16 and h5["features/F"].shape[:2] == (6, 3)
        assert h5["features/F"].chunks[0] == 1
        assert h5["tables/tau_e"].shape[:2] == (6, 4) and h5["tables/tau_e"].dtype == np.float32
        assert h5["tables/reg"].shape[-2:] == (2, 7)
        assert all(h5[f"tables/{k}"].compression == "lzf" for k in h5["tables"])  # lossless, see zero_undecodable
        assert h5["selection/order"].shape == (6, 2, 40 * 40)
        assert h5.attrs["detector_sha256"] == sha256_file(d / "detector" / "detector.pt")
        assert h5.attrs["frames_input_hash"] == "fixture-0-6"


def test_feature_tables_equal_direct_mode_on_the_written_cache(trained):
    root, _ = trained
    d = root / DATASET
    bundle = load_detector(d / "detector" / "detector.pt")
    rng = np.random.default_rng(0)
    with FeaturesCache(next(d.glob("features-*.h5"))) as fc:
        worst = 0.0
        for row in range(len(fc)):
            feats = torch.from_numpy(fc.features(row).astype(np.float32))
            present = fc.present[row]
            tables = fc.tables(row)
            tt = targets_to_tensors([fc.targets(row)])
            received = rng.random((2, 40, 40)) < 0.5
            direct = fuse_and_predict_direct(bundle.model, feats, received, present, tt)
            gathered = gather_subset_tables(tables, received_subset_index(received))
            for k in ("tau_e", "l_cls", "l_loc", "l_dir", "cls"):
                worst = max(worst, float(np.abs(direct[k] - gathered[k]).max()))
            # float16-stored head outputs agree to their precision wherever a detection can be decoded, and are
            # zero (never read) elsewhere
            keep = sigmoid(gathered["cls"]) >= bundle.cfg.score_threshold
            assert np.abs(direct["reg"] - gathered["reg"])[keep].max(initial=0.0) < 2e-2
            assert not gathered["reg"][~keep].any() and not gathered["dir"][~keep].any()
            # order is tau_j^2 (1 - tau_e) descending
            pr = fc.h5["selection/priority"][row]
            order = fc.order(row)
            assert np.all(np.diff(pr[0].reshape(-1)[order[0]]) <= 0)
    assert worst <= 1e-5


def test_resume_finished_run_reuses_everything(trained):
    root, _ = trained
    d = root / DATASET
    before = sha256_file(d / "detector" / "checkpoint.pt")
    res = _run(root, "--resume")
    assert res.exit_code == 0, res.output
    assert sha256_file(d / "detector" / "checkpoint.pt") == before
    assert len(list(d.glob("features-*.h5"))) == 1


def test_resume_with_another_config_fails_and_keeps_the_checkpoint(trained):
    root, _ = trained
    ck = root / DATASET / "detector" / "checkpoint.pt"
    before = sha256_file(ck)
    res = _run(root, "--resume", "--lr", "0.1")
    _assert_one_line_error(res, "another config (differs in: lr)", "schedcp pretrain")
    assert sha256_file(ck) == before


def test_corrupt_checkpoint_fails_in_one_line(tmp_path):
    (tmp_path / DATASET / "detector").mkdir(parents=True)
    write_frames_fixture(tmp_path / DATASET / "frames.h5")
    ck = tmp_path / DATASET / "detector" / "checkpoint.pt"
    ck.write_bytes(b"PK\x03\x04 this is not a checkpoint")
    res = _run(tmp_path, "--resume")
    _assert_one_line_error(res, "corrupt", "schedcp pretrain")
    assert ck.read_bytes() == b"PK\x03\x04 this is not a checkpoint"
    assert not (tmp_path / DATASET / "results").exists()


def test_missing_frames_cache_names_preprocess(tmp_path):
    res = _run(tmp_path)
    _assert_one_line_error(res, "frames cache not found", "schedcp preprocess --preset tiny")
    assert not (tmp_path / DATASET).exists()


def test_frames_cache_of_another_schema_version(tmp_path):
    (tmp_path / DATASET).mkdir()
    write_frames_fixture(tmp_path / DATASET / "frames.h5", schema_version=99)
    res = _run(tmp_path)
    _assert_one_line_error(res, "schema version 99", "schedcp preprocess")


def test_empty_training_split(tmp_path):
    (tmp_path / DATASET).mkdir()
    write_frames_fixture(tmp_path / DATASET / "frames.h5", num_frames=3, splits=[2, 2, 2])
    res = _run(tmp_path)
    _assert_one_line_error(res, "training split is empty", "schedcp preprocess")
    assert not (tmp_path / DATASET / "detector").exists()


def test_cuda_requested_without_cuda(tmp_path):
    if torch.cuda.is_available():
        pytest.skip("CUDA present")
    (tmp_path / DATASET).mkdir()
    write_frames_fixture(tmp_path / DATASET / "frames.h5")
    res = runner.invoke(app, ["pretrain", "--preset", "tiny", "--cache", str(tmp_path), "--device", "cuda"])
    _assert_one_line_error(res, "CUDA", "--device auto")


def test_interrupted_run_resumes_from_the_last_epoch(tmp_path, monkeypatch):
    import schedcp_cli.perception.pretrain as pt

    (tmp_path / DATASET).mkdir()
    write_frames_fixture(tmp_path / DATASET / "frames.h5")
    real_save = pt.save_payload
    calls = {"n": 0}

    def save_then_die(path, payload):
        real_save(path, payload)
        calls["n"] += 1
        if calls["n"] == 1:  # killed right after the first epoch's checkpoint
            raise KeyboardInterrupt

    monkeypatch.setattr(pt, "save_payload", save_then_die)
    res = _run(tmp_path, "--epochs", "2")
    assert res.exit_code == 130 and "interrupted" in res.output
    ck = tmp_path / DATASET / "detector" / "checkpoint.pt"
    assert torch.load(ck, weights_only=True)["epoch"] == 1
    assert not (tmp_path / DATASET / "detector" / "detector.pt").exists()
    assert not list((tmp_path / DATASET).glob("*.tmp")) and not list((tmp_path / DATASET / "detector").glob(".*"))
    monkeypatch.setattr(pt, "save_payload", real_save)
    res = _run(tmp_path, "--epochs", "2", "--resume")
    assert res.exit_code == 0, res.output
    summary = json.loads((tmp_path / DATASET / "results" / "pretrain.json").read_text())
    assert summary["train"]["resumed_from_epoch"] == 1
    assert [h["epoch"] for h in torch.load(ck, weights_only=True)["history"]] == [1, 2]


def test_without_subset_tables_ap_uses_the_direct_mode(tmp_path):
    from schedcp_cli.perception.config import pretrain_preset
    from schedcp_cli.perception.pretrain import run_pretrain

    (tmp_path / DATASET).mkdir()
    write_frames_fixture(tmp_path / DATASET / "frames.h5", num_collaborators=2)
    cfg = pretrain_preset("tiny", device="cpu")
    cfg.cache_root = str(tmp_path)
    cfg.max_table_collaborators = 1  # N = 2 > 1: no 2^N tables
    res = run_pretrain(cfg, progress=False)
    with FeaturesCache(res.features_path) as fc:
        assert not fc.has_tables and "tables" not in fc.h5
        assert fc.h5["features/F"].shape[0] == 6
    assert set(res.ap["ap50"]) == {"no_collab", "full_collab", "partial_30"}


def test_thread_tuner_picks_the_faster_setting(monkeypatch):
    from schedcp_cli.perception import threads as pt

    monkeypatch.setattr(pt.os, "cpu_count", lambda: 2)
    before = torch.get_num_threads()
    try:
        tuner = pt.ThreadTuner(0, torch.device("cpu"), probe=2, every=5)
        assert tuner.candidates == [2, 1]
        speed = {1: 1.0, 2: 3.0}  # a busy machine: two threads are slower
        tuner.start_epoch(60)
        for _ in range(4):
            tuner.before_step()
            tuner.after_step(speed[torch.get_num_threads()] * 10, 10)
        assert tuner.best == 1
        speed = {1: 1.0, 2: 0.5}  # the machine became idle: the re-check after `every` steps switches back
        for _ in range(8):
            tuner.before_step()
            tuner.after_step(speed[torch.get_num_threads()], 1)
        assert tuner.best == 2
        assert pt.ThreadTuner(1, torch.device("cpu")).candidates == [1]
    finally:
        torch.set_num_threads(before)
