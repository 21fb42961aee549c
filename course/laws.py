"""Exact laws and moments of the return of a Markov policy (Definitions 1.16-1.17).

Time is 0-based: ``P[t]`` is the book's :math:`P_{t+1}` and :math:`W_{t:H}` is the reward
collected from decision t on (``W_{H:H} = 0``).  Every function here needs a Markov
policy, because the restart property (Proposition 1.15) is what lets the law of the
reward-to-go from (t, s) be computed from the laws at time t+1:

.. math::

    \\eta_t(s) = \\sum_a \\pi_t(a|s) \\sum_{s'} P_t(s'|s, a)\\,
                 \\mathcal{L}\\big(r_t(s, a, s') + G_{t+1}(s')\\big),

where :math:`G_{t+1}(s') \\sim \\eta_{t+1}(s')`.  The same recursion, applied to
:math:`E[W^j]` through the binomial formula or to :math:`E[e^{\\beta W}]`, gives the raw
moments and the exponential moments without forming the law.

How the law is stored.  At each time all states share one sorted support ``z`` (K,), and
the table ``probs`` (S, K) holds ``probs[s, k] = P_{t,s}(W_{t:H} = z[k])``.  A backward step
groups the transitions by the distinct reward values c_1..c_m of ``r_t``: if
``B_j[s, s'] = sum_a pi_t(a|s) P_t(s'|s, a) 1{r_t(s, a, s') = c_j}``, then the new law of
state s is the mixture over j of ``B_j @ probs`` shifted by c_j.  Only the nonzero rows
(s, j) of the B_j are formed, so a step costs one dense product
``(#pairs, S) @ (S, K)`` plus a sort of the m K candidate atoms ``c_j + z``.  Atoms closer
than ``MERGE_RTOL * max(1, max|atom|)`` (the tolerance of :class:`Distribution`) are merged
into the smallest one (chaining consecutive gaps, as :class:`Distribution` does), so that
sums taken in different orders give one atom; unless atoms are crowded at that scale, a
step moves an atom by at most the tolerance, and the mean by at most H times it.  With
integer rewards in a range of width w, K <= H w + 1: the cost is polynomial in H, however
many trajectories there are.  On a sparse MDP (``FiniteMDP.from_successors``) the B_j are
never formed: their nonzero entries come from ``mdp.transitions(t)``.  With real rewards the
number of atoms may grow geometrically in H; ``return_distribution(..., max_atoms=K)`` keeps
at most K and certifies the Wasserstein-1 error (see its notes).
"""

from __future__ import annotations

import math
import numbers

import numpy as np

from .checks import positive_int
from .distribution import Distribution, merge_close_values
from .kernels import kernel_rows
from .mdp import FiniteMDP
from .policies import as_randomized

__all__ = ["return_distribution", "return_distribution_table", "ApproximateLaw", "project_table", "moments",
           "exponential_moments", "log_exponential_moments"]

#: Below this value a fast log-sum-exp (shifted by a global maximum) is recomputed row by row.
_UNDERFLOW = 1e-250


# ---------------------------------------------------------------------------- validation

def _check_grid(grid) -> np.ndarray:
    try:
        grid = np.asarray(grid, dtype=np.float64)
    except (TypeError, ValueError):
        raise ValueError("grid must be a one-dimensional numeric array") from None
    if grid.ndim != 1 or grid.size == 0:
        raise ValueError(f"grid must be a nonempty one-dimensional array, got shape {grid.shape}")
    if not np.all(np.isfinite(grid)):
        raise ValueError("grid must hold finite values")
    if grid.size > 1 and not np.all(np.diff(grid) > 0):
        i = int(np.argmax(np.diff(grid) <= 0))
        raise ValueError(f"grid must be strictly increasing, but grid[{i + 1}] = {grid[i + 1]!r} "
                         f"<= grid[{i}] = {grid[i]!r}")
    return grid


def _check_state(mdp: FiniteMDP, state) -> int:
    if isinstance(state, bool) or not isinstance(state, (numbers.Integral, np.integer)) \
            or not 0 <= state < mdp.n_states:
        raise ValueError(f"state must be an integer in 0..{mdp.n_states - 1}, got {state!r}")
    return int(state)


def _check_real(x, what: str) -> float:
    if isinstance(x, bool) or not isinstance(x, (numbers.Real, np.floating, np.integer)) \
            or not math.isfinite(float(x)):
        raise ValueError(f"{what} must be a finite real number, got {x!r}")
    return float(x)


# ----------------------------------------------------------------- support and projection

def project_table(support, probs, grid) -> np.ndarray:
    """Mean-preserving projection of the laws of a table onto a grid (all rows at once).

    Same rule as :meth:`Distribution.project`: an atom x in a cell ``[g_j, g_{j+1}]`` sends
    the fraction ``(x - g_j) / (g_{j+1} - g_j)`` of its mass to ``g_{j+1}`` and the rest to
    ``g_j``; mass outside the grid goes to the nearest end point.  Each row moves by at most
    half the largest spacing in Wasserstein-1 distance, and keeps its mean when its atoms lie
    inside the grid.

    Parameters
    ----------
    support : ndarray, shape (K,)
        Increasing atoms shared by all rows.
    probs : ndarray, shape (S, K)
    grid : ndarray, shape (G,)
        Strictly increasing.

    Returns
    -------
    ndarray, shape (S, G)
        Probabilities of the grid points.
    """
    support = np.asarray(support, dtype=np.float64)
    grid = _check_grid(grid)
    probs = np.asarray(probs, dtype=np.float64)
    if support.ndim != 1 or probs.ndim != 2 or probs.shape[1] != support.size:
        raise ValueError(f"support must have shape (K,) and probs (S, K); got {support.shape} and {probs.shape}")
    if np.any(np.diff(support) < 0):
        raise ValueError("support must be sorted in increasing order")
    G = grid.size
    out = np.zeros((probs.shape[0], G))
    if G == 1:
        out[:, 0] = probs.sum(axis=1)
        return out
    j = np.clip(np.searchsorted(grid, support, side="right") - 1, 0, G - 2)
    w = np.clip((support - grid[j]) / (grid[j + 1] - grid[j]), 0.0, 1.0)
    # j is nondecreasing along the sorted support: sum the columns of each cell in one pass
    starts = np.flatnonzero(np.r_[True, j[1:] != j[:-1]])
    cells = j[starts]
    out[:, cells] += np.add.reduceat(probs * (1.0 - w), starts, axis=1)
    out[:, cells + 1] += np.add.reduceat(probs * w, starts, axis=1)
    return out


# --------------------------------------------------------------- the distributional step

def _transition_groups(mdp: FiniteMDP, t: int, pi_t: np.ndarray):
    """Group the transitions of time t by (state, reward value).

    Returns ``shifts`` (m,) the distinct rewards of positive-probability transitions,
    ``row_state`` and ``row_shift`` (n,) the state and the reward index of each row, and
    ``mix``, a function of a table ``probs`` (S, K) giving ``B @ probs`` (n, K), where
    ``B[i, s2] = sum_a pi_t(a|s) P_t(s2|s, a) 1{r_t(s, a, s2) = shifts[row_shift[i]]}``
    for ``s = row_state[i]``.  On a dense MDP, B is formed as an (n, S) array; on a sparse
    one, only its nonzero entries are (through ``mdp.transitions``).
    """
    S, A = mdp.n_states, mdp.n_actions
    if mdp.is_sparse:
        sa, s2, p, rewards = mdp.transitions(t)
        w = pi_t.reshape(-1)[sa] * p
        keep = w > 0
        sa, s2, w, rewards = sa[keep], s2[keep], w[keep], rewards[keep]
        shifts, which = np.unique(rewards, return_inverse=True)
        pairs, row = np.unique((sa // A) * shifts.size + which, return_inverse=True)
        order = np.argsort(row, kind="stable")
        row, s2, w = row[order], s2[order], w[order]
        starts = np.flatnonzero(np.r_[True, row[1:] != row[:-1]])

        def mix(probs):
            return np.add.reduceat(w[:, None] * probs[s2], starts, axis=0)

        return shifts, pairs // shifts.size, pairs % shifts.size, mix
    P_t = mdp.P[t]
    if not mdp.reward_depends_on_next_state:
        s_idx, a_idx = np.nonzero(pi_t > 0)
        rewards = mdp.r[t, :, :, 0][s_idx, a_idx]
        shifts, which = np.unique(rewards, return_inverse=True)
        key = s_idx * shifts.size + which
        order = np.argsort(key, kind="stable")
        key = key[order]
        starts = np.flatnonzero(np.r_[True, key[1:] != key[:-1]])
        s_idx, a_idx = s_idx[order], a_idx[order]
        weighted = pi_t[s_idx, a_idx][:, None] * P_t[s_idx, a_idx]
        B = np.add.reduceat(weighted, starts, axis=0)
        pairs = key[starts]
    else:
        W = (pi_t[:, :, None] * P_t).reshape(-1)
        flat = np.flatnonzero(W)
        rewards = np.ascontiguousarray(mdp.r[t]).reshape(-1)[flat]
        shifts, which = np.unique(rewards, return_inverse=True)
        s_idx, s2_idx = flat // (A * S), flat % S
        pairs, row = np.unique(s_idx * shifts.size + which, return_inverse=True)
        B = np.bincount(row * S + s2_idx, weights=W[flat], minlength=pairs.size * S)
        B = B.reshape(pairs.size, S)
    return shifts, pairs // shifts.size, pairs % shifts.size, B.__matmul__


def _law_step(mdp: FiniteMDP, t: int, pi_t: np.ndarray, support: np.ndarray, probs: np.ndarray,
              track_moves: bool = False):
    """One backward step of the distributional recursion: laws at t from laws at t+1.

    With ``track_moves``, also returns ``cost`` (S,): for each state, the sum of mass times
    distance moved by the merge of close candidate atoms (a transport plan, so an upper
    bound of the Wasserstein-1 distance between the law before and after that merge).
    """
    S = mdp.n_states
    shifts, row_state, row_shift, mix = _transition_groups(mdp, t, pi_t)
    mixed = mix(probs)                                      # (n_rows, K)
    K = support.size
    candidates = (shifts[:, None] + support[None, :]).reshape(-1)
    merged_support, column = merge_close_values(candidates)
    K_new = merged_support.size
    column = column.reshape(shifts.size, K)
    target = row_state[:, None] * K_new + column[row_shift]
    new_probs = np.bincount(target.reshape(-1), weights=mixed.reshape(-1), minlength=S * K_new)
    new_probs = new_probs.reshape(S, K_new)
    used = new_probs.any(axis=0)
    new_support = merged_support
    if not used.all():
        new_support, new_probs = merged_support[used], new_probs[:, used]
    if not track_moves:
        return new_support, new_probs
    moved = np.abs(candidates - merged_support[column.reshape(-1)]).reshape(shifts.size, K)
    cost = np.bincount(row_state, weights=np.einsum("ik,ik->i", mixed, moved[row_shift]), minlength=S)
    return new_support, new_probs, cost


def budget_runs(support: np.ndarray, mass: np.ndarray, max_atoms: int) -> np.ndarray:
    """Cut sorted atoms into at most ``max_atoms`` runs of neighbours, the runs of the budget.

    The runs have equal measure under :math:`\\sqrt{f}\\,dx`, where f is the density of
    ``mass`` (with cells of width w(x), merging each run into one atom moves about
    :math:`\\int f w / 4` of mass times distance, which for a given number of cells is smallest
    when w is proportional to :math:`f^{-1/2}`: the optimal cell density of a quantizer for
    the L1 cost); the local density at atom k is ``mass[k]`` over its spacing.

    Parameters
    ----------
    support : ndarray, shape (G,)
        Strictly increasing, G >= 2.
    mass : ndarray, shape (G,)
        Nonnegative mass of each atom.
    max_atoms : int

    Returns
    -------
    ndarray of int, shape (G,)
        The run of each atom: nondecreasing, from 0, each value taken, at most
        ``max_atoms - 1``.
    """
    spacing = np.empty(support.size)
    spacing[1:-1] = (support[2:] - support[:-2]) / 2
    spacing[0], spacing[-1] = support[1] - support[0], support[-1] - support[-2]
    weight = np.sqrt(mass * spacing)
    before = np.cumsum(weight) - weight / 2
    cell = np.minimum((before * (max_atoms / weight.sum())).astype(np.int64), max_atoms - 1)
    return np.cumsum(np.r_[True, cell[1:] != cell[:-1]]) - 1


def _compress(support: np.ndarray, probs: np.ndarray, max_atoms: int):
    """Merge neighbouring atoms of a shared support until at most ``max_atoms`` remain.

    The atoms are cut into the runs of :func:`budget_runs` under the total mass over the
    states, and each run becomes one atom at its mean under the total mass.

    Returns
    -------
    support (G',), probs (S, G') with G' <= max_atoms, and cost (S,): for each state, the sum
    of mass times distance moved, a transport plan between its law before and after.
    """
    S = probs.shape[0]
    if support.size <= max_atoms:
        return support, probs, np.zeros(S)
    total = probs.sum(axis=0)
    group = budget_runs(support, total, max_atoms)
    starts = np.flatnonzero(np.r_[True, group[1:] != group[:-1]])
    first = support[starts]
    offset = support - first[group]
    mass = np.add.reduceat(total, starts)
    location = first + np.add.reduceat(total * offset, starts) / np.maximum(mass, np.finfo(float).tiny)
    cost = np.abs(support - location[group]) @ probs.T          # (S,)
    return location, np.add.reduceat(probs, starts, axis=1), cost


def _check_budget(max_atoms, grid) -> int | None:
    if max_atoms is None:
        return None
    max_atoms = positive_int(max_atoms, "max_atoms")
    if grid is not None:
        raise ValueError("give either grid or max_atoms, not both")
    return max_atoms


def _table(mdp: FiniteMDP, policy, t, grid, max_atoms):
    """Backward recursion shared by the two public functions; returns support, probs, bound (S,)."""
    pi = as_randomized(mdp, policy)
    H, S = mdp.horizon, mdp.n_states
    if isinstance(t, bool) or not isinstance(t, (numbers.Integral, np.integer)) or not 0 <= t <= H:
        raise ValueError(f"t must be an integer in 0..{H} (0-based time), got {t!r}")
    if grid is not None:
        grid = _check_grid(grid)
    max_atoms = _check_budget(max_atoms, grid)
    support = np.zeros(1)
    probs = np.ones((S, 1))
    bound = None if max_atoms is None else np.zeros(S)
    for u in range(H - 1, int(t) - 1, -1):
        if max_atoms is None:
            support, probs = _law_step(mdp, u, pi[u], support, probs)
        else:
            # bound_u(s) = sum_a pi(a|s) sum_s' P(s'|s,a) bound_{u+1}(s') + cost of this step's moves
            carried = np.einsum("sa,sa->s", pi[u], mdp.expect(u, bound))
            support, probs, moved = _law_step(mdp, u, pi[u], support, probs, track_moves=True)
            support, probs, merged = _compress(support, probs, max_atoms)
            bound = carried + moved + merged
        if grid is not None:
            probs = project_table(support, probs, grid)
            support = grid
    return support, probs, bound


def return_distribution_table(mdp: FiniteMDP, policy, t: int = 0, grid=None, max_atoms=None):
    """Laws of the reward-to-go :math:`W_{t:H}` from every state at time t, on a common support.

    Parameters
    ----------
    mdp : FiniteMDP
        Dense or sparse.
    policy : array_like
        Markov policy: (H, S) ints or (H, S, A) probabilities (or their stationary forms).
    t : int
        0-based time in 0..H (the book's t+1); ``t = H`` gives the point mass at 0.
    grid : array_like, shape (G,), optional
        Strictly increasing.  When given, every intermediate law is projected onto it
        (:func:`project_table`), so the support stays the grid; see :func:`return_distribution`
        for the error bound.
    max_atoms : int, optional
        Atom budget: the common support keeps at most this many atoms at every step (see
        :func:`return_distribution`).  Not together with ``grid``.

    Returns
    -------
    support : ndarray, shape (K,)
        Increasing atoms (the grid itself when ``grid`` is given and t < H).
    probs : ndarray, shape (S, K)
        ``probs[s, k] = P_{t,s}(W_{t:H} = support[k])``; each row sums to 1.
    w1_bound : ndarray, shape (S,)
        Only with ``max_atoms``: a guaranteed upper bound of the Wasserstein-1 distance between
        row s and the exact law of :math:`W_{t:H}` from s.

    Raises
    ------
    ValueError
        For a history-dependent policy, a malformed policy, grid or budget, or t outside 0..H.
    """
    support, probs, bound = _table(mdp, policy, t, grid, max_atoms)
    if bound is None:
        return support, probs
    return support, probs, bound


class ApproximateLaw(Distribution):
    """A :class:`Distribution` computed within an atom budget, with a certified error.

    Attributes
    ----------
    w1_bound : float
        A guaranteed upper bound of the Wasserstein-1 distance to the exact law it
        approximates (see :func:`return_distribution`).  Laws derived from it by the methods of
        :class:`Distribution` (shift, mixture ...) are plain Distributions.
    """

    __slots__ = ("_w1_bound",)

    @classmethod
    def _make(cls, atoms, probs) -> Distribution:
        return Distribution._make(atoms, probs)

    @classmethod
    def _with_bound(cls, law: Distribution, bound: float) -> "ApproximateLaw":
        """The atoms of ``law`` (already in canonical form, not redone) with a certified bound."""
        out = object.__new__(cls)
        out._set(law._atoms, law._probs)
        object.__setattr__(out, "_w1_bound", float(bound))
        return out

    @property
    def w1_bound(self) -> float:
        return self._w1_bound

    def __reduce__(self):
        return (_approximate_law, (np.array(self._atoms), np.array(self._probs), self._w1_bound))

    def __repr__(self) -> str:
        return f"{super().__repr__()} (W1 to the exact law <= {self._w1_bound:.3g})"


def _approximate_law(atoms, probs, bound: float) -> ApproximateLaw:
    """Unpickling of an :class:`ApproximateLaw`."""
    return ApproximateLaw._with_bound(Distribution(atoms, probs), bound)


def _w1_sorted(a: np.ndarray, pa: np.ndarray, b: np.ndarray, pb: np.ndarray) -> float:
    """Wasserstein-1 distance of two finitely supported laws given by sorted atoms (any sum order)."""
    z = np.union1d(a, b)
    Fa = np.cumsum(np.bincount(np.searchsorted(z, a), weights=pa, minlength=z.size))
    Fb = np.cumsum(np.bincount(np.searchsorted(z, b), weights=pb, minlength=z.size))
    return float(np.abs(Fa[:-1] - Fb[:-1]) @ np.diff(z))


def return_distribution(mdp: FiniteMDP, policy, state: int | None = None, grid=None,
                        max_atoms: int | None = None) -> Distribution:
    """Exact law of the return :math:`W_H` of a Markov policy (Definition 1.17).

    Parameters
    ----------
    mdp : FiniteMDP
        Dense or sparse (the same law, up to the rounding of sums in another order).
    policy : array_like
        Markov policy: (H, S) ints or (H, S, A) probabilities (or their stationary forms).
    state : int, optional
        Fixed start :math:`\\nu^\\pi(s)`; by default the start is drawn from ``mdp.mu``,
        giving :math:`\\nu^\\pi(\\mu) = \\sum_s \\mu(s) \\nu^\\pi(s)`.
    grid : array_like, shape (G,), optional
        Strictly increasing grid, with largest spacing h.  Each of the H intermediate laws
        is projected onto it by the mean-preserving split of :meth:`Distribution.project`.
        If no mass is pushed beyond the ends of the grid, the mean is exact and the
        Wasserstein-1 distance to the exact law is at most ``H * h / 2``: each projection
        moves a law by at most h/2, and a backward step (a mixture of shifted laws) does not
        increase the distance.  Since a projected law may reach one grid point beyond the
        exact support at each step, a sufficient condition is
        ``grid[0] <= L - (H - 1) * h`` and ``grid[-1] >= U + (H - 1) * h``, where the
        reward-to-go :math:`W_{t:H}` lies in [L, U] from every state at every time
        (for instance L = H min r and U = H max r when min r <= 0 <= max r).
    max_atoms : int, optional
        Atom budget K.  With real rewards the exact law may have up to (S A)^H atoms; with a
        budget, the laws of all states at each step share a support of at most K atoms,
        obtained by merging runs of neighbouring atoms into one atom at their mean (runs chosen
        to make the moved mass times distance small: see ``_compress``).  The
        result is an :class:`ApproximateLaw` whose ``w1_bound`` is a guaranteed upper bound
        of its Wasserstein-1 distance to the exact law.  Not together with ``grid``.

    Returns
    -------
    Distribution
        (an :class:`ApproximateLaw` with ``max_atoms``).

    Raises
    ------
    ValueError
        For a history-dependent policy (exact laws need a Markov policy), a malformed policy,
        grid or budget, or a state out of range.

    Notes
    -----
    Why ``w1_bound`` is an upper bound.  Write :math:`\\eta_t(s)` for the exact law of
    :math:`W_{t:H}` from (t, s) and :math:`\\hat\\eta_t(s)` for the computed one, and
    :math:`T_t` for the exact backward step, :math:`(T_t\\eta)(s) = \\sum_a \\pi_t(a|s)
    \\sum_{s'} P_t(s'|s,a)\\, \\eta(s') * \\delta_{r_t(s,a,s')}` (the recursion of the module
    docstring, from Proposition 1.15).  The computed step is :math:`\\hat\\eta_t = C_t(T_t
    \\hat\\eta_{t+1})`, where :math:`C_t` moves mass: it merges candidate atoms that agree up
    to rounding, then closes gaps to respect the budget.  Each move sends a mass m over a
    distance d; the sum :math:`c_t(s)` of the m d of state s is the cost of a coupling
    between :math:`(T_t\\hat\\eta_{t+1})(s)` and :math:`\\hat\\eta_t(s)`, hence
    :math:`W_1 \\le c_t(s)`.  Two facts on :math:`W_1` of laws on the line: a shift by a
    constant changes nothing, and the distance between two mixtures with the same weights is
    at most the mixture of the distances (mix the couplings).  Hence, with
    :math:`e_t(s) = W_1(\\hat\\eta_t(s), \\eta_t(s))`,

    .. math::

        e_t(s) \\le c_t(s) + W_1\\big((T_t\\hat\\eta_{t+1})(s), (T_t\\eta_{t+1})(s)\\big)
               \\le c_t(s) + \\sum_a \\pi_t(a|s) \\sum_{s'} P_t(s'|s,a)\\, e_{t+1}(s'),

    and :math:`e_H = 0`.  The code carries exactly this recursion, :math:`b_t = c_t + P^\\pi_t
    b_{t+1}`, so :math:`e_t \\le b_t`; from the initial law, :math:`W_1(\\sum_s \\mu(s)
    \\hat\\eta_0(s), \\sum_s \\mu(s) \\eta_0(s)) \\le \\mu \\cdot b_0` by the same mixture fact.  The
    final canonical form of :class:`Distribution` (merging atoms closer than ``MERGE_RTOL``)
    is measured and added too.  The bound is tight when the moves of one step are not undone
    by later ones (they never cancel in the bound, they may in the law), which is the usual
    case: in tests it is within a small factor of the true distance.
    """
    support, probs, bound = _table(mdp, policy, 0, grid, max_atoms)
    if state is None:
        weights = mdp.mu @ probs
        total_bound = None if bound is None else float(mdp.mu @ bound)
    else:
        state = _check_state(mdp, state)
        weights = probs[state]
        total_bound = None if bound is None else float(bound[state])
    keep = weights > 0
    if bound is None:
        return Distribution(support[keep], weights[keep])
    raw_atoms, raw_probs = support[keep], weights[keep] / weights[keep].sum()
    order = np.argsort(raw_atoms, kind="stable")
    raw_atoms, raw_probs = raw_atoms[order], raw_probs[order]
    law = Distribution(raw_atoms, raw_probs)
    total_bound += _w1_sorted(raw_atoms, raw_probs, law.atoms, law.probs)
    return ApproximateLaw._with_bound(law, total_bound)


# ---------------------------------------------------------------------------- moments

def moments(mdp: FiniteMDP, policy, k: int) -> np.ndarray:
    """Raw moments of the reward-to-go up to order k, by the binomial recursion.

    Since :math:`W_{t:H} = R_t + W_{t+1:H}` with :math:`W_{t+1:H}` depending on the past only
    through :math:`S_{t+1}` (Proposition 1.15),

    .. math::

        E_{t,s}[W_{t:H}^j] = \\sum_a \\pi_t(a|s) \\sum_{s'} P_t(s'|s, a)
            \\sum_{i=0}^{j} \\binom{j}{i} r_t(s, a, s')^{j-i} E_{t+1,s'}[W_{t+1:H}^i].

    Parameters
    ----------
    mdp : FiniteMDP
    policy : array_like
        Markov policy.
    k : int
        Highest order, k >= 0.

    Returns
    -------
    ndarray, shape (k+1, H+1, S)
        ``out[j, t, s] = E_{t,s}[W_{t:H}^j]`` (0-based t); ``out[0] = 1`` and ``out[j, H] = 0``
        for j >= 1.
    """
    pi = as_randomized(mdp, policy)
    if isinstance(k, bool) or not isinstance(k, (numbers.Integral, np.integer)) or k < 0:
        raise ValueError(f"k must be a nonnegative integer, got {k!r}")
    k = int(k)
    H, S, A = mdp.horizon, mdp.n_states, mdp.n_actions
    binom = np.array([[math.comb(j, i) for i in range(k + 1)] for j in range(k + 1)], dtype=np.float64)
    out = np.zeros((k + 1, H + 1, S))
    out[0] = 1.0
    X = np.empty((k + 1, S, A))
    for t in range(H - 1, -1, -1):
        M_next = out[:, t + 1, :]                                  # (k+1, S)
        if not mdp.reward_depends_on_next_state:
            r_t = mdp.expected_reward[t]
            PM = mdp.expect(t, M_next.T)                           # (S, A, k+1): E[W_{t+1}^i | s, a]
            powers = r_t[None] ** np.arange(k + 1)[:, None, None]  # (k+1, S, A)
            for j in range(k + 1):
                X[j] = np.einsum("isa,sai->sa", binom[j, :j + 1, None, None] * powers[j::-1],
                                 PM[:, :, :j + 1])
        elif mdp.is_sparse:
            succ, prob, rew = kernel_rows(mdp, t)
            X.fill(0.0)
            gathered = M_next.T[succ]                               # (S, A, K, k+1)
            weighted = np.array(prob)                               # P r^p, starting at p = 0
            for p in range(k + 1):
                Y = np.einsum("sak,saki->sai", weighted, gathered[..., :k + 1 - p])
                for i in range(k + 1 - p):
                    X[i + p] += binom[i + p, i] * Y[:, :, i]
                weighted *= rew
        else:
            r_t = mdp.r[t]
            X.fill(0.0)
            weighted = mdp.P[t].copy()                              # P r^p, starting at p = 0
            for p in range(k + 1):
                Y = (weighted.reshape(S * A, S) @ M_next[:k + 1 - p].T).reshape(S, A, k + 1 - p)
                for i in range(k + 1 - p):
                    X[i + p] += binom[i + p, i] * Y[:, :, i]
                weighted *= r_t
        out[1:, t, :] = np.einsum("sa,jsa->js", pi[t], X[1:])  # out[0] stays exactly 1
    return out


def exponential_moments(mdp: FiniteMDP, policy, beta) -> np.ndarray:
    """Exponential moments :math:`E_{t,s}[\\exp(\\beta W_{t:H})]` of the reward-to-go.

    The recursion is linear: :math:`E_t(s) = \\sum_a \\pi_t(a|s) \\sum_{s'} P_t(s'|s, a)
    e^{\\beta r_t(s, a, s')} E_{t+1}(s')` with :math:`E_H = 1`.  It overflows when
    :math:`\\beta W` exceeds about 700; use :func:`log_exponential_moments` then.

    Parameters
    ----------
    mdp : FiniteMDP
    policy : array_like
        Markov policy.
    beta : float
        Finite exponent.

    Returns
    -------
    ndarray, shape (H+1, S)
        0-based t; row H is 1.
    """
    pi = as_randomized(mdp, policy)
    beta = _check_real(beta, "beta")
    H, S, A = mdp.horizon, mdp.n_states, mdp.n_actions
    E = np.ones((H + 1, S))
    for t in range(H - 1, -1, -1):
        if not mdp.reward_depends_on_next_state:
            inner = np.exp(beta * mdp.expected_reward[t]) * mdp.expect(t, E[t + 1])
        elif mdp.is_sparse:
            succ, prob, rew = kernel_rows(mdp, t)
            inner = np.einsum("sak,sak->sa", prob * np.exp(beta * rew), E[t + 1][succ])
        else:
            inner = ((mdp.P[t] * np.exp(beta * mdp.r[t])).reshape(S * A, S) @ E[t + 1]).reshape(S, A)
        np.einsum("sa,sa->s", pi[t], inner, out=E[t])
    return E


def _log_weighted_sum(weights: np.ndarray, logs: np.ndarray, axis: int = -1) -> np.ndarray:
    """log sum(weights * exp(logs)) along ``axis``, ignoring zero weights, shifted per row."""
    masked = np.where(weights > 0, logs, -np.inf)
    top = masked.max(axis=axis, keepdims=True)
    total = np.sum(weights * np.exp(masked - top), axis=axis)
    return np.squeeze(top, axis=axis) + np.log(total)


def log_exponential_moments(mdp: FiniteMDP, policy, beta) -> np.ndarray:
    """Logarithms :math:`\\log E_{t,s}[\\exp(\\beta W_{t:H})]`, computed in log space.

    Each step is a weighted log-sum-exp, shifted by the largest exponent of each row, so the
    result neither overflows nor underflows for large :math:`|\\beta|` (tested up to 50);
    dividing by beta gives the entropic risk of the reward-to-go.

    Parameters
    ----------
    mdp : FiniteMDP
    policy : array_like
        Markov policy.
    beta : float
        Finite exponent.

    Returns
    -------
    ndarray, shape (H+1, S)
        0-based t; row H is 0.
    """
    pi = as_randomized(mdp, policy)
    beta = _check_real(beta, "beta")
    H, S, A = mdp.horizon, mdp.n_states, mdp.n_actions
    L = np.zeros((H + 1, S))
    for t in range(H - 1, -1, -1):
        L_next = L[t + 1]
        if mdp.is_sparse:
            succ, prob, rew = kernel_rows(mdp, t)
            logs = L_next[succ]
            if not mdp.reward_depends_on_next_state:
                inner = beta * mdp.expected_reward[t] + _log_weighted_sum(prob, logs)
            else:
                inner = _log_weighted_sum(prob, beta * rew + logs)
        elif not mdp.reward_depends_on_next_state:
            P_flat = mdp.P[t].reshape(S * A, S)
            top = float(L_next.max())
            total = P_flat @ np.exp(L_next - top)
            lse = np.empty(S * A)
            ok = total > _UNDERFLOW
            lse[ok] = top + np.log(total[ok])
            if not ok.all():  # rows that only reach states far below the top: redo them exactly
                lse[~ok] = _log_weighted_sum(P_flat[~ok], np.broadcast_to(L_next, (int((~ok).sum()), S)))
            inner = beta * mdp.r[t, :, :, 0] + lse.reshape(S, A)
        else:
            inner = _log_weighted_sum(mdp.P[t], beta * mdp.r[t] + L_next)
        L[t] = _log_weighted_sum(pi[t], inner)
    return L
