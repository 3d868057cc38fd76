"""Shared fixtures: one tiny world preprocessed and pretrained once per test session (real caches, real CLI)."""

from __future__ import annotations

import pytest
from typer.testing import CliRunner


@pytest.fixture(scope="session")
def tiny_pipeline(tmp_path_factory):
    """A cache root holding synthetic-tiny: frames.h5, a (briefly) trained detector and its features cache."""
    from schedcp_cli.cli import app

    root = tmp_path_factory.mktemp("pipeline")
    runner = CliRunner()
    r = runner.invoke(app, ["preprocess", "--preset", "tiny", "--cache", str(root)])
    assert r.exit_code == 0, r.output
    r = runner.invoke(app, ["pretrain", "--preset", "tiny", "--cache", str(root)])
    assert r.exit_code == 0, r.output
    return root
