"""Finite-horizon Markov decision processes (Definition 1.10).

Time is 0-based in code: ``P[t]`` for ``t = 0..H-1`` is the book's kernel
:math:`P_{t+1}`, and value arrays have ``H + 1`` rows with ``V[H] = 0`` (the
book's :math:`V_{H+1}`).  Gains are maximized; a cost is a negative reward
(Remark 1.11 (iv)).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Sequence

import numpy as np

from .kernels import DenseKernel, SparseKernel, _read_only, canonical_successors

__all__ = ["FiniteMDP", "ROW_SUM_TOL", "COPY_LIMIT_BYTES"]

#: Tolerance on the row sums of kernels, initial laws and randomized policies.
ROW_SUM_TOL = 1e-9


#: Arrays given to :class:`FiniteMDP` of at most this many bytes are copied by default (see ``copy``).
COPY_LIMIT_BYTES = 2 ** 26


def _as_float_array(x, what: str, copy: bool | None = True) -> np.ndarray:
    """A finite float64 array: a private copy, or (``copy`` False, or None for a big array) ``x`` itself."""
    try:
        if copy is None:
            copy = not (isinstance(x, np.ndarray) and x.nbytes > COPY_LIMIT_BYTES)
        # a private copy keeps later edits of x away from the model
        arr = np.array(x, dtype=np.float64) if copy else np.asarray(x, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise ValueError(f"{what} must be a numeric array: {exc}") from None
    # a sum is finite when every entry is (no full-size boolean temporary for a big array);
    # only when it is not are the entries checked one by one, to name the first bad one
    if not np.isfinite(np.add.reduce(arr, axis=None)) and not np.isfinite(arr).all():
        idx = tuple(int(i) for i in np.argwhere(~np.isfinite(arr))[0])
        raise ValueError(f"{what} has a non-finite entry {float(arr[idx])} at index {idx}")
    return arr


def _time_view(arr: np.ndarray, horizon: int) -> np.ndarray:
    """Read-only (H, ...) view of a stationary array, without copying it H times.

    Each ``view[t]`` is the original C-contiguous array.
    """
    arr = np.ascontiguousarray(arr)
    view = np.broadcast_to(arr, (horizon,) + arr.shape)
    return view


@dataclass(frozen=True, eq=False)
class FiniteMDP:
    """A finite-horizon MDP :math:`(S, A, (P_t), (r_t), H)` with an initial law (Definition 1.10).

    Two storages of the kernels give the same model (see :mod:`course.kernels`): this
    constructor stores them dense, (H, S, A, S), which is the fast choice for small S;
    :meth:`from_successors` stores successor lists (H, S, A, K), whose size grows like S
    instead of S².  Every algorithm of the kit reads the kernels through :meth:`expect`,
    :meth:`push`, :meth:`transitions` and :meth:`sampler`, which both storages provide.

    Parameters
    ----------
    P : array_like, shape (H, S, A, S) or (S, A, S)
        Transition kernels, ``P[t, s, a, s2]`` is the book's :math:`P_{t+1}(s_2 | s, a)`.
        A stationary kernel (S, A, S) needs ``horizon``; it is stored as a broadcast
        view, not copied H times.
    r : array_like, shape (H, S, A, S), (S, A, S), (H, S, A) or (S, A)
        Rewards :math:`r_{t+1}(s, a, s_2)` of a transition; a 2-d or (H, S, A) array is a
        reward that does not depend on the next state (it is then never expanded to
        (H, S, A, S) in memory: ``mdp.r`` is a broadcast view).  A 3-d array is read as
        (S, A, S) when its shape is (S, A, S) and either ``P`` is stationary or the shape
        is not also (H, S, A); otherwise as (H, S, A).  Pass a 4-d array to avoid any doubt.
    mu : array_like, shape (S,)
        Initial law of :math:`S_1`.
    allowed : array_like of bool, shape (S, A) or (H, S, A), optional
        Admissible actions (Remark 1.11 (i)); every state needs at least one at every time.
        Rows of ``P`` must be probability vectors even for forbidden actions.
    state_names, action_names : sequence of str, optional
        Readable names, used in plots and messages.
    horizon : int, optional
        H, required when ``P`` is stationary; checked against ``P`` otherwise.
    copy : bool, optional
        Whether the model keeps private copies of ``P`` and ``r``.  By default (None) arrays of
        at most ``COPY_LIMIT_BYTES`` are copied, so that later edits of the caller's arrays
        cannot reach the model, and larger float64 C-contiguous arrays are kept as read-only
        views (no second copy of a big kernel): do not edit them afterwards.

    Raises
    ------
    ValueError
        On a wrong shape, a non-finite or negative entry, a kernel row that does not
        sum to 1 within ``ROW_SUM_TOL`` (the first offending (t, s, a) and its sum are
        named), a bad initial law, or a state without admissible action.

    Notes
    -----
    ``mdp.P`` and ``mdp.r`` are the dense (H, S, A, S) arrays.  On a sparse MDP they are built
    on first use (and ``P`` kept), silently, when the dense array takes at most
    ``course.kernels.DENSE_LIMIT_BYTES`` (256 MiB); above that they raise a ValueError that
    names :meth:`successors`, :meth:`expect` and :meth:`push`.  A reward that does not depend
    on the next state costs nothing either way (a broadcast view).
    """

    mu: np.ndarray
    allowed: np.ndarray
    expected_reward: np.ndarray
    state_names: tuple[str, ...]
    action_names: tuple[str, ...]
    stationary: bool

    def __init__(self, P, r, mu, allowed=None, state_names: Sequence[str] | None = None,
                 action_names: Sequence[str] | None = None, horizon: int | None = None,
                 copy: bool | None = None):
        P = _as_float_array(P, "P", copy)
        stationary, H = _stationary_and_horizon(
            P, horizon, "P", "a stationary kernel P of shape (S, A, S) needs horizon=H",
            f"P must have shape (H, S, A, S) or (S, A, S), got {P.shape}")
        S, A = P.shape[-3], P.shape[-2]
        if P.shape[-1] != S or S < 1 or A < 1:
            raise ValueError(f"P must have shape (H, S, A, S) or (S, A, S), got {P.shape}")
        _check_kernel(P, stationary)
        P4 = _time_view(P, H) if stationary else np.ascontiguousarray(P)

        r4, r_next = _reward_view(_as_float_array(r, "r", copy), H, S, A, stationary)

        # expected one-step reward r_t(s, a) = sum_s2 P_t(s2 | s, a) r_t(s, a, s2)
        if r_next is None:
            expected = r4[..., 0]
        elif stationary and r_next.ndim == 3:
            expected = _time_view(np.einsum("ijk,ijk->ij", P, r_next), H)
        else:
            expected = np.einsum("tijk,tijk->tij", P4, r4)
        P4, r4 = _read_only(P4), _read_only(r4)
        self._finish(DenseKernel(P4, r4, r_next, _read_only(expected), stationary),
                     mu, allowed, state_names, action_names)

    def _finish(self, kernel, mu, allowed, state_names, action_names):
        """Check and set what both storages share (initial law, mask, names) around ``kernel``."""
        H, S, A = kernel.H, kernel.S, kernel.A
        mu = _as_float_array(mu, "mu", True)
        if mu.shape != (S,):
            raise ValueError(f"mu must have shape ({S},), got {mu.shape}")
        if np.any(mu < 0) or abs(mu.sum() - 1.0) > ROW_SUM_TOL:
            raise ValueError(f"mu must be a probability vector (nonnegative, summing to 1), "
                             f"got sum {float(mu.sum())!r} and min {float(mu.min())!r}")
        allowed4 = _allowed_view(allowed, H, S, A)
        names_s = _names(state_names, S, "state_names", "s")
        names_a = _names(action_names, A, "action_names", "a")
        object.__setattr__(self, "_kernel", kernel)
        for name, value in [("mu", mu), ("allowed", allowed4),
                            ("expected_reward", kernel.expected), ("state_names", names_s),
                            ("action_names", names_a), ("stationary", kernel.stationary)]:
            if isinstance(value, np.ndarray):
                value = _read_only(value)  # a read-only view: the caller's array keeps its flags
            object.__setattr__(self, name, value)

    @classmethod
    def from_successors(cls, next_states, probs, r, mu, horizon: int | None = None, allowed=None,
                        state_names: Sequence[str] | None = None,
                        action_names: Sequence[str] | None = None) -> "FiniteMDP":
        """An MDP whose kernels are given as successor lists (Definition 1.10), stored sparse.

        Row (t, s, a) lists K candidate next states and their probabilities:
        :math:`P_{t+1}(s' | s, a) = \\sum_k 1\\{next\\_states[t, s, a, k] = s'\\}\\, probs[t, s, a, k]`
        (0-based t).  Padding entries are allowed: give them probability 0 (their next state
        is then ignored and may be any integer, e.g. -1).  A next state listed twice in a row
        has its probabilities added.  The model is the same as the dense
        ``FiniteMDP(P, r, mu, ...)`` with that ``P``, and every algorithm of the kit gives the
        same results on both (up to the rounding of sums taken in another order).

        Parameters
        ----------
        next_states : array_like of int, shape (S, A, K) or (H, S, A, K)
            Successor indices in 0..S-1 (S is ``next_states.shape[-3]``).
        probs : array_like of float, same shape as ``next_states``
            Nonnegative, each row summing to 1 within ``ROW_SUM_TOL``.
        r : array_like, shape (S, A), (H, S, A), (S, A, K) or (H, S, A, K)
            Reward of a transition: ``r[..., s, a]`` if it does not depend on the next state,
            else ``r[..., s, a, k]`` is the reward of moving to ``next_states[..., s, a, k]``
            (two entries of a row with the same next state need the same reward).  A 3-d array
            is read as (S, A, K) when its shape is (S, A, K) and either the lists are stationary
            or the shape is not also (H, S, A); otherwise as (H, S, A) (as for the dense ``r``).
        mu : array_like, shape (S,)
        horizon : int, optional
            H; required when the lists are stationary (S, A, K), checked otherwise.
        allowed, state_names, action_names
            As for :class:`FiniteMDP`.

        Returns
        -------
        FiniteMDP
            ``mdp.is_sparse`` is True.  The successor lists are kept in a canonical form (sorted
            by next state, no repetition, padding last); arrays already in that form (intp,
            float64) are kept as read-only views, not copied.

        Raises
        ------
        ValueError
            On a wrong shape, a next state out of range with positive probability, a negative
            or non-finite probability, a row not summing to 1 (naming the first (t, s, a) and
            its sum), a repeated next state with two rewards, or any error of the dense
            constructor (initial law, admissible actions, names).
        """
        try:
            succ = np.asarray(next_states)
        except (TypeError, ValueError) as exc:
            raise ValueError(f"next_states must be an integer array: {exc}") from None
        if not np.issubdtype(succ.dtype, np.integer):
            raise ValueError(f"next_states must be an integer array, got dtype {succ.dtype}")
        prob = _as_float_array(probs, "probs", False)
        if succ.shape != prob.shape:
            raise ValueError(f"next_states and probs must have the same shape, got {succ.shape} "
                             f"and {prob.shape}")
        stationary, H = _stationary_and_horizon(
            succ, horizon, "next_states", "stationary successor lists of shape (S, A, K) need horizon=H",
            f"next_states must have shape (S, A, K) or (H, S, A, K), got {succ.shape}")
        S, A, K = succ.shape[-3:]
        if S < 1 or A < 1 or K < 1:
            raise ValueError(f"next_states must have shape (S, A, K) or (H, S, A, K) with S, A, K >= 1, "
                             f"got {succ.shape}")
        succ4, prob4 = (succ[None], prob[None]) if stationary else (succ, prob)
        T = succ4.shape[0]
        _check_kernel(prob, stationary, "probs", "entry")
        out_of_range = (prob4 > 0) & ((succ4 < 0) | (succ4 >= S))
        if out_of_range.any():
            t, s, a, k = (int(i) for i in np.argwhere(out_of_range)[0])
            raise ValueError(f"next_states[{_row_name(t, s, a, stationary)}, {k}] = {int(succ4[t, s, a, k])} "
                             f"is not a state in 0..{S - 1}")

        r = _as_float_array(r, "r", False)
        rew4 = reward_sa = None
        if (r.shape == (S, A, K) and (stationary or r.shape != (H, S, A))) or r.shape == (H, S, A, K):
            rew4 = r[None] if r.ndim == 3 else r
        elif r.shape == (S, A) or r.shape == (H, S, A):
            reward_sa = r
        else:
            raise ValueError(f"r must have shape (S, A), (H, S, A), (S, A, K) or (H, S, A, K) with "
                             f"H={H}, S={S}, A={A}, K={K}; got {r.shape}")
        if rew4 is not None and rew4.shape[0] == H and T == 1 and H > 1:
            # time-dependent rewards on stationary lists: the lists are shared, the rewards are not
            succ4c, prob4c, _ = canonical_successors(succ4, prob4, None, S)
            if succ4c is not succ4:
                _, _, rew4 = canonical_successors(np.broadcast_to(succ4, rew4.shape),
                                                  np.broadcast_to(prob4, rew4.shape), rew4, S)
            succ4, prob4 = succ4c, prob4c
        else:
            succ4, prob4, rew4 = canonical_successors(succ4, prob4, rew4, S)
        # intp: np.take would convert narrower indices at every expectation (measured 20-30% slower)
        succ4 = succ4.astype(np.intp, copy=False)
        if rew4 is not None and rew4.shape[0] == 1 and H > 1 and not stationary:
            rew4 = np.broadcast_to(rew4, (H,) + rew4.shape[1:])

        def over_time(arr):
            if arr.shape[0] == 1:
                return _read_only(np.broadcast_to(arr[0], (H,) + arr.shape[1:]))
            if arr.strides[0] == 0:  # already a broadcast view: each arr[t] is one contiguous array
                return _read_only(arr)
            return _read_only(np.ascontiguousarray(arr))

        succ4, prob4 = over_time(succ4), over_time(prob4)
        if rew4 is not None:
            rew4 = over_time(rew4)
            if rew4.strides[0] == 0 and prob4.strides[0] == 0:
                expected = _time_view(np.einsum("sak,sak->sa", prob4[0], rew4[0]), H)
            else:
                expected = np.einsum("tsak,tsak->tsa", prob4, rew4)
        else:
            reward_sa = _time_view(reward_sa, H) if reward_sa.ndim == 2 else np.ascontiguousarray(reward_sa)
            expected = reward_sa
        self = cls.__new__(cls)
        kernel = SparseKernel(succ4, prob4, rew4, _read_only(expected),
                              None if reward_sa is None else _read_only(reward_sa), stationary)
        self._finish(kernel, mu, allowed, state_names, action_names)
        return self

    # ------------------------------------------------------------------ kernel interface
    @property
    def is_sparse(self) -> bool:
        """Whether the kernels are stored as successor lists (:meth:`from_successors`)."""
        return self._kernel.sparse

    @property
    def P(self) -> np.ndarray:
        """Dense kernels (H, S, A, S), read-only; ``P[t, s, a, s2]`` is :math:`P_{t+1}(s_2|s, a)`.

        On a sparse MDP this builds the dense array once (see the class notes), or raises a
        ValueError naming :meth:`successors`, :meth:`expect` and :meth:`push` when it would
        exceed ``course.kernels.DENSE_LIMIT_BYTES``.
        """
        k = self._kernel
        return k.dense_P() if k.sparse else k.P

    @property
    def r(self) -> np.ndarray:
        """Dense rewards (H, S, A, S), read-only (a broadcast view when they do not depend on s2)."""
        k = self._kernel
        return k.dense_r() if k.sparse else k.r

    def expect(self, t: int, V, out=None) -> np.ndarray:
        """:math:`\\sum_{s'} P_{t+1}(s'|s, a) V(s')` for 0-based t: shape (S, A), or (S, A, m) for V (S, m)."""
        return self._kernel.expect(t, np.asarray(V, dtype=np.float64), out)

    def push(self, t: int, d, out=None) -> np.ndarray:
        """Forward step :math:`\\sum_{s, a} d(s, a) P_{t+1}(s'|s, a)` (0-based t) of d (S, A): shape (S,)."""
        return self._kernel.push(t, np.asarray(d, dtype=np.float64), out)

    def transitions(self, t: int):
        """Positive-probability transitions of 0-based time t as flat arrays ``(sa, s2, p, reward)``.

        ``sa = s * A + a`` is nondecreasing and ``s2`` increasing within each pair; ``reward`` is
        :math:`r_{t+1}(s, a, s_2)`.
        """
        return self._kernel.transitions(t)

    def sampler(self, t: int):
        """Generative model of Proposition 1.12 (i) at 0-based time t.

        Its method ``sample(rows, u)`` takes flat pair indices ``rows = s * A + a`` (int64) and
        uniforms ``u`` in [0, 1) and returns the next states (inverse CDF of the row in state
        order, the same draws for both storages) and the rewards of those transitions.
        """
        return self._kernel.sampler(t)

    def successors(self, t: int):
        """Successor lists of 0-based time t: ``(next_states, probs)`` of shape (S, A, K), read-only.

        For a dense MDP, K = S and the lists are ``arange(S)`` and ``P[t]``.
        """
        k = self._kernel
        if k.sparse:
            return k.succ[t], k.prob[t]
        S = self.n_states
        return _read_only(np.broadcast_to(np.arange(S), k.P[t].shape)), k.P[t]

    def to_sparse(self) -> "FiniteMDP":
        """The same MDP stored as successor lists (K = the largest number of successors of a pair)."""
        if self.is_sparse:
            return self
        times = 1 if self.stationary else self.horizon
        P = self.P[:times]
        positive = P > 0
        K = max(int(positive.sum(axis=-1).max()), 1)
        order = np.argsort(~positive, axis=-1, kind="stable")[..., :K]   # positive entries first, in state order
        probs = np.take_along_axis(P, order, axis=-1)
        succ = np.where(probs > 0, order, order[..., :1])
        if self.reward_depends_on_next_state:
            r_times = 1 if _is_time_broadcast(self.r) else self.horizon
            r = np.take_along_axis(self.r[:r_times], np.broadcast_to(order, (max(times, r_times),) + order.shape[1:])
                                   if r_times > times else order, axis=-1)
            r = np.where(np.broadcast_to(probs > 0, r.shape), r, 0.0)
            r = r[0] if r_times == 1 and self.stationary else r
        else:
            er = self.expected_reward
            r = er[0] if _is_time_broadcast(er) else er
        allowed = self.allowed[0] if _is_time_broadcast(self.allowed) else self.allowed
        H = self.horizon
        if (self.stationary and not self.reward_depends_on_next_state and r.ndim == 3
                and r.shape == succ.shape[1:]):
            # an (H, S, A) reward that also reads as (S, A, K): give the lists over time (views)
            succ, probs = np.broadcast_to(succ, (H,) + succ.shape[1:]), np.broadcast_to(probs, (H,) + probs.shape[1:])
        elif self.stationary:
            succ, probs = succ[0], probs[0]
        return FiniteMDP.from_successors(succ, probs, r, self.mu, horizon=H, allowed=allowed,
                                         state_names=self.state_names, action_names=self.action_names)

    def to_dense(self) -> "FiniteMDP":
        """The same MDP with dense kernels (H, S, A, S); see ``P`` for the size limit."""
        if not self.is_sparse:
            return self
        P = self.P[0] if self.stationary else self.P
        if self.reward_depends_on_next_state:
            r = self.r
            r = r[0] if _is_time_broadcast(r) else r
        else:
            er = self.expected_reward
            r = er[0] if _is_time_broadcast(er) else er
        allowed = self.allowed[0] if _is_time_broadcast(self.allowed) else self.allowed
        H, S, A = self.horizon, self.n_states, self.n_actions
        if self.stationary and not self.reward_depends_on_next_state and r.shape == (H, S, A) == (S, A, S):
            P = self.P  # an (H, S, A) reward that also reads as (S, A, S): give the kernel over time
        return FiniteMDP(P, r, self.mu, allowed=allowed, state_names=self.state_names,
                         action_names=self.action_names, horizon=None if P.ndim == 4 else H)

    @property
    def kernel_nbytes(self) -> int:
        """Memory held by the kernels (bytes), counting a stationary kernel once."""
        return self._kernel.nbytes

    # ------------------------------------------------------------------ sizes
    @property
    def n_states(self) -> int:
        """S, the number of states."""
        return self._kernel.S

    @property
    def n_actions(self) -> int:
        """A, the number of actions."""
        return self._kernel.A

    @property
    def horizon(self) -> int:
        """H, the number of decisions."""
        return self._kernel.H

    @property
    def reward_depends_on_next_state(self) -> bool:
        """Whether ``r[t, s, a, s2]`` varies with ``s2`` (False when r was given as (S, A) or (H, S, A))."""
        return self._kernel.on_next

    def kernel(self, t: int) -> np.ndarray:
        """The kernel ``P[t]`` of shape (S, A, S) (book's :math:`P_{t+1}`), C-contiguous."""
        return self.P[t]

    def replace(self, **changes) -> "FiniteMDP":
        """A copy with some constructor arguments changed (``mu``, ``horizon`` ...).

        Changing ``horizon`` is only possible for a stationary MDP.  A sparse MDP stays sparse:
        its changes are arguments of :meth:`from_successors` (``next_states``, ``probs``, ``r`` ...).
        """
        if "horizon" in changes and not self.stationary:
            raise ValueError("only a stationary MDP can change its horizon")
        allowed = self.allowed[0] if _is_time_broadcast(self.allowed) else self.allowed
        common = dict(mu=self.mu, allowed=allowed, state_names=self.state_names,
                      action_names=self.action_names, horizon=self.horizon if self.stationary else None)
        k = self._kernel
        if k.sparse:
            r = k.rewards[0] if _is_time_broadcast(k.rewards) else k.rewards
            args = dict(next_states=k.succ[0] if self.stationary else k.succ,
                        probs=k.prob[0] if self.stationary else k.prob, r=r, **common)
            args.update(changes)
            return FiniteMDP.from_successors(**args)
        base = k.P[0] if self.stationary else k.P
        r = k.r[0] if self.stationary and _is_time_broadcast(k.r) else k.r
        args = dict(P=base, r=r, **common)
        args.update(changes)
        return FiniteMDP(**args)

    @classmethod
    def from_gymnasium(cls, env, horizon: int) -> "FiniteMDP":
        """The finite-horizon MDP of a Gymnasium toy-text environment (Definition 1.10).

        FrozenLake (slippery or not, any map), CliffWalking and Taxi expose their dynamics as a
        table ``P[s][a] = [(prob, next_state, reward, terminated), ...]``; this reads it.
        Repeated next states of one (s, a) are merged (their probabilities added), and their
        rewards must agree, since the reward of a FiniteMDP is a function of (s, a, s').

        Gymnasium's episode ends at the first transition flagged ``terminated``, and no reward
        follows.  Here every next state entered with that flag becomes absorbing with zero
        reward (a self-loop with r = 0 for every action).  Then, under any policy, the
        return of the MDP over H steps has exactly the law of the reward collected by a
        Gymnasium episode stopped after at most H steps, started from the initial law or from
        any state such an episode can visit; the cut at H steps is the horizon of Definition
        1.10 (it plays the role of Gymnasium's truncation).  This needs termination to be a
        property of the next state, which is checked on every transition that such an episode
        can use (Taxi's table also lists moves out of "passenger delivered" states that no
        episode reaches; they are kept as they are).

        Parameters
        ----------
        env : gymnasium.Env or object
            Wrapped or not (``env.unwrapped`` is read).  Only its attributes ``P``,
            ``observation_space.n``, ``action_space.n`` and ``initial_state_distrib`` are
            used; no Gymnasium class is needed to read them.
        horizon : int
            H >= 1, the number of decisions.

        Returns
        -------
        FiniteMDP
            Stationary: ``P`` (H, S, A, S), ``r`` (H, S, A, S), ``mu`` (S,) from
            ``initial_state_distrib``; state indices are Gymnasium's observations.  Known
            environments get readable names (FrozenLake tiles such as ``"S(0,0)"``, actions
            ``left/down/right/up``; CliffWalking ``up/right/down/left``; Taxi's six actions).

        Raises
        ------
        ValueError
            Naming the problem: no table, non-Discrete spaces, horizon < 1, an empty or
            malformed row, probabilities not summing to 1, two rewards for one transition
            (as in the slippery CliffWalking, where a slip into the cliff and a bump into the
            wall both lead back to the start; see Remark 1.11 (ii)), termination that depends
            on more than the next state, a missing or invalid initial law.

        Notes
        -----
        The implementation lives in :mod:`course.gym`, which needs the ``gym`` extra
        (``pip install 'cr15-course-kit[gym]'``).
        """
        from .gym import mdp_from_table

        return mdp_from_table(env, horizon)

    def state_index(self, name: str) -> int:
        """Index of the state called ``name``."""
        try:
            return self.state_names.index(name)
        except ValueError:
            raise ValueError(f"no state named {name!r}") from None

    def __repr__(self) -> str:
        kind = "stationary" if self.stationary else "time-dependent"
        return (f"FiniteMDP(S={self.n_states}, A={self.n_actions}, H={self.horizon}, {kind})")


# ---------------------------------------------------------------- validation helpers

def _is_time_broadcast(arr: np.ndarray) -> bool:
    return arr.ndim >= 1 and arr.strides[0] == 0


def _stationary_and_horizon(arr: np.ndarray, horizon, name: str, needs_horizon: str, bad_shape: str):
    """``(stationary, H)`` of a kernel array of 3 axes (stationary) or 4 (one kernel per time).

    ``horizon`` is required for a stationary array and checked against ``arr.shape[0]`` otherwise;
    ``needs_horizon`` and ``bad_shape`` are the messages of a missing horizon and of a wrong ndim.
    """
    if arr.ndim == 3:
        if horizon is None:
            raise ValueError(needs_horizon)
        stationary = True
    elif arr.ndim == 4:
        stationary = False
        if horizon is not None and int(horizon) != arr.shape[0]:
            raise ValueError(f"horizon={horizon} does not match {name}.shape[0]={arr.shape[0]}")
        horizon = arr.shape[0]
    else:
        raise ValueError(bad_shape)
    H = int(horizon)
    if H < 1 or H != horizon:
        raise ValueError(f"horizon must be a positive integer, got {horizon}")
    return stationary, H


def _row_name(t: int, s: int, a: int, stationary: bool) -> str:
    return f"(s={s}, a={a})" if stationary else f"(t={t}, s={s}, a={a})"


def _check_kernel(P: np.ndarray, stationary: bool, what: str = "P", entry: str = "next state") -> None:
    """Raise a ValueError naming the first (t, s, a) whose row is not a probability vector.

    ``P`` is (S, A, K) when stationary, else (H, S, A, K): dense rows (``entry`` "next state") or
    successor lists (``entry`` "entry").
    """
    P4 = P[None] if stationary else P
    if P4.size and P4.min() < 0:
        neg = P4 < 0
        t, s, a, k = (int(i) for i in np.argwhere(neg)[0])
        raise ValueError(f"{what} has a negative probability {float(P4[t, s, a, k])!r} at "
                         f"{_row_name(t, s, a, stationary)}, {entry} {k}")
    sums = P4.sum(axis=-1)
    bad = np.abs(sums - 1.0) > ROW_SUM_TOL
    if bad.any():
        t, s, a = (int(i) for i in np.argwhere(bad)[0])
        raise ValueError(f"{what} is not stochastic: row {_row_name(t, s, a, stationary)} sums to "
                         f"{float(sums[t, s, a])!r}, not 1")


def _reward_view(r: np.ndarray, H: int, S: int, A: int, stationary: bool):
    """Return the (H, S, A, S) view of r and the array that depends on s2 (or None)."""
    if r.shape == (S, A, S) and r.ndim == 3 and (stationary or r.shape != (H, S, A)):
        return _time_view(r, H), r
    if r.shape == (H, S, A, S):
        r = np.ascontiguousarray(r)
        return r, r
    if r.shape == (S, A):
        rt = _time_view(r, H)
    elif r.shape == (H, S, A):
        rt = np.ascontiguousarray(r)
    else:
        raise ValueError(f"r must have shape (H, S, A, S), (S, A, S), (H, S, A) or (S, A) "
                         f"with H={H}, S={S}, A={A}; got {r.shape}")
    return np.broadcast_to(rt[..., None], (H, S, A, S)), None


def _allowed_view(allowed, H: int, S: int, A: int) -> np.ndarray:
    if allowed is None:
        return np.broadcast_to(np.ones((S, A), dtype=bool), (H, S, A))
    arr = np.array(allowed)
    if arr.dtype != bool:
        raise ValueError(f"allowed must be a boolean mask, got dtype {arr.dtype}")
    if arr.shape == (S, A):
        view = _time_view(arr, H)
    elif arr.shape == (H, S, A):
        view = np.ascontiguousarray(arr)
    else:
        raise ValueError(f"allowed must have shape (S, A) or (H, S, A) = ({S}, {A}) or ({H}, {S}, {A}); "
                         f"got {arr.shape}")
    empty = ~view.any(axis=-1)
    if empty.any():
        t, s = (int(i) for i in np.argwhere(empty)[0])
        raise ValueError(f"state {s} has no admissible action at t={t}")
    return view


def _names(names, n: int, what: str, prefix: str) -> tuple[str, ...]:
    if names is None:
        return tuple(f"{prefix}{i}" for i in range(n))
    names = tuple(str(x) for x in names)
    if len(names) != n:
        raise ValueError(f"{what} must have {n} entries, got {len(names)}")
    return names
