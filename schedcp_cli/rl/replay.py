"""The replay memories of :mod:`schedcp_cli.rl.ddqn`: the agent's ring buffer of transitions, n-step transitions of
whole episodes, and mini-batches mixed from the agent's memory and the demonstrations'
(:mod:`schedcp_cli.rl.demonstrations`)."""

from __future__ import annotations

from typing import Any

import numpy as np
import torch

from ..io import check_memory


class ReplayMemory:
    """Preallocated ring buffer of (s, a, r, s', done) with compact float32 state vectors."""

    def __init__(self, capacity: int, state_dim: int):
        self.capacity = int(capacity)
        check_memory(self.capacity * (8.0 * state_dim + 16), f"the replay memory of {self.capacity:,} transitions",
                     "lower [ddqn] memory_size")
        self.s = np.zeros((self.capacity, state_dim), np.float32)
        self.s2 = np.zeros((self.capacity, state_dim), np.float32)
        self.a = np.zeros(self.capacity, np.int64)
        self.r = np.zeros(self.capacity, np.float32)
        self.d = np.zeros(self.capacity, np.float32)
        self.pos = 0
        self.size = 0

    def add(self, s: np.ndarray, a: np.ndarray, r: np.ndarray, s2: np.ndarray, d: np.ndarray) -> None:
        n = len(a)
        idx = (self.pos + np.arange(n)) % self.capacity
        self.s[idx], self.a[idx], self.r[idx], self.s2[idx], self.d[idx] = s, a, r, s2, d
        self.pos = int((self.pos + n) % self.capacity)
        self.size = int(min(self.size + n, self.capacity))

    def sample(self, rng: np.random.Generator, batch: int) -> tuple[np.ndarray, ...]:
        idx = rng.integers(0, self.size, size=batch)
        return self.s[idx], self.a[idx], self.r[idx], self.s2[idx], self.d[idx]

    def state_dict(self) -> dict[str, Any]:
        """The filled rows as tensors (copies: a saved view would carry the whole buffer) and the ring position."""
        n = self.size
        return {"capacity": self.capacity, "pos": self.pos, "size": n,
                **{k: torch.from_numpy(getattr(self, k)[:n].copy()) for k in ("s", "s2", "a", "r", "d")}}

    def load_state_dict(self, sd: dict[str, Any]) -> None:
        n = int(sd["size"])
        if int(sd["capacity"]) != self.capacity or not 0 <= n <= self.capacity or not 0 <= int(sd["pos"]) < max(
                self.capacity, 1):
            raise ValueError("replay memory of another capacity")
        for k in ("s", "s2", "a", "r", "d"):
            v = sd[k].numpy()
            if v.shape[0] != n or v.shape[1:] != getattr(self, k).shape[1:]:
                raise ValueError(f"replay memory field {k} of shape {tuple(v.shape)}")
            getattr(self, k)[:n] = v
        self.pos, self.size = int(sd["pos"]), n


def n_step_transitions(states: np.ndarray, actions: np.ndarray, rewards: np.ndarray, gamma: float, n: int
                       ) -> tuple[np.ndarray, ...]:
    """n-step transitions of E episodes of T slots, slot-major like the one-step ones: (s_t, a_t, R_t, s_(t+n),
    done) with R_t = sum_(k < n, t + k < T) gamma^k r_(t+k), and done where t + n >= T (no bootstrap past the
    interval's end). ``states``: (T + 1, E, D), the last the state after the final slot; ``actions``, ``rewards``:
    (T, E). n = 1 gives the one-step transitions of eq. (update)."""
    t_len, e = rewards.shape
    returns = np.zeros((t_len, e), np.float64)
    for t in range(t_len):
        for k in range(min(n, t_len - t)):
            returns[t] += gamma ** k * rewards[t + k].astype(np.float64)
    nxt = np.minimum(np.arange(t_len) + n, t_len)
    done = (np.arange(t_len) + n >= t_len).astype(np.float32)
    return (states[:t_len].reshape(t_len * e, -1), actions.reshape(-1), returns.astype(np.float32).reshape(-1),
            states[nxt].reshape(t_len * e, -1), np.repeat(done, e))


def mixed_batch(memory: ReplayMemory, demos: ReplayMemory, rng: np.random.Generator, batch: int, demo_rows: int
                ) -> tuple[np.ndarray, ...]:
    """A mini-batch of ``batch - demo_rows`` rows of the agent's memory, then ``demo_rows`` of the demonstrations."""
    own = memory.sample(rng, batch - demo_rows)
    demo = demos.sample(rng, demo_rows)
    return tuple(np.concatenate([x, y]) for x, y in zip(own, demo, strict=True))
