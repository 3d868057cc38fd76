"""Where every artifact of a dataset lives under the cache root (docs/cache.md): one object per dataset folder.

``DatasetDir(root, "synthetic-quick")`` names ``cache/synthetic-quick/`` and everything in it; stages ask it for
their inputs and outputs instead of joining path components themselves.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

from .config import validate_name
from .errors import CacheError
from .locks import artifact_lock


@dataclass(frozen=True)
class DatasetDir:
    """The folder ``<cache root>/<dataset>`` and the paths of its artifacts."""

    root: Path  # the cache root
    name: str  # the dataset (one path component, checked)

    def __init__(self, cache_root: str | Path, dataset: str, option: str = "--dataset"):
        object.__setattr__(self, "root", Path(cache_root))
        object.__setattr__(self, "name", validate_name(dataset, option))

    @property
    def path(self) -> Path:
        return self.root / self.name

    # -- preprocess / pretrain ----------------------------------------------------------------------------------------
    @property
    def frames(self) -> Path:
        """``frames.h5``, written by ``schedcp preprocess``."""
        return self.path / "frames.h5"

    @property
    def raw(self) -> Path:
        """``raw/``: the V2X-Sim layout the synthetic world writes (and its ``world_manifest.json``)."""
        return self.path / "raw"

    @property
    def detector_checkpoint(self) -> Path:
        """``detector/checkpoint.pt``: pretraining's resume state (optimiser, schedule, epoch)."""
        return self.path / "detector" / "checkpoint.pt"

    @property
    def detector(self) -> Path:
        """``detector/detector.pt``, written by ``schedcp pretrain``."""
        return self.path / "detector" / "detector.pt"

    def features(self) -> Path:
        """The features cache that ``schedcp pretrain`` wrote last (recorded in ``results/pretrain.json`` by its file
        name; an older record's absolute path is read as that name in this folder, so that a copied or moved cache
        never reads another's features); else the newest ``features-*.h5``."""
        rec = self.result("pretrain")
        if rec.is_file():
            try:
                p = json.loads(rec.read_text()).get("features_path")
                if isinstance(p, str) and p and (self.path / Path(p).name).is_file():
                    return self.path / Path(p).name
            except (OSError, ValueError, AttributeError):
                pass
        found = sorted(self.path.glob("features-*.h5"), key=lambda p: p.stat().st_mtime)
        if not found:
            raise CacheError(f"{self.path}: no features cache", hint="run `schedcp pretrain` first")
        return found[-1]

    def require_frames(self) -> Path:
        """``frames.h5``, or a one-line error saying which command writes it."""
        if not self.frames.is_file():
            raise CacheError(f"{self.frames}: frames cache not found", hint="run `schedcp preprocess` first")
        return self.frames

    # -- agents -------------------------------------------------------------------------------------------------------
    @property
    def agents(self) -> Path:
        """``agents/``: one folder per trained agent name."""
        return self.path / "agents"

    def agent(self, name: str, seed: int | None = None) -> Path:
        """``agents/<name>/`` or, with ``seed``, ``agents/<name>/seed_<seed>/`` (checkpoint.pt, resume.pt, ...)."""
        d = self.agents / validate_name(name, "--name")
        return d if seed is None else d / f"seed_{int(seed)}"

    # -- sweeps and tuning ----------------------------------------------------------------------------------------------
    def sweep(self, name: str) -> Path:
        """``sweeps/<name>/``: a sweep's trials (``trials/<trial>.json``) and Ray's files."""
        return self.path / "sweeps" / validate_name(name, "--name")

    def sweep_trial(self, sweep: str, trial: str) -> Path:
        """``sweeps/<sweep>/trials/<trial>.json``: one trial's result."""
        return self.sweep(sweep) / "trials" / f"{trial}.json"

    def tune(self, name: str) -> Path:
        """``tune/<name>/``: a tuning run's files (Ray's under ``ray/``)."""
        return self.path / "tune" / validate_name(name, "--name")

    # -- results and figures ------------------------------------------------------------------------------------------
    @property
    def results(self) -> Path:
        return self.path / "results"

    @property
    def figures(self) -> Path:
        return self.path / "figures"

    def result(self, stem: str, suffix: str = ".json") -> Path:
        """``results/<stem><suffix>`` (eval.json, case_study.json, sweep_<name>.csv, ...)."""
        return self.results / f"{stem}{suffix}"

    def figure(self, stem: str) -> Path:
        """``figures/<stem>.png``."""
        return self.figures / f"{stem}.png"

    # -- locks --------------------------------------------------------------------------------------------------------
    def lock(self, artifact: str, what: str | Path, **kwargs):
        """:func:`~schedcp_cli.locks.artifact_lock` of ``artifact`` in this folder (``what`` names it in messages)."""
        return artifact_lock(self.path, artifact, str(what), **kwargs)


# The files of one agent seed's folder (DatasetDir.agent(name, seed)).
AGENT_CHECKPOINT = "checkpoint.pt"  # the weights kept (best validation return) and the final ones, the run's config
AGENT_RESUME = "resume.pt"  # the replay memory and generator states: an exact resume
AGENT_CURVE = "curve.json"
AGENT_CONFIG = "config.json"
