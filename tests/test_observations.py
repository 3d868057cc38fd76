"""Table I estimator: hand-made subset tables with known answers, and tables == direct on a real tiny pipeline."""

from __future__ import annotations

import json

import numpy as np
import pytest
from _helpers import one_line_error
from typer.testing import CliRunner

from schedcp_cli.cli import app
from schedcp_cli.study.observations import ChainCounts, FrameTau, ObservationConfig, observation_statistics


def _handmade() -> FrameTau:
    # subsets by bitmask: 0 = ego alone, 1 = {collaborator 1}, 2 = {collaborator 2}, 3 = both
    tau = np.array([
        # cell 0 (object)   cell 1 (background)   cell 2 (background)
        [0.3, 0.05, 0.1],   # {}
        [0.1, 0.05, 0.1],   # {1}
        [0.5, 0.05, 0.3],   # {2}
        [0.6, 0.05, 0.1],   # {1, 2}
    ])
    return FrameTau(tau, np.array([1, 0, 0], np.int8), np.ones(3, bool), np.ones(2, bool))


def test_true_to_false_counts_on_handmade_tables():
    c = ChainCounts(2, [0.01, 0.05])
    c.add(_handmade(), zeta=0.2)
    s = c.summary()["true_to_false"]
    assert s["collaborators"] == [2]
    assert s["chains"] == [2]  # orders (1, 2) and (2, 1)
    # cell 0 breaks in chain (1, 2) (0.3 -> 0.1), cell 2 in chain (2, 1) (0.1 -> 0.3): 2 of 6 (cell, chain) pairs
    assert s["probability_pct"][0] == pytest.approx(100 * 2 / 6, abs=1e-3)
    assert s["object_cells_pct"][0] == pytest.approx(50.0)
    assert s["per_step_pct"][0] == pytest.approx(100 * 2 / 10, abs=1e-3)


def test_violation_counts_on_handmade_tables():
    c = ChainCounts(2, [0.01, 0.05])
    c.add(_handmade(), zeta=0.2)
    v = c.summary()["violation"]
    # changes away from the label: cell 0 0.3 -> 0.1 (label 1), cell 2 0.1 -> 0.3 (label 0); both |0.2|
    assert v["away_changes"] == 2 and v["changes"] == 6
    assert v["probability_pct"] == [pytest.approx(100.0), pytest.approx(0.0)]  # sqrt(0.01) = 0.1 <= 0.2 < 0.224
    assert v["unconditional_pct"][0] == pytest.approx(100 * 2 / 6, abs=1e-3)


def test_absent_collaborators_and_invalid_cells_are_left_out():
    ft = _handmade()
    ft.present = np.array([True, False])
    c = ChainCounts(2, [0.01])
    c.add(ft, zeta=0.2)
    assert c.summary()["true_to_false"]["collaborators"] == []  # one present collaborator: no chain of 2
    ft = _handmade()
    ft.valid = np.array([False, True, True])
    c = ChainCounts(2, [0.01])
    c.add(ft, zeta=0.2)
    s = c.summary()["true_to_false"]
    assert s["probability_pct"][0] == pytest.approx(100 * 1 / 4)
    assert s["object_cells_pct"] == [None]


def test_tables_and_direct_agree_and_cli_writes_json(tiny_pipeline):
    root = tiny_pipeline
    tables = observation_statistics(ObservationConfig(dataset="synthetic-tiny", split="train"), root)
    direct = observation_statistics(ObservationConfig(dataset="synthetic-tiny", split="train", direct=True), root)
    assert tables["mode"] == "tables" and direct["mode"] == "direct"
    assert tables["true_to_false"]["eligible_cells"] == direct["true_to_false"]["eligible_cells"]
    for a, b in zip(tables["true_to_false"]["probability_pct"], direct["true_to_false"]["probability_pct"], strict=True):
        assert a == pytest.approx(b, abs=1e-6)
    assert tables["true_to_false"]["collaborators"] == [2, 3, 4]
    r = CliRunner().invoke(app, ["observations", "--dataset", "synthetic-tiny", "--cache", str(root)])
    assert r.exit_code == 0, r.output
    out = json.loads((root / "synthetic-tiny" / "results" / "observations.json").read_text())
    assert out["paper"]["true_to_false_pct"]["5"] == 0.71
    assert (root / "synthetic-tiny" / "figures" / "observations.png").stat().st_size > 0


def test_bad_input_is_one_line(tiny_pipeline, tmp_path):
    runner = CliRunner()
    r = runner.invoke(app, ["observations", "--dataset", "nope", "--cache", str(tmp_path)])
    one_line_error(r, "detector.pt")
    r = runner.invoke(app, ["observations", "--dataset", "synthetic-tiny", "--xi", "0.1,abc",
                            "--cache", str(tiny_pipeline)])
    one_line_error(r, "--xi")
