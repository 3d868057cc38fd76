"""CLI commands: each module defines module-level ``<name>_command`` functions (parse the options, call the stage,
render) and ``register(app)``. The order here is the order in ``schedcp --help``."""

from __future__ import annotations

COMMAND_MODULES = ["preprocess", "pretrain", "train", "eval", "case_study", "observations", "selection_size", "report", "demo", "sweep",
                   "bench", "info"]
