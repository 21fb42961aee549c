"""A generative model of a finite MDP, vectorized over trajectories (Proposition 1.12).

Every transition uses exactly one uniform number ``u`` and the inverse CDF of the kernel row:
the next state is the index ``j`` with ``F(j-1) <= u < F(j)``, where ``F`` is the cumulative sum of
``P_t(. | s, a)`` in the order of the states.  This is the map ``f(s, a, u)`` built in the proof of
Proposition 1.12 (i); randomized actions are drawn the same way from ``pi_t(. | s)``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .checks import as_generator
from .kernels import index_dtype
from .mdp import FiniteMDP
from .policies import HistoryPolicy, as_deterministic, as_randomized, is_history_dependent

__all__ = ["Trajectories", "simulate", "next_states", "inverse_cdf_table", "RowSampler", "sample_rows"]


@dataclass(frozen=True)
class Trajectories:
    """``n`` simulated trajectories (0-based times).

    Attributes
    ----------
    states : ndarray of int, shape (n, H+1), or None
        ``states[:, t]`` is the book's :math:`S_{t+1}` (None with ``returns_only``).
    actions : ndarray of int, shape (n, H), or None
    rewards : ndarray of float, shape (n, H), or None
        ``rewards[:, t] = r_t(S_t, A_t, S_{t+1})`` in code indices.
    returns : ndarray of float, shape (n,)
        The return :math:`W_H` of each trajectory (Definition 1.16).
    """

    states: np.ndarray
    actions: np.ndarray
    rewards: np.ndarray
    returns: np.ndarray

    def __len__(self) -> int:
        return self.returns.shape[0]


def inverse_cdf_table(probs: np.ndarray) -> np.ndarray:
    """Cumulative sums of probability rows, made exact at the end of each row.

    Parameters
    ----------
    probs : ndarray, shape (..., K)
        Rows summing to 1 (within the validation tolerance).

    Returns
    -------
    ndarray, shape (..., K)
        ``F[..., j] = P(X <= j)``; entries from the last positive probability on are exactly 1, so a
        zero-probability outcome at the end of a row can never be drawn.
    """
    cum = np.cumsum(probs, axis=-1)
    cum /= cum[..., -1:]
    K = probs.shape[-1]
    last_positive = K - 1 - np.argmax(probs[..., ::-1] > 0, axis=-1)
    cum[np.arange(K) >= last_positive[..., None]] = 1.0
    return cum


class RowSampler:
    """Exact inverse-CDF sampling of one outcome per requested row of a table of laws.

    Parameters
    ----------
    cum : ndarray, shape (R, K)
        Table from :func:`inverse_cdf_table`.

    Notes
    -----
    The draw for row ``k`` and uniform ``u`` is the index ``j`` with
    ``cum[k, j-1] <= u < cum[k, j]``.  To find it without a binary search per draw, a guide table
    (Chen and Asau's indexed search) stores, for each row and each of ``K`` equal buckets of [0, 1),
    a lower bound of the answer; each draw starts there and steps forward while ``cum <= u``.  The
    steps are vectorized over the draws, and on average there are about two of them.  The guide
    entries are lower bounds even in floating point, so the result is exactly the inverse CDF.
    """

    def __init__(self, cum: np.ndarray):
        self.cum = np.ascontiguousarray(cum)
        R, K = self.cum.shape
        self.n_buckets = K
        flat = (self.cum + np.arange(R)[:, None]).ravel()
        edges = np.arange(R)[:, None] + np.arange(K)[None, :] / K
        # number of entries strictly below each bucket's left edge: a lower bound of the answer
        guide = np.searchsorted(flat, edges.ravel(), side="left").reshape(R, K)
        guide -= (np.arange(R) * K)[:, None]
        self._guide = np.clip(guide, 0, K - 1).ravel()
        self._flat_cum = self.cum.ravel()

    def draw(self, rows: np.ndarray, u: np.ndarray) -> np.ndarray:
        """Indices ``j`` of shape (n,) for ``rows`` (int) and uniforms ``u`` in [0, 1), both of shape (n,)."""
        M = self.n_buckets
        bucket = np.minimum((u * M).astype(np.int64), M - 1)
        bucket -= bucket > u * M  # guard against u * M rounding up to the next integer
        base = rows * M
        pos = base + self._guide[base + bucket]  # flat position in cum, a lower bound
        active = np.flatnonzero(self._flat_cum[pos] <= u)
        while active.size:
            pos[active] += 1
            active = active[self._flat_cum[pos[active]] <= u[active]]
        return pos - base


def sample_rows(cum: np.ndarray, rows: np.ndarray, u: np.ndarray) -> np.ndarray:
    """One inverse-CDF draw per row (see :class:`RowSampler`); ``cum`` (R, K), ``rows`` and ``u`` (n,)."""
    return RowSampler(cum).draw(np.asarray(rows, dtype=np.int64), np.asarray(u, dtype=np.float64))


def next_states(mdp: FiniteMDP, t: int, states, actions, u) -> np.ndarray:
    """The generative model :math:`s' = f_t(s, a, u)` of Proposition 1.12 (i), vectorized.

    Parameters
    ----------
    mdp : FiniteMDP
        Dense or sparse (the same draws for both storages).
    t : int
        0-based time (the book's kernel :math:`P_{t+1}`).
    states, actions : array_like of int, shape (n,)
    u : array_like of float, shape (n,)
        Uniform numbers in [0, 1).

    Returns
    -------
    ndarray of int, shape (n,)
    """
    states = np.asarray(states, dtype=np.int64)
    actions = np.asarray(actions, dtype=np.int64)
    u = np.asarray(u, dtype=np.float64)
    s2, _ = mdp.sampler(t).sample(states * mdp.n_actions + actions, u)
    return s2.astype(np.int64, copy=False)


def simulate(mdp: FiniteMDP, policy, n: int, rng, initial_state=None, *, compact: bool = False,
             returns_only: bool = False) -> Trajectories:
    """Simulate ``n`` independent trajectories of ``policy`` from ``mu`` (Theorem 1.14).

    Parameters
    ----------
    mdp : FiniteMDP
        Dense or sparse; both storages give the same trajectories from the same generator.
    policy : array or HistoryPolicy or callable
        Deterministic (H, S) / randomized (H, S, A) Markov arrays are vectorized over the ``n``
        trajectories.  A :class:`~course.policies.HistoryPolicy` is vectorized through its ``act``
        method.  Any other callable ``policy(t, history) -> action or probability vector`` with
        ``history = (s_0, a_0, ..., s_t)`` is called once per trajectory and step (slow path).
    n : int
        Number of trajectories.
    rng : numpy.random.Generator or int
        Source of randomness (a seed is turned into a Generator).
    initial_state : int, optional
        Start every trajectory in this state instead of drawing it from ``mu``.
    compact : bool, default False
        Store ``states`` and ``actions`` with the smallest of int16 / int32 / int64 that holds
        S (resp. A) instead of int64, i.e. 4 times less memory for S < 32768.  Beware that
        arithmetic on int16 arrays wraps around: convert (``.astype(np.int64)``) before
        computing indices such as ``s * A + a``.
    returns_only : bool, default False
        Keep only the returns: ``states``, ``actions`` and ``rewards`` are None and the memory
        used is O(n) instead of O(n H).  The returns are the same as with the full record
        (the same random numbers are drawn).  Markov policies only (a history-dependent
        policy needs the histories).

    Returns
    -------
    Trajectories
    """
    n = int(n)
    if n < 1:
        raise ValueError(f"n must be a positive number of trajectories, got {n}")
    rng = as_generator(rng)
    H, S, A = mdp.horizon, mdp.n_states, mdp.n_actions
    markov = not (isinstance(policy, HistoryPolicy) or is_history_dependent(policy))
    if returns_only and not markov:
        raise ValueError("returns_only=True needs a Markov policy (array); a history-dependent "
                         "policy needs the histories")
    s_dtype = index_dtype(S) if compact else np.dtype(np.int64)
    a_dtype = index_dtype(A) if compact else np.dtype(np.int64)
    if initial_state is None:
        s0 = sample_rows(inverse_cdf_table(mdp.mu[None]), np.zeros(n, dtype=np.int64), rng.random(n))
    else:
        if not 0 <= int(initial_state) < S:
            raise ValueError(f"initial_state must be in 0..{S - 1}, got {initial_state}")
        s0 = np.full(n, int(initial_state), dtype=np.int64)
    choose = _action_chooser(mdp, policy)
    if returns_only:
        returns = np.zeros(n)
    else:
        # time-major while simulating (each step writes one contiguous row), transposed at the end
        states = np.empty((H + 1, n), dtype=s_dtype)
        actions = np.empty((H, n), dtype=a_dtype)
        rewards = np.empty((H, n), dtype=np.float64)
        states[0] = s0
    current = s0
    for t in range(H):
        if markov:
            a = choose(t, current[:, None], None, None, rng)
        else:
            a = choose(t, states[: t + 1].T, actions[:t].T, rewards[:t].T, rng)
        current, reward = mdp.sampler(t).sample(current * A + a, rng.random(n))
        if returns_only:
            returns += reward
        else:
            actions[t], rewards[t], states[t + 1] = a, reward, current
    if returns_only:
        return Trajectories(None, None, None, returns)
    return Trajectories(np.ascontiguousarray(states.T), np.ascontiguousarray(actions.T),
                        np.ascontiguousarray(rewards.T), rewards.sum(axis=0))


def _action_chooser(mdp: FiniteMDP, policy):
    """A function ``(t, states, actions, rewards, rng) -> actions at t`` for any kind of policy."""
    H = mdp.horizon
    if isinstance(policy, HistoryPolicy):
        return lambda t, st, ac, rw, rng: _checked(mdp, t, st[:, -1], np.asarray(policy.act(t, st, ac, rw, rng)))
    if is_history_dependent(policy):
        return lambda t, st, ac, rw, rng: _call_each(mdp, policy, t, st, ac, rng)
    arr = np.asarray(policy)
    if np.issubdtype(arr.dtype, np.integer) and arr.ndim <= 2:
        det = as_deterministic(mdp, arr)
        return lambda t, st, ac, rw, rng: det[t][st[:, -1]]
    cum = inverse_cdf_table(as_randomized(mdp, arr))  # (H, S, A)
    samplers = [RowSampler(cum[t]) for t in range(H)]
    return lambda t, st, ac, rw, rng: samplers[t].draw(st[:, -1], rng.random(st.shape[0]))


def _checked(mdp: FiniteMDP, t: int, s: np.ndarray, a: np.ndarray) -> np.ndarray:
    a = a.astype(np.int64, copy=False)
    if a.shape != s.shape:
        raise ValueError(f"a history policy returned actions of shape {a.shape}, expected {s.shape}")
    if np.any((a < 0) | (a >= mdp.n_actions)):
        raise ValueError(f"a history policy returned an action outside 0..{mdp.n_actions - 1} at t={t}")
    ok = mdp.allowed[t][s, a]
    if not ok.all():
        i = int(np.argmin(ok))
        raise ValueError(f"a history policy picked the forbidden action {int(a[i])} in state {int(s[i])} at t={t}")
    return a


def _call_each(mdp: FiniteMDP, policy, t, states, actions, rng) -> np.ndarray:
    """Slow path: call a plain ``policy(t, history)`` on every trajectory."""
    n = states.shape[0]
    out = np.empty(n, dtype=np.int64)
    for i in range(n):
        history = [None] * (2 * t + 1)
        history[0::2] = states[i].tolist()
        history[1::2] = actions[i].tolist()
        choice = policy(t, tuple(history))
        if np.ndim(choice) == 0:
            out[i] = int(choice)
        else:
            p = np.asarray(choice, dtype=np.float64)
            if p.shape != (mdp.n_actions,) or np.any(p < 0) or abs(p.sum() - 1) > 1e-9:
                raise ValueError(f"a history policy must return an action or a probability vector over "
                                 f"{mdp.n_actions} actions, got {choice!r} at t={t}")
            out[i] = sample_rows(inverse_cdf_table(p[None]), np.zeros(1, dtype=np.int64), rng.random(1))[0]
    return _checked(mdp, t, states[:, -1], out)
