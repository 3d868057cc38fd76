"""The configuration of one training run (``schedcp train``), and the one builder every entry point uses.

A run is the scheduling problem it trains on (an :class:`~schedcp_cli.scheduling.env.EnvConfig`: reward, bandwidth,
interval, state options, channel, reward weights, and the run's seed) and the DDQN schedule
(:class:`~schedcp_cli.rl.ddqn.TrainConfig`). :func:`build_train_config` turns user input into it, the same for
``schedcp train`` (options and ``--config`` TOML), sweep and tune trials and the demo.
"""

from __future__ import annotations

import dataclasses
from dataclasses import field
from typing import Annotated, Any

from pydantic import AfterValidator

from ..config import drop_unsigned_defaults, to_dict
from ..errors import SchedcpError
from ..scheduling.channel import ChannelConfig
from ..scheduling.env import EnvConfig
from ..scheduling.policies import validate_method_name
from ..scheduling.rewards import REWARD_KINDS, RewardConfig
from ..scheduling.subchannels import subchannel_agent_name
from ..settings import Name, Str, build, settings
from .ddqn import DDQNConfig, TrainConfig

# the run's fields a "train" section sets on the environment (every other key of it is a TrainConfig field)
RUN_KEYS = ("reward", "bandwidth_khz", "interval_ms", "seed", "time_feature", "lookahead_feature", "progress_feature",
            "bandwidth_feature", "bandwidth_mix_khz", "subchannels")
# run fields an agent's files store only when set off their default (absent: the default), so that the files of a
# run that leaves them alone are byte for byte those written before the field existed
STORED_WHEN_SET = {"subchannels": 1}
SECTIONS = ("train", "ddqn", "reward", "channel")
VALIDATION_SEED_OFFSET = 10_000  # validation draws its channels with seed + 10,000 (never a training draw)


def _agent_name(name: str) -> str:
    return validate_method_name(name, "--name")


@settings
class TrainStageConfig:
    """One training run: its dataset and agent name, the problem it trains on and the DDQN schedule.

    ``env.seed`` is the run's one seed: the training channels (keyed by (seed, episode)), the agent's initial
    weights and the generator of frames, exploration and mini-batches; validation uses seed + 10,000."""

    dataset: Name = "synthetic-quick"
    # default: schedcp / schedcp_wl, by reward; never a built-in method's name (it would shadow that method)
    name: Annotated[Str, AfterValidator(_agent_name)] | None = None
    env: EnvConfig = field(default_factory=EnvConfig)
    train: TrainConfig = field(default_factory=TrainConfig)

    @property
    def reward(self) -> str:
        return self.env.reward

    @property
    def seed(self) -> int:
        return self.env.seed

    @property
    def agent_name(self) -> str:
        if self.name is not None:
            return self.name
        return subchannel_agent_name(REWARD_KINDS[self.env.reward].default_agent, self.env.subchannels)


def build_train_config(dataset: str, sections: dict[str, dict[str, Any]] | None = None, *, name: str | None = None,
                       where: str = "[{section}]") -> TrainStageConfig:
    """A training config from sections of plain values, the one path from user input to a run.

    ``sections``: ``train`` (the run's :data:`RUN_KEYS`: reward, bandwidth, interval, seed, state options, the
    bandwidth mixture; and any :class:`TrainConfig` field), ``ddqn`` (:class:`DDQNConfig`), ``reward``
    (:class:`~schedcp_cli.scheduling.rewards.RewardConfig`) and ``channel``
    (:class:`~schedcp_cli.scheduling.channel.ChannelConfig`). Every value is type-checked and an unknown key is a
    one-line error naming ``where`` (``{section}`` in it is the section's name); ``episodes`` defaults to the paper's
    count for the reward (Table III)."""
    sections = dict(sections or {})
    unknown = sorted(set(sections) - set(SECTIONS))
    if unknown:
        raise SchedcpError(f"{where.format(section=unknown[0])}: unknown section(s) {', '.join(unknown)}",
                           hint=f"sections: {', '.join(SECTIONS)}")
    tr = dict(sections.get("train") or {})
    if "ddqn" in tr:
        raise SchedcpError(f"{where.format(section='train')}: unknown key 'ddqn'", hint="use a [ddqn] table")
    run = {k: tr.pop(k) for k in RUN_KEYS if k in tr}
    channel = build(ChannelConfig, dict(sections.get("channel") or {}), where.format(section="channel"))
    rewards = build(RewardConfig, dict(sections.get("reward") or {}), where.format(section="reward"))
    env = build(EnvConfig, {**run, "channel": channel, "rewards": rewards}, where.format(section="train"))
    ddqn = build(DDQNConfig, dict(sections.get("ddqn") or {}), where.format(section="ddqn"))
    tr.setdefault("episodes", REWARD_KINDS[env.reward].default_episodes)  # Table III
    train = build(TrainConfig, {**tr, "ddqn": ddqn}, where.format(section="train"))
    return TrainStageConfig(dataset=dataset, name=name, env=env, train=train)


def train_section_keys() -> set[str]:
    """The keys a ``train`` section takes: the run's, and the :class:`TrainConfig` fields."""
    return set(RUN_KEYS) | ({f.name for f in dataclasses.fields(TrainConfig)} - {"ddqn"})


# The signature's sections and the config classes their fields come from: a field declared with
# config.signed_since(version, default) is left out of the signature while at its default, so that the agents trained
# before it existed stay current. The top level holds the run's fields of the EnvConfig.
SIGNED_SECTIONS = ((None, EnvConfig), ("rewards", RewardConfig), ("train", TrainConfig), ("train.ddqn", DDQNConfig))
SIGNED_CHANNEL_BANDWIDTH_KHZ = 300.0  # a channel field that nothing read, removed since: signed at its only value


def stored_config(cfg: TrainStageConfig) -> dict[str, Any]:
    """The run's config as an agent's files store it (``checkpoint.pt``, ``resume.pt``, ``config.json``), in the
    layout agents have always been written in: the run's fields at the top level, the seed also under ``train``, the
    channel's former ``bandwidth_khz``; the same keys in the same order, so equal runs write equal bytes and every
    reader of an older agent finds its fields (:func:`~schedcp_cli.rl.agents.load_policy` reads both layouts)."""
    env = to_dict(cfg.env)
    train: dict[str, Any] = {}
    for key, value in to_dict(cfg.train).items():
        train[key] = value
        if key == "parallel_episodes":
            train["seed"] = cfg.env.seed
    channel: dict[str, Any] = {}
    for key, value in env["channel"].items():
        if key == "shadowing_std_db":
            channel["bandwidth_khz"] = SIGNED_CHANNEL_BANDWIDTH_KHZ
        channel[key] = value
    run = {k: env[k] for k in RUN_KEYS
           if k != "reward" and not (k in STORED_WHEN_SET and env[k] == STORED_WHEN_SET[k])}
    return {"dataset": cfg.dataset, "reward": env["reward"], "name": cfg.name, **run, "train": train,
            "channel": channel, "rewards": env["rewards"]}


def config_signature(cfg: TrainStageConfig) -> dict[str, Any]:
    """What must match for ``--resume`` and for an agent to be current: :func:`stored_config` but the episode budget
    and how the arithmetic is run (threads, fused or autograd update: the same step up to float rounding), and the
    fields added later (``config.signed_since``) while at their defaults, so that every agent trained before stays
    current."""
    d = stored_config(cfg)
    for key in ("episodes", "checkpoint_every", "torch_threads"):
        d["train"].pop(key, None)
    d["train"]["ddqn"].pop("fused", None)
    for section, cls in SIGNED_SECTIONS:
        where = d
        for part in (section.split(".") if section else ()):
            where = where[part]
        drop_unsigned_defaults(where, cls)
    return d
