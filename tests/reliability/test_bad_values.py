"""Bad values get one line before any work: raw tables, TOML values, options, method options, plug-ins, world
settings, sizes and bounds that do not fit the machine, markup and characters a terminal cannot show.

Real caches (the tiny world, preprocessed and pretrained once per test run), real CLI calls, and `schedcp`
as a real subprocess where a test kills, limits or races it."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
from _helpers import one_line_error
from robust import DS, SCHEDCP, artifacts, cli, env, ok, runner

from schedcp_cli.cli import app


def _dataroot(tmp_path: Path, ego_only: bool = False) -> Path:
    from handmade import handmade_scene

    from schedcp_cli.world.v2xsim_writer import write_v2xsim

    scenes = [handmade_scene(1, "train"), handmade_scene(2, "test", seed=1)]
    if ego_only:
        for sc in scenes:
            sc.agents = [a for a in sc.agents if a.name == "id_1"]
            for kf in sc.keyframes:
                kf.agents = {"id_1": kf.agents["id_1"]}
    root = tmp_path / "v2xsim"
    write_v2xsim(root, "v2.0-mini", scenes)
    return root


def _edit_table(root: Path, table: str, fn) -> None:
    p = root / "v2.0-mini" / f"{table}.json"
    recs = json.loads(p.read_text())
    fn(recs)
    p.write_text(json.dumps(recs))


PLUGIN = '''
import sys
import numpy as np


class Bad:
    name = "bad"

    def __init__(self, how="float"):
        self.how = how

    def reset(self, env):
        self.n = env.n
        if self.how == "reset-raises":
            raise RuntimeError("boom in reset")

    def act(self, obs, info):
        e = len(obs)
        if self.how == "float":
            return np.full(e, 0.9)
        if self.how == "raises":
            raise ValueError("boom in act")
        if self.how == "exit":
            sys.exit(0)
        if self.how == "text":
            return "zero"
        if self.how == "short":
            return np.zeros(e - 1, dtype=int) if e > 1 else np.zeros(2, dtype=int)
        if self.how == "range":
            return np.full(e, self.n)
        return np.zeros(e, dtype=int)
'''


@pytest.mark.parametrize("table, edit, needle", [
    ("sample_data", lambda r: r[0].pop("filename"), "has no 'filename'"),
    ("sample_data", lambda r: r[0].update(filename=7), "'filename' = 7"),
    ("sample_data", lambda r: r[0].pop("ego_pose_token"), "has no 'ego_pose_token'"),
    ("ego_pose", lambda r: r[0].update(translation="abc"), "'translation' = abc"),
    ("ego_pose", lambda r: r[0].update(rotation=[1, 0, 0]), "list of 4 finite numbers"),
    ("calibrated_sensor", lambda r: r[0].update(sensor_token=None), "'sensor_token' = None"),
    ("sample", lambda r: r[0].update(timestamp="soon"), "'timestamp' = soon"),
    ("scene", lambda r: r[0].update(name=5), "'name' = 5"),
    ("sample_annotation", lambda r: [x.update(size=[1, 2]) for x in r], "list of 3 finite numbers"),
    ("sample_annotation", lambda r: [x.pop("instance_token") for x in r], "has no 'instance_token'"),
    ("instance", lambda r: [x.pop("category_token") for x in r], "has no 'category_token'"),
    ("sample_data", lambda r: r[0].update(token=["x"]), "'token' = ['x']"),
    ("sample", lambda r: r[0].update(token=3), "'token' of type int"),
])
def test_table_records_with_missing_keys_or_wrong_types(tmp_path, table, edit, needle):
    root = _dataroot(tmp_path)
    _edit_table(root, table, edit)
    r = cli(tmp_path / "c", "preprocess", "--dataroot", str(root))
    one_line_error(r, f"{table}.json", needle)


@pytest.mark.parametrize("toml, cmd, needles", [
    ('[train]\nepisodes = "many"\n', "train", ["[train].episodes = 'many'", "expected an integer, got str"]),
    ('[ddqn]\nlr = "fast"\n', "train", ["[ddqn].lr = 'fast'", "expected a number, got str"]),
    ('[ddqn]\nhidden = []\n', "train", ["[ddqn].hidden = []", "expected at least 1 value(s)"]),
    ('[ddqn]\nhidden = "wide"\n', "train", ["[ddqn].hidden = 'wide'", "expected a list"]),
    ("[ddqn]\nlr = -0.001\n", "train", ["[ddqn].lr = -0.001", "must be > 0"]),
    ("[ddqn]\nlr = nan\n", "train", ["[ddqn].lr = nan", "finite"]),
    ("[train]\nparallel_episodes = 0\n", "train", ["[train].parallel_episodes = 0", ">= 1"]),
    ("[ddqn]\nbatch_size = 0\n", "train", ["[ddqn].batch_size = 0", ">= 1"]),
    ("[ddqn]\ngamma = 1.5\n", "train", ["[ddqn].gamma = 1.5", "<= 1"]),
    ("[trian]\nepisodes = 10\n", "train", ["unknown table [trian]", "[train]"]),
    ('[preprocess]\nmax_collaborators = "4"\n', "preprocess",
     ["[preprocess].max_collaborators = '4'", "expected an integer, got str"]),
    ("[preprocess]\n[preprocessing]\n", "preprocess", ["unknown table [preprocessing]"]),
    ("[tune]\nepisodes = 1000\n[tune.spaces]\n", "tune", ["unknown key 'spaces'"]),
    ("[tunes]\n", "tune", ["unknown table [tunes]"]),
    ('[tune]\nnum_samples = "8"\n', "tune", ["[tune].num_samples = '8'", "expected an integer, got str"]),
    ('[sweep]\n[sweep.grid]\n"train.seed" = [0]\n[reward]\nlambda_u = nan\n', "sweep", ["reward.lambda_u", "finite"]),
    ('[sweep]\n[sweep.grid]\n"train.seed" = [0]\n[reward]\nlambda_det = -1\n', "sweep",
     ["reward.lambda_det", ">= 0"]),
    ('[sweep]\n[sweep.grid]\n"ddqn.lr" = [0.001, "x"]\n', "sweep", ["ddqn.lr = 'x'", "expected a number, got str"]),
    ('[sweep]\ndataset = "../x"\n[sweep.grid]\n"train.seed" = [0]\n', "sweep", ["dataset", "not a valid name"]),
    ('[sweep]\nname = "../../x"\n[sweep.grid]\n"train.seed" = [0]\n', "sweep",
     ["[sweep].name = '../../x'", "letters, digits"]),
    ('[sweep]\n[sweep.grid]\n"train.seed" = [0]\n[eval]\ninterval_ms = 99999000\n', "sweep", ["at most 2000 ms"]),
])
def test_toml_values_of_the_wrong_type_or_range(cache, tmp_path, toml, cmd, needles):
    p = tmp_path / "c.toml"
    p.write_text(toml)
    args = {"train": ["train", "--episodes", "10", "--dataset", DS], "preprocess": ["preprocess", "--preset", "tiny"],
            "tune": ["tune", "--dataset", DS], "sweep": ["sweep", "--sequential", "--dataset", DS]}[cmd]
    before = artifacts(cache)
    r = cli(cache, *args, "--config", str(p))
    one_line_error(r, *needles)
    if "lr" not in toml:
        assert "--lr" not in r.output, r.output  # the hint names what is wrong, not the learning rate
    assert artifacts(cache) == before


def test_a_toml_file_that_is_not_utf8(cache, tmp_path):
    p = tmp_path / "c.toml"
    p.write_bytes(b"[train]\nepisodes = 10 # \xff\xfe caf\xe9\n")
    one_line_error(cli(cache, "train", "--dataset", DS, "--config", str(p)), "c.toml", "not UTF-8")
    one_line_error(cli(cache, "preprocess", "--config", str(p)), "c.toml", "not UTF-8")


@pytest.mark.parametrize("args, needles", [
    (["pretrain", "--preset", "tiny", "--lr", "nan"], ["--lr", "finite"]),
    (["pretrain", "--preset", "tiny", "--lr", "-1"], ["--lr", "> 0"]),
    (["train", "--seeds", "0", "--dataset", DS], ["--seeds", ">= 1"]),
    (["train", "--episodes", "0", "--dataset", DS], ["--episodes", ">= 1"]),
    (["train", "--lambda-u", "nan", "--dataset", DS], ["--lambda-u", "finite"]),
    (["train", "--lambda-u", "-0.3", "--dataset", DS], ["--lambda-u", ">= 0"]),
    (["train", "--reward", "label", "--lambda-det", "inf", "--dataset", DS], ["--lambda-det", "finite"]),
    (["train", "--reward", "label", "--lambda-det", "-8", "--dataset", DS], ["--lambda-det", ">= 0"]),
    (["eval", "--methods", ":X", "--dataset", DS], ["--methods :X", "module:Class"]),
    (["eval", "--methods", ".x:X", "--dataset", DS], ["--methods .x:X", "no leading dot"]),
    (["eval", "--methods", "json:loads", "--dataset", DS], ["json:loads", "not a class"]),
    (["eval", "--methods", "os.path:sep", "--dataset", DS], ["not a class"]),
    (["eval", "--methods", "nosuchmodule_xyz:X", "--dataset", DS], ["cannot import"]),
    (["eval", "--methods", ",", "--dataset", DS], ["no method given"]),
    (["eval", "--bandwidth", "1-100000000000000kHz", "--dataset", DS], ["--bandwidth", "at most 200"]),
    (["eval", "--bandwidth", "1,2,3", "--step", "0", "--dataset", DS], ["outside the channel model's range"]),
    (["eval", "--interval", "99999s", "--dataset", DS], ["--interval", "at most 2000 ms"]),
    (["eval", "--interval", "fast", "--dataset", DS], ["--interval 'fast'", "expected a duration"]),
    (["eval", "--interval", "50 milliseconds", "--dataset", DS], ["--interval '50 milliseconds'"]),
    (["case-study", "--interval", "1.2.3ms", "--dataset", DS], ["--interval '1.2.3ms'"]),
    (["eval", "--frames", "-1", "--dataset", DS], ["--frames", ">= 1"]),
    (["eval", "--frames", "0", "--dataset", DS], ["--frames", ">= 1"]),
    (["eval", "--seeds", "0", "--dataset", DS], ["--seeds", ">= 1"]),
    (["eval", "--bits-per-cell", "nan", "--dataset", DS], ["--bits-per-cell = nan", "finite"]),
    (["observations", "--xi", "nan", "--dataset", DS], ["--xi", "finite"]),
])
def test_bad_options_get_one_line(cache, args, needles):
    before = artifacts(cache)
    one_line_error(cli(cache, *args), *needles)
    assert artifacts(cache) == before


def test_eval_frames_caps_the_test_frames(cache):
    ok(cli(cache, "eval", "--bandwidth", "300kHz", "--methods", "max_rate", "--frames", "2", "--dataset", DS))
    assert json.loads((cache / DS / "results" / "eval.json").read_text())["frames"] == 2


def test_a_dataset_whose_only_lidar_is_the_egos(tmp_path):
    root = _dataroot(tmp_path, ego_only=True)
    c = tmp_path / "c"
    ok(cli(c, "preprocess", "--dataroot", str(root), "--dataset", "egoonly"))
    ok(cli(c, "pretrain", "--preset", "tiny", "--dataset", "egoonly"))
    for args in (["train", "--episodes", "10", "--dataset", "egoonly"],
                 ["eval", "--bandwidth", "300kHz", "--dataset", "egoonly"],
                 ["case-study", "--frame", "0", "--dataset", "egoonly"]):
        one_line_error(cli(c, *args), "no collaborators", "ego")


def test_nan_never_reaches_a_json_file(tmp_path):
    from schedcp_cli.io import write_json

    p = write_json(tmp_path / "x.json", {"a": float("nan"), "b": [1.0, float("inf")], "c": np.float32("nan")})
    assert json.loads(p.read_text(), parse_constant=lambda c: pytest.fail(c)) == {"a": None, "b": [1.0, None],
                                                                                 "c": None}


def test_a_cache_path_that_looks_like_markup_is_printed_as_it_is(tmp_path):
    """Rich reads "[/]" in a printed f-string as a closing tag: a cache under a folder named so made preprocess end
    in a MarkupError traceback after its work was done. Paths are shown as text."""
    root = tmp_path / "C[/]x [bold]"
    r = ok(cli(root, "preprocess", "--preset", "tiny"))
    assert f"{root}/{DS}/frames.h5" in " ".join(r.output.split()).replace(" /", "/")


def test_a_terminal_that_cannot_show_a_character_gets_a_replacement_not_a_traceback(tmp_path):
    """PYTHONIOENCODING=ascii (or LANG=C): a cache path with "é" printed on stdout was a UnicodeEncodeError."""
    root = tmp_path / "café"
    ok(cli(root, "preprocess", "--preset", "tiny"))
    r = subprocess.run([*SCHEDCP, "info", "--cache", str(root)], capture_output=True, text=True,
                       env=dict(env(), PYTHONIOENCODING="ascii"), timeout=120)
    assert r.returncode == 0, r.stderr
    assert "Traceback" not in r.stderr and "caf\\xe9" in r.stdout and "frames.h5" in r.stdout


@pytest.mark.parametrize("cmd, table", [("train", "[train]"), ("train", "[ddqn]"), ("preprocess", "[preprocess]"),
                                        ("sweep", "[sweep]"), ("sweep", "[sweep.grid]"), ("sweep", "[eval]"),
                                        ("tune", "[tune]"), ("tune", "[tune.space]")])
def test_help_keeps_the_toml_table_names(cmd, table):
    r = runner.invoke(app, [cmd, "--help"], env={"COLUMNS": "200"})
    assert r.exit_code == 0 and table in r.output.replace("│", " "), r.output


@pytest.mark.parametrize("option, needle", [("proportional_fair.beta=nan", "must be a finite number"),
                                            ("proportional_fair.beta=-5", "must be > 0"),
                                            ("proportional_fair.beta=2", "must be <= 1"),
                                            ("proportional_fair.beta='x'", "expected a number"),
                                            ("random.seed=1.5", "expected an integer")])
def test_method_options_out_of_range_or_of_the_wrong_type(cache, option, needle):
    name = option.split(".")[0]
    one_line_error(cli(cache, "eval", "--bandwidth", "300kHz", "--methods", name, "--method-option", option,
                       "--dataset", DS), f"{name}.", needle)


@pytest.mark.parametrize("how, needle", [("float", "non-integer action 0.9"), ("raises", "ValueError: boom in act"),
                                         ("exit", "called sys.exit(0)"), ("text", "not integers"),
                                         ("short", "returned shape"), ("range", "outside [0,"),
                                         ("reset-raises", "RuntimeError: boom in reset")])
def test_a_failing_plugin_is_one_line_naming_it(cache, tmp_path, monkeypatch, how, needle):
    (tmp_path / "badplug.py").write_text(PLUGIN)
    monkeypatch.syspath_prepend(str(tmp_path))
    sys.modules.pop("badplug", None)
    r = cli(cache, "eval", "--bandwidth", "300kHz", "--methods", "round_robin,badplug:Bad", "--method-option",
            f"bad.how={how}", "--workers", "1", "--dataset", DS)
    one_line_error(r, "method 'bad'", needle)


@pytest.mark.parametrize("line, needle", [
    ("lidar = { beams = 0 }", "lidar.beams = 0: must be >= 1"),
    ("lidar = { max_range_m = nan }", "lidar.max_range_m = nan: must be a finite number"),
    ("lidar = { dropout = 1.5 }", "lidar.dropout = 1.5: must be <= 0.99"),
    ("lidar = { azimuth_step_deg = 0.0 }", "lidar.azimuth_step_deg = 0: must be >= 0.01"),
    ("lidar = { fov_up_deg = -30.0 }", "the low end must be below the high end"),
    ("train_scenes = -3", "train_scenes = -3: must be >= 0"),
    ("train_scenes = 0\nval_scenes = 0\ntest_scenes = 0\nselect_scenes = 0", "no scenes"),
    ("keyframe_hz = 0.0", "keyframe_hz = 0: must be > 0"),
    ("speed_kmh = [30.0, 10.0]", "speed_kmh = [30, 10]: the low end must be at most the high end"),
    ("speed_kmh = [0.0, inf]", "speed_kmh[1] = inf: must be a finite number"),
    ("num_cavs = 0\nrsu = false", "no collaborator"),
    ("seed = 100000000000000000000", "seed = 100000000000000000000: must be <= 4294967295"),
])
def test_world_settings_out_of_range_are_refused_before_anything_is_written(tmp_path, line, needle):
    cfg = tmp_path / "w.toml"
    cfg.write_text(f"[preprocess.world]\n{line}\n")
    root = tmp_path / "cache"
    one_line_error(cli(root, "preprocess", "--preset", "tiny", "--config", str(cfg)), needle)
    assert not (root / DS / "frames.h5").exists() and not (root / DS / "raw").exists()


def test_reversed_z_range_is_refused(tmp_path):
    cfg = tmp_path / "z.toml"
    cfg.write_text("[preprocess]\nz_range_m = [4.0, -1.0]\n")
    one_line_error(cli(tmp_path / "cache", "preprocess", "--preset", "tiny", "--config", str(cfg)),
                   "z_range_m = [4, -1]: the low end must be below the high end")


def test_a_config_changes_only_what_it_names_on_the_chosen_preset(tmp_path):
    cfg = tmp_path / "seed.toml"
    cfg.write_text("[preprocess.world]\nseed = 3\n")
    root = tmp_path / "cache"
    ok(cli(root, "preprocess", "--preset", "tiny", "--config", str(cfg)))
    frames = json.loads((root / DS / "results" / "preprocess.json").read_text())["frames"]
    assert frames == {"train": 6, "val": 3, "test": 3, "select": 3}  # the tiny world (2 + 1 + 1 + 1 scenes of 3)


@pytest.mark.parametrize("text", ["[train]\nx = " + "[" * 3000 + "]" * 3000,
                                  "[train]\nx = " + "{a=" * 3000 + "1" + "}" * 3000,
                                  "[train]\nx = " + "[" * 40 + "]" * 40])
def test_toml_nested_too_deeply_is_one_line(cache, tmp_path, text):
    cfg = tmp_path / "deep.toml"
    cfg.write_text(text)
    one_line_error(cli(cache, "train", "--config", str(cfg), "--dataset", DS), str(cfg), "nested too deeply")


@pytest.mark.parametrize("args, needle", [
    (["train", "--episodes", "10", "--seed", "100000000000000000000000"], "--seed = 100000000000000000000000"),
    (["eval", "--bandwidth", "300kHz", "--methods", "round_robin", "--oracle-beam", "100000000"],
     "--oracle-beam = 100000000: must be <= 4096"),
    (["eval", "--bandwidth", "300kHz", "--methods", "round_robin", "--bits-per-cell", "1e-300"],
     "--bits-per-cell = 1e-300: must be >= 1"),
])
def test_sizes_without_an_upper_bound_are_refused(cache, args, needle):
    one_line_error(cli(cache, *args, "--dataset", DS), needle)


def test_an_enormous_q_network_is_refused_before_it_is_allocated(cache, tmp_path):
    cfg = tmp_path / "wide.toml"
    cfg.write_text("[ddqn]\nhidden = [100000000, 1, 1]\n")
    one_line_error(cli(cache, "train", "--config", str(cfg), "--episodes", "10", "--dataset", DS),
                   "[ddqn].hidden[0] = 100000000: must be <= 65536")


@pytest.mark.parametrize("name, text, needle", [
    ("eval.json", "[1, 2]", "not a schedcp record"),
    ("eval.json", '{"methods": 3, "bandwidths_khz": "x"}', "a record of an unexpected shape"),
    ("preprocess.json", '{"frames": 3}', "a record of an unexpected shape"),
    ("pretrain.json", '"a string"', "not a schedcp record"),
    ("case_study.json", '{"methods": [1]}', "a record of an unexpected shape"),
])
def test_report_over_records_of_the_wrong_shape_is_one_line(cache, name, text, needle):
    path = cache / DS / "results" / name
    path.write_text(text)
    one_line_error(cli(cache, "report", "--dataset", DS), str(path), needle)


@pytest.mark.parametrize("toml, needles", [
    ("[ddqn]\nhidden = [65536, 65536, 65536]\n", ["Q-network", "GiB", "narrower [ddqn] hidden"]),
    ("[ddqn]\nmemory_size = 50000000\nhidden = [8, 8, 8]\n", ["replay memory", "GiB", "memory_size"]),
])
def test_documented_bounds_that_do_not_fit_this_machine_fail_before_allocating(cache, monkeypatch, toml, needles):
    """Within the documented bounds but beyond this machine's memory (a 17 GB network, a 7 GB replay memory with
    2 GiB available, as on a small laptop): a one-line error before any allocation, nothing written."""
    import schedcp_cli.io as sio

    monkeypatch.setattr(sio, "available_memory_bytes", lambda: 2 * 2 ** 30)
    cfgf = cache / "big.toml"
    cfgf.write_text(toml)
    before = artifacts(cache)
    one_line_error(cli(cache, "train", "--episodes", "10", "--name", "big", "--config", str(cfgf), "--dataset", DS),
                   *needles)
    assert artifacts(cache) == before


def test_worker_counts_never_exceed_the_cores(monkeypatch):

    from schedcp_cli.rl.agents import train_workers
    from schedcp_cli.study.evaluate import EvalConfig, eval_workers

    monkeypatch.setattr(os, "cpu_count", lambda: 2)
    assert train_workers(40, 256) == 2 and train_workers(40, 0) == 2 and train_workers(1, 256) == 1
    assert eval_workers(EvalConfig(seeds=5, workers=64)) == 2 and eval_workers(EvalConfig(seeds=1, workers=0)) == 1


def test_a_lidar_read_from_the_world_manifest_is_held_to_the_config_bounds(cache):
    """world_manifest.json with a million beams made the case study allocate terabytes; a value read from a cache
    is checked as a config value is: a one-line error naming the file and the field, nothing written."""
    manifest = cache / DS / "raw" / "world_manifest.json"
    doc = json.loads(manifest.read_text())
    doc["world"]["lidar"]["beams"] = 1_000_000
    manifest.write_text(json.dumps(doc))
    before = artifacts(cache)
    one_line_error(cli(cache, "case-study", "--methods", "round_robin", "--dataset", DS), "world_manifest.json",
                   "lidar.beams")
    assert artifacts(cache) == before


def test_a_detector_checkpoint_whose_pseudo_image_cannot_fit_is_refused_before_allocating(cache):
    """A detector.pt (tensors and plain data, so it loads) with 0.0005 m pillars: a 128,000-cell pseudo-image a side
    ran out of memory; the values read from it are checked first, in one line."""

    path = cache / DS / "detector" / "detector.pt"
    payload = torch.load(path, weights_only=True)
    payload["detector_config"]["pillar_size_m"] = 0.0005
    torch.save(payload, path)
    one_line_error(cli(cache, "case-study", "--methods", "round_robin", "--dataset", DS), "detector.pt",
                   "pseudo-image", "pillar_size_m 0.0005")
