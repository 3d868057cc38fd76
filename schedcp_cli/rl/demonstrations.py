"""Learning from the label-free reference's schedules (ours, not the paper's): demonstrations and a margin loss.

The label-free reference (``teacher``, ``docs/scheduling.md``) searches each frame's schedule with full
collaboration's detections in place of the labels and the interval's channel known in advance. Rewarding an agent
with its proxy (``[reward] free_term = "teacher"``) evaluates that proxy at every slot of every episode; here the
search runs once per demonstration episode instead, before training, and the agent learns from what it found, as in
DQN from demonstrations (Hester et al., 2018):

- ``[train] demo_episodes`` episodes of training frames, each on a fresh channel draw of a stream of its own
  (:data:`DEMO_STREAM`, never a training or adapter stream) at the run's bandwidths (the mixture's draw where the run
  trains over one); the reference's schedule of each is replayed through the environment, and its (n-step)
  transitions, rewarded with the run's own reward, fill a memory that is never overwritten (:func:`demonstrations`);
- every mini-batch takes ``[ddqn] demo_fraction`` of its rows from that memory; on them the large-margin loss
  J_E = max_a [Q(s, a) + m 1(a != a_E)] - Q(s, a_E) (:func:`~schedcp_cli.rl.ddqn.large_margin_loss`), weighted by
  ``demo_weight``, is added to the TD loss over the whole batch (:meth:`~schedcp_cli.rl.ddqn.DDQNAgent.update`);
- ``[train] demo_pretrain_updates`` updates on demonstrations alone before the first episode (DQfD's pre-training).

The deployed agent evaluates no proxy: the reference's tables are read while the demonstrations are built only.
The memory is a function of the run's seed, data and config, so it is built again, not saved, when a run resumes.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from ..errors import SchedcpError
from ..scheduling.channel import episode_bandwidths_khz
from ..scheduling.episodes import MAX_STREAM, EpisodeSource
from ..scheduling.oracle import schedule_search
from ..scheduling.proxy import OracleConfig
from .replay import ReplayMemory, n_step_transitions

DEMO_STREAM = MAX_STREAM  # the demonstrations' channel stream: an adapter's streams end at MAX_STREAM - 1
DEMO_SEED_KEY = 0xDE40  # the demonstrations' frame generator: [seed, DEMO_SEED_KEY], none of the run's own draws


def reference_schedules(env: Any, cfg: OracleConfig | None = None) -> tuple[np.ndarray, np.ndarray]:
    """The label-free reference's schedules (E, T) and proxy values (E,) for the episodes ``env`` was just reset to,
    at their own channel: :func:`~schedcp_cli.scheduling.oracle.schedule_search` on the teacher tables of the
    episodes' frames (full collaboration's detections as the vehicles). The search alone: in evaluation the
    reference also takes the other schedulers' schedules as candidates, which a training episode has not run."""
    cfg = cfg or OracleConfig()
    tables = env.data.teacher_tables(env.zeta).take(env.frames)
    acts, value, _ = schedule_search(tables, env.order, env.rank, env.channel.grids_per_slot,
                                     env.data.present[env.frames], cfg.beam_width, cfg.exact_limit)
    return acts, value


def demonstrations(env: Any, episodes: int, block: int, seed: int, gamma: float, n_step: int, memory: ReplayMemory,
                   on_block: Any = None, bandwidth_mix_khz: tuple[float, ...] = ()) -> np.ndarray:
    """Fill ``memory`` with ``episodes`` demonstration episodes, ``block`` at a time: training frames drawn by
    ``[seed, DEMO_SEED_KEY]``, channels of :data:`DEMO_STREAM`, the reference's schedule of each
    (:func:`reference_schedules`) replayed through ``env`` with the run's reward, at the run's bandwidths or, with
    ``bandwidth_mix_khz`` (lo, hi), at draws over that range (keyed as the run's mixture is, by episode and stream).
    Returns the schedules' proxy values (E,); ``on_block(done)`` after each block."""
    if getattr(env, "subchannels", 1) > 1:
        raise SchedcpError("[train] demo_episodes: demonstrations are searched one link per slot; this run assigns "
                           f"{env.subchannels} subchannels", hint="set demo_episodes = 0 for a run with subchannels")
    source = EpisodeSource(env.data.num_frames, DEMO_STREAM, np.random.default_rng([int(seed), DEMO_SEED_KEY]), 0)
    values = []
    done_eps = 0
    while done_eps < episodes:
        batch = source.draw(min(block, episodes - done_eps))
        bws = None if not bandwidth_mix_khz else episode_bandwidths_khz(bandwidth_mix_khz, env.cfg.seed,
                                                                         batch.episodes, batch.stream)
        obs, _ = env.reset(batch.frames, episodes=batch.episodes, stream=batch.stream, bandwidths_khz=bws)
        acts, value = reference_schedules(env)  # reads the episodes' channel, which stepping does not change
        states, rewards = [obs], []
        for t in range(acts.shape[1]):
            obs, r, _, _ = env.step(acts[:, t])
            states.append(obs)
            rewards.append(r)
        memory.add(*n_step_transitions(np.stack(states), acts.T.copy(), np.stack(rewards), gamma, n_step))
        values.append(value)
        done_eps += len(batch.frames)
        if on_block is not None:
            on_block(done_eps)
    return np.concatenate(values) if values else np.zeros(0)
