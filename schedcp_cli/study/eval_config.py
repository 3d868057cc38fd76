"""The evaluation's config and its checks, below the evaluation and its outputs (both read it)."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

from ..config import DEFAULT_BANDWIDTHS, MAX_BANDWIDTHS, MAX_SEED, check_number, parse_bandwidths_khz, validate_name
from ..data.frames import SPLITS
from ..errors import SchedcpError
from ..scheduling.channel import ChannelConfig, validate_bandwidth
from ..scheduling.env import validate_interval
from ..scheduling.proxy import OracleConfig, validate_oracle
from ..scheduling.subchannels import validate_subchannels


@dataclass
class EvalConfig:
    dataset: str = "synthetic-quick"
    bandwidths_khz: list[float] = field(default_factory=lambda: parse_bandwidths_khz(DEFAULT_BANDWIDTHS))
    methods: list[str] | None = None  # None: the baselines, the bounds, and every trained agent found
    interval_ms: float = 200.0
    frames: int | None = None  # cap on test frames
    seeds: int = 1
    first_seed: int = 0  # seeds first_seed .. first_seed + seeds - 1: channel seed k is paired with agent seed k
    split: str = "test"
    channel: ChannelConfig = field(default_factory=ChannelConfig)
    oracle: OracleConfig = field(default_factory=OracleConfig)
    agent_weights: str = "best"  # trained agents: the weights of their best validation return, or "final"
    replicates: int = 2000  # bootstrap resamples of the test scenes for the paired intervals (study/significance.py)
    workers: int = 0  # processes for the seeds (0: one per CPU core, at most 4); the result does not depend on it
    subchannels: int = 1  # K subchannels of W / K per slot (scheduling/subchannels.py); 1: the paper's one link
    # keyword options per method, keyed by its name (policies.method_label); "{seed}" in a string is the eval seed
    method_options: dict[str, dict[str, Any]] = field(default_factory=dict)
    # plug-ins from outside the package run in a spawned worker even with one worker (their threads, forks or
    # os._exit cannot hang, lock or end the command); True: in this process, for a debugger or a plug-in whose
    # in-memory record is read afterwards (the results are the same)
    plugins_in_process: bool = False



def validate_eval_config(cfg: EvalConfig) -> None:
    """Every option of an evaluation in range before anything is read or allocated (one-line errors)."""
    from ..scheduling.channel import validate_channel_config

    validate_name(cfg.dataset, "--dataset")
    validate_channel_config(cfg.channel)
    validate_interval(cfg.channel, cfg.interval_ms)
    if not isinstance(cfg.bandwidths_khz, (list, tuple)) or not cfg.bandwidths_khz:
        raise SchedcpError("--bandwidth: no bandwidth given")
    if len(cfg.bandwidths_khz) > MAX_BANDWIDTHS:
        raise SchedcpError(f"--bandwidth: {len(cfg.bandwidths_khz)} bandwidths, at most {MAX_BANDWIDTHS}")
    for bw in cfg.bandwidths_khz:
        check_number(bw, "--bandwidth")
        validate_bandwidth(cfg.channel, bw)
    check_number(cfg.seeds, "--seeds", minimum=1, maximum=1000, integer=True)
    if cfg.frames is not None:
        check_number(cfg.frames, "--frames", minimum=1, integer=True)
    if cfg.split not in SPLITS:
        raise SchedcpError(f"split '{cfg.split}': expected one of {', '.join(SPLITS)}")
    if cfg.methods is not None and (not isinstance(cfg.methods, list) or not cfg.methods):
        raise SchedcpError("--methods: no method given")
    check_number(cfg.first_seed, "--first-seed", minimum=0, maximum=MAX_SEED - cfg.seeds + 1, integer=True)
    check_number(cfg.workers, "--workers", minimum=0, maximum=64, integer=True)
    check_number(cfg.replicates, "replicates", minimum=100, maximum=100_000, integer=True)
    validate_subchannels(cfg.subchannels, "--subchannels")
    from ..rl.agents import AGENT_WEIGHTS

    if cfg.agent_weights not in AGENT_WEIGHTS:
        raise SchedcpError(f"--agent-weights '{cfg.agent_weights}': expected {' or '.join(AGENT_WEIGHTS)}")
    validate_oracle(cfg.oracle)
