"""What an evaluation was computed from, recorded in its JSON and checked by every later reader (the report).

``schedcp eval`` refuses to mix inputs that do not belong together; a result written earlier can still go stale
after it was written: ``preprocess`` rewrites the frames, ``pretrain`` the detector and the features, ``train`` an
agent's weights. :func:`evaluation_inputs` records the identity of each input an evaluation read (the frames cache's
input hash, the features cache's name, the detector's SHA-256, the SHA-256 of every trained agent's checkpoint per
seed); :func:`stale_reason` compares that record with the cache as it is now and says what changed, or None.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

from ..data.frames import FramesCache
from ..errors import CacheError
from ..io import sha256_file
from ..paths import AGENT_CHECKPOINT, DatasetDir


def file_sha256(path: Path) -> str | None:
    """The SHA-256 of a file, or None where it cannot be read."""
    try:
        return sha256_file(path)
    except OSError:
        return None



def evaluation_inputs(d: DatasetDir, frames: FramesCache, features_name: str,
                      agents: dict[str, list[int]]) -> dict[str, Any]:
    """The identity of everything an evaluation reads: ``agents`` maps each trained method to the seeds evaluated."""
    return {"frames_input_hash": frames.attrs.get("input_hash"), "features": features_name,
            "detector_sha256": file_sha256(d.detector),
            "agents": {m: {str(k): file_sha256(d.agent(m, k) / AGENT_CHECKPOINT) for k in seeds}
                       for m, seeds in sorted(agents.items())}}


def cache_inputs(d: DatasetDir) -> dict[str, Any]:
    """The identity of the dataset's frames, features and detector as they are now (None where absent): what a
    stored result of a training and evaluation on them (a sweep's trial) must match to be current."""
    try:
        with FramesCache(d.frames) as frames:
            frames_hash = frames.attrs.get("input_hash")
    except CacheError:
        frames_hash = None
    try:
        features: str | None = d.features().name
    except CacheError:
        features = None
    return {"frames_input_hash": frames_hash, "features": features, "detector_sha256": file_sha256(d.detector)}


def stale_reason(d: DatasetDir, record: dict[str, Any] | None, what: str) -> str | None:
    """Why ``record`` (a result's JSON, named ``what`` in the message) no longer describes the cache, or None. Each
    input its ``inputs`` holds is compared with the cache as it is now (a record of the case study's own occlusion
    scene holds no frames or features of the dataset: only the detector and the agents); a record written before
    inputs were recorded is checked by its features cache's name only."""
    if not record:
        return None
    now = cache_inputs(d)
    inputs = record.get("inputs")
    if not isinstance(inputs, dict) or "features" in inputs:  # a result of the dataset's features
        for was in (record.get("features_path"), (inputs or {}).get("features")):
            if isinstance(was, str) and now["features"] is not None and was != now["features"]:
                return _features_changed(what, was, now["features"])
    if not isinstance(inputs, dict):
        return None
    if "frames_input_hash" in inputs and inputs["frames_input_hash"] != now["frames_input_hash"]:
        return f"`{what}` was computed on another frames cache (`schedcp preprocess` has run since)"
    if "detector_sha256" in inputs and inputs["detector_sha256"] != now["detector_sha256"]:
        return f"`{what}` was computed with another detector (`schedcp pretrain` has run since)"
    for m, seeds in (inputs.get("agents") or {}).items():
        for k, sha in seeds.items():
            current = file_sha256(d.agent(m, int(k)) / AGENT_CHECKPOINT)
            if current is None:
                return f"`{what}` evaluated agent `{m}` seed {k}, which is no longer in the cache"
            if current != sha:
                return f"`{what}` evaluated agent `{m}` seed {k}, which has been trained again since"
    return None


def agent_stale_reason(d: DatasetDir, agent_dir: Path) -> str | None:
    """Why an agent's training record (its seeds' curves, Fig. 6) no longer belongs to the cache, or None: each seed's
    ``config.json`` names the features cache it was trained on; a seed trained on another one than the current (a
    ``pretrain`` since) makes the agent stale."""
    import json

    try:
        now: str | None = d.features().name
    except CacheError:
        return None
    for cfg in sorted(agent_dir.glob("seed_*/config.json")):
        try:
            was = json.loads(cfg.read_text()).get("features_file")
        except (OSError, ValueError, AttributeError):
            continue
        if isinstance(was, str) and was != now:
            return (f"agent `{agent_dir.name}` {cfg.parent.name.replace('_', ' ')} was trained on `{was}`, and the "
                    f"features are now `{now}` (`schedcp pretrain` has run since; retrain it with `schedcp train`)")
    return None


def _features_changed(what: str, was: Any, now: str) -> str:
    return f"`{what}` was computed on `{was}`, and the features are now `{now}` (`schedcp pretrain` has run since)"
