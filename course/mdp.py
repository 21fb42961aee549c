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

__all__ = ["FiniteMDP", "ROW_SUM_TOL"]

#: Tolerance on the row sums of kernels, initial laws and randomized policies.
ROW_SUM_TOL = 1e-9


def _as_float_array(x, what: str) -> np.ndarray:
    try:
        arr = np.array(x, dtype=np.float64)  # a private copy: later edits of x cannot reach the model
    except (TypeError, ValueError) as exc:
        raise ValueError(f"{what} must be a numeric array: {exc}") from None
    if not np.all(np.isfinite(arr)):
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

    Parameters
    ----------
    P : array_like, shape (H, S, A, S) or (S, A, S)
        Transition kernels, ``P[t, s, a, s2]`` is the book's :math:`P_{t+1}(s_2 | s, a)`.
        A stationary kernel (S, A, S) needs ``horizon``; it is stored as a broadcast
        view, not copied H times.
    r : array_like, shape (H, S, A, S), (S, A, S), (H, S, A) or (S, A)
        Rewards :math:`r_{t+1}(s, a, s_2)` of a transition; a 2-d or (H, S, A) array is a
        reward that does not depend on the next state.  A 3-d array is read as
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

    Raises
    ------
    ValueError
        On a wrong shape, a non-finite or negative entry, a kernel row that does not
        sum to 1 within ``ROW_SUM_TOL`` (the first offending (t, s, a) and its sum are
        named), a bad initial law, or a state without admissible action.
    """

    P: np.ndarray
    r: np.ndarray
    mu: np.ndarray
    allowed: np.ndarray
    expected_reward: np.ndarray
    state_names: tuple[str, ...]
    action_names: tuple[str, ...]
    stationary: bool

    def __init__(self, P, r, mu, allowed=None, state_names: Sequence[str] | None = None,
                 action_names: Sequence[str] | None = None, horizon: int | None = None):
        P = _as_float_array(P, "P")
        if P.ndim == 3:
            if horizon is None:
                raise ValueError("a stationary kernel P of shape (S, A, S) needs horizon=H")
            stationary = True
        elif P.ndim == 4:
            stationary = False
            if horizon is not None and int(horizon) != P.shape[0]:
                raise ValueError(f"horizon={horizon} does not match P.shape[0]={P.shape[0]}")
            horizon = P.shape[0]
        else:
            raise ValueError(f"P must have shape (H, S, A, S) or (S, A, S), got {P.shape}")
        H = int(horizon)
        if H < 1 or H != horizon:
            raise ValueError(f"horizon must be a positive integer, got {horizon}")
        S, A = P.shape[-3], P.shape[-2]
        if P.shape[-1] != S or S < 1 or A < 1:
            raise ValueError(f"P must have shape (H, S, A, S) or (S, A, S), got {P.shape}")
        _check_kernel(P, stationary)
        P4 = _time_view(P, H) if stationary else np.ascontiguousarray(P)

        r4, r_next = _reward_view(_as_float_array(r, "r"), H, S, A, stationary)

        mu = _as_float_array(mu, "mu")
        if mu.shape != (S,):
            raise ValueError(f"mu must have shape ({S},), got {mu.shape}")
        if np.any(mu < 0) or abs(mu.sum() - 1.0) > ROW_SUM_TOL:
            raise ValueError(f"mu must be a probability vector (nonnegative, summing to 1), "
                             f"got sum {float(mu.sum())!r} and min {float(mu.min())!r}")

        allowed4 = _allowed_view(allowed, H, S, A)
        names_s = _names(state_names, S, "state_names", "s")
        names_a = _names(action_names, A, "action_names", "a")

        # expected one-step reward r_t(s, a) = sum_s2 P_t(s2 | s, a) r_t(s, a, s2)
        if r_next is None:
            expected = r4[..., 0]
        elif stationary and r_next.ndim == 3:
            expected = _time_view(np.einsum("ijk,ijk->ij", P, r_next), H)
        else:
            expected = np.einsum("tijk,tijk->tij", P4, r4)
        for name, value in [("P", P4), ("r", r4), ("mu", mu), ("allowed", allowed4),
                            ("expected_reward", expected), ("state_names", names_s),
                            ("action_names", names_a), ("stationary", stationary)]:
            if isinstance(value, np.ndarray):
                value = value.view()  # a read-only view: the caller's array keeps its flags
                value.flags.writeable = False
            object.__setattr__(self, name, value)

    # ------------------------------------------------------------------ sizes
    @property
    def n_states(self) -> int:
        """S, the number of states."""
        return self.P.shape[1]

    @property
    def n_actions(self) -> int:
        """A, the number of actions."""
        return self.P.shape[2]

    @property
    def horizon(self) -> int:
        """H, the number of decisions."""
        return self.P.shape[0]

    @property
    def reward_depends_on_next_state(self) -> bool:
        """Whether ``r[t, s, a, s2]`` varies with ``s2`` (stride 0 means it does not)."""
        return self.r.strides[-1] != 0

    def kernel(self, t: int) -> np.ndarray:
        """The kernel ``P[t]`` of shape (S, A, S) (book's :math:`P_{t+1}`), C-contiguous."""
        return self.P[t]

    def replace(self, **changes) -> "FiniteMDP":
        """A copy with some constructor arguments changed (``mu``, ``horizon`` ...).

        Changing ``horizon`` is only possible for a stationary MDP.
        """
        if "horizon" in changes and not self.stationary:
            raise ValueError("only a stationary MDP can change its horizon")
        base = self.P[0] if self.stationary else self.P
        r = self.r[0] if self.stationary and _is_time_broadcast(self.r) else self.r
        allowed = self.allowed[0] if _is_time_broadcast(self.allowed) else self.allowed
        args = dict(P=base, r=r, mu=self.mu, allowed=allowed, state_names=self.state_names,
                    action_names=self.action_names,
                    horizon=self.horizon if self.stationary else None)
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


def _check_kernel(P: np.ndarray, stationary: bool) -> None:
    """Raise a ValueError naming the first (t, s, a) whose row is not a probability vector."""
    P4 = P[None] if stationary else P
    neg = P4 < 0
    if neg.any():
        t, s, a, s2 = (int(i) for i in np.argwhere(neg)[0])
        where = f"(s={s}, a={a})" if stationary else f"(t={t}, s={s}, a={a})"
        raise ValueError(f"P has a negative probability {float(P4[t, s, a, s2])!r} at {where}, next state {s2}")
    sums = P4.sum(axis=-1)
    bad = np.abs(sums - 1.0) > ROW_SUM_TOL
    if bad.any():
        t, s, a = (int(i) for i in np.argwhere(bad)[0])
        where = f"(s={s}, a={a})" if stationary else f"(t={t}, s={s}, a={a})"
        raise ValueError(f"P is not stochastic: row {where} sums to {float(sums[t, s, a])!r}, not 1")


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
