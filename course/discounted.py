"""Discounted infinite-horizon planning on a stationary MDP (Chapter 7).

A stationary :class:`~course.mdp.FiniteMDP` (one kernel ``P[0]`` of shape (S, A, S), one expected
reward ``expected_reward[0]`` of shape (S, A) and one admissible-action mask for every time) also
describes an infinite-horizon problem; its horizon is then ignored.  With a discount factor
:math:`\\gamma \\in [0, 1)`, the value of a stationary policy :math:`\\pi` is

.. math:: V^\\pi_\\gamma(s) = E^\\pi_s\\Big[\\sum_{t \\ge 0} \\gamma^t r(S_t, A_t)\\Big]
          = \\sum_{t \\ge 0} \\gamma^t (P^\\pi)^t r^\\pi,

where :math:`P^\\pi(s, s') = \\sum_a \\pi(a|s) P(s'|s, a)` is the chain of Proposition 1.15 (i) and
:math:`r^\\pi(s) = \\sum_a \\pi(a|s) r(s, a)`.  The series is the Neumann series of
:math:`(I - \\gamma P^\\pi)^{-1}`, so the value solves a linear system (:func:`policy_evaluation`).

The optimal value is the fixed point of the Bellman optimality operator
:math:`(TV)(s) = \\max_{a \\in A(s)} r(s, a) + \\gamma \\sum_{s'} P(s'|s, a) V(s')`, a
:math:`\\gamma`-contraction in the sup norm.  :func:`value_iteration` iterates T; :func:`policy_iteration`
alternates exact evaluation and greedy improvement (Howard's algorithm).

Ties between actions are broken toward the lowest admissible index, with the relative tolerance
:data:`course.dp.TIE_RTOL` as in :func:`course.dp.backward_induction`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import NamedTuple

import numpy as np

from .checks import constant_in_time
from .dp import TIE_RTOL, _greedy as _greedy_into
from .mdp import FiniteMDP
from .policies import as_randomized

__all__ = ["StationaryModel", "stationary_model", "stationary_policy", "induced_chain",
           "policy_evaluation", "Backup", "bellman_optimality", "ValueIterationResult",
           "value_iteration", "PolicyIterationResult", "policy_iteration"]


# ----------------------------------------------------------------------------- the stationary model

class StationaryModel(NamedTuple):
    """The time-invariant parts of a stationary MDP.

    Attributes
    ----------
    P : ndarray, shape (S, A, S)
        ``P[s, a, s2]``, the kernel shared by all times.
    r : ndarray, shape (S, A)
        Expected one-step rewards ``r(s, a) = sum_s2 P(s2|s, a) r(s, a, s2)``.
    allowed : ndarray of bool, shape (S, A)
        Admissible actions (Remark 1.11 (i)).
    """

    P: np.ndarray
    r: np.ndarray
    allowed: np.ndarray

def stationary_model(mdp: FiniteMDP) -> StationaryModel:
    """Kernel, expected reward and admissible actions of a stationary MDP, without the horizon.

    Parameters
    ----------
    mdp : FiniteMDP
        Its kernel, expected reward and mask must not depend on time (a kernel given as
        (S, A, S) with ``horizon=H`` is stationary; a (H, S, A, S) kernel is accepted when all
        its H slices are equal).

    Returns
    -------
    StationaryModel
        ``P`` (S, A, S), ``r`` (S, A), ``allowed`` (S, A), read-only views.

    Raises
    ------
    ValueError
        If ``mdp`` is not a FiniteMDP, or if its kernel, its rewards or its admissible actions
        change with time (the discounted and average-reward criteria need a stationary model).
    """
    if not isinstance(mdp, FiniteMDP):
        raise ValueError(f"expected a FiniteMDP, got {type(mdp).__name__}")
    for name, arr in [("kernel P", mdp.P), ("expected reward", mdp.expected_reward),
                      ("admissible-action mask", mdp.allowed)]:
        if not constant_in_time(arr):
            t = int(np.argmax([not np.array_equal(arr[t], arr[0]) for t in range(arr.shape[0])]))
            raise ValueError(f"the discounted and average-reward criteria need a stationary MDP, but its "
                             f"{name} is time-dependent (time {t} differs from time 0)")
    return StationaryModel(mdp.P[0], mdp.expected_reward[0], mdp.allowed[0])


def stationary_policy(mdp: FiniteMDP, policy) -> np.ndarray:
    """Validate a stationary Markov policy and return its action probabilities, shape (S, A).

    Parameters
    ----------
    mdp : FiniteMDP
        A stationary MDP.
    policy : array_like
        Deterministic, ints of shape (S,), or randomized, probabilities of shape (S, A).

    Raises
    ------
    ValueError
        On another shape (a time-dependent (H, S) or (H, S, A) policy is not stationary), or on
        the errors of :func:`course.policies.as_randomized` (forbidden action, bad row ...).
    """
    S, A = mdp.n_states, mdp.n_actions
    if callable(policy):
        raise ValueError("this method needs a stationary Markov policy, an (S,) int or (S, A) float array; "
                         "a history-dependent callable can only be simulated")
    shape = np.shape(policy)
    if shape not in ((S,), (S, A)):
        raise ValueError(f"a stationary policy must have shape (S,) = ({S},) (actions) or "
                         f"(S, A) = ({S}, {A}) (probabilities), got {shape}")
    return np.array(as_randomized(mdp, policy)[0])


def induced_chain(mdp: FiniteMDP, policy) -> tuple[np.ndarray, np.ndarray]:
    """The Markov chain of a stationary policy (Proposition 1.15 (i)) and its reward.

    Parameters
    ----------
    mdp : FiniteMDP
        A stationary MDP.
    policy : array_like, shape (S,) int or (S, A) float

    Returns
    -------
    P_pi : ndarray, shape (S, S)
        :math:`P^\\pi(s, s') = \\sum_a \\pi(a|s) P(s'|s, a)`.
    r_pi : ndarray, shape (S,)
        :math:`r^\\pi(s) = \\sum_a \\pi(a|s) r(s, a)`.
    """
    model = stationary_model(mdp)
    pi = stationary_policy(mdp, policy)
    P_pi = np.matmul(pi[:, None, :], model.P)[:, 0, :]        # (S, 1, A) @ (S, A, S)
    r_pi = np.einsum("sa,sa->s", pi, model.r)
    return P_pi, r_pi


def _check_gamma(gamma) -> float:
    try:
        g = float(gamma)
    except (TypeError, ValueError):
        raise ValueError(f"gamma (the discount factor) must be a number in [0, 1), got {gamma!r}") from None
    if not 0.0 <= g < 1.0:  # also rejects NaN
        raise ValueError(f"gamma (the discount factor) must be in [0, 1), got {gamma!r}")
    return g


def _check_epsilon(epsilon) -> float:
    epsilon = float(epsilon)
    if not epsilon > 0 or not math.isfinite(epsilon):
        raise ValueError(f"epsilon must be a positive number, got {epsilon}")
    return epsilon


def _check_max_iter(max_iter, minimum: int = 1) -> int:
    if int(max_iter) != max_iter or max_iter < minimum:
        raise ValueError(f"max_iter must be an integer >= {minimum}, got {max_iter}")
    return int(max_iter)


def _check_vector(V, S: int, what: str) -> np.ndarray:
    V = np.asarray(V, dtype=np.float64)
    if V.shape != (S,):
        raise ValueError(f"{what} must have shape ({S},), got {V.shape}")
    if not np.all(np.isfinite(V)):
        raise ValueError(f"{what} must be finite")
    return V


# ----------------------------------------------------------------------------- evaluation

def policy_evaluation(mdp: FiniteMDP, policy, gamma: float) -> np.ndarray:
    """Exact discounted value of a stationary policy, :math:`V = (I - \\gamma P^\\pi)^{-1} r^\\pi`.

    Parameters
    ----------
    mdp : FiniteMDP
        A stationary MDP (the horizon is ignored).
    policy : array_like, shape (S,) int or (S, A) float
        A stationary deterministic or randomized policy.
    gamma : float
        Discount factor in [0, 1).

    Returns
    -------
    ndarray, shape (S,)
        ``V[s]`` is the expected discounted return from s; ``mdp.mu @ V`` the value from mu.

    Raises
    ------
    ValueError
        For gamma outside [0, 1), a time-dependent MDP or a malformed policy.
    """
    gamma = _check_gamma(gamma)
    P_pi, r_pi = induced_chain(mdp, policy)
    system = np.eye(P_pi.shape[0]) - gamma * P_pi   # invertible: gamma P_pi has norm gamma < 1
    return np.linalg.solve(system, r_pi)


# ----------------------------------------------------------------------------- Bellman operator

class Backup(NamedTuple):
    """Result of :func:`bellman_optimality`; unpacks as ``Q, V, policy``.

    Attributes
    ----------
    Q : ndarray, shape (S, A)
        ``r + gamma P V``, ``-inf`` on forbidden actions.
    V : ndarray, shape (S,)
        ``(TV)(s) = max_a Q[s, a]``.
    policy : ndarray of int, shape (S,)
        A greedy action, the lowest index among the tied ones.
    """

    Q: np.ndarray
    V: np.ndarray
    policy: np.ndarray


def _masked_rewards(model: StationaryModel) -> np.ndarray:
    """r with -inf on forbidden actions, so that r + gamma P V is already masked."""
    return np.where(model.allowed, model.r, -np.inf)


def _lookahead(model: StationaryModel, V: np.ndarray, gamma: float) -> np.ndarray:
    """``Q = r + gamma P V``, shape (S, A), ``-inf`` on forbidden actions."""
    S, A = model.r.shape
    return _masked_rewards(model) + gamma * (model.P.reshape(S * A, S) @ V).reshape(S, A)


def _greedy(Q: np.ndarray, tol: float) -> tuple[np.ndarray, np.ndarray]:
    """Row maxima of Q (S, A) and the lowest action within ``tol`` of them (as in course.dp)."""
    best = np.empty(Q.shape[0])
    choice = np.empty(Q.shape[0], dtype=np.int64)
    _greedy_into(Q, tol, best, choice)
    return best, choice


def _tie_tolerance(model: StationaryModel, V: np.ndarray, gamma: float) -> float:
    """TIE_RTOL times the size of the terms summed into Q (as in backward_induction)."""
    return TIE_RTOL * (float(np.abs(model.r).max()) + gamma * float(np.abs(V).max()))


def bellman_optimality(mdp: FiniteMDP, V, gamma: float) -> Backup:
    """One application of the discounted Bellman optimality operator T.

    Parameters
    ----------
    mdp : FiniteMDP
        A stationary MDP.
    V : array_like, shape (S,)
    gamma : float
        Discount factor in [0, 1).

    Returns
    -------
    Backup
        ``Q`` (S, A) with ``Q[s, a] = r(s, a) + gamma sum_s2 P(s2|s, a) V[s2]`` (``-inf`` on forbidden
        actions), ``V`` (S,) its row maxima ``TV``, ``policy`` (S,) the greedy actions (lowest index
        among ties).
    """
    gamma = _check_gamma(gamma)
    model = stationary_model(mdp)
    V = _check_vector(V, model.r.shape[0], "V")
    Q = _lookahead(model, V, gamma)
    best, choice = _greedy(Q, _tie_tolerance(model, V, gamma))
    return Backup(Q, best, choice)


# ----------------------------------------------------------------------------- value iteration

@dataclass(frozen=True, eq=False)
class ValueIterationResult:
    """Result of :func:`value_iteration`.

    Attributes
    ----------
    V : ndarray, shape (S,)
        The last iterate :math:`V_{k+1} = T V_k`.
    policy : ndarray of int, shape (S,)
        Greedy with respect to ``V`` (lowest index among ties).
    iterations : int
        k + 1, the number of Bellman backups applied to the starting vector.
    error_bound : float
        A guaranteed bound on :math:`\\|V^* - V^{\\pi}\\|_\\infty` for the returned policy,
        :math:`2 \\gamma \\|V_{k+1} - V_k\\|_\\infty / (1 - \\gamma)`; below ``epsilon`` when ``converged``.
    value_error_bound : float
        A guaranteed bound on :math:`\\|V^* - V\\|_\\infty`, half of ``error_bound``.
    converged : bool
        Whether the stopping rule was met within ``max_iter`` backups.
    value : float
        ``mu @ V``.
    """

    V: np.ndarray
    policy: np.ndarray
    iterations: int
    error_bound: float
    value_error_bound: float
    converged: bool
    value: float


def value_iteration(mdp: FiniteMDP, gamma: float, epsilon: float = 1e-8, max_iter: int | None = None,
                    V0=None) -> ValueIterationResult:
    """Value iteration :math:`V_{k+1} = T V_k` with an epsilon-optimality stopping rule (Chapter 7).

    The iteration stops at the first k with
    :math:`\\|V_{k+1} - V_k\\|_\\infty < \\varepsilon (1 - \\gamma) / (2 \\gamma)`.  Why this works: T and
    the operator :math:`T^\\pi` of the greedy policy are :math:`\\gamma`-contractions and agree at
    :math:`V_{k+1}`, so both :math:`\\|V^* - V_{k+1}\\|` and :math:`\\|V^\\pi - V_{k+1}\\|` are at most
    :math:`\\|T V_{k+1} - V_{k+1}\\| / (1 - \\gamma) \\le \\gamma \\|V_{k+1} - V_k\\| / (1 - \\gamma)`;
    their sum bounds :math:`\\|V^* - V^\\pi\\|` by
    :math:`2 \\gamma \\|V_{k+1} - V_k\\| / (1 - \\gamma) < \\varepsilon`.
    The bound holds at every k, so it is reported even when ``max_iter`` stops the loop first.

    Parameters
    ----------
    mdp : FiniteMDP
        A stationary MDP (the horizon is ignored).
    gamma : float
        Discount factor in [0, 1); with gamma = 0 one backup is exact.
    epsilon : float
        Target suboptimality of the returned policy (> 0).
    max_iter : int, optional
        Largest number of backups.  By default, the count after which the contraction guarantees the
        stopping rule, :math:`1 + \\log(\\text{threshold} / \\|V_1 - V_0\\|) / \\log \\gamma`, plus 10.  In
        floating point an ``epsilon`` too small for the scale of the values may never be reached: the
        result then has ``converged=False`` and its (still valid) bound.
    V0 : array_like, shape (S,), optional
        Starting vector, zero by default.

    Returns
    -------
    ValueIterationResult
    """
    gamma = _check_gamma(gamma)
    epsilon = _check_epsilon(epsilon)
    limit = None if max_iter is None else _check_max_iter(max_iter)
    model = stationary_model(mdp)
    S = model.r.shape[0]
    V = np.zeros(S) if V0 is None else _check_vector(V0, S, "V0").copy()
    threshold = math.inf if gamma == 0 else epsilon * (1 - gamma) / (2 * gamma)
    k = 0
    while True:
        V_new = _lookahead(model, V, gamma).max(axis=1)
        delta = float(np.abs(V_new - V).max())
        V, k = V_new, k + 1
        if delta < threshold:
            break
        if limit is None:  # first pass: delta_k <= gamma^(k-1) delta_1 bounds the remaining work
            limit = 1 + int(math.ceil(math.log(threshold / delta) / math.log(gamma))) + 10
        if k >= limit:
            break
    _, policy = _greedy(_lookahead(model, V, gamma), _tie_tolerance(model, V, gamma))
    bound = gamma * delta / (1 - gamma)
    for arr in (V, policy):
        arr.flags.writeable = False
    return ValueIterationResult(V=V, policy=policy, iterations=k, error_bound=2 * bound,
                                value_error_bound=bound, converged=delta < threshold,
                                value=float(mdp.mu @ V))


# ----------------------------------------------------------------------------- policy iteration

@dataclass(frozen=True, eq=False)
class PolicyIterationResult:
    """Result of :func:`policy_iteration`.

    Attributes
    ----------
    policy : ndarray of int, shape (S,)
        An optimal stationary deterministic policy, the lowest-index greedy policy of ``V``.
    V : ndarray, shape (S,)
        Its exact value, the optimal value :math:`V^*_\\gamma`.
    Q : ndarray, shape (S, A)
        :math:`Q^* = r + \\gamma P V^*`, ``-inf`` on forbidden actions.
    improvements : int
        Number of improvement steps that changed the policy.
    value : float
        ``mu @ V``.
    """

    policy: np.ndarray
    V: np.ndarray
    Q: np.ndarray
    improvements: int
    value: float


def policy_iteration(mdp: FiniteMDP, gamma: float, policy0=None,
                     max_iter: int = 10_000) -> PolicyIterationResult:
    """Howard's policy iteration: exact evaluation, then greedy improvement, until no change.

    An improvement step switches the action of a state only when another action beats the current
    one by more than the tie tolerance (so that the loop cannot cycle among tied actions); each
    step then increases the value and the loop ends after finitely many steps with an optimal
    policy.  The returned policy is finally replaced by the lowest-index greedy policy of the
    optimal value, which is optimal as well, so the result does not depend on ``policy0``
    (ties as in :func:`course.dp.backward_induction`).

    Parameters
    ----------
    mdp : FiniteMDP
        A stationary MDP (the horizon is ignored).
    gamma : float
        Discount factor in [0, 1).
    policy0 : array_like of int, shape (S,), optional
        Starting policy; by default the greedy policy of the immediate reward.
    max_iter : int
        Largest number of improvement steps.

    Returns
    -------
    PolicyIterationResult

    Raises
    ------
    ValueError
        For gamma outside [0, 1), a time-dependent MDP or a bad starting policy.
    RuntimeError
        If the policy still changes after ``max_iter`` improvements (not expected to happen).
    """
    gamma = _check_gamma(gamma)
    max_iter = _check_max_iter(max_iter, minimum=0)
    model = stationary_model(mdp)
    S = model.r.shape[0]
    if policy0 is None:
        _, policy = _greedy(_masked_rewards(model), _tie_tolerance(model, np.zeros(S), gamma))
    else:
        policy = np.asarray(policy0)
        if policy.shape != (S,) or not np.issubdtype(policy.dtype, np.integer):
            raise ValueError(f"policy0 must be an int array of shape ({S},), "
                             f"got {policy.dtype} {policy.shape}")
        stationary_policy(mdp, policy)  # validates range and admissibility
        policy = policy.astype(np.int64)
    states = np.arange(S)
    for improvements in range(max_iter + 1):
        V = policy_evaluation(mdp, policy, gamma)
        Q = _lookahead(model, V, gamma)
        tol = _tie_tolerance(model, V, gamma)
        best, greedy = _greedy(Q, tol)
        better = best > Q[states, policy] + tol
        if not better.any():
            break
        if improvements == max_iter:
            raise RuntimeError(f"policy iteration did not stabilize after max_iter={max_iter} improvements")
        # switch to a maximizer, which beats the current action by more than tol
        policy = np.where(better, np.argmax(Q, axis=1), policy)
    if not np.array_equal(greedy, policy):   # the same value, with the lowest-index actions
        policy = greedy
        V = policy_evaluation(mdp, policy, gamma)
        Q = _lookahead(model, V, gamma)
    for arr in (policy, V, Q):
        arr.flags.writeable = False
    return PolicyIterationResult(policy=policy, V=V, Q=Q, improvements=improvements, value=float(mdp.mu @ V))
