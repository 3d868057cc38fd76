"""The reliability tests' caches: the tiny pipeline plus one trained, evaluated and case-studied agent, built once
per test run; each test breaks a private copy of it."""

from __future__ import annotations

import shutil

import pytest
from robust import DS, cli, ok


@pytest.fixture(scope="session")
def base(tiny_pipeline_pristine, tmp_path_factory):
    """The tiny pipeline plus one trained agent ``a`` (seed 0), in a cache of the reliability tests' own (built from the
    pipeline as it was made, whatever other modules did with their copies); tests break copies of it (``cache``)."""
    from _helpers import copy_pipeline

    root = copy_pipeline(tiny_pipeline_pristine, tmp_path_factory.mktemp("robust") / "cache")
    ok(cli(root, "train", "--episodes", "100", "--name", "a", "--dataset", DS))
    ok(cli(root, "eval", "--bandwidth", "300kHz", "--methods", "a,round_robin", "--dataset", DS))
    ok(cli(root, "case-study", "--methods", "a,round_robin", "--dataset", DS))  # the occlusion scene's caches
    return root


@pytest.fixture()
def cache(base, tmp_path):
    """A private copy of ``base`` to break."""
    root = tmp_path / "cache"
    shutil.copytree(base, root)
    return root


