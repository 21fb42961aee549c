"""Planning for criteria that need memory: P(W >= u) and the CVaR of the return (Exercise 1.5).

No Markov policy is optimal for these criteria in general, but the pair (state, reward
collected so far) is a sufficient statistic (Remark 1.11 (vi)): a backward induction on this
augmented state is exact over *all* history-dependent policies (:func:`optimize_threshold`,
:func:`optimize_cvar`).  The optimal policies are returned as :class:`RewardSumPolicy`
objects that can be simulated.  With real-valued rewards the partial sums may number
:math:`(SA)^t` at time t; an atom budget (``max_atoms``) merges neighbouring sums, and the
solutions then state a proven error (``threshold_shift``, ``error_bound``).

Time is 0-based as everywhere in the library: ``V[t]`` is the book's :math:`V_{t+1}` and
``V[H] = 0``.  Gains are maximized.  The entropic criteria, which need no memory, are in
:mod:`course.risk_planning`.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .checks import positive_int
from .distribution import merge_close_values
from .dp import TIE_RTOL
from .kernels import kernel_rows as _rows
from .laws import budget_runs
from .mdp import FiniteMDP
from .policies import HistoryPolicy
from .risk_planning import _greedy, _readonly

__all__ = ["RewardSumPolicy", "ThresholdSolution", "optimize_threshold", "CvarSolution",
           "optimize_cvar"]

#: Relative tolerance below which two partial sums of rewards are considered equal.
SUM_RTOL = 1e-9

#: Default bound on the number of distinct partial sums of rewards at one time.
MAX_SUMS = 200_000

#: Rough bound on the number of float64 entries of a temporary array in the augmented inductions.
_BLOCK_ENTRIES = 1 << 22


def _sum_scale(mdp: FiniteMDP) -> float:
    """A bound on |partial sums of rewards|, used to turn SUM_RTOL into an absolute tolerance.

    Only transitions of positive probability count, so that an arbitrary reward on an impossible
    transition does not coarsen the tolerance.
    """
    constant = all(x.strides[0] == 0 for x in mdp._kernel.time_arrays())
    largest = max(float(np.abs(mdp.transitions(t)[3]).max()) for t in range(1 if constant else mdp.horizon))
    return max(1.0, mdp.horizon * largest)


def _check_sum_budget(max_sums, max_atoms) -> tuple[int, int | None]:
    """Validated ``(max_sums, max_atoms)``: positive integers, ``max_atoms <= max_sums``."""
    max_sums = positive_int(max_sums, "max_sums")
    if max_atoms is None:
        return max_sums, None
    max_atoms = positive_int(max_atoms, "max_atoms")
    if max_atoms > max_sums:
        raise ValueError(f"max_atoms={max_atoms} exceeds max_sums={max_sums}, the hard limit on the number "
                         f"of partial sums kept at one time; lower max_atoms or raise max_sums too")
    return max_sums, max_atoms


def _budget_runs(points: np.ndarray, max_atoms: int) -> np.ndarray:
    """Cut sorted points into at most ``max_atoms`` runs of neighbours of about equal length.

    The runs of the atom budget of :func:`course.laws.return_distribution`
    (:func:`course.laws.budget_runs`), under a uniform density: a planner has no law to give
    (the policy is not known while the sums are enumerated, and its bound must hold for every
    policy), so the mass of a point is the length of the part of the line closer to it than
    to its neighbours.  The runs then have about equal lengths, which keeps small the largest
    distance a point moves, the quantity that the error bounds of :func:`optimize_threshold`
    add up.

    Parameters
    ----------
    points : ndarray, shape (G,)
        Strictly increasing, G > max_atoms.
    max_atoms : int
        At least 1.

    Returns
    -------
    ndarray of int, shape (G,)
        Nondecreasing run index of each point, from 0 to at most ``max_atoms - 1``.
    """
    gaps = np.diff(points)
    length = np.empty(points.size)
    length[1:-1] = (gaps[1:] + gaps[:-1]) / 2
    length[0], length[-1] = gaps[0], gaps[-1]
    return budget_runs(points, length, max_atoms)


def _kept_sums(values: np.ndarray, atol: float, max_atoms: int | None):
    """The partial sums kept at one time from the candidate sums ``w + r_t``, and where each goes.

    Candidates closer than ``atol`` are first merged into the smallest one (the convention of the
    exact enumeration).  With a budget, if more than ``max_atoms`` remain, they are cut into runs
    (:func:`_budget_runs`) and each run is kept as the midpoint of its smallest and largest
    candidate, the point that moves its candidates the least far.

    Parameters
    ----------
    values : ndarray, shape (n,)
        Every candidate sum of the step (repeats allowed).
    atol : float
    max_atoms : int or None

    Returns
    -------
    kept : ndarray, shape (k,)
        Increasing kept sums.
    index : ndarray of int, shape (n,)
        ``kept[index[i]]`` stands for ``values[i]``.
    cells : ndarray, shape (2, k), or None
        With a budget only: the smallest and largest candidate sent to each kept sum.
    move : float
        With a budget: the largest move ``max |values - kept[index]|``; 0 without one.
    merged : bool
        Whether the budget merged anything at this step.
    """
    kept, index = merge_close_values(values, atol)
    if max_atoms is None:
        return kept, index, None, 0.0, False
    merged = kept.size > max_atoms
    if merged:
        runs = _budget_runs(kept, max_atoms)
        index = runs[index]
        k = int(runs[-1]) + 1
    else:
        k = kept.size
    low, high = np.full(k, np.inf), np.full(k, -np.inf)
    np.minimum.at(low, index, values)
    np.maximum.at(high, index, values)
    if merged:
        kept = (low + high) / 2
    move = float(np.abs(values - kept[index]).max())
    return kept, index, np.stack((low, high)), move, merged


@dataclass(frozen=True, eq=False)
class _SumGrids:
    """The partial sums of rewards enumerated forward in time (see :func:`_reward_sum_grids`).

    ``sums`` (H+1 arrays (n_t,)) and ``links`` (H int arrays (S, A, K, n_t)) as returned there;
    with a budget that merged some step, ``cells[t]`` (2, n_{t+1}) holds the smallest and largest
    candidate sent to each entry of ``sums[t+1]`` and ``shift`` the sum over t of the largest
    distance a candidate moved at step t (otherwise ``cells`` is None and ``shift`` 0).
    """

    sums: list
    links: list
    cells: list | None
    shift: float


def _reward_sum_grids(mdp: FiniteMDP, atol: float, max_sums: int, max_atoms: int | None = None) -> _SumGrids:
    """Partial sums of rewards reachable at each time, and where each one leads.

    Returns
    -------
    _SumGrids
        ``sums[t]`` (sorted, shape (n_t,)) holds every value of :math:`R_0 + ... + R_{t-1}` that a
        trajectory can produce (``sums[0] = [0]``); values closer than ``atol`` are merged (the
        smallest one is kept); with ``max_atoms``, at most that many are kept, by merging neighbours
        (:func:`_kept_sums`).  ``links[t][s, a, k, j]`` (shape (S, A, K, n_t)) is the index in
        ``sums[t+1]`` of the sum kept for ``sums[t][j] + r_t(s, a, s2)``, for the k-th listed next
        state s2 of (s, a) (see :func:`_rows`: K = S and s2 = k for a dense MDP); 0 for impossible
        or forbidden transitions, which never count.

    Raises
    ------
    ValueError
        Without ``max_atoms``, when more than ``max_sums`` sums occur at one time; in both cases
        when a step would need more than ``64 * _BLOCK_ENTRIES`` candidate sums.
    """
    H = mdp.horizon
    sums = [np.zeros(1)]
    links, cells = [], []
    shift, merged_any = 0.0, False
    for t in range(H):
        _, prob, rew = _rows(mdp, t)
        valid = (prob > 0) & mdp.allowed[t][:, :, None]  # (S, A, K)
        entries = prob.size * sums[t].size
        if entries > 64 * _BLOCK_ENTRIES:
            raise ValueError(f"the augmented state is too large at time {t}: {sums[t].size} partial sums "
                             f"of rewards times S A K = {prob.size} transitions "
                             f"(round the rewards to a coarser grid, or store the kernel sparse)")
        rewards, which = np.unique(rew[valid], return_inverse=True)  # the m distinct rewards
        values = rewards[:, None] + sums[t]  # (m, n_t): every candidate sum, once
        kept, index, cell, move, merged = _kept_sums(values.ravel(), atol, max_atoms)
        if kept.size > max_sums:
            raise ValueError(f"the rewards collected up to time {t + 1} take {kept.size} distinct values, "
                             f"more than max_sums={max_sums}; the augmented state (s, sum of rewards) "
                             f"is too large (round the rewards to a grid to make it finite and small, or "
                             f"give max_atoms to merge neighbouring sums with a certified error)")
        link = np.zeros(prob.shape + (sums[t].size,), dtype=np.int64)
        link[valid] = index.reshape(values.shape)[which]
        sums.append(kept)
        links.append(link)
        cells.append(cell)
        shift += move
        merged_any |= merged
    if not merged_any:  # the budget was never needed: the exact enumeration, as without one
        return _SumGrids(sums, links, None, 0.0)
    return _SumGrids(sums, links, cells, shift)


def _augmented_backup(mdp: FiniteMDP, t: int, link: np.ndarray, V_next: np.ndarray) -> np.ndarray:
    """Q_t(s, a, j, ...) = sum_s2 P_t(s2 | s, a) V_{t+1}(s2, link[s, a, s2, j], ...).

    ``V_next`` has shape (S, n_{t+1}, K); the result has shape (S, A, n_t, K), with -inf for
    forbidden actions.  The candidate axis K is processed in blocks to bound the memory.
    """
    S, A = mdp.n_states, mdp.n_actions
    n_t, K = link.shape[-1], V_next.shape[-1]
    succ, prob, _ = _rows(mdp, t)
    P = prob[..., None, None]  # (S, A, K', 1, 1)
    s2 = np.arange(S)[None, None, :, None] if not mdp.is_sparse else succ[..., None]
    block = max(1, _BLOCK_ENTRIES // max(1, prob.size * n_t))
    Q = np.empty((S, A, n_t, K))
    for k0 in range(0, K, block):
        gathered = V_next[s2, link, k0:k0 + block]  # (S, A, S, n_t, b)
        Q[..., k0:k0 + block] = (P * gathered).sum(axis=2)
    Q[~mdp.allowed[t]] = -np.inf
    return Q


class RewardSumPolicy(HistoryPolicy):
    """A history-dependent policy that looks only at (t, current state, sum of rewards so far).

    This is a deterministic Markov policy of the MDP whose state is augmented with the reward
    collected so far, seen as a history-dependent policy of the original MDP (Definition 1.13).

    Parameters
    ----------
    sums : sequence of H sorted arrays
        ``sums[t]`` (shape (n_t,)) lists the partial sums :math:`R_0 + \\dots + R_{t-1}` that can
        occur at 0-based time t.
    actions : sequence of H int arrays, shape (S, n_t)
        ``actions[t][s, j]`` is the action in state s at time t when the rewards so far sum to
        ``sums[t][j]``.
    atol : float
        Two sums closer than ``atol`` are the same; a history whose sum is farther than ``atol``
        from every entry of ``sums[t]`` cannot occur, and raises a ValueError.
    cells : sequence of H arrays, shape (2, n_{t+1}), optional
        For the policies of a planner with an atom budget, whose sums are *kept* sums rather than
        the true ones: ``cells[t][:, j]`` is the range ``[low, high]`` of the candidate sums
        ``w + r_t`` (w a kept sum of time t) that were merged into ``sums[t+1][j]`` (for t = H-1,
        into the final kept sums, not stored here).  The policy then follows the kept sum of the
        history, :math:`\\hat w_0 = 0`, :math:`\\hat w_{k+1}` = the kept sum whose range contains
        :math:`\\hat w_k + r_k`, exactly as the planner did, which costs t vectorized look-ups at
        time t (so a simulation of horizon H does about H^2 / 2 of them).
    """

    def __init__(self, sums, actions, atol: float, cells=None):
        self.sums = tuple(_readonly(np.asarray(x, dtype=np.float64)) for x in sums)
        self.actions = tuple(_readonly(np.asarray(x, dtype=np.int64)) for x in actions)
        self.atol = float(atol)
        self.cells = None if cells is None else tuple(_readonly(np.asarray(c, dtype=np.float64)) for c in cells)
        if len(self.sums) != len(self.actions):
            raise ValueError("sums and actions must have one entry per time")
        for t, (w, a) in enumerate(zip(self.sums, self.actions)):
            if a.ndim != 2 or a.shape[1] != w.shape[0]:
                raise ValueError(f"actions[{t}] must have shape (S, {w.shape[0]}), got {a.shape}")
        if self.cells is not None:
            if len(self.cells) != len(self.sums):
                raise ValueError("cells must have one entry per time")
            sizes = [w.size for w in self.sums[1:]] + [self.cells[-1].shape[-1]]
            for t, (c, n) in enumerate(zip(self.cells, sizes)):
                if c.shape != (2, n):
                    raise ValueError(f"cells[{t}] must have shape (2, {n}), got {c.shape}")

    @property
    def horizon(self) -> int:
        """H, the number of decisions."""
        return len(self.sums)

    def _impossible(self, t: int, w: np.ndarray, far: np.ndarray):
        bad = float(np.ravel(w)[np.argmax(np.ravel(far))])
        raise ValueError(f"a reward sum of {bad!r} at t={t} cannot occur in this MDP "
                         f"(was the policy built for another MDP?)")

    def sum_index(self, t: int, w) -> np.ndarray:
        """Index in ``sums[t]`` of each partial sum in ``w`` (array), within ``atol``."""
        grid = self.sums[t]
        w = np.asarray(w, dtype=np.float64)
        right = np.clip(np.searchsorted(grid, w), 0, grid.size - 1)
        left = np.clip(right - 1, 0, grid.size - 1)
        idx = np.where(np.abs(grid[left] - w) <= np.abs(grid[right] - w), left, right)
        far = np.abs(grid[idx] - w) > self.atol
        if np.any(far):
            self._impossible(t, w, far)
        return idx

    def cell_index(self, t: int, x) -> np.ndarray:
        """Index (among the kept sums of time t+1) of the cell of ``cells[t]`` holding each ``x``.

        ``x`` (array) holds candidate sums ``w + r_t`` (w kept at time t); a value farther than
        ``atol`` from every cell cannot occur, and raises a ValueError.
        """
        low, high = self.cells[t]
        x = np.asarray(x, dtype=np.float64)
        j = np.clip(np.searchsorted(low, x, side="right") - 1, 0, low.size - 1)
        above = np.minimum(j + 1, low.size - 1)  # just below the next cell, within atol: that cell
        j = np.where((x > high[j] + self.atol) & (x >= low[above] - self.atol), above, j)
        far = (x < low[j] - self.atol) | (x > high[j] + self.atol)
        if np.any(far):
            self._impossible(t + 1, x, far)
        return j

    def kept_index(self, t: int, rewards) -> np.ndarray:
        """Index in ``sums[t]`` of the sum the policy acts on, for n histories ``rewards`` (n, t).

        Without ``cells``, the sum of the rewards (within ``atol``); with them, the kept sum of the
        history, replayed merge by merge (see the class docstring).
        """
        rewards = np.asarray(rewards, dtype=np.float64)
        rewards = rewards.reshape(rewards.shape[0] if rewards.ndim == 2 else 1, t)
        if self.cells is None:
            return self.sum_index(t, rewards.sum(axis=1))
        idx = np.zeros(rewards.shape[0], dtype=np.int64)
        for k in range(t):
            idx = self.cell_index(k, self.sums[k][idx] + rewards[:, k])
        return idx

    def act(self, t, states, actions, rewards, rng=None) -> np.ndarray:
        """Actions at 0-based time t for n histories: ``states`` (n, t+1), ``rewards`` (n, t)."""
        if not 0 <= t < self.horizon:
            raise ValueError(f"t must be in 0..{self.horizon - 1}, got {t}")
        states = np.asarray(states, dtype=np.int64)
        rewards = np.asarray(rewards, dtype=np.float64).reshape(states.shape[0], t)
        return self.actions[t][states[:, -1], self.kept_index(t, rewards)]


def _sum_policy(grids: _SumGrids, actions, atol: float) -> RewardSumPolicy:
    """The policy of ``actions`` (H arrays (S, n_t)) on the sums of ``grids``, kept sums if merged."""
    H = len(grids.links)
    return RewardSumPolicy(grids.sums[:H], actions, atol, cells=grids.cells)


def _threshold_check(u) -> float:
    try:
        value = float(u)
    except (TypeError, ValueError):
        raise ValueError(f"the threshold u must be a real number, got {u!r}") from None
    if not np.isfinite(value):
        raise ValueError(f"the threshold u must be finite, got {value}")
    return value


@dataclass(frozen=True, eq=False)
class ThresholdSolution:
    """Result of :func:`optimize_threshold`.

    Attributes
    ----------
    value : float
        The largest :math:`\\mathbb{P}_\\mu^\\pi(W \\ge u)` over all policies; with an atom budget
        that merged sums, the largest probability that the *kept* sum reaches u (see
        ``threshold_shift``).
    policy : RewardSumPolicy
        An optimal policy; it acts on (t, s_t, sum of rewards so far), or on the kept sum with a
        budget.
    u : float
        The threshold.
    sums : tuple of H+1 arrays
        ``sums[t]`` (shape (n_t,)): the partial sums of rewards that can occur at time t (the kept
        sums, at most ``max_atoms`` of them, with a budget).
    V : tuple of H+1 arrays
        ``V[t]`` (shape (S, n_t)): the best probability of reaching u from state s at time t with
        ``sums[t][j]`` already collected.
    threshold_shift : float
        A proven bound D on the shift of the threshold caused by the atom budget: writing
        ``p(v)`` for the exact optimum at threshold v (what :func:`optimize_threshold` computes
        without a budget),

        .. math:: p(u + D) \\le \\text{value} \\le p(u - D), \\qquad
                  \\mathbb{P}^{\\text{policy}}(W \\ge u - D) \\ge \\text{value} \\ge p(u + D)

        (proof in the notes of :func:`optimize_threshold`).  ``0.0`` without a budget, or when
        the budget merged nothing (the result is then the exact one).  The probability itself has
        no such bound: it is discontinuous in the sums.
    max_atoms : int or None
        The budget used.
    """

    value: float
    policy: RewardSumPolicy
    u: float
    sums: tuple
    V: tuple
    threshold_shift: float = 0.0
    max_atoms: int | None = None


def optimize_threshold(mdp: FiniteMDP, u: float, max_sums: int = MAX_SUMS,
                       max_atoms: int | None = None) -> ThresholdSolution:
    """Maximize :math:`\\mathbb{P}(W \\ge u)` over all history-dependent policies (Exercise 1.5).

    The probability of ending above u is the expectation of a function of the final sum, so the
    state augmented with the reward collected so far, :math:`(s, w)`, carries everything relevant
    from the past (Remark 1.11 (vi)), and a backward induction on it is exact over all policies:

    .. math:: V_H(s, w) = \\mathbb{1}\\{w \\ge u\\}, \\qquad
              V_t(s, w) = \\max_a \\sum_{s'} P_t(s' \\mid s, a)\\, V_{t+1}(s', w + r_t(s, a, s')).

    The value is :math:`\\sum_s \\mu(s) V_0(s, 0)`.  The possible partial sums w are enumerated
    forward in time; they are finitely many, so the method is exact, but their number may grow
    quickly with H when the rewards take many different values (up to :math:`(SA)^t` at time t
    with real rewards).  An atom budget (``max_atoms``) keeps it bounded, with a proven shift of
    the threshold (``threshold_shift``).

    Parameters
    ----------
    mdp : FiniteMDP
        Dense or sparse (:meth:`FiniteMDP.from_successors`); both give the same result.
    u : float
        Finite threshold.  A final sum within ``SUM_RTOL`` (relative to the scale of the returns)
        below u counts as reaching u, so that float rounding in sums such as 0.1 + 0.2 cannot
        decide the answer.
    max_sums : int
        Hard limit on the number of distinct partial sums at one time.  Without ``max_atoms``,
        more raise a ValueError; with it, ``max_atoms`` must not exceed ``max_sums``.
    max_atoms : int, optional
        Atom budget K: at every time, the partial sums are merged, neighbours with neighbours,
        until at most K remain (only at the times where more than K occur).  The error this
        causes is bounded in ``threshold_shift`` (see the notes).

    Returns
    -------
    ThresholdSolution
        Ties between actions (values within ``TIE_RTOL``) go to the lowest action index.

    Raises
    ------
    ValueError
        If u is not finite, ``max_sums`` or ``max_atoms`` is not a positive integer, ``max_atoms``
        exceeds ``max_sums``, or (without ``max_atoms``) the number of partial sums exceeds
        ``max_sums``.

    Notes
    -----
    *The budget.*  At each time t the candidate sums :math:`x = \\hat w + r_t(s, a, s')`, for
    every kept sum :math:`\\hat w` of time t and every possible transition, are first merged up to
    rounding, as without a budget.  If more than K remain, they are cut into at most K runs of
    neighbours of about equal length, with the merge of the atom budget of
    :func:`course.laws.return_distribution` (see ``_budget_runs``), and each run is replaced by
    the midpoint of its extreme candidates.  Call :math:`\\varphi_t(x)` the kept sum of the run of
    x and :math:`d_t = \\max_x |\\varphi_t(x) - x|` the largest move of step t, measured over all
    candidates.  ``threshold_shift`` is :math:`D = d_0 + \\dots + d_{H-1}`.

    *Why D bounds the shift.*  The planner follows, along a trajectory, the kept sum
    :math:`\\hat w_0 = 0`, :math:`\\hat w_{t+1} = \\varphi_t(\\hat w_t + R_t)`, instead of the true
    partial sum :math:`w_{t+1} = w_t + R_t`.  Then :math:`|w_{t+1} - \\hat w_{t+1}| \\le
    |w_t - \\hat w_t| + d_t`, so on every trajectory :math:`|W - \\hat W| \\le D`, whatever the
    policy.  Since :math:`\\hat w_{t+1}` is a function of :math:`(\\hat w_t, R_t)`, the pair
    :math:`(s_t, \\hat w_t)` is a state of an MDP in its own right (Remark 1.11 (vi)), and the
    induction above with :math:`\\varphi_t` applied in the second argument is exact on it, over
    all history-dependent policies of the original MDP (their histories determine the kept sums):
    ``value`` is :math:`\\max_\\pi \\mathbb{P}^\\pi(\\hat W \\ge u)`, and the returned policy, which
    replays the kept sums of its history, attains it.  The inclusions of events
    :math:`\\{W \\ge u + D\\} \\subset \\{\\hat W \\ge u\\} \\subset \\{W \\ge u - D\\}`, true on
    every trajectory, give for every policy :math:`\\pi`

    .. math:: \\mathbb{P}^\\pi(W \\ge u + D) \\le \\mathbb{P}^\\pi(\\hat W \\ge u)
              \\le \\mathbb{P}^\\pi(W \\ge u - D),

    and the maximum over :math:`\\pi` of each side gives :math:`p(u + D) \\le \\text{value} \\le
    p(u - D)`, p the exact optimum; the right inequality for the returned policy gives
    :math:`\\mathbb{P}(W \\ge u - D) \\ge \\text{value}`.  The rounding tolerance applies alike to
    both sides (a return within it below a threshold reaches it), and is left out here.

    *What is not bounded.*  No bound on ``|value - p(u)|`` itself can hold: the criterion is
    discontinuous in the sums.  If a policy has a return just below u surely, moving that sum by
    an arbitrarily small amount across u changes the optimum from 0 to 1.  A shift of the
    threshold is what merging sums can certify.

    *Cost.*  With n_t kept sums the work is of order :math:`S A K n_t` per step (K next states per
    pair), and the links of all steps are kept: :math:`8 \\sum_t S A K n_t` bytes.  D grows like
    :math:`\\sum_t (\\text{range of the sums at } t) / (2K)`, about :math:`H^2 \\Delta r / (4K)` for
    rewards in a range of width :math:`\\Delta r`.
    """
    u = _threshold_check(u)
    max_sums, max_atoms = _check_sum_budget(max_sums, max_atoms)
    atol = SUM_RTOL * _sum_scale(mdp)
    grids = _reward_sum_grids(mdp, atol, max_sums, max_atoms)
    sums, links = grids.sums, grids.links
    H = mdp.horizon
    V = [None] * (H + 1)
    V[H] = np.broadcast_to((sums[H] >= u - atol).astype(np.float64), (mdp.n_states, sums[H].size))
    actions = [None] * H
    for t in range(H - 1, -1, -1):
        Q = _augmented_backup(mdp, t, links[t], V[t + 1][..., None])[..., 0]  # (S, A, n_t)
        V[t], actions[t] = _greedy(Q, TIE_RTOL, axis=1)  # probabilities: the scale is 1
    value = float(mdp.mu @ V[0][:, 0])
    return ThresholdSolution(value=value, policy=_sum_policy(grids, actions, atol), u=u,
                             sums=tuple(_readonly(w) for w in sums), V=tuple(_readonly(v) for v in V),
                             threshold_shift=grids.shift, max_atoms=max_atoms)


# ------------------------------------------------------------------------------------ CVaR

@dataclass(frozen=True, eq=False)
class CvarSolution:
    """Result of :func:`optimize_cvar`.

    Attributes
    ----------
    value : float
        The largest :math:`\\mathrm{CVaR}_\\alpha(W)` over all policies (within ``error_bound``).
    threshold_c : float
        The maximizing c in :math:`\\max_c [c - \\mathbb{E}(c - W)_+ / \\alpha]`; it is the
        alpha-quantile (value at risk) of the return of ``policy`` (of its kept sum, with a budget).
    policy : RewardSumPolicy
        An optimal policy; it acts on (t, s_t, sum of rewards so far), or on the kept sum with a
        budget.
    alpha : float
        The level in (0, 1].
    candidates : ndarray, shape (K,)
        The values of c that were tried: every final sum of rewards that can occur (every kept
        final sum, with a budget).
    objective : ndarray, shape (K,)
        ``objective[k] = candidates[k] - min_pi E(candidates[k] - W)_+ / alpha``;
        ``value = objective.max()``.
    error_bound : float
        A proven bound caused by the atom budget: ``|value - max_pi CVaR_alpha(W)| <= error_bound``,
        and the CVaR of the returned policy is at least ``value - error_bound``, hence within
        ``2 * error_bound`` of the optimum (proof in the notes of :func:`optimize_cvar`).  It is
        the ``threshold_shift`` D of :func:`optimize_threshold`; ``0.0`` without a budget, or when
        the budget merged nothing (the result is then the exact one).
    max_atoms : int or None
        The budget used.
    """

    value: float
    threshold_c: float
    policy: RewardSumPolicy
    alpha: float
    candidates: np.ndarray
    objective: np.ndarray
    error_bound: float = 0.0
    max_atoms: int | None = None


def optimize_cvar(mdp: FiniteMDP, alpha: float, max_sums: int = MAX_SUMS,
                  max_atoms: int | None = None) -> CvarSolution:
    """Maximize the conditional value at risk :math:`\\mathrm{CVaR}_\\alpha(W)` over all policies.

    CVaR is taken on gains, the mean of the worst alpha-fraction of the return (conventions of
    Chapter 6).  It has the variational form (a concave maximization in c)

    .. math:: \\mathrm{CVaR}_\\alpha(W) = \\max_{c \\in \\mathbb{R}}
              \\Big[c - \\tfrac1\\alpha \\mathbb{E}(c - W)_+\\Big],

    so that :math:`\\max_\\pi \\mathrm{CVaR}_\\alpha = \\max_c [c - \\frac1\\alpha\\min_\\pi
    \\mathbb{E}(c - W)_+]`.  For a fixed c the inner problem is the expectation of a function of
    the final sum, solved exactly by backward induction on the state augmented with the reward
    collected so far (as in :func:`optimize_threshold`), with terminal value
    :math:`-(c - w)_+`.  All candidates c are handled at once on an extra array axis.

    Why the final sums are enough as candidates: for a fixed policy, c -> c - E(c - W)_+/alpha is
    concave and piecewise linear with kinks only at atoms of the law of W, so its maximum is reached
    at an atom, its alpha-quantile.  Take an optimal policy pi*: its alpha-quantile is a final sum
    that can occur, hence one of the candidates, and for that candidate the inner maximum is at
    least CVaR of pi*, the optimum; conversely no candidate can give more than the optimum, since
    each objective value is attained by a policy whose CVaR is at least as large.

    Parameters
    ----------
    mdp : FiniteMDP
        Dense or sparse (:meth:`FiniteMDP.from_successors`); both give the same result.
    alpha : float
        Level in (0, 1]; ``alpha = 1`` gives the mean (and a Markov-optimal value).
    max_sums : int
        Hard limit on the number of distinct partial sums at one time.  Without ``max_atoms``,
        more raise a ValueError; with it, ``max_atoms`` must not exceed ``max_sums``.
    max_atoms : int, optional
        Atom budget K, as in :func:`optimize_threshold`: at most K partial sums are kept at each
        time, hence at most K candidates c.  The error is bounded in ``error_bound``.

    Returns
    -------
    CvarSolution
        Among equally good candidates, the smallest c is kept; ties between actions go to the
        lowest action index.

    Notes
    -----
    The cost is of order :math:`\\sum_t S A K' n_t n_H` where n_t is the number of partial sums at
    time t, n_H the number of final sums and K' the number of next states per pair: with a budget
    K it is at most :math:`H S A K' K^2`, so budgets of a few hundred suit this planner.

    *Why ``error_bound`` holds.*  With a budget, the planner follows the kept sums
    :math:`\\hat w_t` of :func:`optimize_threshold`, and on every trajectory, for every policy,
    :math:`\\hat W - D \\le W \\le \\hat W + D` with D the sum of the largest moves of each step
    (proof there).  CVaR is an average of quantiles (conventions of the kit), and quantiles are
    monotone in the pathwise order and move with a constant shift (if :math:`X \\le Y` on every
    outcome, :math:`F_X^{-1} \\le F_Y^{-1}`; and :math:`F_{X+D}^{-1} = F_X^{-1} + D`), hence
    :math:`|\\mathrm{CVaR}_\\alpha(W^\\pi) - \\mathrm{CVaR}_\\alpha(\\hat W^\\pi)| \\le D` for every
    policy :math:`\\pi`, with no factor :math:`1/\\alpha` since the coupling holds pathwise.  The
    induction on :math:`(s, \\hat w)` is exact for the kept sum, and the argument on the
    candidates above applies to it (the atoms of :math:`\\hat W` are final kept sums), so
    ``value`` is :math:`\\max_\\pi \\mathrm{CVaR}_\\alpha(\\hat W^\\pi)`, attained by the returned
    policy.  Maximizing both sides of the inequality over :math:`\\pi` gives
    :math:`|\\text{value} - \\max_\\pi \\mathrm{CVaR}_\\alpha(W^\\pi)| \\le D`, and for the returned
    policy :math:`\\mathrm{CVaR}_\\alpha(W) \\ge \\text{value} - D \\ge \\text{optimum} - 2D`.

    Raises
    ------
    ValueError
        If alpha is not in (0, 1], ``max_sums`` or ``max_atoms`` is not a positive integer,
        ``max_atoms`` exceeds ``max_sums``, or (without ``max_atoms``) the number of partial sums
        exceeds ``max_sums``.
    """
    try:
        alpha = float(alpha)
    except (TypeError, ValueError):
        raise ValueError(f"alpha must be a number in (0, 1], got {alpha!r}") from None
    if not (0.0 < alpha <= 1.0):
        raise ValueError(f"alpha must be in (0, 1], got {alpha}")
    max_sums, max_atoms = _check_sum_budget(max_sums, max_atoms)
    atol = SUM_RTOL * _sum_scale(mdp)
    grids = _reward_sum_grids(mdp, atol, max_sums, max_atoms)
    sums, links = grids.sums, grids.links
    H, S = mdp.horizon, mdp.n_states
    c = sums[H]  # candidates, (K,)
    V = -np.maximum(c[None, :] - sums[H][:, None], 0.0)  # (n_H, K): -(c_k - w_j)_+
    V = np.broadcast_to(V, (S,) + V.shape)
    tables = [None] * H
    tol = TIE_RTOL * 2.0 * _sum_scale(mdp)  # |c - w| is at most twice the scale of the sums
    for t in range(H - 1, -1, -1):
        Q = _augmented_backup(mdp, t, links[t], V)  # (S, A, n_t, K)
        V, tables[t] = _greedy(Q, tol, axis=1)  # (S, n_t, K) each
    inner = mdp.mu @ V[:, 0, :]  # (K,): max_pi E[-(c - W)_+]
    objective = c + inner / alpha
    k = int(np.argmax(objective))
    policy = _sum_policy(grids, [tab[..., k] for tab in tables], atol)
    return CvarSolution(value=float(objective[k]), threshold_c=float(c[k]), policy=policy, alpha=alpha,
                        candidates=_readonly(c), objective=_readonly(objective),
                        error_bound=grids.shift, max_atoms=max_atoms)
