"""Two optimal stopping problems: the photo booth (Example 1.6) and the secretary (Example 1.7).

Both have the actions ``stop`` (index 0: keep the shot, hire the candidate) and ``continue``
(index 1: discard, dismiss), and an absorbing state entered when the process has been stopped.

Time convention (0-based, as everywhere in the library): the decision at code time ``t`` is the
book's decision t+1, taken right after the (t+1)-th shot or interview.  So the initial law ``mu``
is the law of what is seen first: the first shot for the photo booth, the first candidate (always
the best seen so far) for the secretary.
"""

from __future__ import annotations

import numpy as np

from ..checks import positive_int
from ..distribution import Distribution
from ..dp import occupation_measures
from ..mdp import ROW_SUM_TOL, FiniteMDP

__all__ = ["photo_booth", "photo_booth_values", "photo_booth_thresholds", "photo_booth_on_shots",
           "secretary", "secretary_threshold_value", "secretary_cutoff_values",
           "secretary_threshold_policy", "secretary_best_cutoff", "best_so_far",
           "secretary_on_candidates", "stopping_time_law", "STOP", "CONTINUE"]

#: Action indices shared by both problems.
STOP, CONTINUE = 0, 1

#: Below this, the probability of never stopping is taken as rounding and set to 0.
_NEVER_TOL = 1e-12


# ---------------------------------------------------------------------------- photo booth

def photo_booth(values, probs, H: int) -> FiniteMDP:
    """The photo booth of Example 1.6 as a finite MDP.

    States ``0..K-1``: the session goes on and the current shot has value ``values[k]``
    (the book's v_{k+1}); state ``K``: ``"stopped"``, absorbing, nothing more is earned.
    Actions ``"keep"`` (0), which earns the value of the current shot and stops, and
    ``"continue"`` (1), which discards it and draws the next shot from the shot law.
    At the last decision (code time ``H - 1``) only ``keep`` is admissible in the shot states:
    she must keep the last shot.  The return is the value of the shot kept.

    Parameters
    ----------
    values : array_like, shape (K,)
        Shot values v_1 < ... < v_K (strictly increasing).
    probs : array_like, shape (K,)
        Their probabilities p_1, ..., p_K (nonnegative, summing to 1).
    H : int
        Number of shots, which is the horizon.

    Returns
    -------
    FiniteMDP
        Stationary kernel (S, 2, S) with S = K + 1 (broadcast to (H, S, 2, S)), rewards
        that do not depend on the next state, admissible actions of shape (H, S, 2), and
        ``mu = (p_1, ..., p_K, 0)``: the state at code time 0 is the first shot X_1.

    Raises
    ------
    ValueError
        If the values are not finite and strictly increasing, the probabilities are not a
        probability vector of the same length, or H < 1.
    """
    values, probs = _shot_law(values, probs)
    H = positive_int(H, "H (the number of shots)")
    K = values.size
    S = K + 1
    stopped = K
    P = np.zeros((S, 2, S))
    P[:, STOP, stopped] = 1.0
    P[:K, CONTINUE, :K] = probs
    P[stopped, CONTINUE, stopped] = 1.0
    r = np.zeros((S, 2))
    r[:K, STOP] = values
    allowed = np.ones((H, S, 2), dtype=bool)
    allowed[H - 1, :K, CONTINUE] = False
    mu = np.append(probs, 0.0)
    names = [f"shot {v:g}" for v in values] + ["stopped"]
    return FiniteMDP(P, r, mu, allowed=allowed, state_names=names,
                     action_names=("keep", "continue"), horizon=H)


def photo_booth_values(values, probs, H: int) -> np.ndarray:
    """Optimal values of the photo booth by the one-line recursion w = E[max(X, w_next)].

    ``w[t]`` is the best expected value of the kept shot when the session is still on and the
    shot of code time ``t`` (the book's X_{t+1}) has not been seen yet, that is with ``H - t``
    shots left.  The last shot must be kept, so ``w[H-1] = E[X]``, and with more shots left one
    keeps the current shot exactly when it is worth at least what continuing brings:
    ``w[t] = E[max(X, w[t+1])]``.  Hence the optimal value of :func:`photo_booth` is ``w[0]``, and
    its optimal value in shot state k at time t < H-1 is ``max(values[k], w[t+1])``.

    Parameters
    ----------
    values, probs : array_like, shape (K,)
        As in :func:`photo_booth`.
    H : int
        Number of shots.

    Returns
    -------
    ndarray, shape (H,)
        Nonincreasing in t (fewer shots left is never better).
    """
    values, probs = _shot_law(values, probs)
    H = positive_int(H, "H (the number of shots)")
    w = np.empty(H)
    w[H - 1] = probs @ values
    for t in range(H - 2, -1, -1):
        w[t] = probs @ np.maximum(values, w[t + 1])
    return w


def photo_booth_thresholds(values, probs, H: int) -> np.ndarray:
    """The optimal photo-booth rule as one threshold per shot.

    By :func:`photo_booth_values`, at code time ``t < H - 1`` keeping the current shot is optimal
    exactly when its value is at least ``w[t+1]``, the best one can expect from the ``H - t - 1``
    shots still to come; the last shot is always kept.  Ties are resolved toward keeping, as
    :func:`course.dp.backward_induction` does (it prefers the lower action index, ``keep``).

    Parameters
    ----------
    values, probs : array_like, shape (K,)
        As in :func:`photo_booth`.
    H : int
        Number of shots.

    Returns
    -------
    ndarray, shape (H,)
        ``c[t] = w[t+1]`` for ``t < H - 1`` and ``c[H-1] = -inf``: keep the shot of code time t
        if and only if its value is ``>= c[t]``.  Nonincreasing in t: one gets less picky as
        the session runs out.
    """
    w = photo_booth_values(values, probs, H)
    return np.append(w[1:], -np.inf)


def photo_booth_on_shots(shots, thresholds) -> tuple[np.ndarray, np.ndarray]:
    """Run a threshold rule on given sequences of shots.

    The shot of code time t is kept when its value is at least ``thresholds[t]``; the last shot
    is kept in any case.  Giving the shots explicitly (drawn i.i.d. from the shot law, for
    instance) checks the law computed on the MDP against the definition of Example 1.6.

    Parameters
    ----------
    shots : array_like, shape (n, H)
        ``shots[i, t]`` is the value of shot t + 1 in session i.
    thresholds : array_like, shape (H,)
        For instance :func:`photo_booth_thresholds`; ``-inf`` means keep whatever comes.

    Returns
    -------
    tau : ndarray of int, shape (n,)
        The number of the kept shot, from 1 to H (the book's time index).
    kept : ndarray, shape (n,)
        Its value, the return of the session.

    Raises
    ------
    ValueError
        On shapes that do not match or non-finite shot values.
    """
    shots = np.asarray(shots, dtype=np.float64)
    thresholds = np.asarray(thresholds, dtype=np.float64)
    if shots.ndim != 2 or shots.shape[1] < 1:
        raise ValueError(f"shots must have shape (n, H) with H >= 1, got {shots.shape}")
    if thresholds.shape != (shots.shape[1],):
        raise ValueError(f"thresholds must have shape ({shots.shape[1]},), got {thresholds.shape}")
    if not np.all(np.isfinite(shots)) or np.any(np.isnan(thresholds)):
        raise ValueError("shots must be finite and thresholds must not be nan")
    keep = shots >= thresholds
    keep[:, -1] = True                          # the last shot must be kept
    index = np.argmax(keep, axis=1)
    return index + 1, shots[np.arange(shots.shape[0]), index]


def _shot_law(values, probs) -> tuple[np.ndarray, np.ndarray]:
    values = np.asarray(values, dtype=np.float64)
    probs = np.asarray(probs, dtype=np.float64)
    if values.ndim != 1 or values.size < 1:
        raise ValueError(f"values must be a nonempty 1-d array, got shape {values.shape}")
    if probs.shape != values.shape:
        raise ValueError(f"probs must have the shape of values {values.shape}, got {probs.shape}")
    if not np.all(np.isfinite(values)) or np.any(np.diff(values) <= 0):
        raise ValueError(f"values must be finite and strictly increasing, got {values}")
    if not np.all(np.isfinite(probs)) or np.any(probs < 0) or abs(probs.sum() - 1.0) > ROW_SUM_TOL:
        raise ValueError(f"probs must be nonnegative and sum to 1, got {probs} (sum {probs.sum()!r})")
    return values, probs


# ---------------------------------------------------------------------------- secretary

def secretary(H: int, reward: str = "indicator") -> FiniteMDP:
    """The secretary problem of Example 1.7 on the relative-rank state of Exercise 1.7.

    The state after the interview of candidate number ``t + 1`` (code time t) is
    ``I = 1`` if she is the best seen so far and ``I = 0`` otherwise.  By Exercise 1.7 the
    indicators are independent with ``P(I = 1) = 1 / (t + 1)`` for candidate t + 1, so
    dismissing at code time ``t < H - 1`` leads to ``"I=1"`` with probability ``1 / (t + 2)``;
    dismissing the last candidate ends the process with nobody hired.  The first candidate is
    always the best so far: ``mu`` is the point mass on ``"I=1"``.

    Hiring a candidate with ``I = 0`` never pays.  Hiring the best-so-far candidate number
    ``t + 1`` pays off if no later candidate beats her, which has probability
    ``prod_{u=t+2}^{H} (1 - 1/u) = (t + 1) / H`` and is independent of everything observed so far.
    Two rewards express this:

    * ``reward="indicator"`` (default): the hiring transition from ``"I=1"`` goes to the absorbing
      state ``"stop: best hired"`` with probability (t + 1)/H and pays 1 there, and to
      ``"stop"`` otherwise.  The fourth state plays the part of the final check of who was best: the
      return is exactly the indicator that the hired candidate is the best of all H, so its law is
      the Bernoulli law of success.
    * ``reward="conditional"``: the book's three states ``{0, 1, stop}``; hiring ``"I=1"`` at code
      time t pays (t + 1)/H for sure.  Values and optimal policies are the same as above, but the
      return is now the conditional probability of success given what was seen when hiring, a
      random variable with values in {0, 1/H, ..., 1} and the same mean as the indicator.

    Parameters
    ----------
    H : int
        Number of candidates, which is the horizon.
    reward : {"indicator", "conditional"}
        Which of the two models above.

    Returns
    -------
    FiniteMDP
        Time-dependent kernel (H, S, 2, S) with S = 4 (indicator) or 3 (conditional), states
        ``("I=0", "I=1", "stop"[, "stop: best hired"])``, actions ``("hire", "dismiss")``.

    Raises
    ------
    ValueError
        If H < 1 or ``reward`` is not one of the two names.
    """
    H = positive_int(H, "H (the number of candidates)")
    if reward not in ("indicator", "conditional"):
        raise ValueError(f"reward must be 'indicator' or 'conditional', got {reward!r}")
    indicator = reward == "indicator"
    S = 4 if indicator else 3
    other, best_so_far, stop, won = 0, 1, 2, 3
    t = np.arange(H)
    success = (t + 1) / H                  # P(candidate t+1 is the overall best | she is best so far)
    next_best = np.zeros(H)                # P(candidate t+2 is best so far); no candidate after the last
    next_best[:-1] = 1.0 / (t[:-1] + 2)

    P = np.zeros((H, S, 2, S))
    P[:, other, STOP, stop] = 1.0
    P[:, stop:, :, stop:] = np.eye(S - stop)[:, None, :]   # absorbing stop states
    for s in (other, best_so_far):
        P[:-1, s, CONTINUE, best_so_far] = next_best[:-1]
        P[:-1, s, CONTINUE, other] = 1.0 - next_best[:-1]
        P[-1, s, CONTINUE, stop] = 1.0
    r = np.zeros((H, S, 2, S))
    if indicator:
        P[:, best_so_far, STOP, won] = success
        P[:, best_so_far, STOP, stop] = 1.0 - success
        r[:, best_so_far, STOP, won] = 1.0
    else:
        P[:, best_so_far, STOP, stop] = 1.0
        r[:, best_so_far, STOP, stop] = success
    mu = np.zeros(S)
    mu[best_so_far] = 1.0
    names = ["I=0", "I=1", "stop"] + (["stop: best hired"] if indicator else [])
    return FiniteMDP(P, r, mu, state_names=names, action_names=("hire", "dismiss"))


def secretary_threshold_value(H: int, r: int) -> float:
    """Success probability of the rule "dismiss the first r candidates, then hire the first best-so-far".

    For ``1 <= r <= H`` it is ``(r / H) * sum_{k=r+1}^{H} 1 / (k - 1)``: candidate k > r is hired and
    is the overall best when she is the best of all (probability 1/H) and the best of the first
    k - 1 is among the first r (probability r / (k - 1)).  For ``r = 0`` the rule hires the first
    candidate, who is the best with probability 1/H; for ``r = H`` nobody is hired.

    Parameters
    ----------
    H : int
        Number of candidates.
    r : int
        Number of candidates dismissed before hiring is allowed, ``0 <= r <= H``.

    Returns
    -------
    float
    """
    H = positive_int(H, "H (the number of candidates)")
    if int(r) != r or not 0 <= r <= H:
        raise ValueError(f"r must be an integer in 0..{H}, got {r}")
    r = int(r)
    if r == 0:
        return 1.0 / H
    return float(r / H * np.sum(1.0 / np.arange(r, H)))


def secretary_cutoff_values(H: int) -> np.ndarray:
    """:func:`secretary_threshold_value` for every cutoff r = 0, ..., H at once.

    With the harmonic sums ``h[r] = sum_{j=1}^{r} 1/j``, the value of cutoff ``r >= 1`` is
    ``(r / H) * (h[H-1] - h[r-1])``; the value of ``r = 0`` is ``1 / H``.

    Returns
    -------
    ndarray, shape (H + 1,)
        Entry r is the success probability of "dismiss r, then hire the first best so far";
        the last entry (r = H, nobody is hired) is 0.  As H grows, entry r is close to
        ``-x log x`` at ``x = r / H``, whose maximum ``1/e`` is reached at ``x = 1/e``.
    """
    H = positive_int(H, "H (the number of candidates)")
    h = np.concatenate(([0.0], np.cumsum(1.0 / np.arange(1, H + 1))))   # h[j] = 1 + ... + 1/j
    r = np.arange(1, H + 1)
    values = np.empty(H + 1)
    values[0] = 1.0 / H
    values[1:] = r / H * (h[H - 1] - h[r - 1])
    values[H] = 0.0                             # an empty sum, without rounding
    return values


def secretary_best_cutoff(H: int) -> int:
    """The smallest r maximizing :func:`secretary_threshold_value` (close to H / e)."""
    values = secretary_cutoff_values(H)
    # the smallest r within rounding of the maximum, as backward induction breaks ties toward hiring
    return int(np.argmax(values >= values.max() - 1e-12 * values.max()))


def secretary_threshold_policy(mdp: FiniteMDP, r: int) -> np.ndarray:
    """The cutoff rule of :func:`secretary_threshold_value` as a deterministic Markov policy.

    Parameters
    ----------
    mdp : FiniteMDP
        A model built by :func:`secretary` (either reward).
    r : int
        Number of candidates dismissed first, ``0 <= r <= H``.

    Returns
    -------
    ndarray of int, shape (H, S)
        ``hire`` in state ``"I=1"`` from code time r on, ``dismiss`` everywhere else.
    """
    H, S = mdp.horizon, mdp.n_states
    if S not in (3, 4) or mdp.state_names[:3] != ("I=0", "I=1", "stop"):
        raise ValueError("mdp must be a secretary model built by secretary(H)")
    if int(r) != r or not 0 <= r <= H:
        raise ValueError(f"r must be an integer in 0..{H}, got {r}")
    policy = np.full((H, S), CONTINUE, dtype=np.int64)
    policy[int(r):, 1] = STOP
    return policy


def best_so_far(values) -> np.ndarray:
    """The relative-rank indicators of Exercise 1.7 for given sequences of candidates.

    Parameters
    ----------
    values : array_like, shape (n, H)
        ``values[i, t]`` is the value of candidate t + 1 in sequence i (i.i.d. uniform values
        for Example 1.7; any values without ties).

    Returns
    -------
    ndarray of bool, shape (n, H)
        ``I[i, t]`` is True when candidate t + 1 is the best of the first t + 1.  For i.i.d.
        continuous values the columns are independent and column t is True with probability
        ``1 / (t + 1)`` (Exercise 1.7).

    Raises
    ------
    ValueError
        If ``values`` is not a 2-d array of finite numbers.
    """
    values = np.asarray(values, dtype=np.float64)
    if values.ndim != 2 or values.shape[1] < 1:
        raise ValueError(f"values must have shape (n, H) with H >= 1, got {values.shape}")
    if not np.all(np.isfinite(values)):
        raise ValueError("values must be finite")
    return values >= np.maximum.accumulate(values, axis=1)


def secretary_on_candidates(values, r: int) -> tuple[np.ndarray, np.ndarray]:
    """Run the cutoff rule "dismiss r, then hire the first best so far" on given candidates.

    This uses the definition of Example 1.7 (the values themselves), not the relative-rank
    MDP, so comparing its frequencies with :func:`secretary_threshold_value` or
    :func:`stopping_time_law` tests the reduction of Exercise 1.7.

    Parameters
    ----------
    values : array_like, shape (n, H)
        Candidate values without ties, as in :func:`best_so_far`.
    r : int
        Number of candidates dismissed first, ``0 <= r <= H``.

    Returns
    -------
    tau : ndarray of int, shape (n,)
        Number of the hired candidate, from 1 to H, and ``H + 1`` when nobody is hired.
    success : ndarray of bool, shape (n,)
        Whether the hired candidate is the best of all H.
    """
    indicators = best_so_far(values)
    n, H = indicators.shape
    if int(r) != r or not 0 <= r <= H:
        raise ValueError(f"r must be an integer in 0..{H}, got {r}")
    indicators[:, : int(r)] = False
    hired = indicators.any(axis=1)
    index = np.argmax(indicators, axis=1)
    tau = np.where(hired, index + 1, H + 1)
    success = hired & (index == np.argmax(np.asarray(values, dtype=np.float64), axis=1))
    return tau, success


def stopping_time_law(mdp: FiniteMDP, policy) -> Distribution:
    """Exact law of the stopping time of a policy in a model of this module.

    The stopping time tau is the number (1 to H, the book's time index) of the decision at
    which ``STOP`` is chosen in a state where the process is still running; ``tau = H + 1``
    stands for "never stopped", which happens in the secretary problem when every candidate
    is dismissed.  Its law comes from the occupation measures of Exercise 1.4:
    ``P(tau = t + 1) = sum_s d_t(s, STOP)`` over the running states s.

    Parameters
    ----------
    mdp : FiniteMDP
        A model built by :func:`photo_booth` or :func:`secretary`.  The running states are those
        that are not absorbing (some action at some time leaves them); the stopped states are
        absorbing.
    policy : array_like
        A Markov policy, deterministic (H, S) or randomized (H, S, A).

    Returns
    -------
    Distribution
        On a subset of {1, ..., H + 1}.

    Raises
    ------
    ValueError
        If the model does not have the two actions ``STOP`` and ``CONTINUE`` of this module, or
        the policy is not a valid Markov policy of the model.
    """
    if mdp.n_actions != 2 or mdp.action_names not in (("keep", "continue"), ("hire", "dismiss")):
        raise ValueError("mdp must be a stopping model built by photo_booth or secretary")
    H, S = mdp.horizon, mdp.n_states
    stays = mdp.P[:, np.arange(S), :, np.arange(S)]            # (S, H, A): P_t(s | s, a)
    running = ~np.all(stays == 1.0, axis=(1, 2))
    d = occupation_measures(mdp, policy)                       # (H, S, A)
    probs = np.empty(H + 1)
    probs[:H] = d[:, running, STOP].sum(axis=1)
    never = 1.0 - probs[:H].sum()
    probs[H] = never if never > _NEVER_TOL else 0.0      # rounding of a sum that is exactly 1
    return Distribution(np.arange(1.0, H + 2.0), probs)
