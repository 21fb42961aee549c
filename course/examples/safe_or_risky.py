"""Safe or risky (Example 1.19, Exercise 1.5): a sure reward against a fair gamble, H times.

At each of the H decisions the agent picks ``a`` (reward 1 for sure) or ``b`` (reward 2 or 0 with
probability 1/2 each, independently of the past).  The problem has a single "real" state; to make the
random reward of ``b`` a function of the transition, as the book's convention requires, the next
state records the reward just obtained (Remark 1.11 (ii)):

States
    ``"start"`` (before the first decision) and ``"got 0"``, ``"got 1"``, ``"got 2"`` (the last
    reward).
Kernel
    From every state, ``a`` leads to ``"got 1"``; ``b`` leads to ``"got 0"`` or ``"got 2"`` with
    probability 1/2 each.
Reward
    ``r(s, x, "got k") = k``, whatever the state s and the action x.

Because the state shows the last reward, a Markov policy of this MDP may react to it.  The policies
of the original single-state problem, which cannot see the outcomes, are the *open-loop* ones whose
action depends on the time only (:func:`open_loop_policy`); with H = 2 they are the four
deterministic Markov policies of Exercise 1.5.  The exercise's history-dependent policy ("b, then a
after a 2 and b after a 0") is :func:`adaptive_policy`, which is Markov on the enlarged state.
"""

from __future__ import annotations

import numpy as np

from ..mdp import FiniteMDP

__all__ = ["STATES", "ACTIONS", "safe_or_risky", "open_loop_policy", "adaptive_policy"]

#: State names, in index order; ``"got k"`` means the last reward was k.
STATES = ("start", "got 0", "got 1", "got 2")
#: Action names: ``a`` is safe, ``b`` is risky.
ACTIONS = ("a", "b")
_REWARD_OF_STATE = np.array([0.0, 0.0, 1.0, 2.0])  # reward of entering each state


def safe_or_risky(H: int = 1) -> FiniteMDP:
    """The safe-or-risky choice of Example 1.19 repeated H times (Exercise 1.5 for H = 2).

    Parameters
    ----------
    H : int
        Number of decisions (the book's H; Example 1.19 is H = 1).

    Returns
    -------
    FiniteMDP
        4 states (:data:`STATES`), 2 actions (:data:`ACTIONS`), a stationary kernel (4, 2, 4), a
        reward ``r[s, x, s2]`` equal to the reward recorded by ``s2``, and ``mu`` the Dirac mass at
        ``"start"``.  Under ``a`` forever the return is H; under ``b`` forever it is twice a
        Binomial(H, 1/2).

    Raises
    ------
    ValueError
        If H is not a positive integer.
    """
    if int(H) != H or H < 1:
        raise ValueError(f"the horizon H must be a positive integer, got {H!r}")
    P = np.zeros((4, 2, 4))
    P[:, 0, 2] = 1.0                      # a: reward 1 for sure
    P[:, 1, 1] = P[:, 1, 3] = 0.5         # b: reward 0 or 2, a fair coin
    r = np.broadcast_to(_REWARD_OF_STATE, (4, 2, 4))
    mu = np.array([1.0, 0.0, 0.0, 0.0])
    return FiniteMDP(P, r, mu, state_names=STATES, action_names=ACTIONS, horizon=int(H))


def open_loop_policy(mdp: FiniteMDP, plan: str) -> np.ndarray:
    """The policy that plays the letters of ``plan`` in order, whatever happens (e.g. ``"ab"``).

    Parameters
    ----------
    mdp : FiniteMDP
        Built by :func:`safe_or_risky`.
    plan : str
        H letters among ``a`` and ``b``; letter t is the action of the book's decision t+1.

    Returns
    -------
    ndarray of int, shape (H, 4)
    """
    if len(plan) != mdp.horizon or any(x not in ACTIONS for x in plan):
        raise ValueError(f"plan must be {mdp.horizon} letters among 'a' and 'b', got {plan!r}")
    actions = np.array([ACTIONS.index(x) for x in plan], dtype=np.int64)
    return np.ascontiguousarray(np.broadcast_to(actions[:, None], (mdp.horizon, 4)))


def adaptive_policy(mdp: FiniteMDP) -> np.ndarray:
    """Exercise 1.5's policy: play b first; afterwards a if the last reward was 2, b otherwise.

    For H = 2 this is the history-dependent policy "b, then a if the first reward was 2 and b
    otherwise" of the exercise, written on the enlarged state where it is Markov.  (After an ``a``
    the state is ``"got 1"`` and the policy plays ``b``.)

    Returns
    -------
    ndarray of int, shape (H, 4)
    """
    rule = np.array([1, 1, 1, 0], dtype=np.int64)  # start -> b, got 0 -> b, got 1 -> b, got 2 -> a
    return np.ascontiguousarray(np.broadcast_to(rule, (mdp.horizon, 4)))
