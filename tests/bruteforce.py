"""Slow, independent ground truth: enumeration of every trajectory of a tiny MDP.

Nothing here is vectorized or clever on purpose.  The law of a trajectory is computed
directly from the product formula (1.1) of Theorem 1.14,

    P(omega) = mu(s_0) * prod_t pi_t(a_t | h_t) * P_t(s_{t+1} | s_t, a_t),

with 0-based times, and every quantity the library computes by a recursion (values,
return laws, moments, marginals, occupation measures) can be recomputed from the list of
trajectories by plain sums.  Use only on tiny MDPs (S, A, H of 2 or 3): the number of
trajectories grows like (S A)^H.

Policies accepted by :func:`trajectories`:

* a deterministic Markov policy, int array (H, S);
* a randomized Markov policy, float array (H, S, A);
* a history-dependent policy given as a callable, with one of the signatures
  ``policy(t, states, actions, rewards)`` (tuples of what was seen so far: t+1 states,
  t actions, t rewards), ``policy(t, history)`` or ``policy(t, history, rewards)`` where
  ``history = (s_0, a_0, ..., s_t)``.  It returns an action index, or a probability vector
  over the actions (a randomized history-dependent policy).  A
  :class:`course.policies.HistoryPolicy` is treated through its single-history
  ``__call__`` and must then be deterministic.
"""

from __future__ import annotations

import inspect
import itertools
import math
from typing import Iterator, NamedTuple

import numpy as np

from course.mdp import FiniteMDP
from course.policies import HistoryPolicy

__all__ = ["Trajectory", "trajectories", "return_law", "all_deterministic_markov", "random_mdp",
           "random_policy", "tail_problem", "expectation", "merge_atoms"]

#: Relative tolerance used to merge returns that differ only by float rounding.
MERGE_RTOL = 1e-9


class Trajectory(NamedTuple):
    """One trajectory of positive probability.

    Attributes
    ----------
    states : ndarray of int, shape (H+1,)
    actions : ndarray of int, shape (H,)
    rewards : ndarray of float, shape (H,)
    probability : float
        Its probability by formula (1.1).
    """

    states: np.ndarray
    actions: np.ndarray
    rewards: np.ndarray
    probability: float

    @property
    def ret(self) -> float:
        """The return W (Definition 1.16), summed left to right."""
        total = 0.0
        for x in self.rewards:
            total += float(x)
        return total


# ------------------------------------------------------------------------------ policies

def _decision_rule(mdp: FiniteMDP, policy):
    """A function (t, states, actions, rewards) -> list of A action probabilities."""
    H, S, A = mdp.horizon, mdp.n_states, mdp.n_actions

    def as_probs(choice, t):
        arr = np.asarray(choice)
        if arr.ndim == 0:
            a = int(arr)
            if not 0 <= a < A:
                raise ValueError(f"the policy returned action {a} at t={t}, outside 0..{A - 1}")
            probs = [0.0] * A
            probs[a] = 1.0
            return probs
        probs = [float(x) for x in arr]
        if len(probs) != A or min(probs) < 0 or abs(sum(probs) - 1) > 1e-9:
            raise ValueError(f"the policy returned {choice!r} at t={t}, not an action nor a law on {A} actions")
        return probs

    if isinstance(policy, HistoryPolicy) or callable(policy):
        if isinstance(policy, HistoryPolicy):
            n_args = 3
        else:
            params = [p for p in inspect.signature(policy).parameters.values()
                      if p.kind in (p.POSITIONAL_ONLY, p.POSITIONAL_OR_KEYWORD)]
            n_args = len(params)
        if n_args not in (2, 3, 4):
            raise ValueError("a history-dependent policy takes (t, states, actions, rewards), "
                             "(t, history) or (t, history, rewards)")

        def rule(t, states, actions, rewards):
            history = tuple(x for pair in zip(states, actions) for x in pair) + (states[-1],)
            if n_args == 4:
                choice = policy(t, tuple(states), tuple(actions), tuple(rewards))
            elif n_args == 3:
                choice = policy(t, history, tuple(rewards))
            else:
                choice = policy(t, history)
            return as_probs(choice, t)
        return rule

    arr = np.asarray(policy)
    if arr.shape == (H, S) and np.issubdtype(arr.dtype, np.integer):
        return lambda t, states, actions, rewards: as_probs(arr[t, states[-1]], t)
    if arr.shape == (H, S, A):
        return lambda t, states, actions, rewards: [float(x) for x in arr[t, states[-1]]]
    raise ValueError(f"policy must be (H, S) ints, (H, S, A) floats or a callable; got shape {arr.shape}")


# --------------------------------------------------------------------------- enumeration

def trajectories(mdp: FiniteMDP, policy, state: int | None = None) -> list[Trajectory]:
    """Every trajectory of positive probability under ``policy``, by formula (1.1).

    Parameters
    ----------
    mdp : FiniteMDP
    policy : see the module docstring
    state : int, optional
        Start in this state (the book's :math:`\\mathbb{P}_s^\\pi`) instead of ``mdp.mu``.

    Returns
    -------
    list of Trajectory
        The probabilities sum to 1 (up to rounding).  Trajectories of probability zero are
        not listed; they contribute nothing to any law or expectation.
    """
    H, S, A = mdp.horizon, mdp.n_states, mdp.n_actions
    rule = _decision_rule(mdp, policy)
    P = mdp.P
    r = mdp.r
    start = [float(x) for x in mdp.mu] if state is None else [1.0 if s == state else 0.0 for s in range(S)]
    out: list[Trajectory] = []

    def extend(states, actions, rewards, prob):
        t = len(actions)
        if t == H:
            out.append(Trajectory(np.array(states), np.array(actions, dtype=np.int64),
                                  np.array(rewards, dtype=np.float64), prob))
            return
        s = states[-1]
        probs = rule(t, states, actions, rewards)
        for a in range(A):
            if probs[a] == 0.0:
                continue
            if not mdp.allowed[t, s, a]:
                raise ValueError(f"the policy plays the forbidden action {a} at (t={t}, s={s})")
            for s2 in range(S):
                p = float(P[t, s, a, s2])
                if p == 0.0:
                    continue
                extend(states + [s2], actions + [a], rewards + [float(r[t, s, a, s2])],
                       prob * probs[a] * p)

    for s0 in range(S):
        if start[s0] > 0:
            extend([s0], [], [], start[s0])
    return out


def expectation(trajs, f) -> float:
    """Sum of ``probability * f(trajectory)`` over a list of trajectories."""
    return math.fsum(tr.probability * f(tr) for tr in trajs)


def merge_atoms(values, probs, rtol: float = MERGE_RTOL):
    """Sort atoms and merge those closer than ``rtol * max(1, max|atom|)``; returns (atoms, probs)."""
    pairs = sorted(zip((float(v) for v in values), (float(p) for p in probs)))
    if not pairs:
        return np.zeros(0), np.zeros(0)
    scale = max(1.0, max(abs(v) for v, _ in pairs))
    atoms, masses = [pairs[0][0]], [pairs[0][1]]
    for v, p in pairs[1:]:
        if v - atoms[-1] <= rtol * scale:
            masses[-1] += p
        else:
            atoms.append(v)
            masses.append(p)
    return np.array(atoms), np.array(masses)


def return_law(mdp: FiniteMDP, policy, state: int | None = None):
    """Law of the return W (Definition 1.17) by enumeration.

    Returns
    -------
    atoms : ndarray, shape (K,), increasing
    probs : ndarray, shape (K,), positive, summing to 1
        Probabilities of equal returns are added in a dict, then returns that differ only by
        rounding (relative gap below ``MERGE_RTOL``) are merged.
    """
    law: dict[float, float] = {}
    for tr in trajectories(mdp, policy, state=state):
        w = tr.ret
        law[w] = law.get(w, 0.0) + tr.probability
    return merge_atoms(list(law), list(law.values()))


def all_deterministic_markov(mdp: FiniteMDP) -> Iterator[np.ndarray]:
    """Every deterministic Markov policy, as (H, S) int arrays (A^(SH) of them without a mask).

    Only admissible actions are used, so the count is
    :func:`course.policies.count_deterministic_markov`.
    """
    H, S = mdp.horizon, mdp.n_states
    choices = [np.flatnonzero(mdp.allowed[t, s]).tolist() for t in range(H) for s in range(S)]
    for combo in itertools.product(*choices):
        yield np.array(combo, dtype=np.int64).reshape(H, S)


def tail_problem(mdp: FiniteMDP, policy, t: int):
    """The MDP and policy restricted to the decisions t..H-1 (for the laws :math:`P_{t,s}^\\pi`).

    Returns ``(mdp_t, policy_t)`` with horizon H - t; only for Markov array policies and t < H.
    """
    H = mdp.horizon
    P = np.array(mdp.P[t:])
    r = np.array(mdp.r[t:])
    allowed = np.array(mdp.allowed[t:])
    return FiniteMDP(P, r, mdp.mu, allowed=allowed, horizon=H - t), np.asarray(policy)[t:]


# ----------------------------------------------------------------------- random problems

def random_mdp(rng, S: int, A: int, H: int, integer_rewards: bool = False, stationary: bool = False,
               reward_on_next: bool = True, masked: bool = False, sparsity: float = 0.3) -> FiniteMDP:
    """A random tiny MDP for tests.

    Parameters
    ----------
    rng : numpy.random.Generator or int
    S, A, H : int
    integer_rewards : bool
        Rewards in {-2, ..., 2} (so that many returns coincide) instead of uniform on [-1, 1].
    stationary : bool
        One (S, A, S) kernel and reward for all times.
    reward_on_next : bool
        Rewards r(s, a, s2) depending on the next state; otherwise r(s, a).
    masked : bool
        Draw a random admissible-action mask (every state keeps at least one action).
    sparsity : float
        Probability that a kernel entry is set to zero (each row keeps at least one entry),
        so that some trajectories are impossible.
    """
    rng = np.random.default_rng(rng)
    lead = () if stationary else (H,)
    P = rng.random(lead + (S, A, S)) ** 2
    P[rng.random(P.shape) < sparsity] = 0.0
    empty = P.sum(-1) == 0
    P[empty, 0] = 1.0  # an emptied row becomes a sure move to state 0
    P /= P.sum(-1, keepdims=True)
    rshape = lead + ((S, A, S) if reward_on_next else (S, A))
    if integer_rewards:
        r = rng.integers(-2, 3, size=rshape).astype(np.float64)
    else:
        r = rng.uniform(-1.0, 1.0, size=rshape)
    mu = rng.random(S) + 0.1
    mu /= mu.sum()
    allowed = None
    if masked:
        allowed = rng.random(lead + (S, A)) < 0.6
        allowed[..., 0] |= ~allowed.any(-1)
    return FiniteMDP(P, r, mu, allowed=allowed, horizon=H)


def random_policy(rng, mdp: FiniteMDP, deterministic: bool = False) -> np.ndarray:
    """A random admissible Markov policy: (H, S) ints or (H, S, A) probabilities (some zeros)."""
    rng = np.random.default_rng(rng)
    allowed = np.asarray(mdp.allowed)
    if deterministic:
        scores = np.where(allowed, rng.random(allowed.shape), -1.0)
        return scores.argmax(-1).astype(np.int64)
    w = rng.random(allowed.shape) * allowed
    w[rng.random(w.shape) < 0.2] = 0.0
    none = w.sum(-1) == 0
    w[none] = allowed[none]  # fall back to uniform on the admissible actions
    return w / w.sum(-1, keepdims=True)
