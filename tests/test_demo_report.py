"""`schedcp demo` end to end on the tiny preset (every stage real, small budgets), its skipping of cached stages,
and `schedcp report`."""

from __future__ import annotations

import json

import pytest
from _helpers import one_line_error
from typer.testing import CliRunner

from schedcp_cli.cli import app
from schedcp_cli.study.demo import DemoConfig, run_demo


def _cfg() -> DemoConfig:
    return DemoConfig(preset="tiny", seeds=2, bandwidths_khz=[200.0, 300.0], intervals_ms=[50.0],
                      episodes={"label-free": 200, "label": 200}, threads=1, jobs=1)


@pytest.fixture(scope="module")
def demo_root(tmp_path_factory):
    """The cache of one demo run, as that run left it: tests that run more stages (or break something) do so on
    their own copy (``demo_copy``), so that no test sees what another did."""
    root = tmp_path_factory.mktemp("demo")
    first = run_demo(_cfg(), root)
    return root, first


@pytest.fixture()
def demo_copy(demo_root, tmp_path):
    from _helpers import copy_pipeline

    root, first = demo_root
    return copy_pipeline(root, tmp_path / "demo"), first


def test_every_stage_runs_and_the_report_has_everything(demo_root):
    root, first = demo_root
    assert all(r.status == "ran" for r in first)
    stages = [r.stage for r in first]
    assert stages[:2] == ["preprocess", "pretrain"]
    assert "train schedcp_wl seed 1" in stages and "eval 50 ms" in stages and "case study" in stages
    assert "Table I, 5 collaborators" in stages and stages[-1] == "report"
    ddir = root / "synthetic-tiny"
    md = (ddir / "report.md").read_text()
    for needle in ("Fig. 6", "Fig. 7", "Fig. 8", "Fig. 9", "Table IV", "Fig. 10", "Table I", "Fig. 11", "Fig. 12",
                   "Fig. 13", "+12.9% / +16.3%", "+2.9% / +4.0%", "SchedCP-wl"):
        assert needle in md, needle
    assert "Not run yet" not in md
    page = (ddir / "report.html").read_text()
    assert page.count("data:image/png;base64,") >= 8  # self-contained: figures embedded
    five = json.loads((ddir / "results" / "observations_synthetic-tiny-n5.json").read_text())
    assert five["true_to_false"]["collaborators"] == [2, 3, 4, 5]
    demo = json.loads((ddir / "results" / "demo.json").read_text())
    assert [s["stage"] for s in demo["stages"]] == stages
    # each stage's time against the 10-minute budget, in the JSON and in the report
    assert demo["budget_s"] == 600.0 and demo["within_budget"] == (demo["computed_total_s"] <= 600.0)
    assert "Against the 10-minute budget of the quick study" in md
    assert f"select {json.loads((ddir / 'results' / 'preprocess.json').read_text())['frames']['select']}" in md
    intervals = json.loads((ddir / "results" / "intervals.json").read_text())
    assert intervals["intervals_ms"] == [50.0, 200.0]
    # the paper's claims at 200 and 300 kHz measured, adjusted together, and read first by the report
    claims = json.loads((ddir / "results" / "claims.json").read_text())
    assert claims["measured"] >= 24 and sum(claims["tally"].values()) == claims["declared"]
    assert claims["tally"]["not measured"] == claims["declared"] - claims["measured"]
    assert all(c["p_adjusted"] >= c["p"] for c in claims["claims"] if c["tested"])
    assert "p (Holm)" in md and "exploratory" in md
    assert md.index("p (Holm)") < md.index("Fig. 7: AP@0.5 and AP@0.7 vs bandwidth")


def test_rerun_skips_what_is_cached(demo_copy):
    root, first = demo_copy
    ddir = root / "synthetic-tiny"
    (ddir / "results" / "case_study.json").unlink()
    again = run_demo(_cfg(), root)
    status = {r.stage: r.status for r in again}
    assert status["case study"] == "ran" and status["report"] == "ran"
    assert all(s == "cached" for k, s in status.items() if k not in ("case study", "report")), status
    cached = {r.stage: r for r in again}
    assert cached["pretrain"].computed_s == pytest.approx(next(r.seconds for r in first if r.stage == "pretrain"), abs=0.01)


def test_more_episodes_resume_the_agents(demo_copy):
    root, _ = demo_copy
    cfg = _cfg()
    cfg.episodes = {"label-free": 300, "label": 200}
    status = {r.stage: r.status for r in run_demo(cfg, root)}
    assert status["train schedcp seed 0"] == "ran" and status["train schedcp_wl seed 0"] == "cached"
    assert status["eval 200 ms"] == "ran"  # an agent changed: its evaluation is redone
    curve = json.loads((root / "synthetic-tiny" / "agents" / "schedcp" / "seed_0" / "curve.json").read_text())
    assert curve["episodes"][-1] == 300


def test_parallel_jobs_give_the_same_agents_as_one_at_a_time(demo_root, tmp_path):
    """Two worker processes (spawned, each opening the caches itself) train bit-identical agents."""
    import shutil

    import torch

    root, _ = demo_root
    other = tmp_path / "cache"
    shutil.copytree(root, other, ignore=shutil.ignore_patterns("agents", "eval*.json", "case_study.json"))
    cfg = _cfg()
    cfg.jobs = 2
    recs = {r.stage: r.status for r in run_demo(cfg, other)}
    assert recs["train schedcp seed 1"] == "ran" and recs["eval 50 ms"] == "ran"
    for name in ("schedcp", "schedcp_wl"):
        for seed in (0, 1):
            a = torch.load(root / "synthetic-tiny" / "agents" / name / f"seed_{seed}" / "checkpoint.pt",
                           weights_only=False)["agent"]["online"]
            b = torch.load(other / "synthetic-tiny" / "agents" / name / f"seed_{seed}" / "checkpoint.pt",
                           weights_only=False)["agent"]["online"]
            assert all(torch.equal(a[k], b[k]) for k in a), (name, seed)


def test_report_cli(demo_copy, tmp_path):
    root, _ = demo_copy
    from schedcp_cli.scale.sweep import SweepConfig, run_sweep

    run_sweep(SweepConfig(name="rep", dataset="synthetic-tiny", grid={"train.seed": [0, 1]},
                          base={"train": {"episodes": 100}, "eval": {"bandwidths_khz": [300.0]}}),
              root, backend="sequential")
    r = CliRunner().invoke(app, ["report", "--dataset", "synthetic-tiny", "--cache", str(root)])
    assert r.exit_code == 0, r.output
    assert "report.md" in r.output
    md = (root / "synthetic-tiny" / "report.md").read_text()
    assert "sweep `rep`" in md and "2 of 2 trial(s) finished" in md
    r = CliRunner().invoke(app, ["report", "--dataset", "nope", "--cache", str(tmp_path)])
    one_line_error(r, "no such dataset")
    r = CliRunner().invoke(app, ["demo", "--seeds", "0", "--cache", str(tmp_path)])
    one_line_error(r, "--seeds")
