"""Treatments (Example 1.9, Exercise 1.6): a K-armed bandit and its Bayesian information-state MDP.

As an MDP in the physical sense the problem has a single state: a patient's outcome depends only
on the treatment.  :class:`BanditEnvironment` is that environment, for simulations and learning
algorithms.  What evolves is the physician's information; with Bernoulli outcomes and
independent uniform priors on the unknown means, the counts of recoveries and failures of each
treatment are a sufficient statistic, and the problem becomes the finite MDP of
:func:`bayes_bandit` (Exercise 1.6).

Counts are stored as an array of shape (..., K, 2): ``[..., a, 0]`` is u_a, the number of
recoveries seen with treatment a, and ``[..., a, 1]`` is v_a, the number of failures.
"""

from __future__ import annotations

import math

import numpy as np

from ..checks import positive_int
from ..mdp import FiniteMDP

__all__ = ["BanditEnvironment", "posterior_predictive", "information_states", "count_information_states",
           "bayes_bandit", "MAX_DENSE_BYTES"]

#: Largest memory (bytes) that :func:`bayes_bandit` accepts for its dense kernel and rewards.
MAX_DENSE_BYTES = 512 * 2**20


class BanditEnvironment:
    """K treatments whose outcomes in [0, 1] are i.i.d. with unknown means theta_a (Example 1.9).

    Parameters
    ----------
    means : array_like, shape (K,)
        theta_1, ..., theta_K in [0, 1] (in (0, 1) for ``kind="beta"``).
    rng : numpy.random.Generator or int
        Source of all outcomes (a seed is accepted).
    kind : {"bernoulli", "beta"}
        Outcome law of treatment a: Bernoulli(theta_a) (recovery 1 or death 0), or the Beta law
        with mean theta_a and the given ``concentration`` kappa, that is
        Beta(kappa theta_a, kappa (1 - theta_a)), a partial recovery in (0, 1).
    concentration : float, default 2.0
        kappa > 0 of the Beta option (its variance is theta (1 - theta) / (kappa + 1)).

    Attributes
    ----------
    means : ndarray, shape (K,)
    n_arms : int
    best_mean : float
    """

    def __init__(self, means, rng, kind: str = "bernoulli", concentration: float = 2.0):
        means = np.array(means, dtype=np.float64)
        if means.ndim != 1 or means.size < 1:
            raise ValueError(f"means must be a nonempty 1-d array, got shape {means.shape}")
        if not np.all(np.isfinite(means)) or np.any((means < 0) | (means > 1)):
            raise ValueError(f"means must lie in [0, 1], got {means}")
        if kind not in ("bernoulli", "beta"):
            raise ValueError(f"kind must be 'bernoulli' or 'beta', got {kind!r}")
        concentration = float(concentration)
        if kind == "beta":
            if np.any((means <= 0) | (means >= 1)):
                raise ValueError(f"a Beta outcome law needs means strictly inside (0, 1), got {means}")
            if not np.isfinite(concentration) or concentration <= 0:
                raise ValueError(f"concentration must be positive, got {concentration}")
        means.flags.writeable = False
        self.means = means
        self.kind = kind
        self.concentration = concentration
        self.rng = np.random.default_rng(rng)

    @property
    def n_arms(self) -> int:
        """K, the number of treatments."""
        return self.means.size

    @property
    def best_mean(self) -> float:
        """max_a theta_a."""
        return float(self.means.max())

    def pull(self, arms) -> np.ndarray:
        """Outcomes of the treatments ``arms`` given to as many new patients.

        Parameters
        ----------
        arms : array_like of int, any shape
            Treatment indices in ``0..K-1`` (one patient per entry, all independent).

        Returns
        -------
        ndarray of float, same shape as ``arms``, values in [0, 1].
        """
        arms = self._arms(arms)
        theta = self.means[arms]
        if self.kind == "bernoulli":
            return (self.rng.random(arms.shape) < theta).astype(np.float64)
        kappa = self.concentration
        return self.rng.beta(kappa * theta, kappa * (1.0 - theta))

    def pseudo_regret(self, arms) -> np.ndarray:
        """Expected outcomes lost against always giving the best treatment: ``best_mean - theta[arms]``.

        Cumulate along the time axis for the pseudo-regret curve of a run.
        """
        return self.best_mean - self.means[self._arms(arms)]

    def _arms(self, arms) -> np.ndarray:
        arms = np.asarray(arms)
        if not np.issubdtype(arms.dtype, np.integer):
            if not np.all(np.mod(arms, 1) == 0):
                raise ValueError("arms must be integer treatment indices")
            arms = arms.astype(np.int64)
        if np.any((arms < 0) | (arms >= self.n_arms)):
            raise ValueError(f"arms must lie in 0..{self.n_arms - 1}")
        return arms

    def __repr__(self) -> str:
        return f"BanditEnvironment(means={self.means.tolist()}, kind={self.kind!r})"


def posterior_predictive(u, v, prior=(1.0, 1.0)) -> np.ndarray:
    """Probability of a recovery given u recoveries and v failures: ``(u + 1) / (u + v + 2)``.

    With a uniform prior on theta (Exercise 1.6) the posterior after u recoveries and v failures
    is Beta(u + 1, v + 1), whose mean is the probability that the next patient recovers.  A
    Beta(alpha, beta) prior gives ``(u + alpha) / (u + v + alpha + beta)``.

    Parameters
    ----------
    u, v : array_like of int
        Counts, broadcast together.
    prior : (float, float)
        (alpha, beta) of the Beta prior; (1, 1) is the uniform prior.

    Returns
    -------
    ndarray of float, the broadcast shape of u and v.
    """
    alpha, beta = _prior(prior)
    u, v = np.asarray(u, dtype=np.float64), np.asarray(v, dtype=np.float64)
    if np.any(u < 0) or np.any(v < 0):
        raise ValueError("counts u and v must be nonnegative")
    return (u + alpha) / (u + v + alpha + beta)


def count_information_states(K: int, H: int, include_final: bool = True) -> int:
    """Number of count vectors ``(u_a, v_a)_{a in [K]}`` that H patients can produce.

    After t patients the counts are 2K nonnegative integers summing to t; by stars and bars there
    are ``C(t + 2K - 1, 2K - 1)`` of them, and summing over ``t = 0..H`` gives ``C(H + 2K, 2K)``,
    the number of states of :func:`bayes_bandit`.  Without the final counts (after the last
    patient, where nothing is decided any more) the sum stops at ``t = H - 1``: ``C(H - 1 + 2K, 2K)``.
    The count grows like ``H^(2K) / (2K)!``: polynomial in the number of patients but exponential in
    the number of treatments, which is what makes exact dynamic programming hopeless beyond a few
    arms (the question closing Exercise 1.6).
    """
    K, H = positive_int(K, "K (the number of treatments)"), positive_int(H, "H (the number of patients)")
    return math.comb(H + 2 * K if include_final else H - 1 + 2 * K, 2 * K)


def information_states(K: int, H: int) -> np.ndarray:
    """All count vectors with total at most H, in the state order of :func:`bayes_bandit`.

    The order is by total number of patients first (so the states of time t form one block), then
    lexicographic in ``(u_1, v_1, u_2, v_2, ...)``.

    Returns
    -------
    ndarray of int, shape (S, K, 2) with S = ``count_information_states(K, H)``
    """
    K, H = positive_int(K, "K (the number of treatments)"), positive_int(H, "H (the number of patients)")
    flat = np.zeros((1, 0), dtype=np.int64)
    for _ in range(2 * K):                       # add one coordinate at a time, within the budget H
        room = H - flat.sum(axis=1)
        rows = np.repeat(np.arange(flat.shape[0]), room + 1)
        starts = np.cumsum(room + 1) - (room + 1)
        new = np.arange(rows.size) - np.repeat(starts, room + 1)
        flat = np.column_stack([flat[rows], new])
    order = np.lexsort(tuple(flat[:, ::-1].T) + (flat.sum(axis=1),))
    return np.ascontiguousarray(flat[order].reshape(-1, K, 2))


def bayes_bandit(K: int, H: int, *, prior=(1.0, 1.0)) -> FiniteMDP:
    """The Bayes-optimal treatment problem of Exercise 1.6 as a finite MDP on the counts.

    State: the counts ``(u_a, v_a)_a`` (:func:`information_states`); only the states whose counts
    sum to t are reachable at code time t (the book's time t + 1), and the states with total H are
    the possible final states S_{H+1}.  Action a: give treatment a to the next patient.  The
    patient recovers with the posterior predictive probability ``(u_a + 1) / (u_a + v_a + 2)``
    (:func:`posterior_predictive`), which increments u_a and pays 1, and fails otherwise, which
    increments v_a and pays 0.  So the value is the Bayes-optimal expected number of recoveries
    and the return is the number of recoveries.  The states with total H are never left (a
    self-loop that pays nothing; they are only reached after the last decision).

    Parameters
    ----------
    K : int
        Number of treatments.
    H : int
        Number of patients, which is the horizon.
    prior : (float, float), keyword-only
        (alpha, beta) of the common Beta prior of the means; (1, 1), the uniform prior of the book,
        by default.

    Returns
    -------
    FiniteMDP
        Stationary, S = C(H + 2K, 2K) states (dense kernel: keep S small, e.g. K = 2 and H <= 12),
        actions ``"treatment 1" .. "treatment K"``, ``mu`` the point mass on the zero counts.
    """
    alpha, beta = _prior(prior)
    S = count_information_states(K, H)
    size = 2 * S * K * S * 8                                   # the dense kernel and reward, in bytes
    if size > MAX_DENSE_BYTES:
        raise ValueError(f"bayes_bandit(K={K}, H={H}) has {S} states: its dense kernel and rewards "
                         f"would take {size / 2**20:.0f} MiB; take fewer patients or treatments")
    counts = information_states(K, H)
    flat = counts.reshape(S, 2 * K)
    base = H + 1
    weights = base ** np.arange(2 * K - 1, -1, -1, dtype=np.int64)    # key of a count vector
    keys = flat @ weights
    order = np.argsort(keys)
    sorted_keys = keys[order]

    def index_of(k):
        return order[np.searchsorted(sorted_keys, k)]

    u, v = counts[..., 0], counts[..., 1]                              # (S, K)
    recover = (u + alpha) / (u + v + alpha + beta)
    open_ = flat.sum(axis=1) < H                                      # states where the next patient exists
    s_open = np.flatnonzero(open_)
    arms = np.arange(K)
    P = np.zeros((S, K, S))
    r = np.zeros((S, K, S))
    up = index_of(keys[s_open, None] + weights[2 * arms][None, :])    # (n_open, K): u_a + 1
    down = index_of(keys[s_open, None] + weights[2 * arms + 1][None, :])
    rows = np.repeat(s_open, K)
    cols = np.tile(arms, s_open.size)
    P[rows, cols, up.ravel()] = recover[s_open].ravel()
    P[rows, cols, down.ravel()] = 1.0 - recover[s_open].ravel()
    r[rows, cols, up.ravel()] = 1.0
    s_final = np.flatnonzero(~open_)
    P[s_final, :, s_final] = 1.0
    mu = np.zeros(S)
    mu[0] = 1.0
    names = [f"u={tuple(int(x) for x in row[:, 0])} v={tuple(int(x) for x in row[:, 1])}" for row in counts]
    return FiniteMDP(P, r, mu, state_names=names,
                     action_names=[f"treatment {a + 1}" for a in range(K)], horizon=H)


def _prior(prior) -> tuple[float, float]:
    try:
        alpha, beta = (float(x) for x in prior)
    except (TypeError, ValueError):
        raise ValueError(f"prior must be a pair (alpha, beta), got {prior!r}") from None
    if not (np.isfinite(alpha) and np.isfinite(beta) and alpha > 0 and beta > 0):
        raise ValueError(f"prior parameters must be positive, got {prior!r}")
    return alpha, beta
