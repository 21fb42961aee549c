"""The two storages of the kernels of a :class:`~course.mdp.FiniteMDP`, behind one interface.

Every algorithm of the kit reads the transition kernels :math:`P_{t+1}` of Definition 1.10
(0-based ``t`` in code) through these few operations, so that it is written once for both
storages:

``expect(t, V)``
    :math:`(P_t V)(s, a) = \\sum_{s'} P_t(s'|s, a) V(s')`, shape (S, A) for V of shape (S,),
    or (S, A, m) for V of shape (S, m);
``push(t, d)``
    the forward step :math:`\\sum_{s, a} d(s, a) P_t(s'|s, a)`, shape (S,), for d of shape (S, A)
    (the state marginals and occupation measures of Exercise 1.4);
``transitions(t)``
    the positive-probability transitions ``(sa, s2, p, reward)`` of time t as flat arrays, with
    ``sa = s * A + a``, sorted by ``sa`` then ``s2`` (a coordinate list of the kernel);
``sampler(t)``
    the generative model of Proposition 1.12 (i): ``sample(rows, u) -> (next_states, rewards)``.

:class:`DenseKernel` stores ``P`` as (H, S, A, S) (a broadcast view when stationary); it is the
faster choice for small S.  :class:`SparseKernel` stores successor lists ``next_states`` and
``probs`` of shape (H, S, A, K) (broadcast views when stationary), in a canonical form: in each
row the successors of positive probability come first, in increasing state order and without
repetition, and the ``K - k`` padding entries have probability 0 and repeat the first successor.
Both storages give the same dense kernel, entry for entry, so inverse-CDF sampling (which
follows the order of the states) draws the same next states from the same uniforms.

Which algorithms use only this interface (so never form an S x A x S array on a sparse MDP):
``course.dp`` (evaluate, backward_induction, bellman_backup, state_marginals,
occupation_measures), ``course.simulate``, ``course.laws`` (return laws, the atom budget,
moments, exponential moments), ``course.risk_planning`` (entropic planning and front),
``course.memory_planning`` (optimize_threshold, optimize_cvar), ``course.td``, ``course.montecarlo``,
``course.exploration.evaluate_batch`` and ``epsilon_greedy_q_learning``, ``course.approximation``,
``course.regularized``, ``course.policy_gradient`` and ``course.gym``.  The others need dense
arrays by nature and read ``mdp.P`` / ``mdp.r``: ``course.discounted`` and
``course.average_reward`` (linear solves with S x S matrices), ``exploration.psrl`` and
``optimistic_exploration`` (learned dense models) and ``course.mean_field``.  On a sparse MDP
those arrays are built on first use up to ``DENSE_LIMIT_BYTES`` (the results are then those of
the dense MDP, bit for bit) and refused above it with a ValueError.
"""

from __future__ import annotations

import numpy as np

__all__ = ["DenseKernel", "SparseKernel", "DENSE_LIMIT_BYTES", "index_dtype", "kernel_rows"]

#: From this many list entries S A K on, the expectation of a stationary sparse kernel runs over
#: a (K, S A) transposed copy of the lists (see ``SparseKernel._expect_k_major``).
K_MAJOR_FROM = 2 ** 17

#: Largest dense array (in bytes) that a sparse MDP builds on request (``mdp.P`` or ``mdp.r``
#: with a reward that depends on the next state).  Above it, ``mdp.P`` raises a ValueError.
DENSE_LIMIT_BYTES = 2 ** 28


def index_dtype(n: int):
    """The smallest of int16, int32, int64 that holds every integer in 0..n-1."""
    if n <= np.iinfo(np.int16).max:
        return np.dtype(np.int16)
    if n <= np.iinfo(np.int32).max:
        return np.dtype(np.int32)
    return np.dtype(np.int64)


def kernel_rows(mdp, t: int):
    """The kernel of 0-based time t as rows ``(succ, prob, rew)`` of shape (S, A, K), read-only.

    ``prob[s, a, k]`` is the probability of moving to ``succ[s, a, k]`` and ``rew[s, a, k]`` the
    reward of that transition.  A dense MDP gives K = S, ``succ = arange(S)`` (broadcast), ``P[t]``
    and ``r[t]``, so that code written on rows does the dense computation on a dense MDP; a
    sparse MDP gives its successor lists.
    """
    succ, prob = mdp.successors(t)
    kernel = mdp._kernel
    if not kernel.sparse:
        return succ, prob, kernel.r[t]
    rew = kernel.rew[t] if kernel.on_next else np.broadcast_to(kernel.reward_sa[t][..., None], prob.shape)
    return succ, prob, rew


def _read_only(arr: np.ndarray) -> np.ndarray:
    view = arr.view()
    view.flags.writeable = False
    return view


class _Kernel:
    """What the two storages share: transitions and sampling, written once on flat rows.

    A storage provides ``_rows(t)``: ``(succ, prob, K)`` with ``prob`` the flat (S A K) table of
    the rows (K = S for a dense kernel), ``succ`` the flat int64 next states of its entries, or
    None when entry k of a row is next state k (dense); and ``_entry_rewards``, the (H, S, A, K)
    rewards of the entries when they depend on the next state.
    """

    sparse: bool

    def _flat_rewards(self, t: int) -> np.ndarray:
        """Rewards of time t, flat: per list entry when they depend on s', else per pair (s, a)."""
        values = self._entry_rewards[t] if self.on_next else self.expected[t]
        return np.ascontiguousarray(values).reshape(-1)

    def transitions(self, t: int):
        succ, p, K = self._rows(t)
        flat = np.flatnonzero(p)
        sa = flat // K
        s2 = flat % K if succ is None else succ[flat]
        rewards = self._flat_rewards(t)
        return sa, s2, p[flat], rewards[flat] if self.on_next else rewards[sa]

    def sampler(self, t: int):
        if not self.stationary:  # one table per time would cost H times the kernel: not cached
            return _Sampler(self._table(t), self._flat_rewards(t), self.on_next)
        if self._stationary_table is None:  # the table of a stationary kernel, kept; rewards may depend on t
            self._stationary_table = self._table(0)
        return _Sampler(self._stationary_table, self._flat_rewards(t), self.on_next)

    def _table(self, t: int):
        from .simulate import RowSampler, inverse_cdf_table

        succ, p, K = self._rows(t)
        return RowSampler(inverse_cdf_table(p.reshape(-1, K))), succ, K


class _Sampler:
    """The generative model at one time: inverse-CDF draws over the rows, then next states and rewards."""

    def __init__(self, table, rewards: np.ndarray, on_next: bool):
        self._draw, self._succ, self._K = table
        self._rewards = rewards
        self._on_next = on_next

    def sample(self, rows: np.ndarray, u: np.ndarray):
        """Next states and rewards for flat pair indices ``rows = s * A + a`` and uniforms ``u``."""
        j = self._draw.draw(rows, u)
        if self._succ is None and not self._on_next:
            return j, self._rewards[rows]
        pos = rows * self._K + j
        s2 = j if self._succ is None else self._succ[pos]
        return s2, self._rewards[pos] if self._on_next else self._rewards[rows]


class DenseKernel(_Kernel):
    """Kernels stored as one dense array ``P`` (H, S, A, S); see the module docstring."""

    sparse = False

    def __init__(self, P4: np.ndarray, r4: np.ndarray, r_next, expected: np.ndarray, stationary: bool):
        self.P = P4
        self.r = r4
        self.on_next = r_next is not None
        self.expected = expected
        self.stationary = stationary
        self.H, self.S, self.A = P4.shape[0], P4.shape[1], P4.shape[2]
        self._stationary_table = None

    @property
    def nbytes(self) -> int:
        """Bytes held by the kernel (once for a stationary one)."""
        return int(self.P[0].nbytes if self.stationary else self.P.nbytes)

    @property
    def _entry_rewards(self) -> np.ndarray:
        return self.r

    def time_arrays(self) -> tuple:
        """The arrays over time (leading axis H) that define the kernels and the rewards."""
        return self.P, self.r

    def _rows(self, t: int):
        return None, self.P[t].reshape(-1), self.S

    def expect(self, t: int, V: np.ndarray, out: np.ndarray | None = None) -> np.ndarray:
        S, A = self.S, self.A
        if V.ndim == 1:
            flat = None if out is None else out.reshape(S * A)
            return np.matmul(self.P[t].reshape(S * A, S), V, out=flat).reshape(S, A)
        return (self.P[t].reshape(S * A, S) @ V).reshape((S, A) + V.shape[1:])

    def push(self, t: int, d: np.ndarray, out: np.ndarray | None = None) -> np.ndarray:
        S, A = self.S, self.A
        return np.matmul(d.reshape(S * A), self.P[t].reshape(S * A, S), out=out)


class SparseKernel(_Kernel):
    """Kernels stored as successor lists (H, S, A, K); see the module docstring."""

    sparse = True

    def __init__(self, succ: np.ndarray, prob: np.ndarray, rew, expected: np.ndarray, reward_sa,
                 stationary: bool):
        self.succ = succ            # (H, S, A, K) int, canonical
        self.prob = prob            # (H, S, A, K) float64
        self.rew = rew              # (H, S, A, K) float64 or None (reward independent of s')
        self.reward_sa = reward_sa  # (H, S, A) reward when it does not depend on s', else None
        self.on_next = rew is not None
        self.expected = expected
        self.stationary = stationary
        self.H, self.S, self.A, self.K = succ.shape
        self._stationary_table = None
        self._dense = None
        self._dense_r = None
        self._k_major = None

    @property
    def nbytes(self) -> int:
        arrays = [self.succ, self.prob] + ([self.rew] if self.on_next else [])
        return int(sum(a[0].nbytes if self.stationary else a.nbytes for a in arrays))

    @property
    def rewards(self) -> np.ndarray:
        """The rewards as given: (H, S, A, K) when they depend on the next state, else (H, S, A)."""
        return self.rew if self.on_next else self.reward_sa

    @property
    def _entry_rewards(self) -> np.ndarray:
        return self.rew

    def time_arrays(self) -> tuple:
        """The arrays over time (leading axis H) that define the kernels and the rewards."""
        return self.succ, self.prob, self.rewards

    def _rows(self, t: int):
        # int64 next states: callers compute s * A + a
        return self.succ[t].reshape(-1).astype(np.int64, copy=False), self.prob[t].reshape(-1), self.K

    def dense_nbytes(self) -> int:
        return (1 if self.stationary else self.H) * self.S * self.A * self.S * 8

    def expect(self, t: int, V: np.ndarray, out: np.ndarray | None = None) -> np.ndarray:
        if V.ndim == 1 and self.stationary and self.S * self.A * self.K >= K_MAJOR_FROM:
            return self._expect_k_major(V, out)
        gathered = np.take(V, self.succ[t], axis=0)     # (S, A, K) or (S, A, K, m)
        if V.ndim == 1:
            return np.einsum("sak,sak->sa", self.prob[t], gathered, out=out)
        return np.einsum("sak,sak...->sa...", self.prob[t], gathered)

    def _expect_k_major(self, V: np.ndarray, out) -> np.ndarray:
        """The expectation for a big stationary kernel, one successor rank at a time.

        With the lists transposed to (K, S A) (built once, kept), each rank is one contiguous
        gather, product and sum, with no (S, A, K) temporary: about 20% faster than the gather
        and einsum of the general path for S A K of 10^6 and more, at the price of a second
        copy of the lists.
        """
        if self._k_major is None:
            S, A, K = self.S, self.A, self.K
            self._k_major = (np.ascontiguousarray(self.succ[0].reshape(S * A, K).T),
                             np.ascontiguousarray(self.prob[0].reshape(S * A, K).T))
        succ_k, prob_k = self._k_major
        n = self.S * self.A
        q = out.reshape(n) if out is not None and out.flags.c_contiguous else np.empty(n)
        np.take(V, succ_k[0], out=q)
        q *= prob_k[0]
        tmp = np.empty(n)
        for k in range(1, self.K):
            np.take(V, succ_k[k], out=tmp)
            tmp *= prob_k[k]
            q += tmp
        q = q.reshape(self.S, self.A)
        if out is not None and q.base is not out and q is not out:
            out[...] = q
            return out
        return q

    def push(self, t: int, d: np.ndarray, out: np.ndarray | None = None) -> np.ndarray:
        weights = (self.prob[t] * d[:, :, None]).reshape(-1)
        m = np.bincount(self.succ[t].reshape(-1), weights=weights, minlength=self.S)
        if out is not None:
            out[...] = m
            return out
        return m

    # -------------------------------------------------------------- dense forms on request
    def dense_P(self) -> np.ndarray:
        """The (H, S, A, S) kernel (a broadcast view when stationary), built once."""
        if self._dense is None:
            self._check_dense_size("mdp.P")
            self._dense = self._densify(self.prob)
        return self._dense

    def dense_r(self) -> np.ndarray:
        if not self.on_next:
            return np.broadcast_to(self.reward_sa[..., None], (self.H, self.S, self.A, self.S))
        if self._dense_r is None:
            self._check_dense_size("mdp.r")
            self._dense_r = self._densify(self.rew)
        return self._dense_r

    def _check_dense_size(self, what: str) -> None:
        size = self.dense_nbytes()
        if size > DENSE_LIMIT_BYTES:
            raise ValueError(
                f"{what} of this sparse MDP would be a dense array of {size / 2 ** 30:.2f} GiB "
                f"(more than course.kernels.DENSE_LIMIT_BYTES = {DENSE_LIMIT_BYTES / 2 ** 20:.0f} MiB); "
                f"use mdp.successors(t) for the successor lists, mdp.expect(t, V) for "
                f"sum_s' P_t(s'|s,a) V(s'), or mdp.push(t, d) for the forward step")

    def _densify(self, values: np.ndarray) -> np.ndarray:
        S, A, K = self.S, self.A, self.K
        # one time suffices when both the lists and the values are the same at every time
        times = 1 if self.stationary and values.strides[0] == 0 else self.H
        out = np.zeros((times, S * A, S))
        for t in range(times):
            p = self.prob[t].reshape(S * A, K)
            rows, cols = np.nonzero(p)
            out[t, rows, self.succ[t].reshape(S * A, K)[rows, cols]] = values[t].reshape(S * A, K)[rows, cols]
        out = out.reshape(times, S, A, S)
        out.flags.writeable = False
        if times == 1:
            return _read_only(np.broadcast_to(out[0], (self.H, S, A, S)))
        return out


# ------------------------------------------------------------------ canonical successor lists

def canonical_successors(succ: np.ndarray, prob: np.ndarray, rew, S: int):
    """Sort each row by next state, merge repeated next states, move zero entries to the end.

    Parameters
    ----------
    succ : int array (T, S, A, K); prob : float array (T, S, A, K) with rows summing to 1;
    rew : float array (T', S, A, K) with T' in {1, T} or None (T' = 1 is broadcast over T).

    Returns
    -------
    succ, prob, rew : arrays (T, S, A, K') in canonical form (see the module docstring); the
    inputs themselves (no copy) when they already are.  Repeated next states of a row have
    their probabilities added in the order given (as ``np.add.at`` into a dense row would) and
    must carry the same reward.

    Raises
    ------
    ValueError
        When two entries of a row lead to the same next state with different rewards.
    """
    T, S_, A, K = prob.shape
    positive = prob > 0
    key = np.where(positive, succ, S)                           # zeros sort last
    diff = np.diff(key, axis=-1)
    ok = (diff > 0) | ((key[..., 1:] == S) & (key[..., :-1] == S))
    pad_ok = np.where(positive, True, succ == np.where(positive[..., :1], succ[..., :1], succ))
    if ok.all() and pad_ok.all() and bool(positive[..., 0].all()):
        return succ, prob, rew
    # general path: stable sort by key, merge runs of equal positive keys
    order = np.argsort(key, axis=-1, kind="stable")
    key_s = np.take_along_axis(key, order, axis=-1)
    prob_s = np.take_along_axis(prob, order, axis=-1)
    if rew is not None:
        rew_b = np.broadcast_to(rew, prob.shape) if rew.shape[0] != T else rew
        rew_s = np.take_along_axis(rew_b, order, axis=-1)
    new = np.ones(key_s.shape, dtype=bool)
    new[..., 1:] = key_s[..., 1:] != key_s[..., :-1]
    new &= key_s < S
    valid = key_s < S
    # group index within each row (0-based), -1 for the zero entries at the end
    group = np.cumsum(new, axis=-1) - 1
    counts = new.sum(axis=-1)
    K2 = max(int(counts.max()), 1)
    rows = np.arange(T * S_ * A).reshape(T, S_, A, 1)
    target = (rows * K2 + group)[valid]
    total = T * S_ * A * K2
    new_prob = np.bincount(target, weights=prob_s[valid], minlength=total)
    new_succ = np.zeros(total, dtype=succ.dtype)
    new_succ[target] = key_s[valid]
    new_rew = None
    if rew is not None:
        new_rew = np.zeros(total)
        new_rew[target] = rew_s[valid]
        again = np.zeros(total)
        np.maximum.at(again, target, np.abs(rew_s[valid] - new_rew[target]))
        bad = again > 0
        if bad.any():
            i = int(np.argmax(bad))
            t, s, a = np.unravel_index(i // K2, (T, S_, A))
            raise ValueError(f"two entries of row (t={t}, s={s}, a={a}) lead to the same next state "
                             f"{int(new_succ[i])} with different rewards; the reward of a FiniteMDP "
                             f"is a function of (s, a, s') (Definition 1.10)")
    new_succ = new_succ.reshape(T, S_, A, K2)
    new_prob = new_prob.reshape(T, S_, A, K2)
    pad = np.arange(K2) >= counts[..., None]
    new_succ = np.where(pad, new_succ[..., :1], new_succ)
    if new_rew is not None:
        new_rew = new_rew.reshape(T, S_, A, K2)
    return new_succ, new_prob, new_rew
