"""One episode source for every trainer (schedcp_cli.scheduling.episodes), tested on every path: `schedcp train`'s
loop, the Gymnasium env (alone and as copies in a vector env), the batched vector env and the SB3 VecEnv. On each:
two episodes of one frame see different channels; two copies (streams) see different channels; the same seed gives
the same episodes."""

from __future__ import annotations

import numpy as np
import pytest
from envdata import random_scheduling_data

from schedcp_cli.scheduling.env import EnvConfig, SchedulingEnv
from schedcp_cli.scheduling.episodes import TRAIN_STREAM, EpisodeSource, stream_of_seed

CFG = EnvConfig(interval_ms=20.0)  # 4 slots


def _signature(env: SchedulingEnv, i: int = 0) -> bytes:
    """What identifies an episode's channel draw: its per-slot rates."""
    return env.channel.rate_bps[i].tobytes()


def _check_episodes(episodes: list[tuple[int, bytes]]) -> None:
    """No two episodes on one frame share a channel; some frame is drawn more than once (so the check bites)."""
    by_frame: dict[int, set[bytes]] = {}
    count: dict[int, int] = {}
    for frame, sig in episodes:
        by_frame.setdefault(frame, set()).add(sig)
        count[frame] = count.get(frame, 0) + 1
    assert any(c > 1 for c in count.values())
    assert all(len(by_frame[f]) == count[f] for f in count)


def test_the_source_keys_every_episode_by_its_stream_and_index():
    a = EpisodeSource.seeded(5, seed=3)
    b = EpisodeSource.seeded(5, seed=3)
    assert a.stream == b.stream == stream_of_seed(3) != TRAIN_STREAM
    x, y = a.draw(4), b.draw(4)
    assert np.array_equal(x.frames, y.frames) and x.episodes.tolist() == [0, 1, 2, 3]
    assert a.draw(2).episodes.tolist() == [4, 5]
    assert EpisodeSource.seeded(5, seed=4).stream != a.stream
    with pytest.raises(ValueError):
        stream_of_seed(-1)
    # the same frame and episode index in two streams: two channels
    data = random_scheduling_data(frames=3, n=3)
    env = SchedulingEnv(data, CFG)
    env.reset(np.array([1, 1]), episodes=np.array([0, 0]), stream=TRAIN_STREAM)
    one = _signature(env, 0)
    env.reset(np.array([1]), episodes=np.array([0]), stream=stream_of_seed(0))
    assert _signature(env) != one


class RecordingEnv(SchedulingEnv):
    """The training environment, recording each training episode's frame and channel."""

    def __init__(self, *a, **k):
        super().__init__(*a, **k)
        self.seen: list[tuple[int, bytes]] = []

    def reset(self, frames, episodes=None, stream=0):
        out = super().reset(frames, episodes, stream)
        if episodes is not None:
            self.seen += [(int(f), _signature(self, i)) for i, f in enumerate(self.frames)]
        return out


def test_schedcp_train_takes_fresh_channels_from_the_source():
    from schedcp_cli.rl.ddqn import DDQNConfig, TrainConfig, train_ddqn

    data = random_scheduling_data(frames=6, n=3, hw=(8, 8), seed=2)
    cfg = TrainConfig(episodes=120, parallel_episodes=20, val_every=60,
                      ddqn=DDQNConfig(hidden=(16, 16, 8), eps_decay_episodes=100, warmup_transitions=40, batch_size=16))
    runs = []
    for seed in (4, 4):
        env = RecordingEnv(data, CFG)
        train_ddqn(env, SchedulingEnv(data, CFG), np.arange(2), cfg, seed=seed)
        runs.append(env.seen)
    assert len(runs[0]) == 120
    _check_episodes(runs[0])
    assert runs[0] == runs[1]  # the same seed, the same episodes


def test_gymnasium_env_and_its_copies():
    gym = pytest.importorskip("gymnasium")
    from schedcp_cli.scheduling.gym_env import SchedulingGymEnv

    data = random_scheduling_data(frames=3, n=3)

    def episodes(env, seed, count):
        out = []
        for k in range(count):
            _, info = env.reset(seed=seed if k == 0 else None)
            out.append((info["frame"], _signature(env.core)))
            assert info["action_mask"].dtype == np.int8 and info["action_mask"].shape == (3,)
        return out

    a = episodes(SchedulingGymEnv(data, CFG), 0, 12)
    _check_episodes(a)
    assert a == episodes(SchedulingGymEnv(data, CFG), 0, 12)  # same seed, same episodes
    # resetting with a seed every episode (examples/gymnasium_loop.py) still gives a new channel each time
    each = [episodes(SchedulingGymEnv(data, CFG), s, 1)[0] for s in range(12)]
    _check_episodes(each)
    # two copies in a Gymnasium vector env (seeds s, s + 1) never share a channel
    seen: list[bytes] = []

    class Recorded(SchedulingGymEnv):
        def reset(self, **kw):
            out = super().reset(**kw)
            seen.append(_signature(self.core))
            return out

    venv = gym.vector.SyncVectorEnv([lambda: Recorded(data, CFG) for _ in range(2)])
    venv.reset(seed=5)
    for _ in range(4 * (CFG.slots + 1)):  # Gymnasium's next-step autoreset: a reset every T + 1 steps
        venv.step(np.zeros(2, int))
    assert len(seen) >= 8 and len(set(seen)) == len(seen)
    venv.close()


def test_batched_vector_env():
    pytest.importorskip("gymnasium")
    from schedcp_cli.scheduling.gym_env import SchedulingVectorEnv

    data = random_scheduling_data(frames=3, n=3)

    def run(seed):
        v = SchedulingVectorEnv(data, 4, CFG, seed=seed)
        _, info = v.reset(seed=seed)
        assert info["action_mask"].shape == (4, 3) and v.autoreset_mode.name == "SAME_STEP"
        seen = [(int(f), _signature(v.core, i)) for i, f in enumerate(v.core.frames)]
        for _ in range(3 * CFG.slots):
            _, _, term, _, _ = v.step(np.zeros(4, int))
            if term.all():
                seen += [(int(f), _signature(v.core, i)) for i, f in enumerate(v.core.frames)]
        return seen

    a = run(1)
    _check_episodes(a)
    assert a == run(1) and a != run(2)


def test_sb3_vec_env():
    pytest.importorskip("stable_baselines3")
    from sb3_contrib.common.maskable.utils import get_action_masks

    from schedcp_cli.rl.sb3 import SchedulingVecEnv

    data = random_scheduling_data(frames=3, n=3)
    data.present[1, 2] = False  # a collaborator absent from frame 1: masked

    def run(seed):
        v = SchedulingVecEnv(data, 4, CFG)
        v.seed(seed)
        v.reset()
        seen = [(int(f), _signature(v.core, i)) for i, f in enumerate(v.core.frames)]
        masks = get_action_masks(v)
        assert masks.shape == (4, 3) and np.array_equal(masks, data.present[v.core.frames])
        for _ in range(3 * CFG.slots):
            v.step_async(np.zeros(4, int))
            _, _, done, infos = v.step_wait()
            assert all("action_mask" in i for i in infos)
            if done.all():
                seen += [(int(f), _signature(v.core, i)) for i, f in enumerate(v.core.frames)]
        return seen

    a = run(7)
    _check_episodes(a)
    assert a == run(7) and a != run(8)
