"""CLI command modules; each defines ``register(app: typer.Typer)``. Order here is the order in ``schedcp --help``."""

from __future__ import annotations

import importlib.util

_ALL = ["preprocess", "pretrain", "train", "eval", "case_study", "observations", "report", "demo", "sweep", "bench", "info"]

# A module that is not there yet (a stage still being built) is simply not offered.
COMMAND_MODULES = [m for m in _ALL if importlib.util.find_spec(f"{__name__}.{m}") is not None]
