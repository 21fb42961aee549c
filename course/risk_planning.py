"""Planning for criteria other than the mean.

Two families of criteria are treated, following the questions at the end of Chapter 1.

* **Entropic criteria** (the generalized means of Chapters 5-6): the entropic value
  :math:`J_\\beta(W) = \\frac1\\beta \\log \\mathbb{E}\\, e^{\\beta W}` of the return.  Because the
  exponential turns a sum into a product, it is optimized exactly by a backward induction over
  the original states, and a deterministic Markov policy is optimal:
  :func:`entropic_backward_induction`.  The optimal policy is piecewise constant in
  :math:`\\beta`; :func:`entropic_front` finds the pieces and their breakpoints.

* **Criteria that need memory** (Exercise 1.5): the probability :math:`\\mathbb{P}(W \\ge u)` of
  reaching a threshold and the conditional value at risk of the return, planned on the
  augmented state (state, reward so far) in :mod:`course.memory_planning`.

Time is 0-based as everywhere in the library: ``V[t]`` is the book's :math:`V_{t+1}` and
``V[H] = 0``.  Gains are maximized; ``beta < 0`` is risk-averse and ``beta > 0`` risk-seeking.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .dp import TIE_RTOL, backward_induction
from .kernels import kernel_rows as _rows
from .mdp import FiniteMDP
from .policies import as_randomized

__all__ = ["EntropicSolution", "entropic_backward_induction", "entropic_evaluate",
           "entropic_policy_value", "FrontPiece", "entropic_front"]

#: Entries of the (betas, S, A, S) temporaries of a block of entropic inductions (cache-sized).
_ENTROPIC_BLOCK = 1 << 17


def _greedy(Q: np.ndarray, tol, axis: int) -> tuple[np.ndarray, np.ndarray]:
    """Maxima of Q along ``axis`` and the lowest index within ``tol`` of the maximum.

    The same tie rule as :func:`course.dp.backward_induction`: actions whose values differ by
    rounding only are tied, and the lowest index wins; the returned maxima are exact.  ``tol`` is
    a float or an array that broadcasts against the maxima.
    """
    best = Q.max(axis=axis)
    choice = np.argmax(Q >= np.expand_dims(best - tol, axis), axis=axis)
    return best, choice


def _readonly(arr: np.ndarray) -> np.ndarray:
    arr = np.ascontiguousarray(arr)
    arr.flags.writeable = False
    return arr


# =============================================================================== entropic

def _check_beta(beta, name: str = "beta") -> float:
    try:
        value = float(beta)
    except (TypeError, ValueError):
        raise ValueError(f"{name} must be a real number, got {beta!r}") from None
    if not np.isfinite(value):
        raise ValueError(f"{name} must be finite, got {value}; the limits beta = -inf / +inf are "
                         f"the worst-case and best-case criteria, not entropic ones")
    return value


def _log_mean_exp(weights: np.ndarray, y: np.ndarray, beta, upper: bool, small: bool,
                  positive: np.ndarray | None = None, normalized: bool = False) -> np.ndarray:
    """:math:`\\frac1\\beta \\log \\sum_k w_k e^{\\beta y_k}` along the last axis, for one kind of beta.

    ``beta`` (a float or an array that broadcasts against ``y[..., 0]``) is nonzero and of one
    sign: positive if ``upper``, negative otherwise.  The exponent is shifted by the extreme point
    that dominates (the largest ``y`` if ``beta > 0``, the smallest if ``beta < 0``), so that every
    exponential lies in (0, 1] and nothing overflows.  With ``small`` (the caller guarantees
    ``|beta| * (max y - min y) <= 1``) the logarithm is taken as ``log1p`` of a sum of ``expm1``,
    which keeps the deviation from the pivot accurate as ``beta -> 0``; otherwise the plain
    ``log`` is used, which stays accurate when the dominant point has a tiny weight.
    Weights are divided by their sum unless ``normalized`` (rows sum to 1 only within the
    validation tolerance); entries of zero weight (``positive`` is False) are ignored whatever
    ``y`` holds there.
    """
    if positive is None:
        positive = weights > 0
    dense = bool(positive.all())
    masked = y if dense else np.where(positive, y, -np.inf if upper else np.inf)
    pivot = masked.max(axis=-1, keepdims=True) if upper else masked.min(axis=-1, keepdims=True)
    d = y - pivot if dense else np.where(positive, y - pivot, 0.0)
    z = np.multiply(np.asarray(beta)[..., None], d, out=d)  # <= 0 wherever the weight is positive
    if small:
        np.expm1(z, out=z)
    else:
        np.exp(z, out=z)
    z *= weights
    mass = z.sum(axis=-1)
    if not normalized:
        mass /= weights.sum(axis=-1)
    part = np.log1p(mass) if small else np.log(mass)
    return pivot[..., 0] + part / beta


def _entropic_average(weights: np.ndarray, y: np.ndarray, beta: float) -> np.ndarray:
    """:math:`\\frac1\\beta \\log \\sum_k w_k e^{\\beta y_k}` along the last axis (scalar beta).

    ``beta = 0`` gives the weighted mean.  See :func:`_log_mean_exp` for the numerics.
    """
    beta = float(beta)
    positive = weights > 0
    if beta == 0.0:
        return (weights * np.where(positive, y, 0.0)).sum(axis=-1) / weights.sum(axis=-1)
    values = y[np.broadcast_to(positive, y.shape)]
    span = float(np.ptp(values)) if values.size else 0.0
    return _log_mean_exp(weights, y, beta, upper=beta > 0, small=abs(beta) * span <= 1.0)


def _beta_groups(betas: np.ndarray, spans: np.ndarray):
    """Split the nonzero betas into (indices, upper, small) groups for :func:`_log_mean_exp`.

    ``small`` means ``|beta| * span <= 1``, with ``spans`` bounding the range of the values that
    are averaged; zero betas belong to no group.
    """
    small = np.abs(betas) * spans <= 1.0
    for upper in (True, False):
        side = betas > 0 if upper else betas < 0
        for is_small in (True, False):
            idx = np.flatnonzero(side & (small == is_small))
            if idx.size:
                yield idx, upper, is_small


class _StepTables:
    """The kernels in a compact form for the vectorized entropic recursion, built once per MDP.

    ``steps[t] = (succ, weights, rewards, r_span, r_abs, allowed)`` where, for K the largest number
    of possible next states of a pair (s, a), ``succ`` (K, S, A) lists the next states of positive
    probability (padded with copies of the first one), ``weights`` (K, S, A, 1) their normalized
    probabilities (0 on the padding), ``rewards`` (K, S, A, 1) the transition rewards, ``r_span``
    the range of the rewards, ``r_abs`` max |r_t| (for the tie tolerance) and ``allowed`` (S, A).
    Padding with a real next state changes no maximum or minimum, so no masking is needed, and the
    next-state axis comes first so that every reduction runs over whole contiguous slices.  When
    kernel, rewards and mask do not depend on time (broadcast views), one entry serves all times.
    """

    def __init__(self, mdp: FiniteMDP):
        def step(t):
            if mdp.is_sparse:
                # canonical successor lists: positive entries first, padding repeats the first successor
                succ, prob, rew = _rows(mdp, t)
                weights = prob / prob.sum(axis=-1, keepdims=True)
                rewards = np.where(prob > 0, rew, rew[..., :1])
                r_abs = float(np.abs(rewards).max())
            else:
                P_t = mdp.P[t]
                positive = P_t > 0
                counts = positive.sum(axis=-1)
                K = int(counts.max())
                succ = np.argsort(~positive, axis=-1, kind="stable")[..., :K]  # possible next states first
                padding = np.arange(K) >= counts[..., None]
                succ = np.where(padding, succ[..., :1], succ)
                weights = np.take_along_axis(P_t / P_t.sum(axis=-1, keepdims=True), succ, axis=-1)
                weights[padding] = 0.0
                rewards = np.take_along_axis(np.asarray(mdp.r[t]), succ, axis=-1)
                r_abs = float(np.abs(mdp.r[t]).max())
            as_leading = lambda x: np.ascontiguousarray(np.moveaxis(x, -1, 0))
            return (as_leading(succ), as_leading(weights)[..., None], as_leading(rewards)[..., None],
                    float(np.ptp(rewards)), r_abs, np.array(mdp.allowed[t]))

        constant = all(arr.strides[0] == 0 for arr in (*mdp._kernel.time_arrays(), mdp.allowed))
        self.steps = [step(0)] * mdp.horizon if constant else [step(t) for t in range(mdp.horizon)]


def _leading_log_mean_exp(weights: np.ndarray, y: np.ndarray, beta: np.ndarray, upper: bool,
                          small: bool) -> np.ndarray:
    """:func:`_log_mean_exp` over the *first* axis, for normalized weights without zeros to mask.

    ``y`` (K, ..., B), ``weights`` broadcasting against it, ``beta`` (B,) nonzero and of one sign.
    """
    pivot = y.max(axis=0) if upper else y.min(axis=0)
    z = y - pivot
    z *= beta
    if small:
        np.expm1(z, out=z)
    else:
        np.exp(z, out=z)
    z *= weights
    mass = z.sum(axis=0)
    return pivot + (np.log1p(mass) if small else np.log(mass)) / beta


def _entropic_inductions(mdp: FiniteMDP, betas: np.ndarray, tables: _StepTables | None = None):
    """Entropic backward inductions for several nonzero betas at once.

    Parameters
    ----------
    betas : ndarray, shape (B,)

    Returns
    -------
    V (B, H+1, S), Q (B, H, S, A), policy (B, H, S) int, value (B,)
    """
    tables = tables or _StepTables(mdp)
    H, S, A = mdp.horizon, mdp.n_states, mdp.n_actions
    B = betas.shape[0]
    V = np.zeros((H + 1, S, B))  # betas last: every step works on contiguous (.., B) slices
    Q = np.empty((H, S, A, B))
    policy = np.empty((H, S, B), dtype=np.int64)
    for t in range(H - 1, -1, -1):
        succ, weights, rewards, r_span, r_abs, allowed = tables.steps[t]
        V_next = V[t + 1]
        y = rewards + V_next[succ]  # (K, S, A, B)
        spans = r_span + np.ptp(V_next, axis=0)  # bounds max y - min y for each beta
        for idx, upper, small in _beta_groups(betas, spans):
            if idx.size == B:
                Q[t] = _leading_log_mean_exp(weights, y, betas, upper, small)
            else:
                Q[t][..., idx] = _leading_log_mean_exp(weights, y[..., idx], betas[idx], upper, small)
        Q[t][~allowed] = -np.inf
        tol = TIE_RTOL * (r_abs + np.abs(V_next).max(axis=0))
        V[t], policy[t] = _greedy(Q[t], tol, axis=1)
    value = np.empty(B)
    start = V[0][mdp.mu > 0]
    for idx, upper, small in _beta_groups(betas, np.ptp(start, axis=0)):
        value[idx] = _log_mean_exp(mdp.mu, V[0][:, idx].T, betas[idx], upper, small)
    return (np.moveaxis(V, -1, 0), np.moveaxis(Q, -1, 0), np.moveaxis(policy, -1, 0), value)


def _entropic_policies(mdp: FiniteMDP, betas, tables: _StepTables | None = None) -> np.ndarray:
    """Optimal policies (B, H, S) for each beta, exactly those of :func:`entropic_backward_induction`.

    Betas are processed in blocks (bounded memory); beta = 0 goes through backward induction.
    """
    betas = np.asarray(betas, dtype=np.float64)
    H, S, A = mdp.horizon, mdp.n_states, mdp.n_actions
    out = np.empty((betas.size, H, S), dtype=np.int64)
    zero = betas == 0
    if zero.any():
        out[zero] = backward_induction(mdp).policy
    rest = np.flatnonzero(~zero)
    block = max(1, _ENTROPIC_BLOCK // (S * A * S))
    tables = tables or _StepTables(mdp)
    for i in range(0, rest.size, block):
        idx = rest[i:i + block]
        out[idx] = _entropic_inductions(mdp, betas[idx], tables)[2]
    return out


@dataclass(frozen=True, eq=False)
class EntropicSolution:
    """Result of :func:`entropic_backward_induction` (same fields as ``dp.Solution``, plus beta).

    Attributes
    ----------
    V : ndarray, shape (H+1, S)
        ``V[t, s]`` is the optimal entropic value :math:`\\frac1\\beta\\log\\mathbb{E}_{t,s}
        e^{\\beta W_{t:H}}` of the reward-to-go from (0-based) time t; ``V[H] = 0``.
    Q : ndarray, shape (H, S, A)
        Entropic action values; ``-inf`` for forbidden actions.
    policy : ndarray of int, shape (H, S)
        An optimal deterministic Markov policy (ties go to the lowest action index).
    value : float
        Entropic value of the return from ``mu``, :math:`\\frac1\\beta\\log\\sum_s \\mu(s)
        e^{\\beta V_0(s)}`.
    beta : float
        The risk parameter.
    """

    V: np.ndarray
    Q: np.ndarray
    policy: np.ndarray
    value: float
    beta: float


def entropic_backward_induction(mdp: FiniteMDP, beta: float) -> EntropicSolution:
    """Optimal policy for the entropic criterion :math:`J_\\beta(W)` (Chapters 5-6).

    The recursion, for t = H-1 down to 0 (0-based),

    .. math:: Q_t(s, a) = \\frac1\\beta \\log \\sum_{s'} P_t(s' \\mid s, a)
              \\exp\\big(\\beta\\,(r_t(s, a, s') + V_{t+1}(s'))\\big), \\qquad
              V_t(s) = \\max_a Q_t(s, a),

    is exact because, under a Markov policy, the exponential of the reward-to-go factorizes along
    the trajectory (Proposition 1.15): the entropic value of :math:`R_t + W_{t+1:H}` given the next
    state is :math:`r_t + V_{t+1}`, and :math:`y \\mapsto J_\\beta` is nondecreasing.  The greedy
    policy is therefore optimal over all policies, history-dependent ones included.

    Parameters
    ----------
    mdp : FiniteMDP
    beta : float
        Finite risk parameter: ``beta < 0`` risk-averse, ``beta > 0`` risk-seeking.  ``beta = 0``
        is the mean, and returns the solution of :func:`course.dp.backward_induction`.

    Returns
    -------
    EntropicSolution

    Notes
    -----
    The log-sum-exp is shifted by the dominant extreme next value, so nothing overflows even for
    ``|beta|`` of several tens with returns of order ``H``.  As ``beta -> 0`` the values converge
    to those of backward induction, within ``|beta| * (range of W_{t:H})^2 / 8`` (Hoeffding's
    lemma); the limits ``beta -> +inf`` and ``-inf`` are the best-case and worst-case returns.
    Ties between actions go to the lowest index, two Q-values being tied when they differ by at
    most ``TIE_RTOL * (max|r_t| + max|V_{t+1}|)``, as in :func:`course.dp.backward_induction`.

    Raises
    ------
    ValueError
        If ``beta`` is not a finite number.
    """
    beta = _check_beta(beta)
    if beta == 0.0:
        sol = backward_induction(mdp)
        return EntropicSolution(V=sol.V, Q=sol.Q, policy=sol.policy, value=float(sol.value), beta=0.0)
    V, Q, policy, value = _entropic_inductions(mdp, np.array([beta]))
    return EntropicSolution(V=_readonly(V[0].copy()), Q=_readonly(Q[0].copy()),
                            policy=_readonly(policy[0].copy()), value=float(value[0]), beta=beta)


def entropic_evaluate(mdp: FiniteMDP, policy, beta: float) -> np.ndarray:
    """Entropic values :math:`\\frac1\\beta\\log\\mathbb{E}_{t,s}^\\pi e^{\\beta W_{t:H}}` of a Markov policy.

    Parameters
    ----------
    mdp : FiniteMDP
    policy : array_like
        Deterministic (H, S) ints or randomized (H, S, A) probabilities.
    beta : float
        Finite risk parameter; ``beta = 0`` gives the expected reward-to-go.

    Returns
    -------
    ndarray, shape (H+1, S)
        ``V[t, s]`` for 0-based t, with ``V[H] = 0``.  The entropic value of the return from
        ``mu`` is :func:`entropic_policy_value`.
    """
    beta = _check_beta(beta)
    probs = as_randomized(mdp, policy)
    H, S = mdp.horizon, mdp.n_states
    V = np.zeros((H + 1, S))
    for t in range(H - 1, -1, -1):
        if mdp.is_sparse:
            succ, prob, rew = _rows(mdp, t)
            Q = _entropic_average(prob, rew + V[t + 1][succ], beta)
        else:
            Q = _entropic_average(mdp.P[t], mdp.r[t] + V[t + 1][None, None, :], beta)
        V[t] = _entropic_average(probs[t], Q, beta)
    return V


def entropic_policy_value(mdp: FiniteMDP, policy, beta: float) -> float:
    """Entropic value :math:`J_\\beta` of the return of a Markov policy from ``mu`` (a float)."""
    V0 = entropic_evaluate(mdp, policy, beta)
    return float(_entropic_average(mdp.mu, V0[0], float(beta)))


def _deterministic_values(mdp: FiniteMDP, policies: np.ndarray, betas: np.ndarray,
                          tables: _StepTables | None = None) -> np.ndarray:
    """Entropic values from mu of deterministic policies (B, H, S), each at its own beta (B,)."""
    tables = tables or _StepTables(mdp)
    H, S = mdp.horizon, mdp.n_states
    B = betas.shape[0]
    rows, cols = np.arange(S)[:, None], np.arange(B)[None, :]
    zero = np.flatnonzero(betas == 0)
    V = np.zeros((S, B))
    for t in range(H - 1, -1, -1):
        succ, weights, rewards, r_span, _, _ = tables.steps[t]
        chosen = policies[:, t].T  # (S, B)
        nxt = succ[:, rows, chosen]  # (K, S, B)
        w = weights[:, rows, chosen, 0]
        y = rewards[:, rows, chosen, 0] + V[nxt, cols]
        V_new = np.empty((S, B))
        for idx, upper, small in _beta_groups(betas, r_span + np.ptp(V, axis=0)):
            V_new[:, idx] = _leading_log_mean_exp(w[..., idx], y[..., idx], betas[idx], upper, small)
        V_new[:, zero] = (w[..., zero] * y[..., zero]).sum(axis=0)
        V = V_new
    value = np.empty(B)
    start = V[mdp.mu > 0]
    for idx, upper, small in _beta_groups(betas, np.ptp(start, axis=0)):
        value[idx] = _log_mean_exp(mdp.mu, V[:, idx].T, betas[idx], upper, small)
    value[zero] = mdp.mu @ V[:, zero]
    return value


# --------------------------------------------------------------------------------- front

@dataclass(frozen=True, eq=False)
class FrontPiece:
    """One piece of the entropic front: the policy found optimal on [beta_low, beta_high].

    See :func:`entropic_front` for what is guaranteed between the sampled values of beta.

    Attributes
    ----------
    beta_low, beta_high : float
        Ends of the piece; consecutive pieces share an end (a breakpoint).
    policy : ndarray of int, shape (H, S)
        The optimal deterministic Markov policy on the piece (its actions in states that it never
        reaches from ``mu`` are those found at one beta of the piece).
    value_low, value_high : float
        Entropic value of the return of ``policy`` from ``mu`` at ``beta_low`` and ``beta_high``.
    """

    beta_low: float
    beta_high: float
    policy: np.ndarray
    value_low: float
    value_high: float


def _on_path(mdp: FiniteMDP, policies: np.ndarray) -> np.ndarray:
    """Policies (B, H, S) with -1 at every (t, s) they never reach from mu.

    Two policies give equal arrays exactly when they agree wherever they go, that is when they
    induce the same law of the trajectory.  Reachability is propagated with boolean products, so
    no tiny probability can underflow to a false zero.
    """
    H, S = mdp.horizon, mdp.n_states
    B = policies.shape[0]
    reach = np.zeros((B, H, S), dtype=bool)
    reach[:, 0] = mdp.mu > 0
    states = np.arange(S)[None, :]
    for t in range(H - 1):
        if mdp.is_sparse:
            succ, prob = mdp.successors(t)
            nxt = succ[states, policies[:, t]]                                   # (B, S, K)
            hit = (prob[states, policies[:, t]] > 0) & reach[:, t, :, None]
            b = np.broadcast_to(np.arange(B)[:, None, None], nxt.shape)
            reach[b[hit], t + 1, nxt[hit]] = True
            continue
        support = (mdp.P[t][states, policies[:, t]] > 0).astype(np.float64)  # (B, S, S): s -> s2
        reach[:, t + 1] = (reach[:, t, None, :].astype(np.float64) @ support)[:, 0] > 0
    return np.where(reach, policies, -1)


def entropic_front(mdp: FiniteMDP, beta_min: float, beta_max: float, tol: float = 1e-6,
                   n_grid: int = 64) -> list[FrontPiece]:
    """The optimal entropic policy as a function of beta on [beta_min, beta_max] (Chapter 6).

    For each beta, :func:`entropic_backward_induction` gives an optimal deterministic Markov policy;
    as beta varies it changes only at finitely many breakpoints.  This function samples beta on a
    uniform grid of ``n_grid`` points, then bisects every grid interval whose two ends have
    different policies until the change is located within ``tol``.  All the betas of a bisection
    round are solved together, vectorized.

    Two policies are treated as **the same** when they agree at every (t, s) that they reach from
    ``mu`` with positive probability: they then induce the same law of the trajectory (formula
    (1.1)), hence the same return law and the same entropic value for *every* beta, and differ only
    in what they would do in situations that never occur.  Policies that differ on reached states
    are kept apart, even if their values happen to tie; no numerical tolerance enters the comparison.

    Parameters
    ----------
    mdp : FiniteMDP
    beta_min, beta_max : float
        Finite ends of the range, ``beta_min < beta_max``.
    tol : float
        Each breakpoint is located within ``tol`` (it is the midpoint of an interval of length at
        most ``tol`` whose ends have different optimal policies).
    n_grid : int
        Number of points of the initial grid (at least 2).

    Returns
    -------
    list of FrontPiece
        Ordered, covering [beta_min, beta_max] without gaps: ``pieces[0].beta_low == beta_min``,
        ``pieces[-1].beta_high == beta_max`` and ``pieces[k].beta_high == pieces[k+1].beta_low``.
        Consecutive pieces have different policies on reached states.

    Notes
    -----
    What is guaranteed: every breakpoint reported is within ``tol / 2`` of a beta where the optimal
    policy (as computed by :func:`entropic_backward_induction`) really changes, and the policy of
    each piece is optimal at every beta where it was sampled (the grid points and bisection points
    in the piece).  What is *not* guaranteed: if the optimal policy changes and changes back between
    two consecutive grid points (a piece shorter than the grid step, whose ends carry the same
    policy), the sampling does not see it.  A finer grid (larger ``n_grid``) lowers that risk; the
    cost is about ``n_grid + (number of breakpoints) * log2(grid step / tol)`` backward inductions.
    """
    lo = _check_beta(beta_min, "beta_min")
    hi = _check_beta(beta_max, "beta_max")
    if not lo < hi:
        raise ValueError(f"beta_min must be smaller than beta_max, got [{lo}, {hi}]")
    tol = float(tol)
    if not (np.isfinite(tol) and tol > 0):
        raise ValueError(f"tol must be a positive number, got {tol}")
    n_grid = int(n_grid)
    if n_grid < 2:
        raise ValueError(f"n_grid must be at least 2, got {n_grid}")

    tables = _StepTables(mdp)
    policies: dict[float, np.ndarray] = {}
    keys: dict[float, bytes] = {}

    def solve(betas: list[float]) -> None:
        fresh = sorted({b for b in betas if b not in keys})
        if not fresh:
            return
        found = _entropic_policies(mdp, fresh, tables)
        for beta, policy, key in zip(fresh, found, _on_path(mdp, found)):
            policies[beta], keys[beta] = policy, key.tobytes()

    grid = [float(b) for b in np.linspace(lo, hi, n_grid)]
    solve(grid)
    # bisect, one round for all intervals at a time, every interval whose end policies differ
    active = [(a, b) for a, b in zip(grid[:-1], grid[1:]) if keys[a] != keys[b]]
    while active:
        splits = [(a, 0.5 * (a + b), b) for a, b in active if b - a > tol and a < 0.5 * (a + b) < b]
        solve([m for _, m, _ in splits])
        active = []
        for a, m, b in splits:
            if keys[m] != keys[a]:
                active.append((a, m))
            if keys[m] != keys[b]:
                active.append((m, b))

    betas = sorted(keys)
    starts = [0] + [i for i in range(1, len(betas)) if keys[betas[i - 1]] != keys[betas[i]]]
    edges = [lo] + [0.5 * (betas[i - 1] + betas[i]) for i in starts[1:]] + [hi]
    chosen = np.array([policies[betas[i]] for i in starts])
    values = _deterministic_values(mdp, np.concatenate((chosen, chosen)),
                                   np.array(edges[:-1] + edges[1:], dtype=np.float64), tables)
    n = len(starts)
    return [FrontPiece(beta_low=edges[k], beta_high=edges[k + 1], policy=_readonly(chosen[k].copy()),
                       value_low=float(values[k]), value_high=float(values[n + k]))
            for k in range(n)]
