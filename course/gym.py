"""Gymnasium interop: finite MDPs from toy-text tables, and environments from finite MDPs.

Two directions, both exact:

* :func:`mdp_from_table` (called by :meth:`FiniteMDP.from_gymnasium`) reads the transition table
  ``P[s][a] = [(prob, next_state, reward, terminated), ...]`` that Gymnasium's toy-text
  environments (FrozenLake, CliffWalking, Taxi) expose, and builds the finite-horizon MDP of
  Definition 1.10 whose return has the same law as the reward collected by a Gymnasium episode
  cut after H steps.
* :func:`as_env` turns a :class:`~course.mdp.FiniteMDP` into a ``gymnasium.Env``: a generative
  model of the MDP (Proposition 1.12) that draws :math:`S_1 \\sim \\mu` and then
  :math:`S_{t+1} \\sim P_t(\\cdot | S_t, A_t)` with the environment's own seeded generator, and
  ends the episode at the horizon H.

Time is 0-based, as everywhere in the kit: the kernel ``mdp.P[t]`` is the book's
:math:`P_{t+1}`.

Reading a table does not use any Gymnasium object (only the attributes ``P``,
``observation_space.n``, ``action_space.n`` and ``initial_state_distrib`` are looked up), but
this module, like every Gymnasium environment, needs Gymnasium installed.
"""

from __future__ import annotations

import numbers

import numpy as np

try:
    import gymnasium
    from gymnasium import spaces
    from gymnasium.envs.registration import EnvSpec
    from gymnasium.error import ResetNeeded
except ImportError as exc:
    raise ImportError("course.gym needs gymnasium: pip install 'cr15-course-kit[gym]'") from exc

from .checks import constant_in_time
from .kernels import kernel_rows
from .mdp import ROW_SUM_TOL, FiniteMDP
from .simulate import inverse_cdf_table

__all__ = ["MDPEnv", "as_env", "mdp_from_table", "toy_text_table", "REWARD_TOL"]

#: Two rewards listed for the same transition (s, a, s') are equal when they differ by at most
#: ``REWARD_TOL * max(1, |reward|)``.
REWARD_TOL = 1e-12

#: Readable action names of the toy-text environments, in the order of their action indices
#: (the constants at the top of each environment's source file).
_ACTION_NAMES = {
    "FrozenLakeEnv": ("left", "down", "right", "up"),
    "CliffWalkingEnv": ("up", "right", "down", "left"),
    "TaxiEnv": ("south", "north", "east", "west", "pickup", "dropoff"),
}


# ============================================================================ table -> FiniteMDP

def mdp_from_table(env, horizon: int) -> FiniteMDP:
    """The finite-horizon MDP of a toy-text environment's transition table (Definition 1.10).

    This is the implementation of :meth:`FiniteMDP.from_gymnasium`; see there for the model.

    Parameters
    ----------
    env : object
        A Gymnasium toy-text environment, wrapped or not (``env.unwrapped`` is read when it
        exists), or any object with the same attributes: ``P`` (the table),
        ``observation_space.n`` (S), ``action_space.n`` (A) and ``initial_state_distrib`` (S,).
    horizon : int
        H >= 1.

    Returns
    -------
    FiniteMDP
        Stationary, with ``P`` (H, S, A, S), ``r`` (H, S, A, S) and ``mu`` (S,).

    Raises
    ------
    ValueError
        When the environment has no such table or no Discrete spaces, when a row of the table
        is empty, malformed or does not sum to 1, when one transition (s, a, s') is listed with
        two different rewards, when termination is not a property of the next state, or when
        the initial law is missing or not a probability vector.
    """
    H = _check_horizon(horizon)
    base = getattr(env, "unwrapped", env)
    S = _discrete_size(base, "observation_space")
    A = _discrete_size(base, "action_space")
    if getattr(base, "fickle_passenger", False):
        raise ValueError("Taxi with fickle_passenger=True changes the destination inside step(), "
                         "which its table P does not describe; use fickle_passenger=False")
    src, act, dst, prob, rew, term = _flatten_table(_get_table(base), S, A)
    pair = src * A + act

    sums = np.bincount(pair, weights=prob, minlength=S * A)
    if np.any(prob < 0):
        i = int(np.argmax(prob < 0))
        raise ValueError(f"P[{src[i]}][{act[i]}] lists a negative probability {float(prob[i])!r}")
    bad = np.abs(sums - 1.0) > ROW_SUM_TOL
    if bad.any():
        k = int(np.argmax(bad))
        raise ValueError(f"the probabilities of P[{k // A}][{k % A}] sum to {float(sums[k])!r}, not 1")

    key = pair * S + dst
    P = np.zeros(S * A * S)
    np.add.at(P, key, prob)  # repeated next states are merged
    P = P.reshape(S, A, S) / sums.reshape(S, A, 1)

    mu = _initial_law(base, S)
    positive = prob > 0
    terminal = np.zeros(S, dtype=bool)
    terminal[dst[positive & term]] = True
    r = _rewards(src, act, dst, key, rew, positive & ~terminal[src], S, A)
    _check_termination(src, act, dst, term, positive, terminal, mu)

    # a terminal state becomes absorbing with zero reward: the episode is over
    ends = np.flatnonzero(terminal)
    P[ends] = 0.0
    P[ends[:, None], np.arange(A)[None, :], ends[:, None]] = 1.0
    r[ends] = 0.0
    state_names, action_names = _names(base, S, A)
    return FiniteMDP(P, r, mu, state_names=state_names, action_names=action_names, horizon=H)


def _check_horizon(horizon) -> int:
    if isinstance(horizon, bool) or not isinstance(horizon, numbers.Integral) or horizon < 1:
        raise ValueError(f"horizon must be a positive integer H >= 1, got {horizon!r}")
    return int(horizon)


def _discrete_size(base, what: str) -> int:
    space = getattr(base, what, None)
    if space is None:
        raise ValueError(f"the environment has no {what}; a Discrete {what} is needed")
    n = getattr(space, "n", None)
    if (isinstance(n, bool) or not isinstance(n, numbers.Integral) or n < 1
            or getattr(space, "shape", ()) not in ((), None)):
        raise ValueError(f"the {what} must be Discrete (a finite set 0..n-1), got {space!r}")
    if int(getattr(space, "start", 0)) != 0:
        raise ValueError(f"the {what} must be Discrete starting at 0, got start={space.start}")
    return int(n)


def _get_table(base):
    try:
        return base.P
    except AttributeError as exc:
        raise ValueError("the environment has no transition table P[s][a] = [(prob, next_state, "
                         "reward, terminated), ...] (the toy-text environments FrozenLake, "
                         f"CliffWalking and Taxi have one): {exc}") from None


def _flatten_table(table, S: int, A: int):
    """One pass over the nested lists; returns (src, act, dst, prob, reward, terminated) arrays."""
    try:
        n_listed = len(table)
    except TypeError:
        raise ValueError(f"the table P must map each state to its actions, "
                         f"got {type(table).__name__}") from None
    if n_listed != S:
        raise ValueError(f"the table P lists {n_listed} states, but the observation space has {S}")
    flat: list = []
    counts = np.empty(S * A, dtype=np.int64)
    for s in range(S):
        try:
            row = table[s]
        except (KeyError, IndexError, TypeError):
            raise ValueError(f"the table P has no entry for state {s}") from None
        if len(row) != A:
            raise ValueError(f"P[{s}] lists {len(row)} actions, but the action space has {A}")
        for a in range(A):
            try:
                entries = row[a]
            except (KeyError, IndexError, TypeError):
                raise ValueError(f"the table P has no entry P[{s}][{a}]") from None
            if len(entries) == 0:
                raise ValueError(f"P[{s}][{a}] is empty: every action needs at least one outcome")
            flat.extend(entries)
            counts[s * A + a] = len(entries)
    try:
        arr = np.array(flat, dtype=np.float64)
    except (TypeError, ValueError):
        arr = None
    if arr is None or arr.ndim != 2 or arr.shape[1] != 4:
        _raise_bad_entry(flat, counts, A)
    if not np.all(np.isfinite(arr)):
        _raise_at(np.flatnonzero(~np.isfinite(arr).all(axis=1))[0], counts, A,
                  "has a non-finite number")
    pair = np.repeat(np.arange(S * A), counts)
    dst_f, flag = arr[:, 1], arr[:, 3]
    wrong = (dst_f != np.round(dst_f)) | (dst_f < 0) | (dst_f > S - 1)
    if wrong.any():
        _raise_at(np.flatnonzero(wrong)[0], counts, A, f"has a next state outside 0..{S - 1}")
    wrong = (flag != 0) & (flag != 1)
    if wrong.any():
        _raise_at(np.flatnonzero(wrong)[0], counts, A, "has a terminated flag that is not a bool")
    return pair // A, pair % A, dst_f.astype(np.int64), arr[:, 0], arr[:, 2], flag == 1


def _raise_at(i, counts, A: int, problem: str):
    k = int(np.searchsorted(np.cumsum(counts), i, side="right"))
    raise ValueError(f"an entry of P[{k // A}][{k % A}] {problem}; entries are "
                     f"(prob, next_state, reward, terminated)")


def _raise_bad_entry(flat, counts, A: int):
    for i, entry in enumerate(flat):
        try:
            ok = len(entry) == 4 and all(np.ndim(x) == 0 for x in entry)
            [float(x) for x in entry]
        except (TypeError, ValueError):
            ok = False
        if not ok:
            _raise_at(i, counts, A, f"is {entry!r}, not a tuple of 4 numbers")
    raise ValueError("the table P has malformed entries")  # pragma: no cover - defensive


def _rewards(src, act, dst, key, rew, check, S: int, A: int) -> np.ndarray:
    """r (S, A, S) from the entries; entries flagged by ``check`` must agree on each (s, a, s')."""
    hi = np.full(S * A * S, -np.inf)
    lo = np.full(S * A * S, np.inf)
    np.maximum.at(hi, key[check], rew[check])
    np.minimum.at(lo, key[check], rew[check])
    seen = np.isfinite(hi)
    gap = np.where(seen, hi - lo, 0.0)
    conflict = gap > REWARD_TOL * np.maximum(1.0, np.abs(np.where(seen, hi, 0.0)))
    if conflict.any():
        k = int(np.argmax(conflict))
        s, a, s2 = k // (A * S), (k // S) % A, k % S
        raise ValueError(f"P[{s}][{a}] lists the next state {s2} twice with different rewards "
                         f"{float(lo[k])!r} and {float(hi[k])!r}; a FiniteMDP needs a reward that is a "
                         f"function of (s, a, s'); enlarging the state to (s', reward) would be needed "
                         f"(Remark 1.11 (ii))")
    # rewards of transitions that are never used (impossible or from a terminal state)
    rest = np.full(S * A * S, -np.inf)
    np.maximum.at(rest, key, rew)
    r = np.where(seen, hi, np.where(np.isfinite(rest), rest, 0.0))
    return r.reshape(S, A, S)


def _initial_law(base, S: int) -> np.ndarray:
    raw = getattr(base, "initial_state_distrib", None)
    if raw is None:
        raise ValueError("the environment has no initial_state_distrib, the initial law mu")
    try:
        mu = np.array(raw, dtype=np.float64).reshape(-1)
    except (TypeError, ValueError):
        raise ValueError(f"initial_state_distrib must be a numeric array, got {raw!r}") from None
    if mu.shape != (S,) or not np.all(np.isfinite(mu)) or np.any(mu < 0):
        raise ValueError(f"initial_state_distrib must be {S} nonnegative numbers, got shape {mu.shape}")
    total = mu.sum()
    if abs(total - 1.0) > ROW_SUM_TOL:
        raise ValueError(f"initial_state_distrib sums to {float(total)!r}, not 1")
    return mu / total


def _check_termination(src, act, dst, term, positive, terminal, mu) -> None:
    """Termination must be a property of the next state, along every episode Gymnasium can run."""
    start = np.flatnonzero((mu > 0) & terminal)
    if start.size:
        raise ValueError(f"the initial law puts mass on state {int(start[0])}, which other "
                         f"transitions enter with terminated=True; its episode would not end there")
    # states reachable from the support of mu by episodes that have not terminated yet
    live = positive & ~terminal[src]
    edge_src, edge_dst = src[live], dst[live]
    reach = mu > 0
    frontier = reach.copy()
    while frontier.any():
        new = np.zeros_like(reach)
        new[edge_dst[frontier[edge_src]]] = True
        new &= ~reach
        reach |= new
        frontier = new
    mixed = live & ~term & terminal[dst] & reach[src]
    if mixed.any():
        i = int(np.argmax(mixed))
        raise ValueError(f"termination is not a property of the next state: P[{src[i]}][{act[i]}] "
                         f"enters state {dst[i]} with terminated=False, while another transition "
                         f"enters it with terminated=True")


def _names(base, S: int, A: int):
    """Readable names when the environment is a known toy-text one or carries its own."""
    states = getattr(base, "state_names", None)
    actions = getattr(base, "action_names", None)
    kinds = {cls.__name__ for cls in type(base).__mro__}
    if states is None:
        if "FrozenLakeEnv" in kinds:
            states = _frozen_lake_names(base, S)
        elif "CliffWalkingEnv" in kinds:
            states = _cliff_names(base, S)
        elif "TaxiEnv" in kinds:
            states = _taxi_names(base, S)
    if actions is None:
        actions = next((_ACTION_NAMES[k] for k in _ACTION_NAMES if k in kinds), None)
    if states is not None and len(states) != S:
        states = None
    if actions is not None and len(actions) != A:
        actions = None
    return states, actions


def _frozen_lake_names(base, S: int):
    desc = np.asarray(getattr(base, "desc", None))
    if desc.ndim != 2 or desc.size != S:
        return None
    return [f"{desc[i, j].decode() if isinstance(desc[i, j], bytes) else desc[i, j]}({i},{j})"
            for i in range(desc.shape[0]) for j in range(desc.shape[1])]


def _cliff_names(base, S: int):
    shape = tuple(getattr(base, "shape", ()))
    cliff = getattr(base, "_cliff", None)
    if len(shape) != 2 or shape[0] * shape[1] != S or cliff is None:
        return None
    start = int(getattr(base, "start_state_index", -1))
    goal = S - 1  # the bottom-right corner ends the episode
    names = []
    for s in range(S):
        i, j = divmod(s, shape[1])
        mark = "S" if s == start else "G" if s == goal else "C" if cliff[i, j] else ""
        names.append(f"{mark}({i},{j})")
    return names


def _taxi_names(base, S: int):
    decode = getattr(base, "decode", None)
    if decode is None or S != 500:
        return None
    where = ("R", "G", "Y", "B", "taxi")
    names = []
    for s in range(S):
        row, col, passenger, destination = decode(s)
        names.append(f"({row},{col}) {where[passenger]}->{where[destination]}")
    return names


# ============================================================================ FiniteMDP -> Env

class MDPEnv(gymnasium.Env):
    """A Gymnasium environment that simulates a finite-horizon MDP (Definition 1.10).

    The environment is the generative model of Proposition 1.12: ``reset`` draws
    :math:`S_1 \\sim \\mu`, and each ``step(a)`` draws
    :math:`S_{t+1} = f_t(S_t, a, U) \\sim P_t(\\cdot | S_t, a)` by the inverse CDF of the kernel
    row with one uniform number U of ``self.np_random`` (Gymnasium's seeded generator), and
    pays :math:`r_t(S_t, a, S_{t+1})`.  The horizon is part of the MDP: the H-th step returns
    ``terminated=True`` (never ``truncated``), and a further step raises.

    Parameters
    ----------
    mdp : FiniteMDP
        Stationary or time-dependent; S states, A actions, horizon H.
    render_mode : {None, "ansi"}
        ``"ansi"`` makes :meth:`render` return a line of text with the time and the state name.

    Attributes
    ----------
    mdp : FiniteMDP
    observation_space : Discrete(S)
    action_space : Discrete(A)
    state_names, action_names : tuple of str
        The MDP's names (read back by :meth:`FiniteMDP.from_gymnasium`).
    P : dict
        Only for an MDP whose kernel and rewards do not depend on time: the toy-text table
        ``P[s][a] = [(prob, next_state, reward, False), ...]`` over the next states of positive
        probability, in increasing order (built on first access).
    initial_state_distrib : ndarray, shape (S,)
        A copy of ``mdp.mu``.

    Notes
    -----
    The ``info`` dictionaries hold ``"t"``, the 0-based time of the returned state (0 after
    ``reset``, H after the last step), ``"prob"``, the probability of the draw that produced
    it, and, before the end, ``"action_mask"`` (A,) int8, the admissible actions of Remark
    1.11 (i) at that time and state.  An MDP with forbidden actions raises ``ValueError`` when
    one is played, so an agent should sample through the mask (Gymnasium's environment
    checker samples actions without it, so it only accepts MDPs without forbidden actions).
    ``options={"state": s}`` in ``reset`` starts in state s instead of drawing it from mu.
    ``env.spec`` is set (without registering anything), so ``gymnasium.make(env.spec)`` gives
    the same environment with Gymnasium's usual wrappers.
    """

    metadata = {"render_modes": ["ansi"], "render_fps": 4}

    def __init__(self, mdp: FiniteMDP, render_mode: str | None = None):
        if not isinstance(mdp, FiniteMDP):
            raise ValueError(f"as_env needs a FiniteMDP, got {type(mdp).__name__}")
        if render_mode is not None and render_mode not in self.metadata["render_modes"]:
            raise ValueError(f"render_mode must be None or one of {self.metadata['render_modes']}, "
                             f"got {render_mode!r}")
        self.mdp = mdp
        self.render_mode = render_mode
        self.observation_space = spaces.Discrete(mdp.n_states)
        self.action_space = spaces.Discrete(mdp.n_actions)
        self.state_names = mdp.state_names
        self.action_names = mdp.action_names
        self.initial_state_distrib = np.array(mdp.mu)
        self.spec = EnvSpec(id="FiniteMDP-v0", entry_point=_EnvFactory(mdp),
                            kwargs={"render_mode": render_mode})
        self._mu_cum = inverse_cdf_table(np.asarray(mdp.mu))
        self._table = None
        self._t: int | None = None
        self._state: int | None = None
        self._last_action: int | None = None

    # ------------------------------------------------------------------ toy-text table
    @property
    def P(self) -> dict:
        """The toy-text table of a time-invariant MDP (see the class docstring)."""
        if self._table is None:
            self._table = toy_text_table(self.mdp)
        return self._table

    # ------------------------------------------------------------------ episode
    def reset(self, *, seed: int | None = None, options: dict | None = None):
        """Start an episode at t = 0; returns ``(state, info)``."""
        super().reset(seed=seed)
        options = {} if options is None else dict(options)
        unknown = set(options) - {"state"}
        if unknown:
            raise ValueError(f"unknown reset options {sorted(unknown)}; the only option is 'state'")
        state = options.get("state")
        if state is None:
            state = int(np.searchsorted(self._mu_cum, self.np_random.random(), side="right"))
            prob = float(self.mdp.mu[state])
        else:
            state = _check_index(state, self.mdp.n_states, "options['state']")
            prob = 1.0
        self._t, self._state, self._last_action = 0, state, None
        return state, self._info(prob)

    def step(self, action):
        """Play ``action`` at the current time t; returns ``(state, reward, terminated, False, info)``."""
        H = self.mdp.horizon
        if self._t is None:
            raise ResetNeeded("call reset() before step()")
        if self._t >= H:
            raise ResetNeeded(f"the episode ended at the horizon H={H}; call reset() to start a new one")
        t, s = self._t, self._state
        a = _check_index(action, self.mdp.n_actions, "the action")
        if not self.mdp.allowed[t, s, a]:
            raise ValueError(f"action {a} ({self.mdp.action_names[a]}) is forbidden in state {s} "
                             f"({self.mdp.state_names[s]}) at t={t}; see info['action_mask']")
        # inverse CDF over the row in state order: the dense row, or the canonical successor list
        # (course.kernels.kernel_rows), which gives the same draw
        succ, probs, rewards = kernel_rows(self.mdp, t)
        row = probs[s, a]
        j = int(np.searchsorted(inverse_cdf_table(row), self.np_random.random(), side="right"))
        nxt = int(succ[s, a, j])
        self._t, self._state, self._last_action = t + 1, nxt, a
        return nxt, float(rewards[s, a, j]), self._t == H, False, self._info(float(row[j]))

    def _info(self, prob: float) -> dict:
        info = {"t": self._t, "prob": prob}
        if self._t < self.mdp.horizon:
            info["action_mask"] = self.mdp.allowed[self._t, self._state].astype(np.int8)
        return info

    def render(self):
        """A line of text for ``render_mode="ansi"``, None otherwise."""
        if self.render_mode != "ansi":
            return None
        if self._t is None:
            return "episode not started: call reset()"
        text = f"t={self._t}/{self.mdp.horizon} state={self.mdp.state_names[self._state]}"
        if self._last_action is not None:
            text += f" (after {self.mdp.action_names[self._last_action]})"
        return text + "\n"


class _EnvFactory:
    """Entry point of ``env.spec``: builds the environment again, possibly with a render mode.

    Copying it (Gymnasium deep-copies specs) keeps the same MDP, which is immutable.
    """

    metadata = MDPEnv.metadata

    def __init__(self, mdp: FiniteMDP):
        self.mdp = mdp

    def __call__(self, render_mode: str | None = None) -> MDPEnv:
        return MDPEnv(self.mdp, render_mode=render_mode)

    def __deepcopy__(self, memo):
        return self

    def __repr__(self) -> str:
        return f"as_env({self.mdp!r})"


def as_env(mdp: FiniteMDP, *, render_mode: str | None = None) -> MDPEnv:
    """A Gymnasium environment that simulates ``mdp`` (Definition 1.10, Proposition 1.12).

    Parameters
    ----------
    mdp : FiniteMDP
        S states, A actions, horizon H; kernels ``P`` (H, S, A, S), rewards ``r`` (H, S, A, S),
        initial law ``mu`` (S,).
    render_mode : {None, "ansi"}

    Returns
    -------
    MDPEnv
        A ``gymnasium.Env`` with ``observation_space = Discrete(S)`` and
        ``action_space = Discrete(A)``; an episode has exactly H steps, the last one returning
        ``terminated=True``.  For a time-invariant MDP, ``FiniteMDP.from_gymnasium(env, H)``
        gives back the same ``P``, ``mu``, names and rewards (wherever ``P > 0``).

    Examples
    --------
    >>> from course.examples.riverswim import riverswim
    >>> env = as_env(riverswim(5, 0.3, 0.6, 10))
    >>> state, info = env.reset(seed=0)
    >>> state, reward, terminated, truncated, info = env.step(1)
    """
    return MDPEnv(mdp, render_mode=render_mode)


def toy_text_table(mdp: FiniteMDP) -> dict:
    """The table ``P[s][a] = [(prob, next_state, reward, False), ...]`` of a time-invariant MDP.

    Parameters
    ----------
    mdp : FiniteMDP
        Its kernel and rewards must not depend on time (they may be given as (H, S, A, S)
        arrays whose slices are all equal).

    Returns
    -------
    dict
        ``{s: {a: [...]}}`` with the next states of positive probability in increasing order;
        the flag is False because the episode ends by the horizon only.

    Raises
    ------
    AttributeError
        When the kernel or the rewards depend on time (a toy-text table describes one kernel).
    """
    S, A = mdp.n_states, mdp.n_actions
    *kernel_arrays, reward = mdp._kernel.time_arrays()
    if not all(constant_in_time(x) for x in kernel_arrays):
        raise AttributeError("a time-dependent MDP has no toy-text table P (its kernel depends on t)")
    if not constant_in_time(reward):
        raise AttributeError("an MDP whose rewards depend on t has no toy-text table P")
    sa, s2, p, rew = mdp.transitions(0)  # by (s, a), then next state
    entries = list(zip(p.tolist(), s2.tolist(), rew.tolist(), [False] * sa.size))
    bounds = np.searchsorted(sa, np.arange(S * A + 1)).tolist()
    return {i: {j: entries[bounds[i * A + j]: bounds[i * A + j + 1]] for j in range(A)}
            for i in range(S)}


def _check_index(value, n: int, what: str) -> int:
    if isinstance(value, np.ndarray) and value.ndim == 0:
        value = value[()]
    if isinstance(value, (bool, np.bool_)) or not isinstance(value, numbers.Integral):
        raise ValueError(f"{what} must be an integer in 0..{n - 1}, got {value!r}")
    if not 0 <= value < n:
        raise ValueError(f"{what} must be in 0..{n - 1}, got {value}")
    return int(value)
