"""Machine replacement (Example 1.8): continuous wear, its discretization, and a simulator.

The continuous model.  At the beginning of year t the wear is ``S_t >= 0``.  The owner either
keeps the machine, paying the maintenance cost ``c(S_t)``, or replaces it, paying
``C + c(0)``; during the year the wear grows by ``X_{t+1} ~ Exponential`` (mean ``wear_mean``),
so that ``S_{t+1} = S_t + X_{t+1}`` after keeping and ``S_{t+1} = X_{t+1}`` after replacing.
Rewards are the negated costs (Remark 1.11 (iv)).

The discretization (what :func:`discretize_machine` builds).  Grid points ``s_k = k * delta`` for
``k = 0..K`` with ``K = ceil(max_wear / delta)``.  State k stands for the wear cell
``[s_k - delta/2, s_k + delta/2)`` (cut at 0 for k = 0), and the last state K for everything from
``s_K - delta/2`` on.  From state k, the next wear ``s_k + X`` (keep) or ``X`` (replace) is sent to
the cell it falls in, with the *exact* exponential mass of that cell; the tail beyond the cap
goes to the last cell, which keeping never leaves.  The cost of state k is ``c(s_k)``, evaluated
at the grid point.  In words: the discrete model is the continuous one in which the wear is
rounded to the nearest grid point at the beginning of every year (and frozen at the cap).
Rounding to the nearest point, rather than down, keeps the rounding error centred, so that
values converge to the continuous ones as ``delta -> 0`` (see :func:`simulate_machine`).
Choose ``max_wear`` well beyond the wear at which replacing becomes optimal: above the cap the
cost of an increasing ``c`` is underestimated.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Callable

import numpy as np

from ..mdp import FiniteMDP

__all__ = ["MachineParameters", "MachineTrajectories", "machine_replacement", "discretize_machine",
           "wear_grid", "default_max_wear", "threshold_policy", "threshold_rule",
           "replacement_thresholds", "simulate_machine", "threshold_average_cost",
           "optimal_average_threshold", "effective_threshold", "KEEP", "REPLACE", "MAX_DENSE_BYTES"]

#: Largest memory (bytes) that :func:`discretize_machine` accepts for its dense kernel.
MAX_DENSE_BYTES = 512 * 2**20

#: Action indices.
KEEP, REPLACE = 0, 1


@dataclass(frozen=True)
class MachineParameters:
    """The continuous model of Example 1.8.

    Attributes
    ----------
    horizon : int
        H, the number of years (decisions).
    replacement_price : float
        C, the price of a new machine (paid on top of ``c(0)``), C >= 0.
    wear_mean : float
        Mean of the yearly wear increment X, exponential with rate ``1 / wear_mean``.
    cost_intercept, cost_slope : float
        a and b of the linear maintenance cost ``c(s) = a + b s`` (b >= 0), used unless
        ``maintenance_cost`` is given.
    maintenance_cost : callable, optional
        A nondecreasing, vectorized ``c(s)`` (array in, array of the same shape out) replacing the
        linear family; it is checked to be finite and nondecreasing on the grid of the model.
    initial_wear : float
        S_1 >= 0, the wear at the start (0: a new machine).
    """

    horizon: int = 10
    replacement_price: float = 5.0
    wear_mean: float = 1.0
    cost_intercept: float = 0.0
    cost_slope: float = 1.0
    maintenance_cost: Callable[[np.ndarray], np.ndarray] | None = None
    initial_wear: float = 0.0

    def __post_init__(self):
        H = self.horizon
        if int(H) != H or H < 1:
            raise ValueError(f"horizon must be a positive integer, got {H}")
        checks = [("replacement_price", self.replacement_price, 0.0), ("wear_mean", self.wear_mean, None),
                  ("cost_intercept", self.cost_intercept, -np.inf), ("cost_slope", self.cost_slope, 0.0),
                  ("initial_wear", self.initial_wear, 0.0)]
        for name, value, low in checks:
            value = float(value)
            if not np.isfinite(value):
                raise ValueError(f"{name} must be finite, got {value}")
            if low is None and value <= 0:
                raise ValueError(f"{name} must be positive, got {value}")
            if low is not None and value < low:
                raise ValueError(f"{name} must be at least {low}, got {value}")
        if self.maintenance_cost is not None and not callable(self.maintenance_cost):
            raise ValueError("maintenance_cost must be a callable c(s) or None")

    def cost(self, wear) -> np.ndarray:
        """Maintenance cost ``c(s)`` at the wear levels ``wear`` (any shape), as floats."""
        wear = np.asarray(wear, dtype=np.float64)
        if self.maintenance_cost is None:
            return self.cost_intercept + self.cost_slope * wear
        try:
            cost = np.broadcast_to(np.asarray(self.maintenance_cost(wear), dtype=np.float64), wear.shape)
        except (TypeError, ValueError) as exc:
            raise ValueError(f"maintenance_cost must map an array of wear levels to an array of the "
                             f"same shape: {exc}") from None
        if not np.all(np.isfinite(cost)):
            raise ValueError("maintenance_cost returned a non-finite cost")
        return cost


@dataclass(frozen=True)
class MachineTrajectories:
    """``n`` simulated years of the continuous model (0-based times).

    Attributes
    ----------
    wear : ndarray, shape (n, H+1)
        ``wear[:, t]`` is the book's S_{t+1}.
    actions : ndarray of int, shape (n, H)
        ``KEEP`` (0) or ``REPLACE`` (1).
    rewards : ndarray, shape (n, H)
        Negated costs of each year.
    returns : ndarray, shape (n,)
        Total reward, minus the total cost over H years.
    """

    wear: np.ndarray
    actions: np.ndarray
    rewards: np.ndarray
    returns: np.ndarray


# ----------------------------------------------------------------------------- discretization

def default_max_wear(params: MachineParameters) -> float:
    """Default cap of the grid: the initial wear plus ``H + 6 sqrt(H) + 6`` mean increments.

    A machine never replaced has wear ``S_1 + Gamma(H)`` (in units of ``wear_mean``); its chance
    of passing this cap within H years is below 3e-6 for every H.
    """
    H = params.horizon
    return float(params.initial_wear + params.wear_mean * (H + 6.0 * np.sqrt(H) + 6.0))


def wear_grid(params: MachineParameters, cell_width: float = 0.1, max_wear: float | None = None) -> np.ndarray:
    """Grid points ``s_k = k * cell_width``, ``k = 0..ceil(max_wear / cell_width)``; shape (S,).

    These are the representative wear levels of the states of :func:`discretize_machine`.
    """
    delta, cap = _grid_sizes(params, cell_width, max_wear)
    K = int(np.ceil(cap / delta - 1e-9))
    return delta * np.arange(K + 1)


def discretize_machine(params: MachineParameters, cell_width: float = 0.1,
                       max_wear: float | None = None) -> FiniteMDP:
    """The discretized machine-replacement MDP (construction in the module docstring).

    Parameters
    ----------
    params : MachineParameters
    cell_width : float
        delta, the width of the wear cells.
    max_wear : float, optional
        The cap s_max; :func:`default_max_wear` when omitted.

    Returns
    -------
    FiniteMDP
        Stationary, S = K + 1 states (the wear cells, named by their grid point), actions
        ``("keep", "replace")``, kernel (S, 2, S) broadcast to H years, rewards ``-c(s_k)`` and
        ``-(C + c(0))``; ``mu`` is the point mass on the cell of ``params.initial_wear``.

    Raises
    ------
    ValueError
        On a non-positive cell width, a cap below one cell, or a cost that is not finite and
        nondecreasing on the grid.
    """
    points = wear_grid(params, cell_width, max_wear)
    delta, S = points[1] - points[0], points.size
    if S * 2 * S * 8 > MAX_DENSE_BYTES:
        raise ValueError(f"a grid of {S} cells needs a dense kernel of {S * 2 * S * 8 / 2**20:.0f} MiB; "
                         f"take a wider cell_width or a smaller max_wear")
    K = S - 1
    rate = 1.0 / params.wear_mean
    # masses of the cells at offset m = j - k from the current point, and tails P(X >= (m - 1/2) delta)
    m = np.arange(S)
    tail = np.exp(-rate * delta * np.maximum(m - 0.5, 0.0))
    mass = np.empty(S)
    mass[0] = -np.expm1(-rate * delta / 2)
    mass[1:] = tail[1:] * -np.expm1(-rate * delta)
    offset = m[None, :] - m[:, None]                    # (k, j) -> j - k
    keep = np.where(offset >= 0, mass[np.clip(offset, 0, K)], 0.0)
    keep[:, K] = tail[K - m]                            # everything beyond the cap, last cell included
    P = np.empty((S, 2, S))
    P[:, KEEP] = keep
    P[:, REPLACE] = keep[0]

    cost = params.cost(points)
    if np.any(np.diff(cost) < -1e-12 * np.maximum(1.0, np.abs(cost[1:]))):
        k = int(np.argmax(np.diff(cost) < 0))
        raise ValueError(f"maintenance cost must be nondecreasing, but c({points[k + 1]:g}) = {cost[k + 1]:g} "
                         f"< c({points[k]:g}) = {cost[k]:g}")
    r = np.empty((S, 2))
    r[:, KEEP] = -cost
    r[:, REPLACE] = -(params.replacement_price + params.cost(0.0))
    mu = np.zeros(S)
    mu[_cell_index(params.initial_wear, delta, K)] = 1.0
    names = [f"wear {s:.4g}" for s in points[:-1]] + [f"wear {points[-1]:.4g}+"]
    return FiniteMDP(P, r, mu, state_names=names, action_names=("keep", "replace"),
                     horizon=params.horizon)


def machine_replacement(H: int = 10, replacement_price: float = 5.0, wear_mean: float = 1.0,
                        cost_intercept: float = 0.0, cost_slope: float = 1.0, *,
                        maintenance_cost: Callable | None = None, initial_wear: float = 0.0,
                        cell_width: float = 0.1, max_wear: float | None = None) -> FiniteMDP:
    """Example 1.8 with its parameters in words, discretized as in the module docstring.

    Parameters
    ----------
    H : int
        Number of years (the book's H).
    replacement_price : float
        The book's C.
    wear_mean : float
        Mean of the exponential yearly increment X_{t+1}.
    cost_intercept, cost_slope : float
        a, b of the maintenance cost c(s) = a + b s (the book's c), unless ``maintenance_cost``
        (a nondecreasing vectorized callable) is given.
    initial_wear : float
        The book's S_1.
    cell_width, max_wear : float
        delta and s_max of the grid.

    Returns
    -------
    FiniteMDP
        See :func:`discretize_machine`; ``MachineParameters`` with the same words gives the
        continuous model for :func:`simulate_machine`.
    """
    params = MachineParameters(horizon=H, replacement_price=replacement_price, wear_mean=wear_mean,
                               cost_intercept=cost_intercept, cost_slope=cost_slope,
                               maintenance_cost=maintenance_cost, initial_wear=initial_wear)
    return discretize_machine(params, cell_width, max_wear)


def _grid_sizes(params: MachineParameters, cell_width, max_wear) -> tuple[float, float]:
    if not isinstance(params, MachineParameters):
        raise ValueError(f"params must be a MachineParameters, got {type(params).__name__}")
    delta = float(cell_width)
    if not np.isfinite(delta) or delta <= 0:
        raise ValueError(f"cell_width must be positive, got {cell_width}")
    cap = default_max_wear(params) if max_wear is None else float(max_wear)
    if not np.isfinite(cap) or cap < delta:
        raise ValueError(f"max_wear must be at least one cell width ({delta:g}), got {max_wear}")
    return delta, cap


def _cell_index(wear, delta: float, K: int) -> np.ndarray | int:
    """Index of the cell holding ``wear`` (rounding to the nearest grid point, capped at K)."""
    index = np.minimum(np.floor(np.asarray(wear, dtype=np.float64) / delta + 0.5), K).astype(np.int64)
    return int(index) if index.ndim == 0 else index


# ----------------------------------------------------------------------------- threshold rules

def _thresholds(threshold, H: int) -> np.ndarray:
    theta = np.asarray(threshold, dtype=np.float64)
    if theta.ndim == 0:
        theta = np.full(H, float(theta))
    if theta.shape != (H,):
        raise ValueError(f"threshold must be a number or an array of shape ({H},), got shape {theta.shape}")
    if np.any(np.isnan(theta)):
        raise ValueError("threshold must not be NaN (use inf for 'never replace')")
    return theta


def threshold_policy(points, threshold, H: int) -> np.ndarray:
    """Deterministic Markov policy "replace iff the wear is at least theta_t" on the grid.

    Parameters
    ----------
    points : ndarray, shape (S,)
        Grid points from :func:`wear_grid`.
    threshold : float or array_like, shape (H,)
        theta_t for each 0-based year t (``inf``: never replace).
    H : int
        Number of years.

    Returns
    -------
    ndarray of int, shape (H, S)
    """
    points = np.asarray(points, dtype=np.float64)
    theta = _thresholds(threshold, H)
    return np.where(points[None, :] >= theta[:, None], REPLACE, KEEP).astype(np.int64)


def threshold_rule(threshold) -> Callable[[int, np.ndarray], np.ndarray]:
    """The same rule for :func:`simulate_machine`: ``policy_fn(t, wear) = wear >= theta_t``."""
    theta = np.asarray(threshold, dtype=np.float64)
    if theta.ndim > 1 or np.any(np.isnan(theta)):
        raise ValueError("threshold must be a number or a 1-d array of numbers, one per year")

    def rule(t: int, wear: np.ndarray) -> np.ndarray:
        return wear >= (theta if theta.ndim == 0 else theta[t])

    return rule


def replacement_thresholds(policy, points) -> np.ndarray:
    """Smallest grid wear at which ``policy`` replaces, for each year; ``inf`` if it never does.

    Parameters
    ----------
    policy : array_like of int, shape (H, S)
    points : ndarray, shape (S,)

    Returns
    -------
    ndarray, shape (H,)
    """
    policy = np.asarray(policy)
    points = np.asarray(points, dtype=np.float64)
    if policy.ndim != 2 or policy.shape[1] != points.size:
        raise ValueError(f"policy must have shape (H, {points.size}), got {policy.shape}")
    replaced = policy == REPLACE
    first = np.argmax(replaced, axis=1)
    return np.where(replaced.any(axis=1), points[first], np.inf)


# ----------------------------------------------------------------------------- simulation

def simulate_machine(params: MachineParameters, policy_fn, n: int, rng) -> MachineTrajectories:
    """Simulate the continuous-wear model under a rule ``policy_fn(t, wear) -> replace?``.

    Parameters
    ----------
    params : MachineParameters
    policy_fn : callable
        ``policy_fn(t, wear)`` with 0-based year t and ``wear`` of shape (n,) returns, for each
        machine, ``True`` / ``REPLACE`` (1) to replace or ``False`` / ``KEEP`` (0) to keep.
    n : int
        Number of independent machines.
    rng : numpy.random.Generator or int
        Source of the exponential increments (a seed is accepted).

    Returns
    -------
    MachineTrajectories
        The Monte Carlo mean of ``returns`` estimates the value of the rule in the continuous model,
        with standard error ``returns.std() / sqrt(n)``.
    """
    if not isinstance(params, MachineParameters):
        raise ValueError(f"params must be a MachineParameters, got {type(params).__name__}")
    if int(n) != n or n < 1:
        raise ValueError(f"n must be a positive integer, got {n}")
    if not callable(policy_fn):
        raise ValueError("policy_fn must be a callable policy_fn(t, wear)")
    rng = np.random.default_rng(rng)
    n, H = int(n), params.horizon
    wear = np.empty((n, H + 1))
    actions = np.empty((n, H), dtype=np.int64)
    rewards = np.empty((n, H))
    wear[:, 0] = params.initial_wear
    replace_cost = params.replacement_price + float(params.cost(0.0))
    for t in range(H):
        s = wear[:, t]
        chosen = np.asarray(policy_fn(t, s.copy()))
        if chosen.shape != (n,) or not np.all((chosen == 0) | (chosen == 1)):
            raise ValueError(f"policy_fn must return {n} values in {{0, 1}} (keep, replace) at t={t}")
        replace = chosen.astype(bool)
        actions[:, t] = replace
        rewards[:, t] = -np.where(replace, replace_cost, params.cost(s))
        wear[:, t + 1] = np.where(replace, 0.0, s) + rng.exponential(params.wear_mean, size=n)
    return MachineTrajectories(wear, actions, rewards, rewards.sum(axis=1))


# ----------------------------------------------------------------------------- renewal-reward analysis

def _linear_costs(params: MachineParameters) -> tuple[float, float, float, float]:
    if not isinstance(params, MachineParameters):
        raise ValueError(f"params must be a MachineParameters, got {type(params).__name__}")
    if params.maintenance_cost is not None:
        raise ValueError("the closed forms hold for the linear cost c(s) = a + b s only "
                         "(maintenance_cost must be None)")
    return (float(params.replacement_price), float(params.cost_intercept), float(params.cost_slope),
            float(params.wear_mean))


def threshold_average_cost(params: MachineParameters, threshold) -> np.ndarray | float:
    """Long-run average cost per year of "replace iff S_t >= theta" in the *continuous* model.

    Renewal-reward argument (the horizon of ``params`` is ignored).  Call a cycle the stretch from
    one replacement year to the next one, the replacement year included.  The replacement year
    costs ``C + c(0)`` and leaves the wear ``Y_1 = X_1``; the machine is then kept in the years
    of wear ``Y_k = X_1 + ... + X_k`` for as long as ``Y_k < theta``, paying ``c(Y_k)`` each.  The
    partial sums of i.i.d. exponential increments of mean ``m`` are the points of a Poisson
    process of rate ``1/m``, so the number N of kept years is Poisson with mean ``theta / m`` and
    ``E sum_k Y_k 1{Y_k < theta} = int_0^theta y dy / m = theta^2 / (2 m)``.  With
    ``c(s) = a + b s`` the cycle lasts ``1 + N`` years and costs ``C + a (1 + N) + b sum_k Y_k``,
    hence (renewal-reward theorem)

        g(theta) = a + (C + b theta^2 / (2 m)) / (1 + theta / m).

    ``theta = 0`` replaces every year: ``g = C + a``.

    Parameters
    ----------
    params : MachineParameters
        With the linear cost (``maintenance_cost`` None).
    threshold : float or array_like
        theta >= 0 (finite).

    Returns
    -------
    float or ndarray
        The average cost (a positive number for positive costs), of the shape of ``threshold``.
    """
    C, a, b, m = _linear_costs(params)
    theta = np.asarray(threshold, dtype=np.float64)
    if np.any(~np.isfinite(theta)) or np.any(theta < 0):
        raise ValueError("threshold must be finite and nonnegative")
    g = a + (C + b * theta ** 2 / (2.0 * m)) / (1.0 + theta / m)
    return float(g) if g.ndim == 0 else g


def optimal_average_threshold(params: MachineParameters) -> tuple[float, float]:
    """The threshold minimizing :func:`threshold_average_cost`, and the optimal average cost.

    With ``u = theta / m``, ``g - a = (C + b m u^2 / 2) / (1 + u)``; setting its derivative to 0
    gives ``u^2 + 2 u = 2 C / (b m)``, so ``theta* = m (sqrt(1 + 2 C / (b m)) - 1)``, and at the
    optimum ``g* = a + b theta* = c(theta*)``: the optimal average cost is the maintenance cost at
    the threshold.  Requires ``b > 0`` (with ``b = 0`` one never replaces).

    Returns
    -------
    (float, float)
        ``(theta*, g*)``.
    """
    C, a, b, m = _linear_costs(params)
    if b <= 0:
        raise ValueError("the cost slope must be positive (with b = 0 one never replaces)")
    theta = m * (np.sqrt(1.0 + 2.0 * C / (b * m)) - 1.0)
    return float(theta), float(a + b * theta)


def effective_threshold(threshold, cell_width: float) -> np.ndarray | float:
    """The continuous threshold that the grid rule "replace iff s_k >= theta" acts like.

    The discrete model rounds the wear to the nearest grid point ``s_k = k delta``; the grid rule
    replaces from the first point ``ceil(theta / delta) delta`` on, that is, in terms of the wear
    before rounding, from ``ceil(theta / delta) delta - delta / 2`` (0 for ``theta <= 0``).  It is
    within ``delta / 2`` of ``theta``, so that the grid's value of the rule is off by O(delta)
    from ``g(theta)`` but only by O(delta^2) from ``g(effective_threshold)``.
    """
    delta = float(cell_width)
    if not np.isfinite(delta) or delta <= 0:
        raise ValueError(f"cell_width must be positive, got {cell_width}")
    theta = np.asarray(threshold, dtype=np.float64)
    first = np.ceil(theta / delta - 1e-9) * delta
    out = np.maximum(first - delta / 2.0, 0.0)
    return float(out) if out.ndim == 0 else out
