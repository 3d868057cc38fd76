"""More than one link per slot: the bandwidth W split into K subchannels of W / K (not in the paper; K = 1 is the
paper's rule, one link over the whole band). docs/scheduling.md ("Subchannels") gives the model.

In each slot every subchannel goes to one collaborator, and one may take several, so a slot's decision is an
*assignment*: a multiset of size K over the N collaborators, written as the counts m_j (sum_j m_j = K). The A = C(N + K
- 1, K) assignments are numbered in lexicographic order of their sorted members (:func:`assignment_table`), so that at
K = 1 assignment j is collaborator j and every K = 1 action is what it was.

A collaborator taking m_j subchannels spreads its transmit power P over m_j W / K (orthogonal subchannels, no
interference between them), so its rate per sub-slot is (:func:`share_rates_bps`)

    C_j(m) = (m W / K) log2(1 + P alpha_j |h_j|^2 / (N0 m W / K)),

with the same fading h_j on every subchannel (flat over W: the bandwidths studied, at most a few hundred kHz, lie
within the channel's coherence bandwidth). C_j(K) is the paper's W log2(1 + SNR), and C_j(m) is concave in m, which
makes the per-subchannel greedy allocation exact for separable concave scores (:func:`allocate_greedy`); a score that
is not concave (Greedy's lookahead, with its floor, minimum of one cell and cap) is maximised by enumerating the
assignments where they are few (:func:`allocate_best`).
"""

from __future__ import annotations

import functools
import itertools
import math

import numpy as np

from ..config import check_number
from ..errors import SchedcpError
from .channel import ChannelConfig, mean_snr_db, shannon_rate_bps

MAX_SUBCHANNELS = 16
MAX_ASSIGNMENTS = 4096  # C(N + K - 1, K) actions at most (a DDQN head of that many outputs)
MAX_SUBCHANNEL_RUNS = 6  # values of K in one ``--subchannels`` list
EXACT_MAX_ASSIGNMENTS = 256  # allocate_best enumerates up to this many assignments (N = 4: K <= 8; N = 7: K <= 3)


def parse_subchannels(text: str, option: str = "--subchannels") -> list[int]:
    """``"1,2,4"`` -> [1, 2, 4]: distinct whole numbers, each a valid K (one-line errors)."""
    parts = [p.strip() for p in str(text).split(",") if p.strip()]
    if not parts:
        raise SchedcpError(f"{option} '{text}': no value given", hint="e.g. --subchannels 1,2,4")
    out = []
    for p in parts:
        try:
            k = int(p)
        except ValueError:
            raise SchedcpError(f"{option} '{text}': '{p}' is not a whole number", hint="e.g. --subchannels 1,2,4") from None
        out.append(validate_subchannels(k, option))
    if len(set(out)) != len(out):
        raise SchedcpError(f"{option} '{text}': a value is given twice")
    if len(out) > MAX_SUBCHANNEL_RUNS:
        raise SchedcpError(f"{option} '{text}': {len(out)} values, at most {MAX_SUBCHANNEL_RUNS}")
    return sorted(out)


def subchannel_agent_name(agent: str, subchannels: int) -> str:
    """The default name of an agent trained with K subchannels: the K = 1 name, then ``_k<K>`` for K > 1."""
    return agent if subchannels == 1 else f"{agent}_k{subchannels}"


def stored_subchannels(stored_config: dict) -> int:
    """The K an agent was trained at, from the run config its files store (absent: 1, as every agent trained before
    the option existed)."""
    section = stored_config.get("env", stored_config)  # the run's fields at the top level; an "env" table also read
    return int(section.get("subchannels", 1)) if isinstance(section, dict) else 1


def num_assignments(n: int, k: int) -> int:
    """A = C(N + K - 1, K): the multisets of size K over N collaborators."""
    return math.comb(int(n) + int(k) - 1, int(k))


def validate_subchannels(k: object, option: str = "--subchannels", collaborators: int | None = None) -> int:
    """K (read from the user: an option's text) a whole number in [1, MAX_SUBCHANNELS]; with ``collaborators``, at
    most MAX_ASSIGNMENTS assignments."""
    check_number(k, option, minimum=1, maximum=MAX_SUBCHANNELS, integer=True)
    count = int(k)  # type: ignore[call-overload]  # a whole number, checked just above
    if collaborators is not None:
        check_assignment_count(collaborators, count, option)
    return count


def check_assignment_count(collaborators: int, k: int, option: str = "subchannels") -> None:
    """The rule K alone cannot say (a config's K is already in [1, MAX_SUBCHANNELS]): its C(N + K - 1, K)
    assignments to the data's N collaborators at most MAX_ASSIGNMENTS."""
    if num_assignments(collaborators, k) > MAX_ASSIGNMENTS:
        raise SchedcpError(f"{option} {k}: {num_assignments(collaborators, k)} assignments of {k} "
                           f"subchannels to {collaborators} collaborators, at most {MAX_ASSIGNMENTS}")


@functools.lru_cache(maxsize=64)
def _table(n: int, k: int) -> np.ndarray:
    rows = [np.bincount(np.asarray(c, np.int64), minlength=n) for c in itertools.combinations_with_replacement(range(n), k)]
    out = np.stack(rows).astype(np.int64) if rows else np.zeros((0, n), np.int64)
    out.setflags(write=False)
    return out


def assignment_table(n: int, k: int) -> np.ndarray:
    """(A, N) int64, read only: row a holds assignment a's subchannel counts m_j (sum K), in lexicographic order of
    the sorted members (K = 1: the identity, assignment j is collaborator j)."""
    return _table(int(n), int(k))


@functools.lru_cache(maxsize=64)
def _lookup(n: int, k: int) -> np.ndarray:
    table = _table(n, k)
    lut = np.full((k + 1) ** n, -1, np.int64)
    lut[table @ ((k + 1) ** np.arange(n))] = np.arange(len(table))
    lut.setflags(write=False)
    return lut


def assignment_index(counts: np.ndarray, k: int) -> np.ndarray:
    """The assignment of each row of subchannel counts (E, N) (each row summing to ``k``): (E,) int64."""
    counts = np.asarray(counts, np.int64)
    n = counts.shape[-1]
    if (counts.sum(-1) != k).any() or (counts < 0).any():
        raise SchedcpError(f"subchannel counts must be non-negative and sum to {k}")
    return _lookup(n, int(k))[counts @ ((k + 1) ** np.arange(n))]


def assignment_mask(present: np.ndarray, k: int) -> np.ndarray:
    """(E, A) bool: the assignments whose every subchannel goes to a present collaborator (at K = 1, ``present``)."""
    present = np.asarray(present, bool)
    if k == 1:
        return present.copy()
    table = assignment_table(present.shape[-1], k)
    return ~((table[None, :, :] > 0) & ~present[:, None, :]).any(-1)


def share_rates_bps(cfg: ChannelConfig, large_scale_loss_db: np.ndarray, fading: np.ndarray,
                    bandwidth_khz: float | np.ndarray, k: int) -> np.ndarray:
    """C_j(m) for m = 1..K subchannels at every sample of ``fading`` (E, N, ...): (E, N, ..., K) in bit/s.

    ``bandwidth_khz``: W, one value or one per episode (E,). Power P over m W / K: the mean SNR at bandwidth m W / K
    times |h|^2 (module docstring); at m = K the paper's rate."""
    loss = np.asarray(large_scale_loss_db, np.float64)
    extra = fading.ndim - loss.ndim
    bw = np.asarray(bandwidth_khz, np.float64)
    bw = bw.reshape(bw.shape + (1,) * (loss.ndim - bw.ndim)) if bw.ndim else bw  # (E, 1) per episode
    gain = np.abs(fading) ** 2
    out = np.empty(fading.shape + (k,), np.float64)
    for m in range(1, k + 1):
        share = bw * (m / k)
        snr = 10.0 ** (mean_snr_db(cfg, loss, share) / 10.0)
        share_s = np.asarray(share).reshape(np.shape(share) + (1,) * extra) if np.ndim(share) else share
        out[..., m - 1] = shannon_rate_bps(snr.reshape(snr.shape + (1,) * extra) * gain, share_s)
    return out


def allocate_greedy(value: np.ndarray, present: np.ndarray, k: int) -> np.ndarray:
    """Subchannel counts (E, N) built one subchannel at a time, each to the present collaborator whose score gains
    most from one more: ``value`` (E, N, K + 1) holds each collaborator's score with 0..K subchannels. For scores
    concave in m (a rate) this is the assignment that maximises their sum. Ties go to the lowest index."""
    e, n = present.shape
    counts = np.zeros((e, n), np.int64)
    rows = np.arange(e)
    for _ in range(k):
        cur = np.take_along_axis(value, counts[:, :, None], 2)[..., 0]
        nxt = np.take_along_axis(value, np.minimum(counts + 1, k)[:, :, None], 2)[..., 0]
        gain = np.where(present, nxt - cur, -np.inf)
        pick = np.argmax(gain, axis=1)
        pick = np.where(present.any(1), pick, 0)  # nobody present: every subchannel to collaborator 0 (masked out)
        counts[rows, pick] += 1
    return counts


def allocate_best(value: np.ndarray, present: np.ndarray, k: int,
                  max_assignments: int = EXACT_MAX_ASSIGNMENTS) -> np.ndarray:
    """Subchannel counts (E, N) maximising sum_j value[e, j, m_j] over the assignments of every subchannel to a
    present collaborator, ``value`` (E, N, K + 1) as for :func:`allocate_greedy`, for scores of any shape: every
    assignment is scored where there are at most ``max_assignments`` of them (ties to the first in table order);
    beyond that :func:`allocate_greedy`, exact only for concave scores. Nobody present: every subchannel to
    collaborator 0 (masked out), as the greedy rule does."""
    e, n = present.shape
    if num_assignments(n, k) > max_assignments:
        return allocate_greedy(value, present, k)
    table = assignment_table(n, k)  # (A, N)
    totals = np.take_along_axis(value[:, None, :, :], np.broadcast_to(table[None, :, :, None], (e,) + table.shape
                                                                       + (1,)), 3)[..., 0].sum(-1)  # (E, A)
    totals = np.where(assignment_mask(present, k), totals, -np.inf)
    return table[np.argmax(totals, axis=1)].copy()


def spread_counts(ranked: np.ndarray, eligible: np.ndarray, k: int, start: np.ndarray | int = 0) -> np.ndarray:
    """Subchannel counts (E, N) giving subchannel s to the ((start + s) mod P)-th eligible collaborator in the order
    ``ranked`` (E, N) (a permutation of 0..N-1 per episode; P the eligible count): K distinct collaborators when P >=
    K, else some take several."""
    e, n = eligible.shape
    elig_sorted = np.take_along_axis(eligible, ranked, 1)  # eligibility in ranked order
    p = np.maximum(elig_sorted.sum(1), 1)
    pos = np.cumsum(elig_sorted, 1) - 1  # position among the eligible, in ranked order
    counts = np.zeros((e, n), np.int64)
    rows = np.arange(e)
    for s in range(k):
        want = (np.asarray(start) + s) % p
        hit = (pos == want[:, None]) & elig_sorted
        col = np.where(hit.any(1), np.argmax(hit, 1), 0)
        counts[rows, ranked[rows, col]] += 1
    return counts
