"""The bakery (Example 1.1): the newsvendor problem, and learning the demand from censored sales.

Every morning the baker bakes a >= 0 loaves; the demand D >= 0 of the day has CDF F.  A loaf sold
brings the margin g > 0, an unsold loaf costs the loss l > 0, and nothing is carried over, so the
day's profit is

    R(a) = g (a ^ D) - l (a - D)_+.

There is no state: this is a one-step decision, solved by the quantile of Proposition 1.2,
a* = F^{-1}(g / (g + l)).  Exercise 1.1 (a production cost c, a price p > c and a salvage price
v < c for unsold loaves) is the same problem with g = p - c and l = c - v (:func:`salvage_parameters`).

A baker who fears bad days may look at the lower tail of R(a) instead of its mean:
:func:`cvar_profit` is the CVaR of the profit for many quantities at once and
:func:`cvar_optimal_quantity` its maximizer, the quantile of D at the smaller level alpha g / (g + l).

When F is unknown, the baker only sees her past *sales* min(D, stock): on a day when everything was
sold (a *censored* day) the demand is only known to be at least the stock.  With uncensored records
of the demand, :func:`plug_in_quantity` bakes the empirical quantile.  :func:`simulate_sales`
produces censored data, :func:`naive_demand_estimate` is the empirical law of the sales (biased toward
small demands) and :func:`kaplan_meier` is the product-limit estimate of F, which corrects for the
censoring (Chapter 2).  :func:`bake_and_learn` closes the loop: the stocks that censor the data are
the baker's own past decisions.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import NamedTuple

import numpy as np

from ..checks import as_generator
from ..distribution import QUANTILE_TOL, Distribution

__all__ = ["optimal_quantity", "daily_profit", "profit_law", "expected_profit", "cvar_profit",
           "cvar_optimal_quantity", "salvage_parameters", "plug_in_quantity", "Sales",
           "simulate_sales", "naive_demand_estimate", "ProductLimitEstimate", "kaplan_meier",
           "bake_and_learn"]


def _positive(x, what: str) -> float:
    x = float(x)
    if not np.isfinite(x) or x <= 0:
        raise ValueError(f"{what} must be a finite positive number, got {x!r}")
    return x


def _check_demand(demand) -> Distribution:
    if not isinstance(demand, Distribution):
        raise ValueError(f"demand must be a Distribution, got {type(demand).__name__}")
    if demand.min() < 0:
        raise ValueError(f"the demand must be nonnegative; its law has the atom {demand.min()!r}")
    return demand


def _quantities(quantities) -> np.ndarray:
    a = np.asarray(quantities, dtype=np.float64)
    if not np.all(np.isfinite(a)) or np.any(a < 0):
        raise ValueError("quantities baked must be finite and nonnegative")
    return a


# ------------------------------------------------------------------ the newsvendor

def optimal_quantity(demand: Distribution, margin: float, loss: float) -> float:
    """The newsvendor quantity a* = F^{-1}(g / (g + l)) of Proposition 1.2.

    Parameters
    ----------
    demand : Distribution
        Law of the demand D >= 0 (CDF F).
    margin : float
        g > 0, gained per loaf sold.
    loss : float
        l > 0, lost per loaf unsold.

    Returns
    -------
    float
        The lower generalized inverse of F at tau = g / (g + l): the smallest maximizer of the
        expected profit.  When F equals tau on an interval, every point of
        [F^{-1}(tau), F^{-1}(tau+)] is optimal as well.
    """
    demand = _check_demand(demand)
    g, l = _positive(margin, "margin"), _positive(loss, "loss")
    return float(demand.quantile(g / (g + l)))


def daily_profit(quantity, demand, margin: float, loss: float):
    """The profit g (a ^ d) - l (a - d)_+ of baking a loaves on a day of demand d (Example 1.1).

    Parameters
    ----------
    quantity : float or array_like
        Quantities a >= 0.
    demand : float or array_like
        Demands d >= 0 (numbers, not a law), broadcast against ``quantity``.
    margin, loss : float
        g > 0 and l > 0.

    Returns
    -------
    float or ndarray
        The profits, with the broadcast shape of ``quantity`` and ``demand``.
    """
    g, l = _positive(margin, "margin"), _positive(loss, "loss")
    a = _quantities(quantity)
    d = np.asarray(demand, dtype=np.float64)
    if not np.all(np.isfinite(d)) or np.any(d < 0):
        raise ValueError("demands must be finite and nonnegative")
    r = g * np.minimum(a, d) - l * np.maximum(a - d, 0.0)
    return float(r) if r.ndim == 0 else r


def profit_law(demand: Distribution, quantity: float, margin: float, loss: float) -> Distribution:
    """Law of the day's profit R(a) = g (a ^ D) - l (a - D)_+ for the quantity a (Example 1.1).

    Parameters
    ----------
    demand : Distribution
        Law of D >= 0.
    quantity : float
        a >= 0, the number of loaves baked.
    margin, loss : float
        g > 0 and l > 0.

    Returns
    -------
    Distribution
        Its atoms are at most g a (reached when D >= a); its mean is ``expected_profit``.
    """
    demand = _check_demand(demand)
    g, l = _positive(margin, "margin"), _positive(loss, "loss")
    a = float(_quantities(quantity))
    return demand.map(lambda d: g * np.minimum(a, d) - l * np.maximum(a - d, 0.0))


def expected_profit(demand: Distribution, quantities, margin: float, loss: float):
    """The expected profit phi(a) = E[R(a)] for many quantities at once (Proposition 1.2).

    Uses phi(a) = g a - (g + l) E[(a - D)_+], with E[(a - D)_+] = a F(a) - E[D 1{D <= a}].

    Parameters
    ----------
    demand : Distribution
        Law of D >= 0.
    quantities : float or array_like
        Quantities a >= 0, any shape.
    margin, loss : float
        g > 0 and l > 0.

    Returns
    -------
    float or ndarray
        phi at each quantity, with the shape of ``quantities``.
    """
    demand = _check_demand(demand)
    g, l = _positive(margin, "margin"), _positive(loss, "loss")
    a = _quantities(quantities)
    atoms, probs = demand.atoms, demand.probs
    cum_p = np.concatenate([[0.0], np.cumsum(probs)])
    cum_pd = np.concatenate([[0.0], np.cumsum(probs * atoms)])
    k = np.searchsorted(atoms, a, side="right")            # number of atoms <= a
    overage = a * cum_p[k] - cum_pd[k]                     # E[(a - D)_+]
    phi = g * a - (g + l) * overage
    return float(phi) if phi.ndim == 0 else phi


def _level(alpha) -> float:
    alpha = float(alpha)
    if not 0.0 < alpha <= 1.0:  # also rejects nan
        raise ValueError(f"alpha must lie in (0, 1], got {alpha!r}")
    return alpha


def cvar_profit(demand: Distribution, quantities, margin: float, loss: float, alpha: float):
    """CVaR at level alpha of the profit R(a), for many quantities at once.

    The profit r(a, d) = g a - (g + l)(a - d)_+ is nondecreasing in d, so the worst alpha-fraction
    of days are those of the alpha-fraction of smallest demands, and

        CVaR_alpha(R(a)) = g a - (g + l) / alpha * E_alpha[(a - D)_+],

    where E_alpha integrates against the lower alpha-tail of D: the atoms below the alpha-quantile
    x_i with their probabilities, and x_i with the rest of the mass alpha - P(D < x_i).  With
    alpha = 1 this is the expected profit of :func:`expected_profit`.

    Parameters
    ----------
    demand : Distribution
        Law of D >= 0.
    quantities : float or array_like
        Quantities a >= 0, any shape.
    margin, loss : float
        g > 0 and l > 0.
    alpha : float in (0, 1]
        Risk level: the mean of the worst alpha-fraction of days.

    Returns
    -------
    float or ndarray
        The CVaR at each quantity, with the shape of ``quantities``.
    """
    demand = _check_demand(demand)
    g, l = _positive(margin, "margin"), _positive(loss, "loss")
    alpha = _level(alpha)
    a = _quantities(quantities)
    atoms, probs = demand.atoms, demand.probs
    i = int(np.searchsorted(atoms, demand.quantile(alpha)))    # index of the alpha-quantile
    mass = probs[: i + 1].copy()
    mass[i] = max(alpha - probs[:i].sum(), 0.0)               # the split atom
    cum_m = np.concatenate([[0.0], np.cumsum(mass)])
    cum_md = np.concatenate([[0.0], np.cumsum(mass * atoms[: i + 1])])
    k = np.searchsorted(atoms[: i + 1], a, side="right")       # tail atoms <= a
    overage = a * cum_m[k] - cum_md[k]                        # alpha * E_alpha[(a - D)_+]
    value = g * a - (g + l) * overage / alpha
    return float(value) if value.ndim == 0 else value


def cvar_optimal_quantity(demand: Distribution, margin: float, loss: float, alpha: float) -> float:
    """The quantity maximizing the CVaR at level alpha of the profit: F^{-1}(alpha g / (g + l)).

    CVaR_alpha(R(a)) is concave in a (a CVaR of profits concave in a), with right derivative
    g - (g + l) min(F(a), alpha) / alpha; it is nonpositive exactly when F(a) >= alpha g / (g + l).
    So the risk-averse baker follows the rule of Proposition 1.2 at the level alpha tau instead of
    tau = g / (g + l): she bakes less, and alpha = 1 gives back the newsvendor quantity.

    Parameters
    ----------
    demand : Distribution
        Law of D >= 0.
    margin, loss : float
        g > 0 and l > 0.
    alpha : float in (0, 1]
        Risk level.

    Returns
    -------
    float
        The smallest maximizer, the lower generalized inverse of F at alpha g / (g + l).
    """
    demand = _check_demand(demand)
    g, l = _positive(margin, "margin"), _positive(loss, "loss")
    return float(demand.quantile(_level(alpha) * g / (g + l)))


def salvage_parameters(price: float, cost: float, salvage: float) -> tuple[float, float]:
    """Margin and loss of the newsvendor with a salvage value (Exercise 1.1).

    A loaf costs c to bake and sells at p; an unsold loaf is sold the next day at v.  The profit
    p (a ^ D) - c a + v (a - D)_+ equals (p - c)(a ^ D) - (c - v)(a - D)_+ because
    a = (a ^ D) + (a - D)_+, so the problem is Example 1.1 with g = p - c and l = c - v, and the
    optimal quantity is the quantile of D at level (p - c) / (p - v).

    Parameters
    ----------
    price, cost, salvage : float
        p > c > v.

    Returns
    -------
    (margin, loss) : tuple of float
        (p - c, c - v).
    """
    p, c, v = float(price), float(cost), float(salvage)
    if not all(np.isfinite([p, c, v])):
        raise ValueError("price, cost and salvage must be finite numbers")
    if not p > c:
        raise ValueError(f"the price must exceed the cost (p > c), got p={p!r}, c={c!r}")
    if not c > v:
        raise ValueError(f"the salvage price must be below the cost (v < c), got c={c!r}, v={v!r}")
    return p - c, c - v


# ------------------------------------------------------------------ learning from sales

def plug_in_quantity(demand_samples, margin: float, loss: float):
    """The newsvendor quantity of the empirical law: the lower tau-quantile of past demands.

    With n recorded demands x_1, ..., x_n (not censored), the empirical CDF reaches
    tau = g / (g + l) first at the order statistic x_(k) with k = ceil(n tau), so the plug-in rule
    bakes x_(k).  A level that exceeds k / n by less than ``QUANTILE_TOL`` counts as reached, as
    in :meth:`Distribution.quantile`.

    Parameters
    ----------
    demand_samples : array_like, shape (..., n)
        Past demands along the last axis (one row per independent history), n >= 1.
    margin, loss : float
        g > 0 and l > 0.

    Returns
    -------
    float or ndarray, shape (...)
        One quantity per history; equal to
        ``Distribution.from_samples(row).quantile(g / (g + l))`` for each row.
    """
    g, l = _positive(margin, "margin"), _positive(loss, "loss")
    x = np.asarray(demand_samples, dtype=np.float64)
    if x.ndim == 0 or x.shape[-1] == 0:
        raise ValueError(f"demand_samples must have a nonempty last axis, got shape {x.shape}")
    if not np.all(np.isfinite(x)):
        raise ValueError("demand_samples must be finite")
    n = x.shape[-1]
    tau = g / (g + l)
    k = min(max(int(np.ceil(n * (tau - QUANTILE_TOL))) - 1, 0), n - 1)
    value = np.partition(x, k, axis=-1)[..., k]
    return float(value) if value.ndim == 0 else value


class Sales(NamedTuple):
    """Observed sales of ``n`` days.

    Attributes
    ----------
    sales : ndarray of float, shape (n,)
        min(D, stock) of each day.
    censored : ndarray of bool, shape (n,)
        True on the days where the stock ran out (D >= stock): the demand is then only known to
        be at least the sales.
    """

    sales: np.ndarray
    censored: np.ndarray


def simulate_sales(demand: Distribution, stock, n_days: int, rng) -> Sales:
    """Draw ``n_days`` independent demands and return what the baker sees: the sales.

    Parameters
    ----------
    demand : Distribution
        Law of D >= 0.
    stock : float or array_like, shape (n_days,)
        Quantity available each day (one number for every day, or one per day), >= 0.
    n_days : int
        Number of days.
    rng : numpy.random.Generator or int
        Source of randomness (an int is used as a seed).

    Returns
    -------
    Sales
        ``sales = min(D, stock)`` and ``censored = (D >= stock)``.
    """
    demand = _check_demand(demand)
    if int(n_days) != n_days or n_days < 1:
        raise ValueError(f"n_days must be a positive integer, got {n_days!r}")
    n_days = int(n_days)
    stock = np.asarray(stock, dtype=np.float64)
    if stock.ndim == 0:
        stock = np.full(n_days, float(stock))
    if stock.shape != (n_days,):
        raise ValueError(f"stock must be a number or an array of shape ({n_days},), got {stock.shape}")
    if not np.all(np.isfinite(stock)) or np.any(stock < 0):
        raise ValueError("stocks must be finite and nonnegative")
    if rng is None:
        raise ValueError("an explicit rng is needed (a numpy.random.Generator or an int seed)")
    rng = as_generator(rng)
    d = demand.sample(n_days, rng)
    return Sales(np.minimum(d, stock), d >= stock)


def naive_demand_estimate(sales) -> Distribution:
    """The empirical law of the sales, taken as if they were demands.

    Under censoring it is stochastically smaller than the demand: on a censored day it records the
    stock instead of the (larger or equal) demand, so its CDF lies above F.

    Parameters
    ----------
    sales : array_like, shape (n,)

    Returns
    -------
    Distribution
    """
    return Distribution.from_samples(sales)


@dataclass(frozen=True, eq=False)
class ProductLimitEstimate:
    """The Kaplan-Meier estimate of the demand's CDF (see :func:`kaplan_meier`).

    Attributes
    ----------
    support : ndarray, shape (k,)
        The distinct uncensored sales, increasing: the only points where the estimate jumps.
    cdf : ndarray, shape (k,)
        Estimated F at ``support``.
    at_risk : ndarray of int, shape (k,)
        Number of days whose demand could equal ``support[j]`` and was not known to be smaller:
        uncensored days with sales >= support[j] and censored days with sales > support[j].
    events : ndarray of int, shape (k,)
        Number of uncensored days with sales equal to ``support[j]``.
    largest_sale : float
        Largest observed sale, censored or not.
    """

    support: np.ndarray
    cdf: np.ndarray
    at_risk: np.ndarray
    events: np.ndarray
    largest_sale: float

    def __call__(self, x):
        """Estimated F(x), a right-continuous step function; vectorized over ``x``."""
        x = np.asarray(x, dtype=np.float64)
        values = np.concatenate([[0.0], self.cdf])[np.searchsorted(self.support, x, side="right")]
        return float(values) if values.ndim == 0 else values

    @property
    def residual_mass(self) -> float:
        """1 - F_n beyond the largest uncensored sale: mass the data only place "above some stock"."""
        return float(1.0 - self.cdf[-1]) if self.cdf.size else 1.0

    def to_distribution(self, tail_value: float | None = None) -> Distribution:
        """A proper law: the jumps of the estimate, plus the residual mass at ``tail_value``.

        Parameters
        ----------
        tail_value : float, optional
            Where to put :attr:`residual_mass`; by default the largest sale (Efron's convention of
            treating the largest observation as uncensored).  It must not be below the support.
            The true demand on those days was at least their stock, so this completion tends to
            understate the upper tail.
        """
        tail = self.largest_sale if tail_value is None else float(tail_value)
        if self.support.size and tail < self.support[-1]:
            raise ValueError(f"tail_value {tail!r} is below the largest uncensored sale {self.support[-1]!r}")
        jumps = np.diff(np.concatenate([[0.0], self.cdf]))
        atoms = np.concatenate([self.support, [tail]])
        probs = np.concatenate([jumps, [self.residual_mass]])
        return Distribution(atoms, np.maximum(probs, 0.0))


def kaplan_meier(sales, censored) -> ProductLimitEstimate:
    """Product-limit (Kaplan-Meier) estimate of the demand's CDF from right-censored sales.

    Write h(x) = P(D = x | D >= x).  A day with uncensored sales x says D = x; a censored day with
    sales x says only D >= x, so it is *at risk* at every value below x but not at x itself (it
    cannot tell whether the demand was exactly x).  At each distinct uncensored value x_j the hazard
    is estimated by events / at risk, and

        F_n(x) = 1 - prod_{x_j <= x} (1 - events_j / at_risk_j).

    With this convention a censored sale tied with an uncensored one is not counted as a survivor,
    which is the nonparametric maximum-likelihood estimate for data of the form "D >= stock".

    Beyond the largest uncensored sale x_max the estimate is flat: F_n(x) = F_n(x_max) for x >= x_max.
    If some day was censored above x_max, F_n(x_max) < 1 and the remaining mass
    (:attr:`ProductLimitEstimate.residual_mass`) is known only to lie above the stocks of those
    days: the data cannot say where.  With a constant stock s the estimate is the empirical CDF
    below s and leaves P(D >= s) undistributed, so it only differs from the naive estimate when the
    stocks vary.

    Parameters
    ----------
    sales : array_like, shape (n,)
        Observed sales, >= 0.
    censored : array_like of bool, shape (n,)
        Whether each day ran out of stock.

    Returns
    -------
    ProductLimitEstimate
        Call it for F_n(x); ``.to_distribution()`` gives a proper law.
    """
    x = np.asarray(sales, dtype=np.float64)
    c = np.asarray(censored)
    if x.ndim != 1 or x.size == 0:
        raise ValueError(f"sales must be a nonempty one-dimensional array, got shape {x.shape}")
    if c.shape != x.shape or c.dtype != bool:
        raise ValueError(f"censored must be a boolean array of the same shape as sales {x.shape}")
    if not np.all(np.isfinite(x)) or np.any(x < 0):
        raise ValueError("sales must be finite and nonnegative")
    exact, cens = np.sort(x[~c]), np.sort(x[c])
    support, events = np.unique(exact, return_counts=True)
    at_risk = (exact.size - np.searchsorted(exact, support, side="left")
               + cens.size - np.searchsorted(cens, support, side="right"))
    survival = np.cumprod(1.0 - events / at_risk)
    return ProductLimitEstimate(support=support, cdf=1.0 - survival, at_risk=at_risk, events=events,
                                largest_sale=float(x.max()))


# ------------------------------------------------------------------ deciding and learning in turn

_ESTIMATORS = ("naive", "kaplan-meier")


def bake_and_learn(demand: Distribution, margin: float, loss: float, first_stock: int, n_rounds: int,
                   days_per_round: int, rng, estimator: str = "naive", jitter: int = 0) -> np.ndarray:
    """A baker who re-estimates the demand from her own censored sales and bakes the plug-in quantile.

    Round k lasts ``days_per_round`` days.  On each day she bakes her current quantity s_k plus an
    independent uniform integer in [-jitter, jitter] (clipped at 0): ``jitter > 0`` is deliberate
    exploration.  At the end of the round she estimates F from *all* the sales seen so far, with the
    empirical law of the sales (``"naive"``) or the Kaplan-Meier estimate (``"kaplan-meier"``,
    completed by :meth:`ProductLimitEstimate.to_distribution`), and s_{k+1} is the
    g / (g + l)-quantile of that estimate (Proposition 1.2).

    Without exploration the baker learns nothing above her stock: started below the newsvendor
    quantity, the naive baker keeps s_k = s_0 forever (the naive CDF jumps to 1 at the stock), and
    so does the Kaplan-Meier baker, whose estimate then coincides with the naive one.

    Parameters
    ----------
    demand : Distribution
        True law of the daily demand, D >= 0.
    margin, loss : float
        g > 0 and l > 0.
    first_stock : int
        s_0 >= 0.
    n_rounds, days_per_round : int
        Numbers of rounds and of days per round, >= 1.
    rng : numpy.random.Generator or int
    estimator : {"naive", "kaplan-meier"}
    jitter : int, default 0
        Half-width of the daily exploration around s_k, >= 0.

    Returns
    -------
    ndarray of float, shape (n_rounds + 1,)
        s_0, s_1, ..., s_{n_rounds}.
    """
    demand = _check_demand(demand)
    g, l = _positive(margin, "margin"), _positive(loss, "loss")
    if estimator not in _ESTIMATORS:
        raise ValueError(f"estimator must be one of {_ESTIMATORS}, got {estimator!r}")
    for value, what in ((first_stock, "first_stock"), (jitter, "jitter")):
        if int(value) != value or value < 0:
            raise ValueError(f"{what} must be a nonnegative integer, got {value!r}")
    for value, what in ((n_rounds, "n_rounds"), (days_per_round, "days_per_round")):
        if int(value) != value or value < 1:
            raise ValueError(f"{what} must be a positive integer, got {value!r}")
    if rng is None:
        raise ValueError("an explicit rng is needed (a numpy.random.Generator or an int seed)")
    rng = as_generator(rng)
    n_rounds, days, jitter = int(n_rounds), int(days_per_round), int(jitter)
    stocks = np.empty(n_rounds + 1)
    stocks[0] = float(first_stock)
    sales = np.empty(n_rounds * days)
    censored = np.empty(n_rounds * days, dtype=bool)
    tau = g / (g + l)
    for k in range(n_rounds):                       # a loop over time: each round uses the last estimate
        daily = np.maximum(stocks[k] + rng.integers(-jitter, jitter + 1, size=days), 0.0)
        seen = simulate_sales(demand, daily, days, rng)
        sales[k * days:(k + 1) * days], censored[k * days:(k + 1) * days] = seen.sales, seen.censored
        if estimator == "naive":
            law = naive_demand_estimate(sales[:(k + 1) * days])
        else:
            law = kaplan_meier(sales[:(k + 1) * days], censored[:(k + 1) * days]).to_distribution()
        stocks[k + 1] = law.quantile(tau)
    return stocks
