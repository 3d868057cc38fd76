"""The evaluation's config, below the evaluation and its outputs (both read it)."""

from __future__ import annotations

from dataclasses import field
from typing import Annotated, Any

from pydantic import Field, model_validator

from ..config import DEFAULT_BANDWIDTHS, MAX_BANDWIDTHS, MAX_SEED, parse_bandwidths_khz
from ..data.frames import SPLITS
from ..rl.agents import AGENT_WEIGHTS
from ..scheduling.channel import ChannelConfig, validate_bandwidth
from ..scheduling.env import validate_interval
from ..scheduling.proxy import OracleConfig
from ..scheduling.subchannels import MAX_SUBCHANNELS
from ..settings import Bool, Int, Name, Positive, Str, one_of, settings


@settings
class EvalConfig:
    """``schedcp eval``. Rules across fields: the interval a whole number of the channel's slots, every bandwidth
    within the channel model's range, the last seed within range (``_the_evaluation``)."""

    dataset: Name = "synthetic-quick"
    bandwidths_khz: Annotated[list[Positive], Field(min_length=1, max_length=MAX_BANDWIDTHS)] = field(
        default_factory=lambda: parse_bandwidths_khz(DEFAULT_BANDWIDTHS))
    # None: the baselines, the bounds, and every trained agent found
    methods: Annotated[list[Str], Field(min_length=1)] | None = None
    interval_ms: Positive = 200.0
    frames: Annotated[Int, Field(ge=1)] | None = None  # cap on test frames
    seeds: Annotated[Int, Field(ge=1, le=1000)] = 1
    # seeds first_seed .. first_seed + seeds - 1: channel seed k is paired with agent seed k
    first_seed: Annotated[Int, Field(ge=0, le=MAX_SEED)] = 0
    split: Annotated[Str, one_of(SPLITS)] = "test"
    channel: ChannelConfig = field(default_factory=ChannelConfig)
    oracle: OracleConfig = field(default_factory=OracleConfig)
    # trained agents: the weights of their best validation return, or "final"
    agent_weights: Annotated[Str, one_of(AGENT_WEIGHTS)] = "best"
    # bootstrap resamples of the test scenes for the paired intervals (study/significance.py)
    replicates: Annotated[Int, Field(ge=100, le=100_000)] = 2000
    # processes for the seeds (0: one per CPU core, at most 4); the result does not depend on it
    workers: Annotated[Int, Field(ge=0, le=64)] = 0
    # K subchannels of W / K per slot (scheduling/subchannels.py); 1: the paper's one link
    subchannels: Annotated[Int, Field(ge=1, le=MAX_SUBCHANNELS)] = 1
    # keyword options per method, keyed by its name (policies.method_label); "{seed}" in a string is the eval seed
    method_options: dict[Str, dict[Str, Any]] = field(default_factory=dict)
    # plug-ins from outside the package run in a spawned worker even with one worker (their threads, forks or
    # os._exit cannot hang, lock or end the command); True: in this process, for a debugger or a plug-in whose
    # in-memory record is read afterwards (the results are the same)
    plugins_in_process: Bool = False

    @model_validator(mode="after")
    def _the_evaluation(self) -> EvalConfig:
        validate_interval(self.channel, self.interval_ms)
        for bw in self.bandwidths_khz:
            validate_bandwidth(self.channel, bw)
        if self.first_seed + self.seeds - 1 > MAX_SEED:
            raise ValueError(f"first_seed = {self.first_seed}: the last seed, first_seed + seeds - 1, must be <= "
                             f"{MAX_SEED}")
        return self
