"""K-armed stochastic bandits (Chapter 13): index and sampling algorithms, regret curves.

The environment is :class:`~course.examples.treatments.BanditEnvironment` (Example 1.9): pulling
arm a returns an outcome in [0, 1] of mean mu_a, independently of the past.  An algorithm chooses
the next arm from the counts ``N_a`` and sums ``S_a`` of the outcomes seen so far, a sufficient
statistic for every algorithm of this module (for Bernoulli arms and Beta priors it is also the
information state of Exercise 1.6).

Every algorithm acts on R independent runs at once: ``counts`` and ``sums`` have shape (R, K) and
one call to ``select`` returns the R next arms.  :func:`run_bandit` drives an algorithm for a
given horizon and returns the arms, the outcomes and the pseudo-regret curves

.. math:: \\bar R_T = \\sum_{t \\le T} (\\mu^* - \\mu_{A_t}) = \\sum_a \\Delta_a N_a(T),

whose mean over runs estimates the expected regret.  The reference curves are the Lai-Robbins
lower bound :func:`lai_robbins_constant` ``* log T`` (for any algorithm whose regret is
``o(T^c)`` for every c > 0 on all Bernoulli problems) and the finite-time upper bound of UCB1,
:func:`ucb1_regret_bound`.

Time convention: ``select(t, ...)`` chooses the pull of 0-based index t, after t pulls; the
confidence levels use ``log t``.  Arms never pulled have an infinite index, so the index
algorithms start by pulling every arm once.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .checks import positive_int
from .examples.treatments import BanditEnvironment, posterior_predictive

__all__ = ["bernoulli_kl", "kl_upper_confidence", "kl_ucb_index", "ucb1_index",
           "lai_robbins_constant", "ucb1_regret_bound",
           "BanditAlgorithm", "EpsilonGreedy", "DecayingEpsilonGreedy", "UCB1", "KLUCB",
           "ThompsonSampling", "argmax_random_ties", "BanditRun", "run_bandit",
           "RegretCurves", "regret_curves"]


# --------------------------------------------------------------------------- divergences and indices

def bernoulli_kl(p, q) -> np.ndarray:
    """Kullback-Leibler divergence ``kl(p, q)`` between Bernoulli(p) and Bernoulli(q).

    ``kl(p, q) = p log(p / q) + (1 - p) log((1 - p) / (1 - q))`` with ``0 log 0 = 0``; it is
    ``+inf`` when q is 0 or 1 and p is not.

    Parameters
    ----------
    p, q : array_like
        Means in [0, 1], broadcast together.

    Returns
    -------
    ndarray, the broadcast shape of p and q, values in [0, inf].
    """
    p = _probabilities(p, "p")
    q = _probabilities(q, "q")
    with np.errstate(divide="ignore", invalid="ignore"):
        head = np.where(p > 0, p * np.log(p / q), 0.0)
        tail = np.where(p < 1, (1 - p) * np.log((1 - p) / (1 - q)), 0.0)
    return np.maximum(head + tail, 0.0)


def kl_upper_confidence(p_hat, level, *, tol: float = 1e-12, max_iter: int = 60) -> np.ndarray:
    """The largest q in [p_hat, 1] with ``kl(p_hat, q) <= level``, elementwise.

    The equation ``kl(p, q) = d`` is solved by Newton's method in the variable
    ``x = -log(1 - q)``, in which ``g(x) = kl(p, 1 - e^{-x})`` is convex and increasing on the
    relevant branch ``x >= -log(1 - p)``, and grows linearly when q approaches 1.  Newton's
    iterates started to the right of the root then decrease to it monotonically; the start is the
    smaller of two points where ``g >= d``: Pinsker's ``q = p + sqrt(d / 2)`` (as
    ``kl(p, q) >= 2 (q - p)^2``) and ``x = (d + h(p)) / (1 - p)`` with h the binary entropy
    (as ``g(x) >= (1 - p) x - h(p)``).  The whole array is iterated at once; about five steps
    reach machine precision.

    Parameters
    ----------
    p_hat : array_like
        Empirical means in [0, 1].
    level : array_like
        Divergence budgets d >= 0 (``+inf`` gives 1), broadcast with ``p_hat``.
    tol : float, keyword-only
        Stop when every Newton step in x is below ``tol * (1 + x)``.
    max_iter : int, keyword-only
        Safety cap on the number of Newton steps.

    Returns
    -------
    ndarray of float, the broadcast shape, values in [p_hat, 1].
    """
    p = _probabilities(p_hat, "p_hat")
    d = np.asarray(level, dtype=np.float64)
    if np.any(np.isnan(d)) or np.any(d < 0):
        raise ValueError("level must be a nonnegative divergence budget (no NaN)")
    p, d = np.broadcast_arrays(p, d)
    q = p.copy()
    q[(p < 1) & np.isinf(d)] = 1.0
    todo = (d > 0) & (p < 1) & np.isfinite(d)
    if todo.any():
        q[todo] = np.maximum(_kl_upper(p[todo], d[todo], tol, max_iter), p[todo])
    return q


#: Means are capped just below 1 inside the Newton iteration (whose start divides by 1 - p).
_P_CAP = 1.0 - 2.0 ** -40
#: Budgets are floored just above 0 (a zero budget is a double root of the Newton equation).
_D_FLOOR = 1e-300


def _kl_upper(p: np.ndarray, d: np.ndarray, tol: float = 1e-12, max_iter: int = 60) -> np.ndarray:
    """Newton's method of :func:`kl_upper_confidence` without validation or special cases.

    ``p`` and ``d`` are float arrays of one shape, clipped here to ``[0, _P_CAP]`` and
    ``[_D_FLOOR, inf)``; the caller restores the exact answers for p = 1 and d = 0 (q = p) and
    for d = inf (q = 1).
    """
    shape = np.shape(p)
    p = np.minimum(np.ravel(p), _P_CAP)
    d = np.maximum(np.ravel(d), _D_FLOOR)
    rest = 1.0 - p
    with np.errstate(divide="ignore", invalid="ignore"):
        entropy = -(np.where(p > 0, p * np.log(p), 0.0) + rest * np.log(rest))
    x_floor = -np.log(rest)                                  # q = p, where g reaches its minimum 0
    x = (d + entropy) / rest
    pinsker = np.minimum(p + np.sqrt(d / 2), _P_CAP)
    np.minimum(x, -np.log1p(-pinsker), out=x)
    offset = entropy + d                                      # g(x) = rest x - p log(1 - e^{-x}) - offset
    step = np.empty_like(x)
    for _ in range(max_iter):
        q = -np.expm1(-x)                                     # 1 - e^{-x}, accurate for small x
        g = rest * x - offset - p * np.log(q)
        slope = rest - p * (1.0 / q - 1.0)                    # g'(x) > 0 right of x_floor
        step.fill(0.0)
        np.divide(g, slope, out=step, where=slope > 0)
        x -= step
        np.maximum(x, x_floor, out=x)
        if np.max(np.abs(step) / (1.0 + x)) <= tol:
            break
    return -np.expm1(-x).reshape(shape)


def kl_ucb_index(means, counts, t, c: float = 0.0) -> np.ndarray:
    """KL-UCB index ``max{q >= p_hat : N kl(p_hat, q) <= log t + c log log t}`` (Chapter 13).

    Parameters
    ----------
    means : array_like
        Empirical means p_hat in [0, 1].
    counts : array_like
        Numbers of pulls N, broadcast with ``means``; arms with ``N = 0`` get ``+inf``.
    t : int
        Number of pulls made so far (all arms together); ``log t`` is the confidence level
        (``t <= 1`` gives the empirical means).
    c : float
        Weight of the ``log log t`` term, used when ``log t > 1`` (0 in practice; the analysis
        of Garivier and Cappé (2011) takes c = 3).

    Returns
    -------
    ndarray of float, the broadcast shape.
    """
    means = _probabilities(means, "means")
    counts = np.asarray(counts, dtype=np.float64)
    if np.any(np.isnan(counts)) or np.any(counts < 0):
        raise ValueError("counts must be nonnegative")
    if np.ndim(t) != 0:
        raise ValueError("t must be a single number of pulls")
    means, counts = np.broadcast_arrays(means, counts)
    return _kl_ucb(means, counts, float(t), float(c))


def _kl_ucb(means: np.ndarray, counts: np.ndarray, t: float, c: float) -> np.ndarray:
    log_t = np.log(max(t, 1.0))
    budget = log_t + (c * np.log(log_t) if log_t > 1 else 0.0)
    if budget <= 0:
        index = means
    else:
        index = np.maximum(_kl_upper(means, budget / np.maximum(counts, 1.0)), means)
    return np.where(counts == 0, np.inf, index)


def ucb1_index(means, counts, t, exploration: float = 2.0) -> np.ndarray:
    """UCB1 index ``p_hat + sqrt(exploration * log t / N)`` (Auer, Cesa-Bianchi and Fischer, 2002).

    Arms with ``N = 0`` get ``+inf``; ``t`` is the number of pulls made so far.
    """
    counts = np.asarray(counts, dtype=np.float64)
    if np.any(counts < 0):
        raise ValueError("counts must be nonnegative")
    log_t = np.log(np.maximum(np.asarray(t, dtype=np.float64), 1.0))
    with np.errstate(divide="ignore", invalid="ignore"):
        return np.where(counts > 0, np.asarray(means) + np.sqrt(exploration * log_t / counts), np.inf)


def lai_robbins_constant(means) -> float:
    """``sum_a (mu* - mu_a) / kl(mu_a, mu*)`` over the suboptimal arms.

    For Bernoulli arms, every algorithm whose regret is ``o(T^c)`` for all c > 0 on every
    Bernoulli problem has ``liminf E[R_T] / log T >=`` this constant (Lai and Robbins, 1985).
    An arm with ``kl = inf`` (only when ``mu* = 1``) contributes 0: a single failure rules it out.

    Parameters
    ----------
    means : array_like, shape (K,)
        Bernoulli means in [0, 1].
    """
    means = _means(means)
    best = means.max()
    sub = means[means < best]
    kl = bernoulli_kl(sub, best)
    return float(np.sum(np.where(np.isfinite(kl), (best - sub) / kl, 0.0)))


def ucb1_regret_bound(means, t) -> np.ndarray:
    """Finite-time bound on the expected regret of UCB1 after t pulls (Auer et al., 2002, Theorem 1).

    ``8 sum_{a: Delta_a > 0} log(t) / Delta_a + (1 + pi^2 / 3) sum_a Delta_a``, valid for
    outcomes in [0, 1] and :class:`UCB1` with its default ``exploration = 2``.

    Parameters
    ----------
    means : array_like, shape (K,)
    t : int or array_like of int
        Numbers of pulls (>= 1).

    Returns
    -------
    ndarray of float, the shape of ``t``.
    """
    means = _means(means)
    t = np.asarray(t, dtype=np.float64)
    if np.any(t < 1):
        raise ValueError("t must be at least 1")
    gaps = means.max() - means
    sub = gaps[gaps > 0]
    return 8 * np.log(t) * np.sum(1 / sub) + (1 + np.pi ** 2 / 3) * gaps.sum()


# --------------------------------------------------------------------------- algorithms

class BanditAlgorithm:
    """Base class: a rule mapping the current statistics of R runs to their next arms.

    Subclasses implement :meth:`select`.  An algorithm holds only its parameters, never the state
    of a run, so one instance can drive any number of runs.
    """

    name = "algorithm"

    def select(self, t: int, counts: np.ndarray, sums: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        """Next arms of R runs.

        Parameters
        ----------
        t : int
            0-based index of the pull to choose, that is, the number of pulls made so far.
        counts : ndarray of int, shape (R, K)
            Pulls of each arm so far.
        sums : ndarray of float, shape (R, K)
            Sums of the outcomes of each arm so far.
        rng : numpy.random.Generator
            For randomized choices and ties.

        Returns
        -------
        ndarray of int, shape (R,)
        """
        raise NotImplementedError

    def __repr__(self) -> str:
        params = ", ".join(f"{k}={v!r}" for k, v in vars(self).items())
        return f"{type(self).__name__}({params})"


class EpsilonGreedy(BanditAlgorithm):
    """With probability epsilon a uniformly random arm, otherwise the best empirical mean.

    With a constant epsilon every arm keeps being pulled at rate at least epsilon / K, so the
    regret grows linearly, at rate ``epsilon * mean_a Delta_a`` once the best arm is identified.
    Arms never pulled count as best (each arm is tried once first); ties are broken uniformly.
    """

    name = "epsilon-greedy"

    def __init__(self, epsilon: float = 0.1):
        epsilon = float(epsilon)
        if not 0.0 <= epsilon <= 1.0:
            raise ValueError(f"epsilon must be a probability in [0, 1], got {epsilon}")
        self.epsilon = epsilon

    def rate(self, t: int, n_arms: int) -> float:
        """Exploration probability at pull t (constant here)."""
        return self.epsilon

    def select(self, t, counts, sums, rng):
        R, K = counts.shape
        arms = argmax_random_ties(_empirical_means(counts, sums, unseen=np.inf), rng)
        explore = rng.random(R) < self.rate(t, K)
        arms[explore] = rng.integers(0, K, size=int(explore.sum()))
        return arms


class DecayingEpsilonGreedy(EpsilonGreedy):
    """Epsilon-greedy with ``epsilon_t = min(1, c K / (gap^2 t))`` (the epsilon_n-greedy of Auer et al., 2002).

    With ``gap`` a lower bound on the smallest positive gap and c large enough, the exploration
    budget grows like ``log T`` and so does the regret; a wrong ``gap`` loses this guarantee.
    """

    name = "decaying epsilon-greedy"

    def __init__(self, c: float = 5.0, gap: float = 0.1):
        c, gap = float(c), float(gap)
        if not (np.isfinite(c) and c > 0):
            raise ValueError(f"c must be positive, got {c}")
        if not 0 < gap <= 1:
            raise ValueError(f"gap must lie in (0, 1], got {gap}")
        self.c, self.gap = c, gap

    def rate(self, t, n_arms):
        return 1.0 if t == 0 else min(1.0, self.c * n_arms / (self.gap ** 2 * t))


class UCB1(BanditAlgorithm):
    """The arm of largest :func:`ucb1_index` (optimism in the face of uncertainty)."""

    name = "UCB1"

    def __init__(self, exploration: float = 2.0):
        exploration = float(exploration)
        if not (np.isfinite(exploration) and exploration >= 0):
            raise ValueError(f"exploration must be nonnegative, got {exploration}")
        self.exploration = exploration

    def select(self, t, counts, sums, rng):
        means = _empirical_means(counts, sums, unseen=0.0)
        return argmax_random_ties(ucb1_index(means, counts, t, self.exploration), rng)


class KLUCB(BanditAlgorithm):
    """The arm of largest :func:`kl_ucb_index`, with the exploration budget ``log t + c log log t``.

    Parameters
    ----------
    c : float, default 0
        The weight of the ``log log t`` term.  The proof that the regret satisfies
        ``limsup E[R_T] / log T <=`` :func:`lai_robbins_constant` on Bernoulli arms, matching the
        lower bound (Garivier and Cappé, 2011), takes ``c = 3``; the default ``c = 0`` (budget
        ``log t``) is the variant that their experiments recommend, and it is not covered by
        that proof.
    """

    name = "KL-UCB"

    def __init__(self, c: float = 0.0):
        c = float(c)
        if not (np.isfinite(c) and c >= 0):
            raise ValueError(f"c must be nonnegative, got {c}")
        self.c = c

    def select(self, t, counts, sums, rng):
        means = np.clip(_empirical_means(counts, sums, unseen=0.0), 0.0, 1.0)
        return argmax_random_ties(_kl_ucb(means, counts.astype(np.float64), float(t), self.c), rng)


class ThompsonSampling(BanditAlgorithm):
    """Draw a mean for each arm from its Beta posterior and pull the largest draw (Thompson, 1933).

    With Bernoulli outcomes and a Beta(alpha, beta) prior, the posterior of mu_a after S_a
    successes in N_a pulls is Beta(alpha + S_a, beta + N_a - S_a) (Exercise 1.6); its mean is
    :func:`~course.examples.treatments.posterior_predictive`.  Outcomes in [0, 1] that are not
    binary enter the same formula as fractional successes.
    """

    name = "Thompson sampling"

    def __init__(self, prior=(1.0, 1.0)):
        posterior_predictive(0, 0, prior)                     # validates the prior
        self.prior = tuple(float(x) for x in prior)

    def posterior_means(self, counts, sums) -> np.ndarray:
        """Posterior means ``(alpha + S) / (alpha + beta + N)``, shape of ``counts``."""
        counts = np.asarray(counts, dtype=np.float64)
        return posterior_predictive(sums, counts - sums, self.prior)

    def select(self, t, counts, sums, rng):
        alpha, beta = self.prior
        draws = rng.beta(alpha + sums, beta + np.maximum(counts - sums, 0.0))
        return np.argmax(draws, axis=1)


def argmax_random_ties(values: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """Row-wise argmax of ``values`` (R, K), ties broken uniformly at random; shape (R,)."""
    # the row maxima gathered at the argmax: the same values (NaN included) as ``max(axis=1)``,
    # several times faster on the few arms of a bandit (a reduction over a short axis is slow)
    best = np.take_along_axis(values, np.argmax(values, axis=1)[:, None], axis=1)
    keys = rng.random(values.shape)
    keys[values < best] = -1.0
    return np.argmax(keys, axis=1)


# --------------------------------------------------------------------------- the driver

@dataclass(frozen=True, eq=False)
class BanditRun:
    """R independent runs of one algorithm on one bandit.

    Attributes
    ----------
    arms : ndarray of int, shape (R, T)
        ``arms[i, t]``: the arm of pull t (0-based) in run i.
    rewards : ndarray of float, shape (R, T)
        The outcomes.
    regret : ndarray of float, shape (R, T)
        Cumulative pseudo-regret ``regret[i, t] = sum_{s <= t} (mu* - mu_{arms[i, s]})``, the
        regret after t + 1 pulls.
    means : ndarray, shape (K,)
        The arm means.
    counts : ndarray of int, shape (R, K)
        Pulls of each arm after T pulls.
    sums : ndarray of float, shape (R, K)
        Sums of the outcomes of each arm after T pulls.
    algorithm : str
        The algorithm's description.
    """

    arms: np.ndarray
    rewards: np.ndarray
    regret: np.ndarray
    means: np.ndarray
    counts: np.ndarray
    sums: np.ndarray
    algorithm: str

    @property
    def runs(self) -> int:
        """R."""
        return self.arms.shape[0]

    @property
    def horizon(self) -> int:
        """T."""
        return self.arms.shape[1]

    @property
    def mean_regret(self) -> np.ndarray:
        """Mean pseudo-regret curve over the runs, shape (T,); entry t is the regret after t + 1 pulls."""
        return self.regret.mean(axis=0)

    def regret_band(self, z: float = 1.96) -> tuple[np.ndarray, np.ndarray]:
        """Pointwise normal confidence band ``mean -/+ z sd / sqrt(R)`` of the mean regret, two (T,) arrays."""
        half = z * self.regret.std(axis=0, ddof=1 if self.runs > 1 else 0) / np.sqrt(self.runs)
        mean = self.mean_regret
        return mean - half, mean + half

    @property
    def realized_regret(self) -> np.ndarray:
        """``(t + 1) mu* - (sum of the first t + 1 outcomes)``, shape (R, T): the regret in outcomes."""
        steps = np.arange(1, self.horizon + 1)
        return steps * self.means.max() - np.cumsum(self.rewards, axis=1)

    def statistics(self, t: int) -> tuple[np.ndarray, np.ndarray]:
        """Counts (R, K) int and sums (R, K) float after the first t pulls (0 <= t <= T)."""
        if int(t) != t or not 0 <= t <= self.horizon:
            raise ValueError(f"t must be an integer in 0..{self.horizon}, got {t}")
        t = int(t)
        K = self.means.size
        onehot = self.arms[:, :t, None] == np.arange(K)
        return onehot.sum(axis=1), np.einsum("rtk,rt->rk", onehot, self.rewards[:, :t])


def run_bandit(algorithm: BanditAlgorithm, means, horizon: int, runs: int, rng, *,
               kind: str = "bernoulli") -> BanditRun:
    """Run ``algorithm`` for ``horizon`` pulls on ``runs`` independent copies of a bandit.

    Parameters
    ----------
    algorithm : BanditAlgorithm
    means : array_like, shape (K,), or BanditEnvironment
        Arm means in [0, 1] (outcomes drawn by a
        :class:`~course.examples.treatments.BanditEnvironment` of the given ``kind``), or an
        environment, whose own generator then draws the outcomes.
    horizon : int
        T, the number of pulls per run.
    runs : int
        R, the number of independent runs.
    rng : numpy.random.Generator or int
        Source of the algorithm's randomness and, unless an environment is given, of the outcomes
        (two independent streams spawned from it, so that two algorithms run with the same seed
        see the same uniforms behind the outcomes).
    kind : {"bernoulli", "beta"}, keyword-only
        Outcome law when ``means`` is an array.

    Returns
    -------
    BanditRun
        Arms, outcomes and pseudo-regret curves of shape (R, T).
    """
    if not isinstance(algorithm, BanditAlgorithm):
        raise ValueError(f"algorithm must be a BanditAlgorithm, got {type(algorithm).__name__}")
    horizon = positive_int(horizon, "horizon")
    runs = positive_int(runs, "runs")
    rng = np.random.default_rng(rng)
    outcome_rng, choice_rng = rng.spawn(2)
    env = means if isinstance(means, BanditEnvironment) else BanditEnvironment(means, outcome_rng, kind=kind)
    K = env.n_arms
    counts = np.zeros((runs, K), dtype=np.int64)
    sums = np.zeros((runs, K))
    arms = np.empty((horizon, runs), dtype=np.int64)
    rewards = np.empty((horizon, runs))
    for t, (a, x) in enumerate(_drive(algorithm, horizon, counts, sums, env.pull, choice_rng)):
        arms[t], rewards[t] = a, x
    arms, rewards = np.ascontiguousarray(arms.T), np.ascontiguousarray(rewards.T)
    regret = np.cumsum(env.pseudo_regret(arms), axis=1)
    return BanditRun(arms=arms, rewards=rewards, regret=regret, means=env.means.copy(), counts=counts,
                     sums=sums, algorithm=repr(algorithm))


def _drive(algorithm: BanditAlgorithm, horizon: int, counts: np.ndarray, sums: np.ndarray, pull, rng):
    """The loop of :func:`run_bandit` and :func:`regret_curves`: yields the arms and outcomes of each pull.

    ``counts`` (int) and ``sums`` (float), of shape (R, K), are updated in place after each pull;
    ``pull(arms)`` draws the R outcomes.
    """
    runs = counts.shape[0]
    rows = np.arange(runs)
    for t in range(horizon):
        a = np.asarray(algorithm.select(t, counts, sums, rng))
        if a.shape != (runs,):
            raise ValueError(f"{algorithm!r} returned arms of shape {a.shape}, expected ({runs},)")
        x = pull(a)
        counts[rows, a] += 1
        sums[rows, a] += x
        yield a, x


@dataclass(frozen=True, eq=False)
class RegretCurves:
    """Mean pseudo-regret curves of one algorithm on P Bernoulli bandits, R runs each.

    Attributes
    ----------
    means : ndarray, shape (P, K)
        The arm means of each problem.
    mean : ndarray, shape (P, T)
        ``mean[p, t]``: mean over the R runs of the pseudo-regret after t + 1 pulls on problem p.
    lower, upper : ndarray, shape (P, T)
        The pointwise normal band ``mean -/+ z sd / sqrt(R)``, as :meth:`BanditRun.regret_band`.
    runs : int
        R.
    algorithm : str
        The algorithm's description.
    """

    means: np.ndarray
    mean: np.ndarray
    lower: np.ndarray
    upper: np.ndarray
    runs: int
    algorithm: str


def regret_curves(algorithm: BanditAlgorithm, means, horizon: int, runs: int, rng, *,
                  z: float = 1.96) -> RegretCurves:
    """Mean regret curves of ``algorithm`` on many Bernoulli bandits at once.

    The P problems times R runs are driven as P R independent runs of one loop over the T pulls,
    so a grid of problems costs far fewer Python steps than P calls of :func:`run_bandit`.  Only
    the per-problem mean and standard deviation of the regret are kept, never the (P R, T) arms.
    The loop and the draws are those of :func:`run_bandit` (``algorithm.select`` on all the runs),
    so that for one problem the curves are :attr:`BanditRun.mean_regret` and
    :meth:`BanditRun.regret_band` of ``run_bandit`` with the same seed; except that on two-armed
    problems :class:`EpsilonGreedy`, :class:`DecayingEpsilonGreedy`, :class:`UCB1` and
    :class:`KLUCB` apply a two-arm form of their rule (the same choices, ties broken uniformly at
    random, with lighter array operations and other draws: the same laws).

    Parameters
    ----------
    algorithm : BanditAlgorithm
    means : array_like, shape (P, K) or (K,)
        Bernoulli arm means in [0, 1] of each problem.
    horizon : int
        T, the number of pulls per run.
    runs : int
        R, the number of independent runs per problem.
    rng : numpy.random.Generator or int
        Two independent streams are spawned from it: one for the outcomes, one for the
        algorithm's choices (so two algorithms run with the same seed see the same uniforms
        behind the outcomes).
    z : float, keyword-only
        Half-width of the band in standard errors.

    Returns
    -------
    RegretCurves
        Curves of shape (P, T) (P = 1 for a single problem of shape (K,)).
    """
    if not isinstance(algorithm, BanditAlgorithm):
        raise ValueError(f"algorithm must be a BanditAlgorithm, got {type(algorithm).__name__}")
    horizon = positive_int(horizon, "horizon")
    runs = positive_int(runs, "runs")
    problems = np.asarray(means, dtype=np.float64)
    if problems.ndim == 1:
        problems = problems[None, :]
    if problems.ndim != 2 or problems.shape[1] < 1:
        raise ValueError(f"means must have shape (P, K) or (K,), got {np.shape(means)}")
    problems = _probabilities(problems, "means")
    P, K = problems.shape
    rng = np.random.default_rng(rng)
    outcome_rng, choice_rng = rng.spawn(2)
    two_arm = K == 2 and type(algorithm) in _TWO_ARM_RULES
    regrets = (_two_arm_regrets if two_arm else _any_arm_regrets)(algorithm, problems, runs, horizon,
                                                                  choice_rng, outcome_rng)
    mean = np.empty((horizon, P))
    var = np.empty((horizon, P))
    for t, regret in enumerate(regrets):
        by_problem = regret.reshape(P, runs)
        mean[t] = by_problem.mean(axis=1)
        deviation = by_problem - mean[t][:, None]
        var[t] = np.einsum("pr,pr->p", deviation, deviation) / (runs - 1 if runs > 1 else 1)
    half = z * np.sqrt(var) / np.sqrt(runs)
    mean, half = np.ascontiguousarray(mean.T), np.ascontiguousarray(half.T)
    return RegretCurves(means=problems, mean=mean, lower=mean - half, upper=mean + half, runs=runs,
                        algorithm=repr(algorithm))


def _any_arm_regrets(algorithm, problems, runs, horizon, choice_rng, outcome_rng):
    """The pseudo-regrets (P R,) of all the runs after each pull, through ``algorithm.select``."""
    theta = np.repeat(problems, runs, axis=0)                  # (P R, K): run i solves problem i // R
    gaps = theta.max(axis=1, keepdims=True) - theta
    n, K = theta.shape
    rows = np.arange(n)

    def pull(a):                                               # BanditEnvironment.pull, one problem per run
        return (outcome_rng.random(n) < theta[rows, a]).astype(np.float64)

    counts = np.zeros((n, K), dtype=np.int64)
    sums = np.zeros((n, K))
    regret = np.zeros(n)
    for a, _ in _drive(algorithm, horizon, counts, sums, pull, choice_rng):
        regret += gaps[rows, a]
        yield regret


def _two_arm_regrets(algorithm, problems, runs, horizon, choice_rng, outcome_rng):
    """:func:`_any_arm_regrets` for two arms: the choice is a boolean (arm 1 or not), the statistics
    are rows (2, P R), so that no step reduces over the short axis of the arms."""
    theta0, theta1 = (np.repeat(problems[:, k], runs) for k in (0, 1))
    best = np.maximum(theta0, theta1)
    gap0, gap1 = best - theta0, best - theta1
    n = theta0.size
    counts = np.zeros((2, n))
    sums = np.zeros((2, n))
    regret = np.zeros(n)
    rule = _TWO_ARM_RULES[type(algorithm)]
    for t in range(horizon):
        one = rule(algorithm, t, counts, sums, choice_rng)
        x = outcome_rng.random(n) < np.where(one, theta1, theta0)
        counts[1] += one
        counts[0] += ~one
        sums[1] += one & x
        sums[0] += ~one & x
        regret += np.where(one, gap1, gap0)
        yield regret


def _pick_larger(index: np.ndarray, rng) -> np.ndarray:
    """True where arm 1 has the larger index of the (2, n) array; ties broken by a fair coin."""
    one = index[1] > index[0]
    tie = index[1] == index[0]
    if tie.any():
        one[tie] = rng.random(int(tie.sum())) < 0.5
    return one


# The rules below are the ``select`` of their algorithm on statistics laid out as (2, n) rows
# (the same index functions, which act elementwise), returning "arm 1" as a boolean.

def _two_arm_greedy(algorithm, t, counts, sums, rng):
    one = _pick_larger(_empirical_means(counts, sums, unseen=np.inf), rng)
    explore = rng.random(one.size) < algorithm.rate(t, 2)
    if explore.any():
        one[explore] = rng.random(int(explore.sum())) < 0.5
    return one


def _two_arm_ucb1(algorithm, t, counts, sums, rng):
    means = _empirical_means(counts, sums, unseen=0.0)
    return _pick_larger(ucb1_index(means, counts, t, algorithm.exploration), rng)


def _two_arm_klucb(algorithm, t, counts, sums, rng):
    means = np.clip(_empirical_means(counts, sums, unseen=0.0), 0.0, 1.0)
    log_t = np.log(max(t, 1.0))
    budget = log_t + (algorithm.c * np.log(log_t) if log_t > 1 else 0.0)
    if budget <= 0 or not counts.all():                     # the first pulls: the general rule
        return _pick_larger(_kl_ucb(means, counts, float(t), algorithm.c), rng)
    # Only the index of the arm of larger mean is solved for: the other arm's index exceeds it
    # exactly when n_other kl(p_other, q_lead) < budget (kl(p, .) increases beyond p, and
    # q_lead >= p_lead >= p_other).
    lead_one = means[1] > means[0]
    p_lead, p_other = np.where(lead_one, means[1], means[0]), np.where(lead_one, means[0], means[1])
    n_lead, n_other = np.where(lead_one, counts[1], counts[0]), np.where(lead_one, counts[0], counts[1])
    q_lead = np.maximum(_kl_upper(p_lead, budget / n_lead), p_lead)
    q_lead[p_lead >= 1.0] = 1.0
    with np.errstate(divide="ignore", invalid="ignore"):
        head = np.where(p_other > 0, p_other * np.log(p_other / q_lead), 0.0)
        tail = np.where(p_other < 1, (1 - p_other) * np.log((1 - p_other) / (1 - q_lead)), 0.0)
    other_wins = n_other * np.maximum(head + tail, 0.0) < budget
    one = lead_one != other_wins
    tie = (p_lead == p_other) & ((n_lead == n_other) | (p_lead >= 1.0))   # equal indices
    if tie.any():
        one[tie] = rng.random(int(tie.sum())) < 0.5
    return one


#: The two-arm form of the rules whose ``select`` loses most to its reductions over the two arms
#: (Thompson sampling's Beta draws dominate its step: it goes through ``select``).
_TWO_ARM_RULES = {EpsilonGreedy: _two_arm_greedy, DecayingEpsilonGreedy: _two_arm_greedy,
                  UCB1: _two_arm_ucb1, KLUCB: _two_arm_klucb}


# --------------------------------------------------------------------------- validation helpers

def _empirical_means(counts: np.ndarray, sums: np.ndarray, unseen: float) -> np.ndarray:
    """``sums / counts`` of shape (R, K), with ``unseen`` for the arms never pulled."""
    with np.errstate(divide="ignore", invalid="ignore"):
        return np.where(counts > 0, sums / counts, unseen)


def _probabilities(x, what: str) -> np.ndarray:
    x = np.asarray(x, dtype=np.float64)
    if np.any(np.isnan(x)) or np.any((x < 0) | (x > 1)):
        raise ValueError(f"{what} must lie in [0, 1]")
    return x


def _means(means) -> np.ndarray:
    means = np.asarray(means, dtype=np.float64)
    if means.ndim != 1 or means.size < 1:
        raise ValueError(f"means must be a nonempty 1-d array, got shape {means.shape}")
    return _probabilities(means, "means")
