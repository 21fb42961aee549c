"""The average-reward criterion on a stationary MDP (Chapter 8).

The *gain* of a stationary policy :math:`\\pi` from a state s is the long-run reward per step,

.. math:: g^\\pi(s) = \\lim_{H \\to \\infty} \\frac1H E^\\pi_s\\Big[\\sum_{t=0}^{H-1} r(S_t, A_t)\\Big]
          = (P^* r^\\pi)(s),

where :math:`P^* = \\lim_H \\frac1H \\sum_{t<H} (P^\\pi)^t` is the Cesaro limit of the chain of
Proposition 1.15 (i) (:func:`limit_matrix`).  The limit always exists on a finite chain; each of its
rows is a mixture of the stationary laws of the recurrent classes, weighted by the probabilities of
ending up in them.

When the chain is *unichain* (a single recurrent class, plus possibly transient states), the
stationary law :math:`\\lambda` is unique, the gain is the same number :math:`g = \\lambda \\cdot r^\\pi` from
every start, and together with a *bias* h it solves the Poisson equation

.. math:: h + g \\mathbf 1 = r^\\pi + P^\\pi h,

whose solutions are ``h + c 1`` for a constant c.  Two normalizations are offered by
:func:`gain_and_bias`: :math:`\\lambda \\cdot h = 0` (the bias proper: the limit of
:math:`V^\\pi_\\gamma - g / (1 - \\gamma)` as :math:`\\gamma \\to 1`) and :math:`h(s_0) = 0` (relative
values).  A multichain policy has no constant gain: :func:`gain_and_bias` and
:func:`stationary_distribution` then raise a ``ValueError``, while :func:`gain_vector` and
:func:`average_reward_of` still answer.

The optimal gain is computed by :func:`relative_value_iteration`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import NamedTuple

import numpy as np

from .discounted import (_check_epsilon, _check_max_iter, _greedy, _lookahead, _tie_tolerance, induced_chain,
                         stationary_model)
from .mdp import FiniteMDP

__all__ = ["recurrent_classes", "is_unichain", "limit_matrix", "stationary_distribution", "gain_vector",
           "average_reward_of", "PoissonSolution", "gain_and_bias", "RelativeValueIterationResult",
           "relative_value_iteration"]


# ----------------------------------------------------------------------------- structure of a chain

def _reachability(P_pi: np.ndarray) -> np.ndarray:
    """reach[i, j]: j can be reached from i in zero or more steps of positive probability."""
    S = P_pi.shape[0]
    reach = (P_pi > 0) | np.eye(S, dtype=bool)
    for _ in range(max(1, math.ceil(math.log2(S)) + 1)):   # each squaring doubles the path length
        longer = (reach.astype(np.float64) @ reach.astype(np.float64)) > 0
        if np.array_equal(longer, reach):
            break
        reach = longer
    return reach


def _chain_classes(P_pi: np.ndarray) -> list[np.ndarray]:
    """Recurrent (closed communicating) classes, sorted by their smallest state."""
    reach = _reachability(P_pi)
    # i is recurrent iff every state reachable from i leads back to i
    recurrent = ~np.any(reach & ~reach.T, axis=1)
    label = np.argmax(reach & reach.T, axis=1)               # smallest state of the class of i
    return [np.flatnonzero(recurrent & (label == c)) for c in np.unique(label[recurrent])]


def _describe(classes: list[np.ndarray]) -> str:
    shown = "; ".join(str(c.tolist()) if c.size <= 8 else f"[{c[0]}, ..., {c[-1]}] ({c.size} states)"
                      for c in classes[:4])
    return shown + ("; ..." if len(classes) > 4 else "")


def _require_unichain(classes: list[np.ndarray]) -> None:
    if len(classes) > 1:
        raise ValueError(f"the policy induces a multichain Markov chain with {len(classes)} recurrent "
                         f"classes (states {_describe(classes)}): its gain depends on the start state and "
                         f"the Poisson equation with a constant gain has no solution; use gain_vector or "
                         f"average_reward_of")


def _irreducible_stationary(P_C: np.ndarray) -> np.ndarray:
    """The stationary law of an irreducible stochastic matrix: lambda (I - P) = 0, sum = 1."""
    n = P_C.shape[0]
    system = np.eye(n) - P_C.T
    system[-1] = 1.0                 # one balance equation is redundant: replace it by the normalization
    rhs = np.zeros(n)
    rhs[-1] = 1.0
    law = np.clip(np.linalg.solve(system, rhs), 0.0, None)
    return law / law.sum()


def _stationary_laws(P_pi: np.ndarray, classes: list[np.ndarray]) -> np.ndarray:
    """One stationary law per recurrent class, shape (n_classes, S)."""
    laws = np.zeros((len(classes), P_pi.shape[0]))
    for k, c in enumerate(classes):   # a loop over classes, not over states
        laws[k, c] = _irreducible_stationary(P_pi[np.ix_(c, c)])
    return laws


def _limit(P_pi: np.ndarray, classes: list[np.ndarray]) -> np.ndarray:
    """Cesaro limit P*: recurrent rows from the class laws, transient rows by absorption."""
    S = P_pi.shape[0]
    laws = _stationary_laws(P_pi, classes)
    limit = np.zeros((S, S))
    recurrent = np.zeros(S, dtype=bool)
    for k, c in enumerate(classes):
        limit[c] = laws[k]
        recurrent[c] = True
    T = np.flatnonzero(~recurrent)
    if T.size:
        # P* = P P* on the transient rows: (I - P_TT) P*_T = P_TR P*_R, and I - P_TT is invertible
        R = np.flatnonzero(recurrent)
        system = np.eye(T.size) - P_pi[np.ix_(T, T)]
        limit[T] = np.linalg.solve(system, P_pi[np.ix_(T, R)] @ limit[R])
    return limit


def recurrent_classes(mdp: FiniteMDP, policy) -> list[np.ndarray]:
    """The recurrent classes of the chain of a stationary policy.

    A class is found from the support of :math:`P^\\pi` (entries > 0), so the answer is exact
    whatever the size of the positive probabilities.

    Parameters
    ----------
    mdp : FiniteMDP
        A stationary MDP.
    policy : array_like, shape (S,) int or (S, A) float

    Returns
    -------
    list of ndarray of int
        The states of each closed communicating class, sorted, the classes ordered by their
        smallest state; the states in none of them are transient.
    """
    return _chain_classes(induced_chain(mdp, policy)[0])


def is_unichain(mdp: FiniteMDP, policy) -> bool:
    """Whether the chain of ``policy`` has a single recurrent class (transient states allowed)."""
    return len(recurrent_classes(mdp, policy)) == 1


def limit_matrix(mdp: FiniteMDP, policy) -> np.ndarray:
    """Cesaro limit :math:`P^* = \\lim_H \\frac1H \\sum_{t<H} (P^\\pi)^t` of the chain of ``policy``.

    Returns
    -------
    ndarray, shape (S, S)
        Row s is the long-run law of the state from s, for unichain and multichain policies alike.
    """
    P_pi = induced_chain(mdp, policy)[0]
    return _limit(P_pi, _chain_classes(P_pi))


def stationary_distribution(mdp: FiniteMDP, policy) -> np.ndarray:
    """The unique stationary law :math:`\\lambda = \\lambda P^\\pi` of a unichain policy.

    Returns
    -------
    ndarray, shape (S,)
        Zero on the transient states.

    Raises
    ------
    ValueError
        If the chain has several recurrent classes (the stationary law is then not unique; the
        rows of :func:`limit_matrix` give the long-run law from each start).
    """
    P_pi = induced_chain(mdp, policy)[0]
    classes = _chain_classes(P_pi)
    _require_unichain(classes)
    return _stationary_laws(P_pi, classes)[0]


def gain_vector(mdp: FiniteMDP, policy) -> np.ndarray:
    """Gain of a stationary policy from every start, :math:`g^\\pi = P^* r^\\pi`, shape (S,).

    Constant for a unichain policy; for a multichain one, the mixture of the class gains.
    """
    P_pi, r_pi = induced_chain(mdp, policy)
    return _limit(P_pi, _chain_classes(P_pi)) @ r_pi


def average_reward_of(mdp: FiniteMDP, policy, state: int | None = None) -> float:
    """Long-run average reward of a stationary policy, from ``mdp.mu`` or from ``state``.

    Parameters
    ----------
    mdp : FiniteMDP
        A stationary MDP.
    policy : array_like, shape (S,) int or (S, A) float
    state : int, optional
        Start state; the initial law ``mdp.mu`` when omitted.

    Returns
    -------
    float
        ``mu @ gain_vector(mdp, policy)`` (or its entry ``state``); valid for multichain policies too.
    """
    g = gain_vector(mdp, policy)
    if state is None:
        return float(mdp.mu @ g)
    return float(g[_check_state(state, mdp.n_states, "state")])


def _check_state(state, S: int, what: str) -> int:
    if not isinstance(state, (int, np.integer)) or not 0 <= state < S:
        raise ValueError(f"{what} must be a state index in 0..{S - 1}, got {state!r}")
    return int(state)


# ----------------------------------------------------------------------------- Poisson equation

class PoissonSolution(NamedTuple):
    """Gain and bias of a unichain policy; unpacks as ``gain, bias``.

    Attributes
    ----------
    gain : float
        g, the average reward per step (the same from every start).
    bias : ndarray, shape (S,)
        h, a solution of ``h + g = r_pi + P_pi h`` with the chosen normalization.
    """

    gain: float
    bias: np.ndarray


def gain_and_bias(mdp: FiniteMDP, policy, reference_state: int | None = None) -> PoissonSolution:
    """Solve the Poisson equation :math:`h + g \\mathbf 1 = r^\\pi + P^\\pi h` of a unichain policy.

    The S equations and one normalization form a nonsingular linear system in (h, g): on a unichain
    chain the only solutions of the homogeneous equation are the constants.

    Parameters
    ----------
    mdp : FiniteMDP
        A stationary MDP.
    policy : array_like, shape (S,) int or (S, A) float
    reference_state : int, optional
        If given, normalize by ``h[reference_state] = 0`` (relative values).  By default the bias
        is normalized by ``stationary_distribution @ h = 0``, which makes it the limit of
        :math:`V^\\pi_\\gamma - g / (1 - \\gamma)` as gamma tends to 1.

    Returns
    -------
    PoissonSolution
        ``gain`` (float) and ``bias`` (S,).

    Raises
    ------
    ValueError
        For a multichain policy (the recurrent classes are named), a time-dependent MDP, a bad
        policy or reference state.
    """
    P_pi, r_pi = induced_chain(mdp, policy)
    S = P_pi.shape[0]
    classes = _chain_classes(P_pi)
    _require_unichain(classes)
    if reference_state is None:
        s0 = int(classes[0][0])          # any state works; the stationary normalization comes after
    else:
        s0 = _check_state(reference_state, S, "reference_state")
    system = np.zeros((S + 1, S + 1))
    system[:S, :S] = np.eye(S) - P_pi
    system[:S, S] = 1.0
    system[S, s0] = 1.0
    solution = np.linalg.solve(system, np.append(r_pi, 0.0))
    h, g = solution[:S], float(solution[S])
    if reference_state is None:
        h = h - _stationary_laws(P_pi, classes)[0] @ h
    return PoissonSolution(g, h)


# ----------------------------------------------------------------------------- relative value iteration

@dataclass(frozen=True, eq=False)
class RelativeValueIterationResult:
    """Result of :func:`relative_value_iteration`.

    Attributes
    ----------
    gain : float
        Estimate of the optimal gain :math:`g^*`, the middle of ``gain_bounds``.
    gain_bounds : tuple of float
        ``(lower, upper)``, the minimum and maximum of :math:`T h - h` at the last iterate: they
        bracket :math:`g^*` (from every start) and ``lower`` is at most the gain of ``policy``.
    bias : ndarray, shape (S,)
        Approximate solution of the optimality equation :math:`h + g^* = \\max_a r + P h`, with
        ``bias[reference_state] = 0`` (in the units of the original, untransformed model).
    policy : ndarray of int, shape (S,)
        Greedy with respect to ``bias`` (lowest index among ties); its gain is within
        ``upper - lower`` of the optimum.
    iterations : int
        Number of backups.
    converged : bool
        Whether ``upper - lower < epsilon`` was reached within ``max_iter`` backups.
    aperiodicity : float
        The self-loop weight tau of the transform that was used.
    """

    gain: float
    gain_bounds: tuple[float, float]
    bias: np.ndarray
    policy: np.ndarray
    iterations: int
    converged: bool
    aperiodicity: float


def relative_value_iteration(mdp: FiniteMDP, epsilon: float = 1e-8, reference_state: int = 0,
                             aperiodicity: float = 0.5,
                             max_iter: int = 100_000) -> RelativeValueIterationResult:
    """Optimal gain, a bias and a gain-optimal policy by relative value iteration (Chapter 8).

    The iteration is :math:`h_{k+1} = T h_k - (T h_k)(s_0)` with the average-reward Bellman operator
    :math:`(T h)(s) = \\max_{a} r(s, a) + \\sum_{s'} P(s'|s, a) h(s')`; subtracting the value at the
    reference state keeps the iterates bounded while :math:`T^k h / k \\to g^*`.  For any h,
    :math:`\\min (T h - h) \\le g^* \\le \\max (T h - h)`, and a policy greedy for h has a gain of at
    least :math:`\\min (T h - h)`: the loop stops when this span is below ``epsilon``.

    *Aperiodicity transform.*  A periodic chain makes the iterates oscillate forever (two states
    swapped at every step, for instance).  The iteration therefore runs on the transformed model
    :math:`\\tilde P = \\tau I + (1 - \\tau) P` with the same rewards, in which every state keeps its
    place with probability at least tau, so that every chain is aperiodic.  The transform changes
    neither the gain of any policy nor the greedy policies, and divides the bias by
    :math:`1 - \\tau`; the returned bias is multiplied back.  ``aperiodicity=0`` runs on the original
    model.

    Convergence needs an optimal gain that does not depend on the start (unichain or communicating
    models, for instance).  Otherwise the span does not vanish, ``converged`` is False, and the
    bounds stay valid.

    Parameters
    ----------
    mdp : FiniteMDP
        A stationary MDP (the horizon is ignored).
    epsilon : float
        Target width of the gain bracket (> 0).
    reference_state : int
        s_0, where the bias is pinned to 0.
    aperiodicity : float
        tau in [0, 1).
    max_iter : int
        Largest number of backups.

    Returns
    -------
    RelativeValueIterationResult
    """
    model = stationary_model(mdp)
    S = model.r.shape[0]
    s0 = _check_state(reference_state, S, "reference_state")
    tau = float(aperiodicity)
    if not 0.0 <= tau < 1.0:
        raise ValueError(f"aperiodicity (the self-loop weight tau) must be in [0, 1), got {aperiodicity!r}")
    epsilon = _check_epsilon(epsilon)
    max_iter = _check_max_iter(max_iter)
    h = np.zeros(S)
    for k in range(1, max_iter + 1):
        # transformed backup: r + (1 - tau) P h + tau h(s); the last term does not depend on a
        Th = _lookahead(model, h, 1.0 - tau).max(axis=1) + tau * h
        diff = Th - h
        lower, upper = float(diff.min()), float(diff.max())
        if upper - lower < epsilon:
            break
        h = Th - Th[s0]
    # greedy for the transformed model, whose Q differs from r + (1 - tau) P h by tau h(s) only
    _, policy = _greedy(_lookahead(model, h, 1.0 - tau), _tie_tolerance(model, h, 1.0 - tau))
    bias = (1.0 - tau) * h
    for arr in (bias, policy):
        arr.flags.writeable = False
    return RelativeValueIterationResult(gain=0.5 * (lower + upper), gain_bounds=(lower, upper), bias=bias,
                                        policy=policy, iterations=k, converged=upper - lower < epsilon,
                                        aperiodicity=tau)
