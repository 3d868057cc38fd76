"""`schedcp bench` on the tiny pipeline, through Typer's CliRunner: each benchmark's JSON, its variants side by side,
its options and one-line errors."""

from __future__ import annotations

import json

import pytest
from _helpers import one_line_error
from typer.testing import CliRunner

from schedcp_cli.cli import app

runner = CliRunner()


def test_bench_env_and_train_print_json(tiny_pipeline):
    r = runner.invoke(app, ["bench", "env", "--frames", "2", "--steps", "3", "--repeats", "1", "--batch", "8",
                            "--json", "--cache", str(tiny_pipeline), "--dataset", "synthetic-tiny"])
    assert r.exit_code == 0, r.output
    res = json.loads(r.output.strip().splitlines()[-1])
    assert res["table_steps_per_s"] > 0 and res["direct_steps_per_s"] > 0
    assert res["ratio"] == pytest.approx(res["table_steps_per_s"] / res["direct_steps_per_s"])
    assert res["max_abs_difference"] <= 1e-5
    r = runner.invoke(app, ["bench", "train", "--episodes", "200", "--json", "--cache", str(tiny_pipeline),
                            "--dataset", "synthetic-tiny"])
    assert r.exit_code == 0, r.output
    res = json.loads(r.output.strip().splitlines()[-1])
    assert res["episodes"] == 200 and res["episodes_per_s"] > 0
    # every (update, threads) variant timed side by side in one run
    assert [(x["update"], x["torch_threads"]) for x in res["runs"]] == [
        ("autograd", 1), ("autograd", 0), ("fused", 1), ("fused", 0)]
    assert res["ratios_to_first"][0] == 1.0 and all(x > 0 for x in res["ratios_to_first"])
    r = runner.invoke(app, ["bench", "train", "--episodes", "50", "--update", "fused,sgd", "--cache",
                            str(tiny_pipeline), "--dataset", "synthetic-tiny"])
    one_line_error(r, "--update fused,sgd")
    r = runner.invoke(app, ["bench", "disk", "--cache", str(tiny_pipeline)])
    assert r.exit_code == 2 and "No such command 'disk'" in r.output and "Traceback" not in r.output
    r = runner.invoke(app, ["bench", "env", "--repeats", "0", "--cache", str(tiny_pipeline), "--dataset",
                            "synthetic-tiny"])
    one_line_error(r, "--repeats, --frames, --steps and --batch must be at least 1")
    r = runner.invoke(app, ["bench", "--help"])  # one command per benchmark, each with its own options
    assert r.exit_code == 0 and all(w in r.output for w in ("env", "train", "sweep", "rl", "decode", "pretrain"))


def test_bench_decode_times_both_paths_on_the_same_masks(tiny_pipeline):
    r = runner.invoke(app, ["bench", "decode", "--frames", "4", "--repeats", "1", "--json", "--cache",
                            str(tiny_pipeline), "--dataset", "synthetic-tiny"])
    assert r.exit_code == 0, r.output
    res = json.loads(r.output.strip().splitlines()[-1])
    assert res["identical"] is True and res["lookups"] == 3 * 3 * res["frames"] and res["frames"] >= 1
    assert res["per_frame_s"] > 0 and res["batched_s"] > 0
    assert res["ratio"] == pytest.approx(res["per_frame_s"] / res["batched_s"])
    assert (tiny_pipeline / "synthetic-tiny" / "results" / "bench_decode.json").is_file()


def test_bench_train_times_a_config_files_training_with_both_updates_and_validations(tiny_pipeline, tmp_path):
    cfg = tmp_path / "plus.toml"
    cfg.write_text('[train]\nepisodes = 1000\nval_every = 20\nval_frames = 4\nbandwidth_mix_khz = [25.0, 600.0]\n'
                   'bandwidth_feature = true\nval_bandwidths_khz = [25.0, 400.0]\n'
                   '[ddqn]\ndueling = true\nwarmup_transitions = 50\nbatch_size = 16\n')
    r = runner.invoke(app, ["bench", "train", "--config", str(cfg), "--episodes", "60", "--threads", "1",
                            "--validation", "batched,per-bandwidth", "--json", "--cache", str(tiny_pipeline),
                            "--dataset", "synthetic-tiny"])
    assert r.exit_code == 0, r.output
    res = json.loads(r.output.strip().splitlines()[-1])
    assert [(x["update"], x["validation"]) for x in res["runs"]] == [
        ("autograd", "batched"), ("autograd", "per-bandwidth"), ("fused", "batched"), ("fused", "per-bandwidth")]
    assert all(x["episodes"] == 60 and x["projected_1000_s"] > 0 for x in res["runs"])
    # the batch validates as one environment per bandwidth does: the same best validation return, per update
    by = {(x["update"], x["validation"]): x["best_validation_return"] for x in res["runs"]}
    assert by[("autograd", "batched")] == by[("autograd", "per-bandwidth")]
    assert by[("fused", "batched")] == by[("fused", "per-bandwidth")]
    r = runner.invoke(app, ["bench", "train", "--validation", "per-bandwidth", "--cache", str(tiny_pipeline),
                            "--dataset", "synthetic-tiny"])
    one_line_error(r, "--validation", "only with --config")
    r = runner.invoke(app, ["bench", "train", "--config", str(cfg), "--validation", "lazy", "--cache",
                            str(tiny_pipeline), "--dataset", "synthetic-tiny"])
    one_line_error(r, "--validation lazy")


@pytest.mark.parametrize("args,needles", [
    (["train", "--episodes", "0"], ["--episodes 0: must be at least 1"]),
    (["train", "--episodes", "-5"], ["--episodes -5: must be at least 1"]),
    (["train", "--threads", "100000"], ["--threads 100000", "this machine's cores"]),
    (["env", "--batch", "1000000000"], ["--batch 1000000000", "at most 100,000 episodes"]),
    (["sweep", "--trials", "100000000"], ["--trials 100000000: from 1 to 64"]),
    (["sweep", "--episodes", "0"], ["--episodes 0: must be at least 1"]),
    (["rl", "--envs", "0"], ["--envs must be at least 1"]),
])
def test_bench_counts_are_checked_before_any_work(tiny_pipeline, args, needles):
    """Counts that ran and wrote negative rates (--episodes -5), segfaulted (--threads 100000), ran out of memory
    (--batch 1e9) or never printed (--trials 1e8): one line, exit 2."""
    r = runner.invoke(app, ["bench", *args, "--cache", str(tiny_pipeline), "--dataset", "synthetic-tiny"])
    one_line_error(r, *needles)
