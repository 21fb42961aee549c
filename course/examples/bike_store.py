"""The bike retail store (Example 1.3): inventory control with a fixed ordering cost.

The shop has room for M bikes.  At the beginning of week t the manager sees the stock S_t, pays
the storage cost lambda S_t, orders A_t <= M - S_t bikes (delivered at once) and pays
f(A_t) = C0 1{A_t > 0} + C A_t.  The week's demand D_{t+1} (i.i.d., a law on the nonnegative
integers) is served from the post-order stock y = S_t + A_t: the shop sells y ^ D_{t+1} bikes at the
price h each, and S_{t+1} = (y - D_{t+1})_+.  Demand beyond the stock is lost.

The same model is given in two forms, which the tests check against each other:

* the kernel form :func:`bike_store`, a :class:`~course.mdp.FiniteMDP` on the stocks 0..M;
* the noisy dynamical system s' = f(s, a, D) of Proposition 1.12 (ii), :class:`BikeStore` with
  :meth:`BikeStore.step`, and its simulator :func:`simulate_store`, which draws the demands;
  :func:`pushforward_kernel` turns the second form into the first by summing the demand law
  through ``step``.

A terminal reward (Remark 1.11 (iii)): :func:`with_salvage` sells the bikes left after the last week
back at a salvage price, folded into the reward of the last week.

Order-up-to ((s, S)) policies: :func:`order_up_to` builds one, :func:`read_order_up_to` reads the
structure off a policy, :func:`order_up_to_policies` lists the whole stationary family.

The reward is a function of the transition
    Only the sales enter the reward, and the sales are always y - S_{t+1}: if the demand was below
    y the shop sold D_{t+1} = y - S_{t+1}; otherwise it sold its whole stock y and S_{t+1} = 0.  So
    although the *demand* is not recoverable from an empty next stock (any D >= y gives S_{t+1} = 0),
    the *reward* is: r(s, a, s2) = -f(a) - lambda s + h (s + a - s2).  Hence no enlargement of the
    state (Remark 1.11 (ii)) is needed, the expected reward E[R_t | s, a] is exact, and the return
    law computed from the kernel is exactly the law of the sum of the rewards of Example 1.3.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import NamedTuple

import numpy as np

from ..checks import as_generator
from ..mdp import FiniteMDP
from ..policies import as_randomized

__all__ = ["BikeStore", "StoreTrajectories", "OrderUpTo", "bike_store", "bike_store_dynamics",
           "simulate_store", "pushforward_kernel", "order_up_to", "read_order_up_to", "order_up_to_policies",
           "with_salvage"]

_INTEGER_TOL = 1e-9


@dataclass(frozen=True, eq=False)
class BikeStore:
    """The parameters of Example 1.3 and the store as a noisy dynamical system (Proposition 1.12).

    Parameters
    ----------
    M : int
        Capacity of the shop (the book's M); stocks are 0..M.
    storage_cost : float
        Cost per bike in stock at the beginning of a week (the book's lambda), >= 0.
    fixed_cost : float
        Fixed cost of a nonzero order (the book's C0), >= 0.
    unit_cost : float
        Cost per bike ordered (the book's C), >= 0.
    price : float
        Selling price of a bike (the book's h), >= 0.
    demand : Distribution
        Law of the weekly demand D, on the nonnegative integers (the book's D_{t+1}).
    H : int
        Number of weeks.
    initial_stock : int
        Stock S_1 of the first week, in 0..M.

    Raises
    ------
    ValueError
        For a capacity or horizon that is not a positive integer, a negative or non-finite cost or
        price, an initial stock outside 0..M, or a demand law with a negative or non-integer atom.
    """

    M: int
    storage_cost: float
    fixed_cost: float
    unit_cost: float
    price: float
    demand: object
    H: int
    initial_stock: int = 0

    def __post_init__(self):
        if int(self.M) != self.M or self.M < 1:
            raise ValueError(f"the capacity M must be a positive integer, got {self.M!r}")
        if int(self.H) != self.H or self.H < 1:
            raise ValueError(f"the horizon H must be a positive integer, got {self.H!r}")
        object.__setattr__(self, "M", int(self.M))
        object.__setattr__(self, "H", int(self.H))
        for name in ("storage_cost", "fixed_cost", "unit_cost", "price"):
            value = float(getattr(self, name))
            if not np.isfinite(value) or value < 0:
                raise ValueError(f"{name} must be a finite nonnegative number, got {getattr(self, name)!r}")
            object.__setattr__(self, name, value)
        s0 = self.initial_stock
        if int(s0) != s0 or not 0 <= s0 <= self.M:
            raise ValueError(f"initial_stock must be an integer in 0..{self.M}, got {s0!r}")
        object.__setattr__(self, "initial_stock", int(s0))
        atoms = np.asarray(getattr(self.demand, "atoms", None), dtype=np.float64)
        if atoms.ndim != 1 or atoms.size == 0:
            raise ValueError("demand must be a Distribution (with atoms and probs)")
        if atoms.min() < 0 or np.any(np.abs(atoms - np.round(atoms)) > _INTEGER_TOL):
            bad = atoms[(atoms < 0) | (np.abs(atoms - np.round(atoms)) > _INTEGER_TOL)][0]
            raise ValueError(f"the demand must live on the nonnegative integers; it has an atom at {bad!r}")

    # ------------------------------------------------------------------ the model
    @property
    def n_states(self) -> int:
        """M + 1 stocks (and as many order sizes)."""
        return self.M + 1

    def order_cost(self, a):
        """f(a) = C0 1{a > 0} + C a, elementwise."""
        a = np.asarray(a, dtype=np.float64)
        return self.fixed_cost * (a > 0) + self.unit_cost * a

    def demand_pmf(self) -> np.ndarray:
        """Array of shape (M + 2,): P(D = k) for k = 0..M, then P(D > M) in the last entry."""
        atoms = np.round(np.asarray(self.demand.atoms, dtype=np.float64)).astype(np.int64)
        probs = np.asarray(self.demand.probs, dtype=np.float64)
        pmf = np.zeros(self.M + 2)
        np.add.at(pmf, np.minimum(atoms, self.M + 1), probs)
        return pmf

    def step(self, s, a, d):
        """One week of the dynamical system: s' = (s + a - d)_+ and the reward R_t (Example 1.3).

        Parameters
        ----------
        s, a, d : int or array_like of int (broadcast together)
            Stock at the beginning of the week, order (0 <= a <= M - s) and demand (>= 0).

        Returns
        -------
        next_stock : ndarray of int
        reward : ndarray of float
            -f(a) - lambda s + h ((s + a) ^ d).

        Raises
        ------
        ValueError
            For a stock outside 0..M, an order outside 0..M - s or a negative demand.
        """
        s, a, d = np.broadcast_arrays(np.asarray(s), np.asarray(a), np.asarray(d))
        if np.any((s < 0) | (s > self.M)):
            raise ValueError(f"stocks must lie in 0..{self.M}")
        if np.any((a < 0) | (s + a > self.M)):
            raise ValueError(f"orders must lie in 0..M - s (the shop holds at most M = {self.M} bikes)")
        if np.any(d < 0):
            raise ValueError("demands must be nonnegative")
        y = s + a
        sales = np.minimum(y, d)
        reward = -self.order_cost(a) - self.storage_cost * s + self.price * sales
        return (y - sales).astype(np.int64), reward.astype(np.float64)

    def allowed(self) -> np.ndarray:
        """Admissible orders, shape (M + 1, M + 1): ``allowed[s, a] = a <= M - s`` (Remark 1.11 (i))."""
        k = np.arange(self.M + 1)
        return k[:, None] + k[None, :] <= self.M

    def mdp(self) -> FiniteMDP:
        """The kernel form of the store; see :func:`bike_store`."""
        M, S = self.M, self.M + 1
        pmf = self.demand_pmf()
        at_least = np.cumsum(pmf[::-1])[::-1]                    # at_least[k] = P(D >= k), k = 0..M+1
        k = np.arange(S)
        # law of the next stock from a post-order stock y: (y - D)_+
        lag = k[:, None] - k[None, :]                            # y - s2
        Q = np.where((lag >= 0) & (k[None, :] >= 1), pmf[np.clip(lag, 0, M)], 0.0)
        Q[:, 0] = at_least[:S]                                   # P(D >= y): the shop is emptied
        # forbidden orders a > M - s behave like the largest allowed one (Remark 1.11 (i))
        a_eff = np.minimum(k[None, :], M - k[:, None])           # (S, A)
        y = k[:, None] + a_eff
        P = Q[y]                                                 # (S, A, S)
        sales = np.maximum(y[:, :, None] - k[None, None, :], 0)  # y - s2 on the possible transitions
        r = (-self.order_cost(a_eff) - self.storage_cost * k[:, None])[:, :, None] + self.price * sales
        mu = np.zeros(S)
        mu[self.initial_stock] = 1.0
        return FiniteMDP(P, r, mu, allowed=self.allowed(),
                         state_names=[f"stock {i}" for i in k], action_names=[f"order {i}" for i in k],
                         horizon=self.H)


def bike_store(M: int, storage_cost: float, fixed_cost: float, unit_cost: float, price: float, demand,
               H: int, initial_stock: int = 0) -> FiniteMDP:
    """The bike retail store of Example 1.3 as a stationary finite-horizon MDP.

    Parameters
    ----------
    M : int
        Capacity (the book's M).
    storage_cost : float
        lambda, paid per bike in stock at the beginning of each week.
    fixed_cost : float
        C0, paid for every nonzero order.
    unit_cost : float
        C, paid per bike ordered.
    price : float
        h, earned per bike sold.
    demand : Distribution
        Law of the weekly demand on the nonnegative integers; its mass above the post-order stock
        empties the shop (it is sent to the next stock 0).
    H : int
        Number of weeks.
    initial_stock : int
        S_1 in 0..M; ``mu`` is the Dirac mass there.

    Returns
    -------
    FiniteMDP
        States ``"stock 0" .. "stock M"``, actions ``"order 0" .. "order M"``.
        ``P`` (S, A, S) with S = A = M + 1: ``P[s, a, s2] = P((s + a - D)_+ = s2)``.
        ``allowed[s, a] = (a <= M - s)``; a forbidden row copies the row (and the reward) of the
        largest allowed order M - s, so that every row is a probability vector.
        ``r[s, a, s2] = -f(a) - lambda s + h (s + a - s2)``: the sales are s + a - s2 on every
        possible transition (see the module docstring), so the reward of the transition, its
        expectation and the law of the return are all exact.

    Raises
    ------
    ValueError
        See :class:`BikeStore`.
    """
    return BikeStore(M, storage_cost, fixed_cost, unit_cost, price, demand, H, initial_stock).mdp()


def bike_store_dynamics(M: int, storage_cost: float, fixed_cost: float, unit_cost: float, price: float,
                        demand, H: int, initial_stock: int = 0) -> BikeStore:
    """The same store as :func:`bike_store`, as a dynamical system s' = f(s, a, D) (Proposition 1.12).

    Returns
    -------
    BikeStore
        Use :meth:`BikeStore.step` for one week and :func:`simulate_store` for whole trajectories;
        :meth:`BikeStore.mdp` gives back the kernel form.
    """
    return BikeStore(M, storage_cost, fixed_cost, unit_cost, price, demand, H, initial_stock)


class StoreTrajectories(NamedTuple):
    """``n`` simulated seasons of the store (0-based weeks).

    Attributes
    ----------
    states : ndarray of int, shape (n, H+1)
        Stocks; ``states[:, t]`` is the book's S_{t+1}.
    actions : ndarray of int, shape (n, H)
        Orders.
    demands : ndarray of int, shape (n, H)
        ``demands[:, t]`` is the book's D_{t+2}, the demand met after the order ``actions[:, t]``.
    sales : ndarray of int, shape (n, H)
    rewards : ndarray of float, shape (n, H)
    returns : ndarray of float, shape (n,)
        Total reward of each season.
    """

    states: np.ndarray
    actions: np.ndarray
    demands: np.ndarray
    sales: np.ndarray
    rewards: np.ndarray
    returns: np.ndarray


def simulate_store(params: BikeStore, policy, n: int, rng) -> StoreTrajectories:
    """Simulate ``n`` seasons of the store by drawing the demands (Proposition 1.12 (ii)).

    Parameters
    ----------
    params : BikeStore
        The store, e.g. from :func:`bike_store_dynamics`.
    policy : array_like
        A Markov policy on the stocks: deterministic orders (H, M+1) or (M+1,), or order
        probabilities (H, M+1, M+1) or (M+1, M+1); it must respect a <= M - s.
    n : int
        Number of seasons.
    rng : numpy.random.Generator or int
        Source of randomness (an int is used as a seed).

    Returns
    -------
    StoreTrajectories
        Every season starts from ``params.initial_stock``.
    """
    if not isinstance(params, BikeStore):
        raise ValueError("params must be a BikeStore (see bike_store_dynamics)")
    n = int(n)
    if n < 1:
        raise ValueError(f"n must be a positive number of seasons, got {n}")
    if rng is None:
        raise ValueError("an explicit rng is needed (a numpy.random.Generator or an int seed)")
    rng = as_generator(rng)
    H, S = params.H, params.n_states
    pi = as_randomized(params.mdp(), policy)                     # validates shape and admissibility
    cum = np.cumsum(pi, axis=-1)
    demands = np.round(np.asarray(params.demand.sample(n * H, rng), dtype=np.float64))
    demands = demands.astype(np.int64).reshape(H, n)
    states = np.empty((H + 1, n), dtype=np.int64)
    actions = np.empty((H, n), dtype=np.int64)
    sales = np.empty((H, n), dtype=np.int64)
    rewards = np.empty((H, n))
    states[0] = params.initial_stock
    for t in range(H):
        s = states[t]
        u = rng.random(n)
        a = np.minimum((cum[t][s] <= u[:, None]).sum(axis=1), S - 1)  # inverse CDF of pi_t(. | s)
        a = np.where(pi[t][s, a] > 0, a, np.argmax(pi[t][s] > 0, axis=1))  # guard against rounding
        actions[t] = a
        states[t + 1], rewards[t] = params.step(s, a, demands[t])
        sales[t] = s + a - states[t + 1]
    return StoreTrajectories(states.T.copy(), actions.T.copy(), demands.T.copy(), sales.T.copy(),
                             rewards.T.copy(), rewards.sum(axis=0))


def order_up_to(mdp_or_M, level, reorder_point=None) -> np.ndarray:
    """The (s, S) policy: when the stock is at most the reorder point, order up to the level.

    Parameters
    ----------
    mdp_or_M : FiniteMDP or int
        A store built by :func:`bike_store` (then the result has shape (H, M+1)), or the capacity M.
    level : int or array_like of int, shape (H,)
        Target post-order stock S (the "order-up-to level"), in 0..M; one per week if an array.
    reorder_point : int or array_like of int, shape (H,), optional
        Reorder point s, in -1..level-1: order when the stock is <= s (-1 never orders).  By default
        level - 1, the base-stock policy that tops the stock up whenever it is below the level.

    Returns
    -------
    ndarray of int
        ``policy[t, stock] = level_t - stock`` if ``stock <= reorder_point_t``, else 0.  Shape (H, M+1)
        when an MDP or per-week arrays are given, (M+1,) for scalars and a capacity.
    """
    if isinstance(mdp_or_M, FiniteMDP):
        M, H = mdp_or_M.n_states - 1, mdp_or_M.horizon
    else:
        if int(mdp_or_M) != mdp_or_M or mdp_or_M < 1:
            raise ValueError(f"the capacity M must be a positive integer, got {mdp_or_M!r}")
        M, H = int(mdp_or_M), None
    level = np.asarray(level)
    reorder = level - 1 if reorder_point is None else np.asarray(reorder_point)
    level, reorder = np.broadcast_arrays(level, reorder)
    if level.ndim > 1 or (H is not None and level.ndim == 1 and level.shape != (H,)):
        raise ValueError(f"level and reorder_point must be integers or arrays of shape (H,), got {level.shape}")
    if np.any(np.mod(level, 1) != 0) or np.any(np.mod(reorder, 1) != 0):
        raise ValueError("level and reorder_point must be integers")
    if np.any((level < 0) | (level > M)):
        raise ValueError(f"the order-up-to level must lie in 0..M = 0..{M}, got {level}")
    if np.any((reorder < -1) | (reorder >= level)):
        raise ValueError(f"the reorder point must lie in -1..level-1, got {reorder} for level {level}")
    stock = np.arange(M + 1)
    level, reorder = level.astype(np.int64)[..., None], reorder.astype(np.int64)[..., None]
    policy = np.where(stock <= reorder, level - stock, 0)
    if H is not None and policy.ndim == 1:
        policy = np.broadcast_to(policy, (H, M + 1))
    return np.ascontiguousarray(policy, dtype=np.int64)


def pushforward_kernel(params: BikeStore) -> tuple[np.ndarray, np.ndarray]:
    """The kernel and expected reward of the dynamical system, by pushing the demand law through it.

    Proposition 1.12 (ii): if S' = f(s, a, D) with D independent of the past, the next stock has the
    law P(s2 | s, a) = P(f(s, a, D) = s2).  Here f is :meth:`BikeStore.step` and the sum over the
    atoms of the demand law is exact (no sampling), for all (s, a, d) at once.

    Parameters
    ----------
    params : BikeStore

    Returns
    -------
    P : ndarray, shape (M+1, M+1, M+1)
        ``P[s, a, s2] = sum_d P(D = d) 1{step(s, a', d) = s2}``.
    R : ndarray, shape (M+1, M+1)
        ``R[s, a] = sum_d P(D = d) reward(s, a', d)``, the expected reward of the week.

    Here a' = min(a, M - s): a forbidden order acts as the largest allowed one, the convention
    of :func:`bike_store` (Remark 1.11 (i)), so that both forms can be compared entry by entry.
    """
    if not isinstance(params, BikeStore):
        raise ValueError("params must be a BikeStore (see bike_store_dynamics)")
    M, S = params.M, params.n_states
    k = np.arange(S)
    a_eff = np.minimum(k[None, :], M - k[:, None])                     # (S, A)
    atoms = np.round(np.asarray(params.demand.atoms, dtype=np.float64)).astype(np.int64)
    probs = np.asarray(params.demand.probs, dtype=np.float64)
    s2, reward = params.step(k[:, None, None], a_eff[:, :, None], atoms[None, None, :])  # (S, A, K)
    P = np.zeros((S, S, S))
    s_idx, a_idx = np.meshgrid(k, k, indexing="ij")
    np.add.at(P, (s_idx[:, :, None], a_idx[:, :, None], s2), np.broadcast_to(probs, s2.shape))
    return P, reward @ probs


class OrderUpTo(NamedTuple):
    """The (s, S) structure read off a policy by :func:`read_order_up_to` (0-based weeks).

    Attributes
    ----------
    levels : ndarray of int, shape (H,)
        ``levels[t]``: the stock right after ordering from an empty shop at week t (the
        order-up-to level S_t).
    reorder_points : ndarray of int, shape (H,)
        ``reorder_points[t]``: the largest stock at which the policy orders at week t, -1 if it
        never orders then (the reorder point s_t).
    exact : bool
        Whether the policy *is* the (s_t, S_t) policy: at every week it orders up to ``levels[t]``
        from every stock <= ``reorder_points[t]`` and orders nothing above.
    """

    levels: np.ndarray
    reorder_points: np.ndarray
    exact: bool


def read_order_up_to(policy) -> OrderUpTo:
    """Read the order-up-to level and the reorder point of each week off a deterministic policy.

    Parameters
    ----------
    policy : array_like of int, shape (H, M+1) or (M+1,)
        Orders ``policy[t, stock]``, with ``0 <= policy[t, stock] <= M - stock``.

    Returns
    -------
    OrderUpTo
        ``levels`` and ``reorder_points`` of shape (H,) (shape () for a single week), and
        ``exact``, True when ``policy`` equals ``order_up_to(M, levels, reorder_points)``.

    Raises
    ------
    ValueError
        For a policy that is not an integer array of orders that the shop can hold.
    """
    pol = np.asarray(policy)
    if pol.dtype == bool or not np.issubdtype(pol.dtype, np.number) or pol.ndim not in (1, 2) \
            or pol.shape[-1] < 2:
        raise ValueError(f"policy must be an integer array of shape (H, M+1) or (M+1,), got {pol.shape}")
    if np.any(pol != np.round(pol)):
        raise ValueError("policy must hold whole numbers of bikes")
    pol = pol.astype(np.int64)
    M = pol.shape[-1] - 1
    stock = np.arange(M + 1)
    if np.any((pol < 0) | (pol + stock > M)):
        raise ValueError(f"orders must lie in 0..M - stock (the shop holds at most M = {M} bikes)")
    levels = pol[..., 0]
    ordering = pol > 0
    reorder = np.where(ordering.any(axis=-1), M - np.argmax(ordering[..., ::-1], axis=-1), -1)
    structured = np.where(stock <= reorder[..., None], levels[..., None] - stock, 0)
    return OrderUpTo(levels, reorder, bool(np.array_equal(structured, pol)))


def order_up_to_policies(mdp_or_M) -> dict:
    """Every stationary (s, S) policy of the store, by (reorder point, level).

    Parameters
    ----------
    mdp_or_M : FiniteMDP or int
        As in :func:`order_up_to`.

    Returns
    -------
    dict of (int, int) to ndarray of int
        Keys ``(-1, 0)`` (never order) and every ``(s, S)`` with ``0 <= s < S <= M``;
        ``M (M + 1) / 2 + 1`` policies, each ``order_up_to(mdp_or_M, S, s)``.
    """
    if isinstance(mdp_or_M, FiniteMDP):
        M = mdp_or_M.n_states - 1
    else:
        if int(mdp_or_M) != mdp_or_M or mdp_or_M < 1:
            raise ValueError(f"the capacity M must be a positive integer, got {mdp_or_M!r}")
        M = int(mdp_or_M)
    family = {(-1, 0): order_up_to(mdp_or_M, 0, -1)}
    for level in range(1, M + 1):
        for reorder in range(level):
            family[(reorder, level)] = order_up_to(mdp_or_M, level, reorder)
    return family


def with_salvage(mdp: FiniteMDP, salvage_price: float) -> FiniteMDP:
    """The store whose leftover bikes are sold back at the end: a terminal reward (Remark 1.11 (iii)).

    After the last week each bike still in the shop fetches ``salvage_price``: a terminal reward
    r_{H+1}(s') = v s'.  As Remark 1.11 (iii) explains, it is folded into the last transition's
    reward, r_H(s, a, s') + v s', so the result is again an MDP of Definition 1.10 (with V_{H+1} = 0).

    Parameters
    ----------
    mdp : FiniteMDP
        A store built by :func:`bike_store` (or any finite MDP whose state index is the stock).
    salvage_price : float
        v >= 0, paid per bike of the final stock S_{H+1}.

    Returns
    -------
    FiniteMDP
        The same kernels, initial law, admissible orders and names; rewards of shape (H, S, A, S),
        equal to ``mdp.r`` except ``r[H-1, s, a, s2] = mdp.r[H-1, s, a, s2] + v * s2`` (0-based:
        row H-1 is the book's week H).

    Raises
    ------
    ValueError
        For a negative or non-finite salvage price.
    """
    v = float(salvage_price)
    if not np.isfinite(v) or v < 0:
        raise ValueError(f"salvage_price must be a finite nonnegative number, got {salvage_price!r}")
    H, S, A = mdp.horizon, mdp.n_states, mdp.n_actions
    r = np.array(np.broadcast_to(mdp.r, (H, S, A, S)), dtype=np.float64)
    r[H - 1] += v * np.arange(S, dtype=np.float64)[None, None, :]
    return mdp.replace(r=r)
