"""Shared fixtures: one tiny world preprocessed and pretrained once per test session (real caches, real CLI), which
no test writes into: each test gets a private copy of it, so that what one test trains, evaluates or breaks is never
seen by another (and a test's outcome does not depend on which tests ran before it)."""

from __future__ import annotations

from pathlib import Path

import pytest
from _helpers import copy_pipeline
from typer.testing import CliRunner

# Fixtures that build real caches (preprocess + pretrain, a demo, a trained detector): every test that uses one is
# `slow`, wherever it sits; a test that is slow on its own (a real training, a calibration) says so itself.
SLOW_FIXTURES = frozenset({"tiny_pipeline_pristine", "demo_root", "trained", "tiny_cache"})


def pytest_collection_modifyitems(items):
    for item in items:
        if SLOW_FIXTURES & set(getattr(item, "fixturenames", ())):
            item.add_marker(pytest.mark.slow)


def _snapshot(root: Path) -> dict[str, tuple[int, int]]:
    return {str(p.relative_to(root)): (p.stat().st_size, p.stat().st_mtime_ns) for p in sorted(root.rglob("*"))
            if p.is_file() and ".locks" not in p.relative_to(root).parts}


@pytest.fixture(scope="session")
def tiny_pipeline_pristine(tmp_path_factory):
    """A cache root holding synthetic-tiny: frames.h5, a (briefly) trained detector and its features cache. Built
    once and never written to: tests copy it (:func:`tiny_pipeline`, :func:`copy_pipeline`); at the session's end
    every file is checked to be as it was built."""
    from schedcp_cli.cli import app

    root = tmp_path_factory.mktemp("pipeline")
    runner = CliRunner()
    r = runner.invoke(app, ["preprocess", "--preset", "tiny", "--cache", str(root)])
    assert r.exit_code == 0, r.output
    r = runner.invoke(app, ["pretrain", "--preset", "tiny", "--cache", str(root)])
    assert r.exit_code == 0, r.output
    built = _snapshot(root)
    yield root
    now = _snapshot(root)
    changed = sorted(k for k in built.keys() | now.keys() if built.get(k) != now.get(k))
    assert not changed, f"a test wrote into the shared pipeline instead of its copy: {changed[:5]}"


@pytest.fixture()
def tiny_pipeline(tiny_pipeline_pristine, tmp_path):
    """This test's own copy of the tiny pipeline (about 13 MB, a few ms to copy)."""
    return copy_pipeline(tiny_pipeline_pristine, tmp_path / "pipeline")
