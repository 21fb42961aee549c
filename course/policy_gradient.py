"""Policy gradient for finite-horizon MDPs with a tabular softmax policy (Chapter 12).

The policy has one parameter per (time, state, action), time being 0-based:

.. math::

    \\pi_{\\theta,t}(a \\mid s) = \\frac{\\exp \\theta[t, s, a]}{\\sum_{b \\in A_t(s)} \\exp \\theta[t, s, b]}
    \\quad (a \\in A_t(s)),

and a forbidden action (Remark 1.11 (i)) has probability 0 whatever its parameter.  The derivative
of :math:`\\log \\pi_{\\theta,t}(a \\mid s)` with respect to :math:`\\theta[t, s, :]` is the vector
:math:`e_a - \\pi_{\\theta,t}(\\cdot \\mid s)`, the *score*; it vanishes on the other rows.  Since only
the policy depends on :math:`\\theta` in the product formula (1.1) of Theorem 1.14, the score of a
whole trajectory is the sum of the scores of its H decisions.

Two ways to get the gradient of :math:`J(\\theta) = E^{\\pi_\\theta}_\\mu[W_H]` are given.

* **Exact** (:func:`exact_gradient`): the policy gradient theorem in finite horizon reads

  .. math::

      \\frac{\\partial J}{\\partial \\theta[t, s, a]} = d_t(s)\\, \\pi_{\\theta,t}(a \\mid s)\\,
      \\big(Q_t(s, a) - V_t(s)\\big),

  with :math:`d_t` the law of :math:`S_t` (Exercise 1.4) and :math:`Q_t, V_t` the values of the
  policy.  The same computation on the pair (state, reward collected so far) gives the gradient of
  :math:`E[u(W_H)]` for any utility u (:func:`expected_utility_gradient`), hence of the CVaR.
* **Monte Carlo** (:func:`reinforce_gradient`): REINFORCE averages, over simulated trajectories,
  the score of each decision times the reward collected from that decision on, minus a baseline
  that does not depend on the action taken (none, the exact value :math:`V_t(S_t)`, or the mean
  of the other trajectories of the batch).  Each choice gives an unbiased estimate; a good
  baseline lowers its variance.

For the conditional value at risk of gains, the Rockafellar-Uryasev formula
:math:`\\mathrm{CVaR}_\\alpha(W) = \\max_c \\{c - E[(c - W)^+]/\\alpha\\}` is maximized at the value at
risk q, so that, where the level alpha is not a value of the CDF of W,

.. math::

    \\nabla_\\theta \\mathrm{CVaR}_\\alpha(W) = \\frac1\\alpha
        E\\big[(W - q)\\, 1\\{W \\le q\\}\\, \\nabla_\\theta \\log p_\\theta(\\text{trajectory})\\big].

:func:`cvar_gradient` estimates it from samples (with the sample value at risk) and
:func:`exact_cvar_gradient` computes it from the exact law of the return.

:func:`gradient_ascent` runs one ascent; :func:`gradient_ascent_runs` runs several at once
(other step sizes, seeds, baselines or levels), vectorized over the runs, each with the same
random numbers and the same result as its single run: an interactive figure that shows many
runs computes them in one call.
"""

from __future__ import annotations

import numbers
from dataclasses import dataclass
from typing import Callable

import numpy as np

from .checks import as_generator
from .distribution import Distribution, merge_close_values
from .dp import evaluate
from .kernels import kernel_rows
from .laws import return_distribution
from .mdp import FiniteMDP
from .simulate import RowSampler, inverse_cdf_table, sample_rows, simulate

__all__ = ["softmax_policy", "policy_value", "policy_cvar", "exact_gradient", "expected_utility_gradient",
           "exact_cvar_gradient", "GradientEstimate", "reinforce_gradient", "cvar_gradient",
           "AscentResult", "gradient_ascent", "AscentRuns", "gradient_ascent_runs", "BASELINES", "ESTIMATORS",
           "MAX_EXACT_ENTRIES"]

#: Baselines accepted by :func:`reinforce_gradient` (an (H, S) or (H+1, S) array is accepted too).
BASELINES = ("none", "value", "mean")

#: Gradient estimators accepted by :func:`gradient_ascent` (a callable is accepted too).
ESTIMATORS = ("exact", "reinforce", "cvar", "cvar_exact")

#: Largest (S, A, S, K) temporary of :func:`expected_utility_gradient`, K being the number of
#: distinct sums of rewards at one time.
MAX_EXACT_ENTRIES = 20_000_000


# ---------------------------------------------------------------------------- validation

def _check_theta(mdp: FiniteMDP, theta) -> np.ndarray:
    H, S, A = mdp.horizon, mdp.n_states, mdp.n_actions
    try:
        theta = np.asarray(theta, dtype=np.float64)
    except (TypeError, ValueError):
        raise ValueError("theta must be a numeric array of shape (H, S, A)") from None
    if theta.shape != (H, S, A):
        raise ValueError(f"theta must have shape (H, S, A) = ({H}, {S}, {A}), got {theta.shape}")
    if not np.all(np.isfinite(theta)):
        raise ValueError("theta must hold finite numbers")
    return theta


def _check_alpha(alpha) -> float:
    if isinstance(alpha, bool) or not isinstance(alpha, (numbers.Real, np.floating, np.integer)) \
            or not 0.0 < float(alpha) <= 1.0:
        raise ValueError(f"alpha must be a level in (0, 1], got {alpha!r}")
    return float(alpha)


def _check_count(n, what: str = "n", minimum: int = 1) -> int:
    if isinstance(n, bool) or not isinstance(n, (numbers.Integral, np.integer)) or n < minimum:
        raise ValueError(f"{what} must be an integer >= {minimum}, got {n!r}")
    return int(n)


# ---------------------------------------------------------------------------- the policy

def softmax_policy(theta, allowed=None) -> np.ndarray:
    """The softmax policy :math:`\\pi_{\\theta,t}(a|s) \\propto \\exp\\theta[t, s, a]` on admissible actions.

    Parameters
    ----------
    theta : array_like, shape (H, S, A)
        Finite parameters; the entries of forbidden actions are ignored.
    allowed : array_like of bool, shape (H, S, A) or (S, A), optional
        Admissible actions (``mdp.allowed``); by default every action is allowed.

    Returns
    -------
    ndarray, shape (H, S, A)
        Rows sum to 1, forbidden actions get probability 0.  The largest parameter of each
        row is subtracted before exponentiating, so large parameters do not overflow.

    Raises
    ------
    ValueError
        On a non-finite or badly shaped ``theta``, or a mask that does not match it or leaves a
        state without admissible action.
    """
    try:
        theta = np.asarray(theta, dtype=np.float64)
    except (TypeError, ValueError):
        raise ValueError("theta must be a numeric array of shape (H, S, A)") from None
    if theta.ndim != 3:
        raise ValueError(f"theta must have shape (H, S, A), got {theta.shape}")
    if not np.all(np.isfinite(theta)):
        raise ValueError("theta must hold finite numbers")
    if allowed is None:
        mask = np.ones(theta.shape, dtype=bool)
    else:
        mask = np.asarray(allowed)
        if mask.dtype != bool:
            raise ValueError(f"allowed must be a boolean mask, got dtype {mask.dtype}")
        if mask.shape == theta.shape[1:]:
            mask = np.broadcast_to(mask, theta.shape)
        if mask.shape != theta.shape:
            raise ValueError(f"allowed must have shape {theta.shape} or {theta.shape[1:]}, got {mask.shape}")
        if not mask.any(axis=-1).all():
            t, s = (int(i) for i in np.argwhere(~mask.any(axis=-1))[0])
            raise ValueError(f"state {s} has no admissible action at t={t}")
    z = np.where(mask, theta, -np.inf)
    z = z - z.max(axis=-1, keepdims=True)
    e = np.exp(z)
    return e / e.sum(axis=-1, keepdims=True)


def _policy(mdp: FiniteMDP, theta) -> np.ndarray:
    return softmax_policy(_check_theta(mdp, theta), mdp.allowed)


def policy_value(mdp: FiniteMDP, theta) -> float:
    """:math:`J(\\theta) = E_\\mu[W_H]` of the softmax policy, by :func:`course.dp.evaluate`."""
    return float(mdp.mu @ evaluate(mdp, _policy(mdp, theta))[0])


def policy_cvar(mdp: FiniteMDP, theta, alpha) -> float:
    """:math:`\\mathrm{CVaR}_\\alpha(W_H)` of the softmax policy, from the exact law of the return."""
    alpha = _check_alpha(alpha)
    return float(return_distribution(mdp, _policy(mdp, theta)).cvar(alpha))


# ---------------------------------------------------------------------------- exact gradients

def exact_gradient(mdp: FiniteMDP, theta) -> np.ndarray:
    """Gradient of :math:`J(\\theta) = E_\\mu^{\\pi_\\theta}[W_H]` by the policy gradient theorem.

    ``grad[t, s, a] = d_t(s) pi_t(a|s) (Q_t(s, a) - V_t(s))`` where ``d_t(s) pi_t(a|s)`` is the
    occupation measure of :func:`course.dp.occupation_measures` and ``Q_t = r_t + P_t V_{t+1}``.

    Parameters
    ----------
    mdp : FiniteMDP
    theta : array_like, shape (H, S, A)

    Returns
    -------
    ndarray, shape (H, S, A)
        0-based t; zero on forbidden actions and on states of probability zero.
    """
    pi = _policy(mdp, theta)[None]                     # the case R = 1 of the runs' gradient
    return _exact_gradient_runs(mdp, pi, _evaluate_runs(mdp, pi))[0]


def expected_utility_gradient(mdp: FiniteMDP, theta, utility: Callable[[np.ndarray], np.ndarray]) -> np.ndarray:
    """Exact gradient of :math:`E_\\mu^{\\pi_\\theta}[u(W_H)]` for a utility u of the return.

    The reward collected so far, :math:`C_t = R_0 + \\dots + R_{t-1}`, makes the problem Markov
    again (as in Exercise 1.5): with :math:`U_t(s, c) = E[u(c + W_{t:H}) \\mid S_t = s]` and
    :math:`Q^u_t(s, a, c)` the same quantity after action a, the policy gradient theorem on the
    pairs (s, c) gives

    .. math::

        \\frac{\\partial}{\\partial\\theta[t, s, a]} E[u(W_H)] = \\sum_c P(S_t = s, C_t = c)\\,
            \\pi_t(a|s)\\,\\big(Q^u_t(s, a, c) - U_t(s, c)\\big).

    The laws of (S_t, C_t) are computed forward on the distinct partial sums of rewards (merged
    within ``MERGE_RTOL``, as for return laws), then U and Q^u backward.  With u the identity
    this is :func:`exact_gradient`.

    Parameters
    ----------
    mdp : FiniteMDP
    theta : array_like, shape (H, S, A)
    utility : callable
        Vectorized ``u(w)``: an array of returns (K,) to finite values (K,).

    Returns
    -------
    ndarray, shape (H, S, A)

    Raises
    ------
    ValueError
        When ``utility`` does not return finite values of the right shape, or when the number of
        distinct partial sums makes a temporary exceed ``MAX_EXACT_ENTRIES`` entries (a small MDP
        is needed: use :func:`cvar_gradient` or :func:`reinforce_gradient` otherwise).
    """
    pi = _policy(mdp, theta)
    if not callable(utility):
        raise ValueError("utility must be a callable mapping an array of returns to an array")
    H, S, A = mdp.horizon, mdp.n_states, mdp.n_actions
    lattice, support = _partial_sums(mdp)
    mass = mdp.mu[:, None].copy()                       # P(S_t = s, C_t = support[k]), (S, K)
    masses = []
    for t, (succ, P_t, col, target, K_next) in enumerate(lattice):
        flow = (pi[t][:, :, None] * P_t)[..., None] * mass[:, None, None, :]       # (S, A, L, K)
        mass_next = np.bincount(target.ravel(), weights=flow.ravel(), minlength=S * K_next)
        masses.append(mass)
        mass = mass_next.reshape(S, K_next)
    try:
        final = np.asarray(utility(support.copy()), dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise ValueError(f"utility failed on an array of returns: {exc}") from None
    if final.shape != support.shape or not np.all(np.isfinite(final)):
        raise ValueError(f"utility must map an array of shape {support.shape} to finite values of the "
                         f"same shape, got shape {final.shape}")
    U = np.broadcast_to(final, (S, support.size))
    grad = np.empty((H, S, A))
    for t in range(H - 1, -1, -1):
        succ, P_t, col = lattice[t][:3]
        Q = np.einsum("xas,xask->xak", P_t, U[np.asarray(succ)[..., None], col])  # (S, A, K)
        U_t = np.einsum("xa,xak->xk", pi[t], Q)
        grad[t] = pi[t] * np.einsum("xk,xak->xa", masses[t], Q - U_t[:, None, :])
        U = U_t
    return grad


def _partial_sums(mdp: FiniteMDP, runs: int = 1):
    """What :func:`expected_utility_gradient` computes before the policy enters: the supports.

    Returns ``(lattice, support)``: ``lattice[t] = (succ, P_t, col, target, K_next)`` with the
    kernel's rows ``succ, P_t`` (S, A, L) (:func:`course.kernels.kernel_rows`), the index
    ``col[s, a, l, k]`` in the support of :math:`C_{t+1}` of ``support_t[k] + r_t(s, a, succ)``,
    the flat index ``target = succ * K_next + col`` of the pair (next state, next partial sum) and
    the size ``K_next`` of that support; ``support`` is the support of :math:`C_H = W_H`.  None
    of it depends on the policy, so that several policies can share it.

    Raises ValueError when a temporary of ``runs`` policies would exceed ``MAX_EXACT_ENTRIES``.
    """
    support = np.zeros(1)
    lattice = []
    for t in range(mdp.horizon):
        K = support.size
        # the kernel as rows (S, A, L) of next states: L = S on a dense MDP, its successor
        # lists on a sparse one (course.kernels.kernel_rows)
        succ, P_t, r_t = kernel_rows(mdp, t)
        if runs * P_t.size * K > MAX_EXACT_ENTRIES:
            raise ValueError(f"too many distinct partial sums of rewards ({K} at t={t}) for the exact "
                             f"gradient" + (f" of {runs} policies at once" if runs > 1 else "")
                             + "; use a sampled estimator" + (" or fewer runs" if runs > 1 else ""))
        valid = mdp.allowed[t][:, :, None] & (P_t > 0)   # transitions that can happen, (S, A, L)
        sums = np.asarray(r_t)[valid][:, None] + support[None, :]
        support_next, index = merge_close_values(sums.ravel())
        col = np.zeros(P_t.shape + (K,), dtype=np.int64)
        col[valid] = index.reshape(-1, K)
        target = np.asarray(succ)[..., None] * support_next.size + col
        lattice.append((succ, P_t, col, target, support_next.size))
        support = support_next
    return lattice, support


def exact_cvar_gradient(mdp: FiniteMDP, theta, alpha) -> np.ndarray:
    """Exact gradient of :math:`\\mathrm{CVaR}_\\alpha(W_H)` of the softmax policy.

    With q the value at risk of the exact law (:func:`course.laws.return_distribution`), it is
    :math:`\\frac1\\alpha \\nabla E[\\min(W - q, 0)]` with q held fixed, computed by
    :func:`expected_utility_gradient`.  This is the derivative of the CVaR wherever alpha is not a
    value of the CDF of W (the CVaR is then smooth in theta); at such a level the CVaR has a kink
    and this is one of its one-sided derivatives.

    Parameters
    ----------
    mdp : FiniteMDP
    theta : array_like, shape (H, S, A)
    alpha : float in (0, 1]

    Returns
    -------
    ndarray, shape (H, S, A)
    """
    alpha = _check_alpha(alpha)
    q = float(return_distribution(mdp, _policy(mdp, theta)).value_at_risk(alpha))
    return expected_utility_gradient(mdp, theta, lambda w: np.minimum(w - q, 0.0)) / alpha


# ---------------------------------------------------------------------------- Monte Carlo

@dataclass(frozen=True)
class GradientEstimate:
    """A Monte Carlo gradient estimate.

    Attributes
    ----------
    gradient : ndarray, shape (H, S, A)
        The average of the per-trajectory estimates.
    stderr : ndarray, shape (H, S, A)
        Their empirical standard deviation divided by sqrt(n), coordinate by coordinate
        (NaN when n = 1).
    n : int
        Number of trajectories.
    objective : float
        The sample estimate of the objective: the mean return for REINFORCE, the sample CVaR for
        :func:`cvar_gradient`.
    """

    gradient: np.ndarray
    stderr: np.ndarray
    n: int
    objective: float


def _score_average(pi: np.ndarray, states: np.ndarray, actions: np.ndarray, w: np.ndarray):
    """Mean and standard error of the per-trajectory estimates ``sum_t w[i, t] score_t(i)``.

    Trajectory i contributes ``w[i, t] (e_{A_t} - pi_t(.|S_t))`` to the row (t, S_t), and
    nothing elsewhere, so the sums over trajectories of the contributions and of their squares
    are counts weighted by w and w**2 (no (n, H, S, A) array is formed).
    """
    H, S, A = pi.shape
    n = w.shape[0]
    ks = np.arange(H)[None, :] * S + states[:, :H]           # (n, H) index of (t, S_t)
    ksa = ks * A + actions                                    # (n, H) index of (t, S_t, A_t)

    def counts(weights):
        by_sa = np.bincount(ksa.ravel(), weights=weights.ravel(), minlength=H * S * A).reshape(H, S, A)
        by_s = np.bincount(ks.ravel(), weights=weights.ravel(), minlength=H * S).reshape(H, S, 1)
        return by_sa, by_s

    sum_sa, sum_s = counts(w)
    mean = (sum_sa - pi * sum_s) / n
    if n == 1:
        return mean, np.full(mean.shape, np.nan)
    sq_sa, sq_s = counts(w * w)
    sum_sq = (1.0 - 2.0 * pi) * sq_sa + pi * pi * sq_s   # sum_i of the squared contributions
    var = np.maximum(sum_sq - n * mean * mean, 0.0) / (n - 1)
    return mean, np.sqrt(var / n)


def _baseline(mdp: FiniteMDP, pi: np.ndarray, baseline, states: np.ndarray, to_go: np.ndarray) -> np.ndarray:
    """The baseline b[i, t] subtracted from the weight of decision t of trajectory i, (n, H)."""
    H, S = mdp.horizon, mdp.n_states
    n = states.shape[0]
    if isinstance(baseline, str):
        if baseline == "none":
            return np.zeros((n, H))
        if baseline == "value":
            return evaluate(mdp, pi)[np.arange(H)[None, :], states[:, :H]]
        if baseline == "mean":
            if n < 2:
                raise ValueError("the 'mean' baseline needs n >= 2 trajectories")
            return (to_go.sum(axis=0, keepdims=True) - to_go) / (n - 1)
        raise ValueError(f"baseline must be one of {BASELINES} or an (H, S) array, got {baseline!r}")
    try:
        b = np.asarray(baseline, dtype=np.float64)
    except (TypeError, ValueError):
        raise ValueError(f"baseline must be one of {BASELINES} or an (H, S) array") from None
    if b.shape not in ((H, S), (H + 1, S)) or not np.all(np.isfinite(b)):
        raise ValueError(f"a baseline array must be finite with shape (H, S) = ({H}, {S}) or (H+1, S), "
                         f"got {b.shape}")
    return b[np.arange(H)[None, :], states[:, :H]]


def reinforce_gradient(mdp: FiniteMDP, theta, n: int, rng, baseline="value",
                       reward_to_go: bool = True) -> GradientEstimate:
    """REINFORCE estimate of :math:`\\nabla J(\\theta)` from ``n`` simulated trajectories.

    Trajectory i, simulated by :func:`course.simulate.simulate`, contributes

    .. math::

        \\sum_{t=0}^{H-1} \\big(G_{i,t} - b_{i,t}\\big)\\, \\nabla_\\theta \\log \\pi_{\\theta,t}(A_{i,t} \\mid S_{i,t}),

    where :math:`G_{i,t}` is the reward collected from decision t on (or the whole return when
    ``reward_to_go=False``).  Rewards before t are independent of the score of decision t given
    the past, which is why dropping them keeps the estimate unbiased and lowers its variance.

    Parameters
    ----------
    mdp : FiniteMDP
    theta : array_like, shape (H, S, A)
    n : int
        Number of trajectories.
    rng : numpy.random.Generator or int
    baseline : {"value", "mean", "none"} or array_like of shape (H, S) or (H+1, S)
        ``"value"``: the exact value :math:`V_t(S_{i,t})` of the current policy (with
        ``reward_to_go=False`` it is still a function of the state only, hence still unbiased);
        ``"mean"``: the average of :math:`G_{j,t}` over the *other* trajectories j != i, which is
        independent of trajectory i and so keeps the estimate exactly unbiased (n >= 2);
        ``"none"``: no baseline; an array ``b[t, s]``: a baseline of your own.
    reward_to_go : bool

    Returns
    -------
    GradientEstimate
        ``objective`` is the mean return of the batch.
    """
    n = _check_count(n)
    pi = _policy(mdp, theta)
    traj = simulate(mdp, pi, n, as_generator(rng))
    if reward_to_go:
        to_go = np.cumsum(traj.rewards[:, ::-1], axis=1)[:, ::-1]
    else:
        to_go = np.repeat(traj.returns[:, None], mdp.horizon, axis=1)
    w = to_go - _baseline(mdp, pi, baseline, traj.states, to_go)
    mean, stderr = _score_average(pi, traj.states, traj.actions, w)
    return GradientEstimate(mean, stderr, n, float(traj.returns.mean()))


def cvar_gradient(mdp: FiniteMDP, theta, alpha, n: int, rng) -> GradientEstimate:
    """Sampled gradient of :math:`\\mathrm{CVaR}_\\alpha(W_H)` of the softmax policy.

    With :math:`\\hat q` the sample value at risk (the lower alpha-quantile of the n simulated
    returns, Proposition 1.2), trajectory i contributes

    .. math::

        \\frac1\\alpha (W_i - \\hat q)\\, 1\\{W_i \\le \\hat q\\} \\sum_t \\nabla_\\theta \\log \\pi_{\\theta,t}(A_{i,t} \\mid S_{i,t}).

    Only the trajectories in the lower alpha-tail move the parameters, each in proportion to
    how far below the value at risk it fell.  The estimate is consistent; when the returns take
    finitely many values and alpha is not a value of their CDF, :math:`\\hat q` equals the true
    value at risk with a probability that tends to 1 exponentially fast, and the estimate is then
    unbiased.  ``stderr`` treats :math:`\\hat q` as fixed.

    Parameters
    ----------
    mdp : FiniteMDP
    theta : array_like, shape (H, S, A)
    alpha : float in (0, 1]
    n : int
    rng : numpy.random.Generator or int

    Returns
    -------
    GradientEstimate
        ``objective`` is the CVaR of the empirical law of the returns.
    """
    alpha = _check_alpha(alpha)
    n = _check_count(n)
    pi = _policy(mdp, theta)
    traj = simulate(mdp, pi, n, as_generator(rng))
    empirical = Distribution.from_samples(traj.returns)
    q = float(empirical.value_at_risk(alpha))
    tail = np.minimum(traj.returns - q, 0.0) / alpha
    w = np.repeat(tail[:, None], mdp.horizon, axis=1)
    mean, stderr = _score_average(pi, traj.states, traj.actions, w)
    return GradientEstimate(mean, stderr, n, float(empirical.cvar(alpha)))


# ---------------------------------------------------------------------------- ascent

@dataclass(frozen=True)
class AscentResult:
    """Result of :func:`gradient_ascent`.

    Attributes
    ----------
    theta : ndarray, shape (H, S, A)
        Final parameters.
    policy : ndarray, shape (H, S, A)
        The final softmax policy.
    values : ndarray, shape (steps+1,)
        Exact mean return :math:`J(\\theta_k)` of every iterate, the learning curve.
    cvars : ndarray, shape (steps+1,) or None
        Exact :math:`\\mathrm{CVaR}_\\alpha(W_H)` of every iterate when ``alpha`` was given.
    """

    theta: np.ndarray
    policy: np.ndarray
    values: np.ndarray
    cvars: np.ndarray | None


def gradient_ascent(mdp: FiniteMDP, steps: int, step_size: float, theta0=None, estimator="exact",
                    n: int = 1000, rng=None, baseline="value", alpha=None) -> AscentResult:
    """Plain gradient ascent :math:`\\theta_{k+1} = \\theta_k + \\eta\\, g_k` on the softmax parameters.

    Parameters
    ----------
    mdp : FiniteMDP
    steps : int
        Number of updates (>= 0).
    step_size : float
        The constant step eta > 0.
    theta0 : array_like, shape (H, S, A), optional
        Starting parameters; zeros (the uniform policy on admissible actions) by default.
    estimator : {"exact", "reinforce", "cvar", "cvar_exact"} or callable
        How g_k is obtained: :func:`exact_gradient`; :func:`reinforce_gradient` with ``n``
        trajectories and ``baseline``; :func:`cvar_gradient` with ``n`` trajectories or
        :func:`exact_cvar_gradient` (both need ``alpha``, and ascend the CVaR); or a callable
        ``estimator(theta, rng) -> (H, S, A)`` (called with ``rng`` made a Generator, or None).
    n : int
        Trajectories per step of the sampled estimators.
    rng : numpy.random.Generator or int, optional
        Needed by the sampled estimators.
    baseline : see :func:`reinforce_gradient`
    alpha : float in (0, 1], optional
        Level of the CVaR; when given, ``cvars`` records the exact CVaR of every iterate.

    Returns
    -------
    AscentResult
    """
    steps = _check_count(steps, "steps", minimum=0)
    if isinstance(step_size, bool) or not isinstance(step_size, (numbers.Real, np.floating, np.integer)) \
            or not 0.0 < float(step_size) < np.inf:
        raise ValueError(f"step_size must be a positive finite number, got {step_size!r}")
    H, S, A = mdp.horizon, mdp.n_states, mdp.n_actions
    theta = np.zeros((H, S, A)) if theta0 is None else _check_theta(mdp, theta0).copy()
    if alpha is not None:
        alpha = _check_alpha(alpha)
    if callable(estimator):
        step = estimator
        rng = None if rng is None else as_generator(rng)
    elif estimator == "exact":
        def step(th, gen):
            return exact_gradient(mdp, th)
    elif estimator == "cvar_exact":
        if alpha is None:
            raise ValueError("the 'cvar_exact' estimator needs alpha")

        def step(th, gen):
            return exact_cvar_gradient(mdp, th, alpha)
    elif estimator in ("reinforce", "cvar"):
        n = _check_count(n)
        rng = as_generator(rng)
        if estimator == "cvar" and alpha is None:
            raise ValueError("the 'cvar' estimator needs alpha")

        def step(th, gen):
            if estimator == "reinforce":
                return reinforce_gradient(mdp, th, n, gen, baseline=baseline).gradient
            return cvar_gradient(mdp, th, alpha, n, gen).gradient
    else:
        raise ValueError(f"estimator must be one of {ESTIMATORS} or a callable, got {estimator!r}")
    values = np.empty(steps + 1)
    cvars = None if alpha is None else np.empty(steps + 1)

    def record(k):
        pi = softmax_policy(theta, mdp.allowed)
        values[k] = mdp.mu @ evaluate(mdp, pi)[0]
        if cvars is not None:
            cvars[k] = return_distribution(mdp, pi).cvar(alpha)

    record(0)
    for k in range(steps):
        g = np.asarray(step(theta, rng), dtype=np.float64)
        if g.shape != theta.shape or not np.all(np.isfinite(g)):
            raise ValueError(f"the gradient estimator must return finite values of shape {theta.shape}, "
                             f"got shape {g.shape}")
        theta += float(step_size) * g
        record(k + 1)
    return AscentResult(theta, softmax_policy(theta, mdp.allowed), values, cvars)


# ---------------------------------------------------------------------------- many runs at once

@dataclass(frozen=True)
class AscentRuns:
    """Result of :func:`gradient_ascent_runs`: R runs of :func:`gradient_ascent`, stacked.

    Attributes
    ----------
    theta : ndarray, shape (R, H, S, A)
        Final parameters of each run.
    policy : ndarray, shape (R, H, S, A)
        Final softmax policies.
    values : ndarray, shape (R, steps+1)
        Exact mean return of every iterate of every run (the learning curves).
    cvars : ndarray, shape (R, steps+1) or None
        Exact CVaR of every iterate at the run's level alpha, when alpha was given.
    """

    theta: np.ndarray
    policy: np.ndarray
    values: np.ndarray
    cvars: np.ndarray | None

    def __len__(self) -> int:
        return self.values.shape[0]

    def __getitem__(self, r: int) -> AscentResult:
        """Run r as the :class:`AscentResult` that :func:`gradient_ascent` returns."""
        return AscentResult(self.theta[r], self.policy[r], self.values[r],
                            None if self.cvars is None else self.cvars[r])


def _per_run(value, what: str) -> list | None:
    """``value`` as a list of per-run values when it is a sequence (a string is one value), else None."""
    if isinstance(value, (str, bytes, np.random.Generator, np.random.SeedSequence)) or np.ndim(value) == 0:
        return None
    values = list(value)
    if not values:
        raise ValueError(f"{what} must not be an empty sequence")
    return values


def _evaluate_runs(mdp: FiniteMDP, pi: np.ndarray) -> np.ndarray:
    """:func:`course.dp.evaluate` of R policies (R, H, S, A) at once: values (R, H+1, S)."""
    R, H, S = pi.shape[0], mdp.horizon, mdp.n_states
    V = np.zeros((R, H + 1, S))
    for t in range(H - 1, -1, -1):
        q = mdp.expect(t, V[:, t + 1].T)                 # (S, A, R): one product for all the runs
        q += mdp.expected_reward[t][:, :, None]
        np.einsum("rsa,sar->rs", pi[:, t], q, out=V[:, t])
    return V


def _exact_gradient_runs(mdp: FiniteMDP, pi: np.ndarray, V: np.ndarray) -> np.ndarray:
    """:func:`exact_gradient` of R policies at once, given their values V (R, H+1, S)."""
    R, H, S, A = pi.shape
    grad = np.empty((R, H, S, A))
    m = np.broadcast_to(mdp.mu, (R, S))                 # law of S_t, (R, S)
    for t in range(H):
        d = m[:, :, None] * pi[:, t]                    # occupation measure d_t(s, a), (R, S, A)
        q = mdp.expect(t, V[:, t + 1].T)                # (S, A, R)
        q += mdp.expected_reward[t][:, :, None]
        grad[:, t] = d * (np.moveaxis(q, -1, 0) - V[:, t][:, :, None])
        if t + 1 < H:                                   # the next law: d pushed through the kernel
            succ, P_t = mdp.successors(t)
            flat = (np.arange(R)[:, None, None, None] * S + succ[None]).ravel()
            m = np.bincount(flat, weights=(d[..., None] * P_t[None]).ravel(), minlength=R * S).reshape(R, S)
    return grad


def _forward_runs(mdp: FiniteMDP, pi: np.ndarray, lattice):
    """The forward pass of :func:`expected_utility_gradient` for R policies (R, H, S, A) at once.

    Returns the laws ``masses[t]`` (R, S, K_t) of the pairs (S_t, C_t), t < H, and the law
    (R, K_H) of the return :math:`W_H = C_H` on the final support of :func:`_partial_sums`.
    """
    R, S = pi.shape[0], mdp.n_states
    mass = np.broadcast_to(mdp.mu[:, None], (R, S, 1))
    masses = []
    for t, (succ, P_t, col, target, K_next) in enumerate(lattice):
        flow = (pi[:, t][..., None] * P_t)[..., None] * mass[:, :, None, None, :]     # (R, S, A, L, K)
        flat = (np.arange(R).reshape(R, 1, 1, 1, 1) * (S * K_next) + target[None]).ravel()
        masses.append(mass)
        mass = np.bincount(flat, weights=flow.ravel(), minlength=R * S * K_next).reshape(R, S, K_next)
    return masses, mass.sum(axis=1)


def _utility_gradient_runs(pi: np.ndarray, lattice, masses, final: np.ndarray) -> np.ndarray:
    """The backward pass of :func:`expected_utility_gradient` for R policies; ``final`` (R, K) is u_r(support)."""
    R, H, S, A = pi.shape
    U = np.broadcast_to(final[:, None, :], (R, S, final.shape[1]))
    grad = np.empty((R, H, S, A))
    for t in range(H - 1, -1, -1):
        succ, P_t, col = lattice[t][:3]
        Q = np.einsum("xal,rxalk->rxak", P_t, U[:, np.asarray(succ)[..., None], col])   # (R, S, A, K)
        U_t = np.einsum("rxa,rxak->rxk", pi[:, t], Q)
        grad[:, t] = pi[:, t] * np.einsum("rxk,rxak->rxa", masses[t], Q - U_t[:, :, None, :])
        U = U_t
    return grad


def _simulate_runs(mdp: FiniteMDP, pi: np.ndarray, counts: np.ndarray, gens: list):
    """Trajectories of R policies, ``counts[r]`` of them for run r, drawn as :func:`simulate` draws.

    Run r takes its uniforms from its own generator in the order of :func:`course.simulate.simulate`
    (the start, then the action and the transition of each step), so its trajectories are the ones
    ``simulate(mdp, pi[r], counts[r], gens[r])`` would give.  Returns ``owner`` (N,), the run of each
    trajectory, and time-major ``states`` (H+1, N), ``actions`` and ``rewards`` (H, N).
    """
    R, H, S, A = pi.shape
    draws = np.concatenate([g.random((2 * H + 1, int(k))) for g, k in zip(gens, counts)], axis=1)
    owner = np.repeat(np.arange(R), counts)
    N = owner.size
    states = np.empty((H + 1, N), dtype=np.int64)
    actions = np.empty((H, N), dtype=np.int64)
    rewards = np.empty((H, N))
    states[0] = sample_rows(inverse_cdf_table(mdp.mu[None]), np.zeros(N, dtype=np.int64), draws[0])
    cum = inverse_cdf_table(pi)                         # the tables simulate builds, one per run
    for t in range(H):
        actions[t] = RowSampler(cum[:, t].reshape(R * S, A)).draw(owner * S + states[t], draws[1 + 2 * t])
        states[t + 1], rewards[t] = mdp.sampler(t).sample(states[t] * A + actions[t], draws[2 + 2 * t])
    return owner, states, actions, rewards


def _score_means(pi: np.ndarray, owner, counts, states, actions, w) -> np.ndarray:
    """The ``gradient`` of :func:`_score_average` for every run at once; w is (H, N)."""
    R, H, S, A = pi.shape
    ks = (owner[None, :] * H + np.arange(H)[:, None]) * S + states[:H]     # (H, N) index of (r, t, S_t)
    ksa = ks * A + actions
    by_sa = np.bincount(ksa.ravel(), weights=w.ravel(), minlength=R * H * S * A).reshape(R, H, S, A)
    by_s = np.bincount(ks.ravel(), weights=w.ravel(), minlength=R * H * S).reshape(R, H, S, 1)
    return (by_sa - pi * by_s) / counts[:, None, None, None]


def gradient_ascent_runs(mdp: FiniteMDP, steps: int, step_size, theta0=None, estimator="exact",
                         n=1000, rng=None, baseline="value", alpha=None) -> AscentRuns:
    """Several runs of :func:`gradient_ascent`, computed together and vectorized over the runs.

    Each of ``step_size``, ``n``, ``rng``, ``baseline`` and ``alpha`` is either one value, shared
    by all the runs, or a sequence with one value per run (all the sequences have the same length
    R, the number of runs).  Run r is ``gradient_ascent(mdp, steps, step_size[r], theta0,
    estimator, n[r], rng[r], baseline[r], alpha[r])``: it draws the same random numbers from its
    own generator, in the same order, so it has the same trajectories and the same result, up to
    the rounding of sums that are taken for all the runs at once (about 1e-15 relative).  One call
    for R runs costs a few times a single run, instead of R times.

    Parameters
    ----------
    mdp : FiniteMDP
    steps : int
    step_size : float or sequence of floats
    theta0 : array_like, shape (H, S, A) or (R, H, S, A), optional
    estimator : {"exact", "reinforce", "cvar", "cvar_exact"}
        As in :func:`gradient_ascent` (a callable is not accepted here).
    n : int or sequence of ints
        Trajectories per step of each run (sampled estimators).
    rng : seed or Generator, or a sequence of them
        One per run for the sampled estimators: a generator cannot be shared by several runs
        (each draws from its own); a single seed gives every run that seed.
    baseline : {"value", "mean", "none"} or a sequence of them
    alpha : float or sequence of floats, optional

    Returns
    -------
    AscentRuns
        ``runs[r]`` is run r as an :class:`AscentResult`.

    Raises
    ------
    ValueError
        On sequences of different lengths, an unknown estimator or baseline, or any argument that
        :func:`gradient_ascent` refuses.
    """
    steps = _check_count(steps, "steps", minimum=0)
    if estimator not in ESTIMATORS:
        raise ValueError(f"estimator must be one of {ESTIMATORS} (a callable needs gradient_ascent), "
                         f"got {estimator!r}")
    options = {"step_size": step_size, "n": n, "rng": rng, "baseline": baseline, "alpha": alpha}
    sequences = {k: v for k, v in ((k, _per_run(v, k)) for k, v in options.items()) if v is not None}
    lengths = {len(v) for v in sequences.values()}
    if theta0 is not None and np.ndim(theta0) == 4:
        sequences["theta0"] = list(np.asarray(theta0, dtype=np.float64))
        lengths.add(len(sequences["theta0"]))
    if len(lengths) > 1:
        raise ValueError("the per-run sequences must have the same length, got "
                         + ", ".join(f"{k}: {len(v)}" for k, v in sequences.items()))
    R = lengths.pop() if lengths else 1
    per_run = {k: sequences.get(k, [v] * R) for k, v in options.items()}
    sizes = []
    for eta in per_run["step_size"]:
        if isinstance(eta, bool) or not isinstance(eta, (numbers.Real, np.floating, np.integer)) \
                or not 0.0 < float(eta) < np.inf:
            raise ValueError(f"step_size must be a positive finite number, got {eta!r}")
        sizes.append(float(eta))
    sizes = np.array(sizes)
    H, S, A = mdp.horizon, mdp.n_states, mdp.n_actions
    if theta0 is None:
        theta = np.zeros((R, H, S, A))
    else:
        starts = sequences.pop("theta0", [theta0] * R)
        theta = np.array([_check_theta(mdp, th) for th in starts])
    alphas = None
    if any(a is not None for a in per_run["alpha"]):
        if any(a is None for a in per_run["alpha"]):
            raise ValueError("alpha must be given for every run or for none")
        alphas = np.array([_check_alpha(a) for a in per_run["alpha"]])
    if estimator in ("cvar", "cvar_exact") and alphas is None:
        raise ValueError(f"the {estimator!r} estimator needs alpha")
    if estimator in ("reinforce", "cvar"):
        counts = np.array([_check_count(k) for k in per_run["n"]])
        shared = [g for g in per_run["rng"] if isinstance(g, np.random.Generator)]
        if len({id(g) for g in shared}) < len(shared):
            raise ValueError("each run draws from its own generator: give one seed or Generator per run")
        gens = [as_generator(g) for g in per_run["rng"]]
        ends = np.cumsum(counts)
        runs = [slice(end - k, end) for end, k in zip(ends, counts)]   # the trajectories of each run
        baselines = per_run["baseline"]
        for b, k in zip(baselines, counts) if estimator == "reinforce" else ():
            if not (isinstance(b, str) and b in BASELINES):
                raise ValueError(f"baseline must be one of {BASELINES} here, got {b!r}")
            if b == "mean" and k < 2:
                raise ValueError("the 'mean' baseline needs n >= 2 trajectories")
    if estimator == "cvar_exact":
        lattice, support = _partial_sums(mdp, R)
    mask = np.broadcast_to(mdp.allowed, theta.shape).reshape(R * H, S, A)
    values = np.empty((R, steps + 1))
    cvars = None if alphas is None else np.empty((R, steps + 1))

    def policies():
        return softmax_policy(theta.reshape(R * H, S, A), mask).reshape(R, H, S, A)

    def record(k, pi, V):
        """Values (and CVaRs) of iterate k; for cvar_exact, also its forward pass and return laws."""
        values[:, k] = V[:, 0] @ mdp.mu
        forward = laws = None
        if estimator == "cvar_exact":       # the exact laws of the return, from the forward pass
            forward = _forward_runs(mdp, pi, lattice)
            laws = [Distribution(support, p) for p in forward[1]]
        elif cvars is not None:
            laws = [return_distribution(mdp, pi[r]) for r in range(R)]
        if cvars is not None:
            cvars[:, k] = [law.cvar(a) for law, a in zip(laws, alphas)]
        return forward, laws

    pi = policies()
    V = _evaluate_runs(mdp, pi)
    forward, laws = record(0, pi, V)
    for k in range(steps):
        if estimator == "exact":
            g = _exact_gradient_runs(mdp, pi, V)
        elif estimator == "cvar_exact":
            q = np.array([float(law.value_at_risk(a)) for law, a in zip(laws, alphas)])
            final = np.minimum(support[None, :] - q[:, None], 0.0)
            g = _utility_gradient_runs(pi, lattice, forward[0], final) / alphas[:, None, None, None]
        else:
            owner, states, actions, rewards = _simulate_runs(mdp, pi, counts, gens)
            if estimator == "reinforce":
                to_go = np.cumsum(rewards[::-1], axis=0)[::-1]          # reward to go, (H, N)
                with_value = np.array([b == "value" for b in baselines])[owner]
                w = to_go - np.where(with_value, V[owner, np.arange(H)[:, None], states[:H]], 0.0)
                for r in (r for r, b in enumerate(baselines) if b == "mean"):
                    mine = np.ascontiguousarray(to_go[:, runs[r]].T)     # (n, H), summed as reinforce_gradient does
                    w[:, runs[r]] = (to_go[:, runs[r]] - ((mine.sum(axis=0, keepdims=True) - mine)
                                                          / (counts[r] - 1)).T)
            else:
                returns = rewards.sum(axis=0)
                tail = np.empty_like(returns)
                for r, part in enumerate(runs):
                    q = float(Distribution.from_samples(returns[part]).value_at_risk(alphas[r]))
                    tail[part] = np.minimum(returns[part] - q, 0.0) / alphas[r]
                w = np.broadcast_to(tail, (H, tail.size))
            g = _score_means(pi, owner, counts, states, actions, w)
        theta += sizes[:, None, None, None] * g
        pi = policies()
        V = _evaluate_runs(mdp, pi)
        forward, laws = record(k + 1, pi, V)
    return AscentRuns(theta, pi, values, cvars)
