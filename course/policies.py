"""Policies of a finite-horizon MDP (Definition 1.13).

Three kinds are accepted across the library:

* a deterministic Markov policy, an int array of shape (H, S) (or (S,) for a stationary one),
  ``policy[t, s]`` being the action at the book's time t+1;
* a randomized Markov policy, a float array of shape (H, S, A) (or (S, A)) whose rows sum to 1;
* a history-dependent policy, a :class:`HistoryPolicy` or a plain callable
  ``policy(t, history) -> action`` (or a probability vector over actions) where
  ``history = (s_0, a_0, s_1, ..., s_t)`` is the book's :math:`h_{t+1}` with 0-based times.

Exact methods (``evaluate``, ``return_distribution`` ...) need a Markov policy and say so;
simulation accepts all three.
"""

from __future__ import annotations

import math
from typing import Callable

import numpy as np

from .mdp import ROW_SUM_TOL, FiniteMDP

__all__ = ["HistoryPolicy", "is_history_dependent", "as_randomized", "as_deterministic",
           "uniform_policy", "count_deterministic_markov", "log10_count_deterministic_markov"]


class HistoryPolicy:
    """Base class of history-dependent policies that can act on many trajectories at once.

    Subclasses implement :meth:`act`, which receives the past of ``n`` trajectories and returns
    their actions; :meth:`__call__` then gives the single-history interface of Definition 1.13.
    """

    def act(self, t: int, states: np.ndarray, actions: np.ndarray, rewards: np.ndarray,
            rng: np.random.Generator) -> np.ndarray:
        """Actions at time ``t`` (0-based) for ``n`` trajectories.

        Parameters
        ----------
        t : int
            Decision index, 0-based (the book's t+1).
        states : ndarray of int, shape (n, t+1)
            States ``s_0 .. s_t`` visited so far.
        actions : ndarray of int, shape (n, t)
            Actions taken so far.
        rewards : ndarray of float, shape (n, t)
            Rewards collected so far.
        rng : numpy.random.Generator
            Source of randomness for randomized policies.

        Returns
        -------
        ndarray of int, shape (n,)
        """
        raise NotImplementedError

    def __call__(self, t: int, history, rewards=None) -> int:
        """Action after one history ``(s_0, a_0, ..., s_t)``; ``rewards`` (length t) is optional."""
        history = tuple(int(h) for h in history)
        if len(history) != 2 * t + 1:
            raise ValueError(f"a history at time t={t} has {2 * t + 1} entries, got {len(history)}")
        states = np.array(history[0::2], dtype=np.int64)[None]
        actions = np.array(history[1::2], dtype=np.int64)[None]
        if rewards is None:
            raise ValueError(f"{type(self).__name__} needs the rewards collected so far")
        rewards = np.asarray(rewards, dtype=np.float64)[None]
        return int(self.act(t, states, actions, rewards, np.random.default_rng(0))[0])


def is_history_dependent(policy) -> bool:
    """Whether ``policy`` is a callable (history-dependent) rather than a Markov array."""
    return isinstance(policy, HistoryPolicy) or callable(policy)


def _markov_array(mdp: FiniteMDP, policy) -> np.ndarray:
    if is_history_dependent(policy):
        raise ValueError("this method needs a Markov policy (an (H, S) int or (H, S, A) float array); "
                         "a history-dependent callable can only be simulated")
    arr = np.asarray(policy)
    if arr.dtype == object or not (np.issubdtype(arr.dtype, np.number) or arr.dtype == bool):
        raise ValueError(f"a policy must be a numeric array, got dtype {arr.dtype}")
    return arr


def as_deterministic(mdp: FiniteMDP, policy) -> np.ndarray:
    """Validate a deterministic Markov policy and return it as an int array of shape (H, S).

    Parameters
    ----------
    mdp : FiniteMDP
    policy : array_like of int, shape (H, S) or (S,)
        ``policy[t, s]`` is the action chosen in state s at 0-based time t.

    Raises
    ------
    ValueError
        On a wrong shape, a non-integer entry, an action out of range, or a forbidden action
        (the first offending (t, s) is named).
    """
    H, S, A = mdp.horizon, mdp.n_states, mdp.n_actions
    arr = _markov_array(mdp, policy)
    if arr.shape == (S,):
        arr = np.broadcast_to(arr, (H, S))
    if arr.shape != (H, S):
        raise ValueError(f"a deterministic policy must have shape (H, S) = ({H}, {S}) or (S,), got {arr.shape}")
    if not np.issubdtype(arr.dtype, np.integer):
        if not np.all(np.mod(arr, 1) == 0):
            raise ValueError("a deterministic policy must hold integer action indices")
        arr = arr.astype(np.int64)
    bad = (arr < 0) | (arr >= A)
    if bad.any():
        t, s = (int(i) for i in np.argwhere(bad)[0])
        raise ValueError(f"policy picks action {int(arr[t, s])} at (t={t}, s={s}), outside 0..{A - 1}")
    arr = np.ascontiguousarray(arr, dtype=np.int64)
    ok = np.take_along_axis(mdp.allowed, arr[..., None], axis=2)[..., 0]
    if not ok.all():
        t, s = (int(i) for i in np.argwhere(~ok)[0])
        raise ValueError(f"policy picks the forbidden action {int(arr[t, s])} at (t={t}, s={s})")
    return arr


def as_randomized(mdp: FiniteMDP, policy) -> np.ndarray:
    """Return any Markov policy as action probabilities of shape (H, S, A).

    Parameters
    ----------
    mdp : FiniteMDP
    policy : array_like
        Deterministic (H, S) / (S,) ints, or probabilities (H, S, A) / (S, A).

    Raises
    ------
    ValueError
        On a wrong shape, a negative probability, a row that does not sum to 1, or positive
        probability on a forbidden action (the first offending (t, s) is named).
    """
    H, S, A = mdp.horizon, mdp.n_states, mdp.n_actions
    arr = _markov_array(mdp, policy)
    if arr.ndim <= 2 and np.issubdtype(arr.dtype, np.integer):
        det = as_deterministic(mdp, arr)
        probs = np.zeros((H, S, A))
        np.put_along_axis(probs, det[..., None], 1.0, axis=2)
        return probs
    arr = np.asarray(arr, dtype=np.float64)
    if arr.shape == (S, A):
        arr = np.broadcast_to(arr, (H, S, A))
    if arr.shape != (H, S, A):
        raise ValueError(f"a randomized policy must have shape (H, S, A) = ({H}, {S}, {A}) or (S, A), "
                         f"got {arr.shape}; a deterministic one must hold integers")
    if not np.all(np.isfinite(arr)) or np.any(arr < 0):
        t, s = (int(i) for i in np.argwhere(~(np.isfinite(arr) & (arr >= 0)).all(-1))[0])
        raise ValueError(f"policy has a negative or non-finite probability at (t={t}, s={s})")
    sums = arr.sum(-1)
    bad = np.abs(sums - 1) > ROW_SUM_TOL
    if bad.any():
        t, s = (int(i) for i in np.argwhere(bad)[0])
        raise ValueError(f"policy probabilities at (t={t}, s={s}) sum to {float(sums[t, s])!r}, not 1")
    forbidden = (arr > 0) & ~mdp.allowed
    if forbidden.any():
        t, s, a = (int(i) for i in np.argwhere(forbidden)[0])
        raise ValueError(f"policy gives probability {float(arr[t, s, a])!r} to the forbidden action {a} "
                         f"at (t={t}, s={s})")
    return np.ascontiguousarray(arr)


def uniform_policy(mdp: FiniteMDP) -> np.ndarray:
    """The policy that picks an admissible action uniformly at random, shape (H, S, A)."""
    allowed = mdp.allowed.astype(np.float64)
    return allowed / allowed.sum(-1, keepdims=True)


def count_deterministic_markov(mdp: FiniteMDP) -> int:
    """Exact number of deterministic Markov policies, :math:`A^{SH}` without constraints (Section 1.5).

    With admissible actions it is the product over (t, s) of the number of admissible actions.
    """
    counts = mdp.allowed.sum(-1).ravel()
    values, multiplicity = np.unique(counts, return_counts=True)
    return math.prod(int(v) ** int(m) for v, m in zip(values, multiplicity))


def log10_count_deterministic_markov(mdp: FiniteMDP) -> float:
    """log10 of :func:`count_deterministic_markov`, computed without forming the integer."""
    return float(np.log10(mdp.allowed.sum(-1)).sum())


PolicyLike = np.ndarray | HistoryPolicy | Callable
