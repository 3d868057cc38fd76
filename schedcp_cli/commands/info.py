"""``schedcp info``: what a cache holds."""

from __future__ import annotations

import json
from pathlib import Path

import typer
from rich.table import Table

from ..config import resolve_cache_root
from ..data.frames import SPLITS, FramesCache
from ..errors import CacheError, SchedcpError
from ._common import CacheOption, console, handle_errors, shown


def describe_cache(root: Path) -> list[dict]:
    """One record per dataset folder under ``root``: its artifacts and what they hold."""
    out: list[dict] = []
    if not root.is_dir():
        return out
    for ddir in sorted(p for p in root.iterdir() if p.is_dir() and not p.name.startswith(".")):
        rec: dict = {"dataset": ddir.name, "path": str(ddir), "artifacts": []}
        frames = ddir / "frames.h5"
        if frames.is_file():
            try:
                fc = FramesCache(frames)
                rec["frames"] = {s: int(len(fc.split_indices(s))) for s in SPLITS}
                rec["agents"] = [f"{n} ({k})" for n, k in zip(fc.agent_names, fc.agent_kinds, strict=True)]
                rec["schema_version"] = fc.attrs.get("schema_version")
                rec["package_version"] = fc.attrs.get("package_version")
                rec["input_hash"] = str(fc.attrs.get("input_hash", ""))[:12]
            except CacheError as exc:
                rec["frames_error"] = str(exc)
        for p in sorted(ddir.rglob("*")):
            parts = p.relative_to(ddir).parts
            # raw sweeps (the synthetic world's, the case-study scene's), Ray's own run folders, locks and
            # temporaries (hidden names) are not listed
            if p.is_file() and "raw" not in parts[:-1] and "ray" not in parts[:-1] and \
                    not any(x.startswith(".") for x in parts):
                rec["artifacts"].append({"path": str(p.relative_to(ddir)), "bytes": p.stat().st_size})
        raw = ddir / "raw" / "world_manifest.json"
        if raw.is_file():
            try:
                rec["synthetic_world"] = str(json.loads(raw.read_text()).get("world_hash", ""))[:12]
            except (OSError, ValueError, AttributeError):
                rec["synthetic_world"] = "(unreadable world_manifest.json)"
        out.append(rec)
    return out


def _size(n: float) -> str:
    for unit in ("B", "KiB", "MiB", "GiB"):
        if n < 1024 or unit == "GiB":
            return f"{n:.0f} {unit}" if unit == "B" else f"{n:.1f} {unit}"
        n /= 1024
    return str(n)


@handle_errors
def info_command(
    cache: Path | None = CacheOption,
    as_json: bool = typer.Option(False, "--json/--no-json", help="Print the description as JSON."),
) -> None:
    """Show what the cache holds: datasets, frames per split, agents and every artifact."""
    root = resolve_cache_root(cache)
    recs = describe_cache(root)
    if as_json:
        console.print_json(json.dumps(recs))
        return
    if not recs:
        raise SchedcpError(f"{root}: no datasets cached yet", hint="run `schedcp preprocess` first")
    for rec in recs:
        t = Table(title=shown(f"{rec['dataset']}  ({rec['path']})"), show_header=True, title_justify="left")
        t.add_column("artifact")
        t.add_column("details")
        if "frames" in rec:
            fr = ", ".join(f"{k} {v}" for k, v in rec["frames"].items())
            t.add_row("frames.h5", f"{fr}; agents: {', '.join(rec['agents'])}; schema v{rec['schema_version']}, "
                                   f"input {rec['input_hash']}")
        if "frames_error" in rec:
            t.add_row("[red]frames.h5[/]", shown(rec["frames_error"]))
        if "synthetic_world" in rec:
            t.add_row("raw/", f"synthetic world in the V2X-Sim 2.0 layout (world {rec['synthetic_world']})")
        for a in rec["artifacts"]:
            if a["path"] != "frames.h5":
                t.add_row(shown(a["path"]), _size(a["bytes"]))
        console.print(t)


def register(app: typer.Typer) -> None:
    app.command("info")(info_command)
