"""Helpers of the reliability tests: the CLI on a cache, one-line errors, crafted files, flipped bytes, locks
held by another process."""

from __future__ import annotations

import os
import sys
from pathlib import Path

from typer.testing import CliRunner

from schedcp_cli.cli import app

REPO = Path(__file__).resolve().parents[2]


DS = "synthetic-tiny"


runner = CliRunner()


def cli(root: Path, *args: str):
    return runner.invoke(app, [*args, "--cache", str(root)])


def ok(r):
    assert r.exit_code == 0, r.output
    assert "Traceback" not in r.output
    return r


def env() -> dict[str, str]:
    return dict(os.environ, PYTHONPATH=str(REPO), PYTHONHASHSEED="0", COLUMNS="200")


SCHEDCP = [sys.executable, "-c", "from schedcp_cli.cli import main; main()"]


def features_file(root: Path) -> Path:
    return next((root / DS).glob("features-*.h5"))


def artifacts(root: Path) -> dict[str, tuple[int, int]]:
    """Size and modification time of every artifact under ``root`` (lock files and temporaries aside): what a
    command that failed must leave as it was."""
    return {str(p.relative_to(root)): (p.stat().st_size, p.stat().st_mtime_ns) for p in sorted(root.rglob("*"))
            if p.is_file() and not any(x.startswith(".") for x in p.relative_to(root).parts)}


