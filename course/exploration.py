"""Exploration in an unknown finite-horizon MDP (Chapter 13), with riverswim (Example 1.5) in mind.

The agent knows the states, the actions, the horizon H and the reward function r_t(s, a, s2),
but not the stationary kernel P.  It plays ``episodes`` episodes of H steps from ``mu``; before
episode k it commits to a Markov policy pi_k computed from the transitions seen so far.  Its
regret in that episode is ``V*(mu) - V^{pi_k}(mu)``, computed exactly with the true kernel
(:func:`~course.dp.backward_induction` and the batched evaluation :func:`evaluate_batch`), so
the learning curves carry no Monte Carlo noise beyond that of the agent's own data.

Three agents, each vectorized over R independent runs:

* :func:`psrl`, posterior sampling: each row ``P(. | s, a)`` has a Dirichlet prior; before each
  episode one kernel is drawn from the posterior and its optimal policy is played;
* :func:`optimistic_exploration`, in the style of UCRL2: the policy is optimal for the most
  favorable kernel within an L1 ball around the empirical one (optimistic backward induction);
* :func:`epsilon_greedy_q_learning`, the naive baseline: Q-learning whose only exploration is
  epsilon-dithering around the greedy action.  In riverswim the reward sits behind a long swim
  against the current, dithering almost never gets there, and the agent has nothing to learn
  from; :attr:`EpisodicRun.reached` records whether each episode visited the far bank.

Shapes: R runs, E episodes, H steps, S states, A actions; times are 0-based.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .checks import positive_int
from .dp import backward_induction
from .mdp import ROW_SUM_TOL, FiniteMDP
from .policies import HistoryPolicy, uniform_policy
from .simulate import inverse_cdf_table, simulate

__all__ = ["EpisodicRun", "psrl", "optimistic_exploration", "epsilon_greedy_q_learning",
           "backward_induction_batch", "optimistic_backward_induction", "evaluate_batch",
           "l1_radius"]


@dataclass(frozen=True, eq=False)
class EpisodicRun:
    """R independent runs of E episodes of an exploring agent.

    Attributes
    ----------
    returns : ndarray, shape (R, E)
        Realized return of each episode.
    regret : ndarray, shape (R, E)
        ``V*(mu) - V^{pi_k}(mu)`` of the policy played in episode k (exact, >= 0 up to rounding).
    reached : ndarray of bool, shape (R, E)
        Whether the episode visited ``target_state`` (the far bank N of riverswim by default).
    optimal_value : float
        ``V*(mu)``.
    method : str
        Name and parameters of the agent.
    transitions : ndarray of int, shape (R, S, A, S)
        Numbers of observed transitions (s, a) -> s2 over all the episodes of each run.
    """

    returns: np.ndarray
    regret: np.ndarray
    reached: np.ndarray
    optimal_value: float
    method: str
    transitions: np.ndarray

    @property
    def runs(self) -> int:
        """R."""
        return self.returns.shape[0]

    @property
    def episodes(self) -> int:
        """E."""
        return self.returns.shape[1]

    @property
    def cumulative_regret(self) -> np.ndarray:
        """Regret summed over the first k + 1 episodes, shape (R, E)."""
        return np.cumsum(self.regret, axis=1)

    @property
    def mean_regret(self) -> np.ndarray:
        """Per-episode regret averaged over the runs, shape (E,)."""
        return self.regret.mean(axis=0)

    def fraction_reached(self, first: int = 0, last: int | None = None) -> float:
        """Fraction of the episodes ``first .. last - 1`` (all runs) that visited the target state."""
        window = self.reached[:, first:last]
        if window.size == 0:
            raise ValueError(f"no episode between {first} and {last}")
        return float(window.mean())


# --------------------------------------------------------------------------- planning in many models

def backward_induction_batch(kernels, mdp: FiniteMDP) -> tuple[np.ndarray, np.ndarray]:
    """Backward induction in R models that share the rewards, mask and horizon of ``mdp``.

    Parameters
    ----------
    kernels : array_like, shape (R, S, A, S)
        One stationary kernel per model (rows summing to 1).
    mdp : FiniteMDP
        Gives ``r`` (H, S, A, S), ``allowed`` and H.

    Returns
    -------
    V : ndarray, shape (R, H+1, S)
        Optimal values of each model, ``V[:, H] = 0``.
    policy : ndarray of int, shape (R, H, S)
        A greedy policy of each model (lowest admissible action index among exact ties).
    """
    kernels = _kernels(kernels, mdp)
    return _plan(mdp, lambda t, W: np.einsum("rsak,rsak->rsa", kernels, W), kernels.shape[0])


def l1_radius(counts, n_pairs: int, n_states: int, episode: int, horizon: int, delta: float) -> np.ndarray:
    """Confidence radius for the L1 distance between an empirical kernel row and the true one.

    For n draws from a law on S points, ``P(||p_hat - p||_1 >= eps) <= (2^S - 2) exp(-n eps^2 / 2)``
    (Weissman et al., 2003).  A union bound over the ``n_pairs`` state-action pairs and the at most
    ``episode * horizon`` sample sizes gives the radius
    ``sqrt(2 (S log 2 + log(n_pairs * episode * horizon / delta)) / max(n, 1))``.

    Parameters
    ----------
    counts : array_like
        Numbers n of observed transitions from each pair.
    n_pairs, n_states, episode, horizon : int
    delta : float
        Total error probability in (0, 1).

    Returns
    -------
    ndarray of float, the shape of ``counts``.
    """
    if not 0 < delta < 1:
        raise ValueError(f"delta must lie in (0, 1), got {delta}")
    log_term = n_states * np.log(2) + np.log(max(n_pairs * episode * horizon, 1) / delta)
    return np.sqrt(2 * log_term / np.maximum(np.asarray(counts, dtype=np.float64), 1.0))


def optimistic_backward_induction(estimates, radius, mdp: FiniteMDP) -> tuple[np.ndarray, np.ndarray]:
    """Backward induction for the most favorable kernel within L1 balls (extended value iteration).

    At each step, for every model, state and action, the next-state law q maximizes
    ``sum_s2 q(s2) (r_t(s, a, s2) + V_{t+1}(s2))`` over ``||q - p_hat(. | s, a)||_1 <= radius``.
    The maximizer moves ``min(radius / 2, 1 - p_hat(best))`` of probability onto the best next
    state and takes it from the worst ones first, which sorting the next states by value makes a
    cumulative sum.

    Parameters
    ----------
    estimates : array_like, shape (R, S, A, S)
        Empirical kernels p_hat.
    radius : array_like, shape (R, S, A)
        L1 radii (a radius >= 2 allows any law).
    mdp : FiniteMDP
        Gives ``r``, ``allowed`` and H.

    Returns
    -------
    V : ndarray, shape (R, H+1, S)
        Optimistic values.
    policy : ndarray of int, shape (R, H, S)
        Greedy policies for the optimistic values.
    """
    estimates = _kernels(estimates, mdp)
    radius = np.asarray(radius, dtype=np.float64)
    if radius.shape != estimates.shape[:-1] or np.any(np.isnan(radius)) or np.any(radius < 0):
        raise ValueError(f"radius must be nonnegative with shape {estimates.shape[:-1]}, got {radius.shape}")
    half = radius / 2

    def q_values(t, W):
        order = np.argsort(W, axis=-1)
        w = np.take_along_axis(W, order, axis=-1)
        p = np.take_along_axis(estimates, order, axis=-1)
        top = p[..., -1]
        moved = np.minimum(half, 1.0 - top)
        lower = p[..., :-1]
        before = np.cumsum(lower, axis=-1) - lower           # mass of the worse states
        taken = np.clip(moved[..., None] - before, 0.0, lower)
        return np.einsum("rsak,rsak->rsa", lower - taken, w[..., :-1]) + (top + moved) * w[..., -1]

    return _plan(mdp, q_values, estimates.shape[0])


def _plan(mdp: FiniteMDP, q_values, R: int) -> tuple[np.ndarray, np.ndarray]:
    """Backward induction with ``q_values(t, W) -> (R, S, A)``, ``W = r_t + V_{t+1}`` of shape (R, S, A, S)."""
    H, S = mdp.horizon, mdp.n_states
    V = np.zeros((R, H + 1, S))
    policy = np.empty((R, H, S), dtype=np.int64)
    for t in range(H - 1, -1, -1):
        W = mdp.r[t][None] + V[:, t + 1, None, None, :]
        Q = q_values(t, W)
        Q[:, ~mdp.allowed[t]] = -np.inf
        policy[:, t] = np.argmax(Q, axis=-1)
        V[:, t] = np.max(Q, axis=-1)
    return V, policy


def evaluate_batch(mdp: FiniteMDP, policies) -> np.ndarray:
    """Values in ``mdp`` of R Markov policies at once (the recursion of :func:`~course.dp.evaluate`).

    Parameters
    ----------
    policies : array_like
        Deterministic, shape (R, H, S) of ints, or randomized, shape (R, H, S, A).

    Returns
    -------
    ndarray, shape (R, H+1, S)
        ``V[i, t, s]``, the expected reward-to-go of policy i from state s at time t.
    """
    H, S = mdp.horizon, mdp.n_states
    pi = _randomized(policies, mdp)
    R = pi.shape[0]
    V = np.zeros((R, H + 1, S))
    for t in range(H - 1, -1, -1):
        Q = mdp.expected_reward[t][None] + np.moveaxis(mdp.expect(t, V[:, t + 1].T), 2, 0)  # (R, S, A)
        V[:, t] = np.einsum("rsa,rsa->rs", pi[:, t], Q)
    return V


# --------------------------------------------------------------------------- agents

def psrl(mdp: FiniteMDP, episodes: int, runs: int, rng, *, prior: float = 1.0,
         target_state: int | None = None) -> EpisodicRun:
    """Posterior sampling for reinforcement learning with Dirichlet posteriors on the kernel.

    Each row ``P(. | s, a)`` has the prior Dirichlet(prior, ..., prior) on the S next states;
    after n_{s,a,s2} observed transitions its posterior is Dirichlet(prior + n_{s,a,.}).  Before
    each episode a kernel is drawn from the posterior (independently for each run, through
    normalized Gamma draws), its optimal policy is computed by backward induction
    (:func:`backward_induction_batch`) and followed for the whole episode.  Acting optimally for a
    plausible model is what drives the agent to try the unknown parts of the MDP: a kernel drawn
    early makes unexplored moves look as likely to help as to hurt.

    Parameters
    ----------
    mdp : FiniteMDP
        The true environment; its kernel must be stationary (it is what is learned).
    episodes, runs : int
        E and R.
    rng : numpy.random.Generator or int
    prior : float, keyword-only
        Dirichlet weight of every next state (> 0).
    target_state : int, optional, keyword-only
        State whose visits are recorded in ``reached``; the last state (N in riverswim) by default.

    Returns
    -------
    EpisodicRun
    """
    prior = float(prior)
    if not (np.isfinite(prior) and prior > 0):
        raise ValueError(f"prior must be a positive Dirichlet weight, got {prior}")

    def choose(k, counts, rng):
        gamma = rng.standard_gamma(prior + counts)
        total = gamma.sum(axis=-1, keepdims=True)
        kernels = np.where(total > 0, gamma / np.where(total > 0, total, 1.0), 1.0 / mdp.n_states)
        return _onehot(backward_induction_batch(kernels, mdp)[1], mdp.n_actions)

    return _episodes(mdp, episodes, runs, rng, choose, target_state, f"PSRL(prior={prior})")


def optimistic_exploration(mdp: FiniteMDP, episodes: int, runs: int, rng, *, delta: float = 0.05,
                           radius_scale: float = 1.0, target_state: int | None = None) -> EpisodicRun:
    """Optimism in the face of uncertainty, in the style of UCRL2, for a finite horizon.

    Before episode k (1-based), each row's empirical kernel ``p_hat(. | s, a)`` (uniform before
    any visit) gets the confidence radius ``radius_scale *`` :func:`l1_radius`, and the agent
    follows the policy of :func:`optimistic_backward_induction`, optimal for the most favorable
    kernel of the balls.  With ``radius_scale = 1``, before any given episode the true kernel lies
    in all the balls with probability at least ``1 - delta``, and the optimistic value then bounds
    the optimal one from above; smaller scales explore less (and lose that guarantee).

    Parameters
    ----------
    mdp : FiniteMDP
        The true environment, with a stationary kernel.
    episodes, runs : int
    rng : numpy.random.Generator or int
    delta : float, keyword-only
        Error probability of the confidence balls, in (0, 1).
    radius_scale : float, keyword-only
        Multiplier of the radii (>= 0).
    target_state : int, optional, keyword-only
        As in :func:`psrl`.

    Returns
    -------
    EpisodicRun
    """
    if not 0 < delta < 1:
        raise ValueError(f"delta must lie in (0, 1), got {delta}")
    radius_scale = float(radius_scale)
    if not (np.isfinite(radius_scale) and radius_scale >= 0):
        raise ValueError(f"radius_scale must be nonnegative, got {radius_scale}")
    S, A, H = mdp.n_states, mdp.n_actions, mdp.horizon

    def choose(k, counts, rng):
        n = counts.sum(axis=-1)
        estimates = np.where(n[..., None] > 0, counts / np.maximum(n, 1)[..., None], 1.0 / S)
        radius = radius_scale * l1_radius(n, S * A, S, k + 1, H, delta)
        return _onehot(optimistic_backward_induction(estimates, radius, mdp)[1], A)

    return _episodes(mdp, episodes, runs, rng, choose, target_state,
                     f"optimistic(delta={delta}, radius_scale={radius_scale})")


def epsilon_greedy_q_learning(mdp: FiniteMDP, episodes: int, runs: int, rng, *, epsilon: float = 0.1,
                              initial_value: float = 0.0, target_state: int | None = None) -> EpisodicRun:
    """Finite-horizon Q-learning with epsilon-greedy dithering: the naive exploration baseline.

    The agent keeps a table ``Q[t, s, a]`` (initialized to ``initial_value``).  In an episode it
    plays, at every step, a uniformly random admissible action with probability epsilon and
    otherwise a greedy one (ties broken uniformly), a randomized Markov policy fixed during the
    episode.  After the episode it updates, from t = H-1 down to 0, the visited entries toward
    ``r_t + max_a Q[t+1, s_{t+1}, a]`` (0 after the last step) with step size ``1 / n``, n the
    number of visits of (t, s, a).

    With ``initial_value = 0`` and rewards only at the far bank of riverswim, the greedy action is
    a coin flip until the bank is reached once, and a random walk against the current almost
    never gets there: see ``reached`` and :meth:`EpisodicRun.fraction_reached`.

    Parameters
    ----------
    mdp : FiniteMDP
    episodes, runs : int
    rng : numpy.random.Generator or int
    epsilon : float, keyword-only
        Dithering probability in [0, 1].
    initial_value : float, keyword-only
        Initial entries of Q (a large value is optimism, another way to explore).
    target_state : int, optional, keyword-only
        As in :func:`psrl`.

    Returns
    -------
    EpisodicRun
    """
    epsilon = float(epsilon)
    if not 0.0 <= epsilon <= 1.0:
        raise ValueError(f"epsilon must be a probability in [0, 1], got {epsilon}")
    initial_value = float(initial_value)
    if not np.isfinite(initial_value):
        raise ValueError(f"initial_value must be finite, got {initial_value}")
    H, S, A = mdp.horizon, mdp.n_states, mdp.n_actions
    Q = np.full((runs, H + 1, S, A), initial_value)
    Q[:, H] = 0.0
    visits = np.zeros((runs, H, S, A), dtype=np.int64)
    uniform = uniform_policy(mdp)                             # (H, S, A), broadcast over the runs
    rows = np.arange(runs)

    def choose(k, counts, rng):
        q = np.where(mdp.allowed, Q[:, :H], -np.inf)
        greedy = q >= q.max(axis=-1, keepdims=True) - 1e-12
        return epsilon * uniform + (1 - epsilon) * greedy / greedy.sum(axis=-1, keepdims=True)

    def learn(traj):
        s, a, r = traj.states, traj.actions, traj.rewards
        for t in range(H - 1, -1, -1):
            s2 = s[:, t + 1]
            if t == H - 1:
                nxt = np.zeros(runs)
            else:
                nxt = np.where(mdp.allowed[t + 1, s2], Q[rows, t + 1, s2], -np.inf).max(axis=-1)
            visited = (rows, t, s[:, t], a[:, t])              # one (t, s, a) entry per run
            visits[visited] += 1
            Q[visited] += (1.0 / visits[visited]) * (r[:, t] + nxt - Q[visited])

    return _episodes(mdp, episodes, runs, rng, choose, target_state,
                     f"epsilon-greedy Q-learning(epsilon={epsilon}, initial_value={initial_value})", learn)


# --------------------------------------------------------------------------- the episode loop

class _PolicyPerRun(HistoryPolicy):
    """Trajectory i follows the randomized Markov policy ``pi[i]`` of shape (H, S, A)."""

    def __init__(self, pi: np.ndarray):
        self.cum = inverse_cdf_table(pi)

    def act(self, t, states, actions, rewards, rng):
        cum = self.cum[np.arange(states.shape[0]), t, states[:, -1]]       # (n, A)
        u = rng.random(states.shape[0])
        return np.minimum((cum <= u[:, None]).sum(axis=-1), cum.shape[-1] - 1)


def _episodes(mdp: FiniteMDP, episodes, runs, rng, choose, target_state, method, learn=None) -> EpisodicRun:
    """Run E episodes on R runs: ``choose(k, counts, rng) -> pi (R, H, S, A)``, then play and record."""
    if not mdp.stationary:
        raise ValueError("exploration needs an MDP with a stationary kernel (the kernel is what is learned)")
    episodes = positive_int(episodes, "episodes")
    runs = positive_int(runs, "runs")
    S, A = mdp.n_states, mdp.n_actions
    target = S - 1 if target_state is None else target_state
    if int(target) != target or not 0 <= target < S:
        raise ValueError(f"target_state must be an integer in 0..{S - 1}, got {target_state}")
    rng = np.random.default_rng(rng)
    optimal = backward_induction(mdp).value
    counts = np.zeros((runs, S, A, S), dtype=np.int64)
    returns = np.empty((runs, episodes))
    regret = np.empty((runs, episodes))
    reached = np.empty((runs, episodes), dtype=bool)
    base = np.arange(runs)[:, None] * (S * A * S)
    for k in range(episodes):
        pi = choose(k, counts, rng)
        regret[:, k] = optimal - evaluate_batch(mdp, pi)[:, 0] @ mdp.mu
        traj = simulate(mdp, _PolicyPerRun(pi), runs, rng)
        returns[:, k] = traj.returns
        reached[:, k] = (traj.states == target).any(axis=1)
        flat = base + (traj.states[:, :-1] * A + traj.actions) * S + traj.states[:, 1:]
        counts += np.bincount(flat.ravel(), minlength=counts.size).reshape(counts.shape)
        if learn is not None:
            learn(traj)
    return EpisodicRun(returns=returns, regret=regret, reached=reached, optimal_value=optimal, method=method,
                       transitions=counts)


# --------------------------------------------------------------------------- validation helpers

def _kernels(kernels, mdp: FiniteMDP) -> np.ndarray:
    kernels = np.asarray(kernels, dtype=np.float64)
    S, A = mdp.n_states, mdp.n_actions
    if kernels.ndim != 4 or kernels.shape[1:] != (S, A, S):
        raise ValueError(f"kernels must have shape (R, {S}, {A}, {S}), got {kernels.shape}")
    if np.any(~np.isfinite(kernels)) or np.any(kernels < 0) or np.any(np.abs(kernels.sum(-1) - 1) > ROW_SUM_TOL):
        raise ValueError("kernels must hold probability rows (nonnegative, summing to 1)")
    return kernels


def _onehot(policy: np.ndarray, A: int) -> np.ndarray:
    return (policy[..., None] == np.arange(A)).astype(np.float64)


def _randomized(policies, mdp: FiniteMDP) -> np.ndarray:
    H, S, A = mdp.horizon, mdp.n_states, mdp.n_actions
    arr = np.asarray(policies)
    if arr.ndim == 3 and arr.shape[1:] == (H, S) and np.issubdtype(arr.dtype, np.integer):
        if np.any((arr < 0) | (arr >= A)):
            raise ValueError(f"policy actions must lie in 0..{A - 1}")
        arr = _onehot(arr, A)
    elif arr.ndim != 4 or arr.shape[1:] != (H, S, A):
        raise ValueError(f"policies must have shape (R, {H}, {S}) (ints) or (R, {H}, {S}, {A}), got {arr.shape}")
    arr = arr.astype(np.float64)
    if np.any(~np.isfinite(arr)) or np.any(arr < 0) or np.any(np.abs(arr.sum(-1) - 1) > ROW_SUM_TOL):
        raise ValueError("randomized policies must hold probability rows")
    if np.any(arr[:, ~mdp.allowed] > 0):
        raise ValueError("a policy gives positive probability to a forbidden action")
    return arr
