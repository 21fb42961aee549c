"""Two-player zero-sum games: regret matching and counterfactual regret minimization (Chapter 15).

Matrix games
    The row player picks a row i, the column player a column j, and the row player receives
    ``payoff_matrix[i, j]`` (the column player its opposite).  :func:`regret_matching` lets both
    players play, at each round, the positive part of their cumulative regrets normalized to a law
    (:func:`regret_matching_strategy`); the time averages of their strategies converge to a Nash
    equilibrium, and the duality gap :func:`duality_gap` of the averages goes to 0.

Games in extensive form with private cards and public actions
    :class:`GameTree` describes a game where chance first deals private information (a *deal*),
    then the players act in turn, every action being seen by both.  The decision nodes are the
    public histories of actions; an information set is a pair (a player's private card, a public
    history), so all the nodes of an information set share the same public history and differ
    by the deal.  This covers Kuhn poker (:func:`kuhn_poker`), the three-card poker solved by hand
    by H. W. Kuhn in 1950: each player antes 1 and gets one of the cards J < Q < K; the first
    player checks or bets 1; after a check the second player checks (showdown for the pot of 2)
    or bets, and then the first player folds or calls; after a bet the second player folds or
    calls; a showdown is won by the higher card.  Its value for the first player is -1/18.

    A *profile* is an array of shape (I, A): row I is the law of the action chosen at information
    set I, whoever owns it.  :func:`cfr` runs counterfactual regret minimization, with regret
    matching at every information set and counterfactual values computed for all deals at once;
    :func:`expected_value` and :func:`exploitability` evaluate a profile exactly, the latter by a
    best response computed information set by information set, deepest first.

Payoffs are always those of the first player (player 0); the second player receives the opposite.
"""

from __future__ import annotations

from dataclasses import dataclass
from itertools import permutations
from typing import Sequence

import numpy as np

from .checks import as_generator
from .simulate import inverse_cdf_table

__all__ = ["regret_matching_strategy", "expected_payoff", "duality_gap", "MatrixGameResult", "regret_matching",
           "GameTree", "kuhn_poker", "uniform_profile", "CFR_VARIANTS", "cfr", "cfr_curve", "CFRCurve",
           "expected_value", "BestResponse", "best_response", "exploitability", "KUHN_VALUE"]

#: The value of Kuhn poker for the first player (Kuhn, 1950).
KUHN_VALUE = -1.0 / 18.0

#: Variants accepted by :func:`cfr`.
CFR_VARIANTS = ("vanilla", "plus")

def _check_iterations(iterations) -> int:
    if isinstance(iterations, bool) or int(iterations) != iterations or iterations < 1:
        raise ValueError(f"iterations must be a positive integer, got {iterations!r}")
    return int(iterations)


# =============================================================================== matrix games

def regret_matching_strategy(cumulative_regret) -> np.ndarray:
    """The regret-matching law: positive parts of the regrets, normalized (uniform if none is positive).

    Parameters
    ----------
    cumulative_regret : array_like, shape (..., A)
        Cumulative regrets of not having played each action.

    Returns
    -------
    ndarray, shape (..., A)
        ``max(R, 0) / sum(max(R, 0))`` row by row, or the uniform law on a row without a positive
        regret.
    """
    R = np.asarray(cumulative_regret, dtype=np.float64)
    if R.ndim == 0 or R.shape[-1] == 0:
        raise ValueError(f"cumulative_regret must have shape (..., A) with A >= 1, got {R.shape}")
    if np.any(np.isnan(R)):
        raise ValueError("cumulative_regret holds NaN")
    return _rm(R)


def _rm(R: np.ndarray) -> np.ndarray:
    """Regret matching without input checks (hot loops)."""
    pos = np.maximum(R, 0.0)
    total = pos.sum(-1, keepdims=True)
    return np.where(total > 0, pos / np.where(total > 0, total, 1.0), 1.0 / R.shape[-1])


def _rm_vector(R: np.ndarray, uniform: np.ndarray) -> np.ndarray:
    pos = np.maximum(R, 0.0)
    total = pos.sum()
    return pos / total if total > 0 else uniform


def _check_matrix(payoff_matrix) -> np.ndarray:
    A = np.asarray(payoff_matrix, dtype=np.float64)
    if A.ndim != 2 or min(A.shape) < 1:
        raise ValueError(f"payoff_matrix must be a 2-d array (rows x columns), got shape {A.shape}")
    if not np.all(np.isfinite(A)):
        raise ValueError("payoff_matrix must hold finite numbers")
    return A


def _check_law(x, n: int, what: str) -> np.ndarray:
    x = np.asarray(x, dtype=np.float64)
    if x.shape != (n,):
        raise ValueError(f"{what} must have shape ({n},), got {x.shape}")
    if not np.all(np.isfinite(x)) or np.any(x < 0) or abs(x.sum() - 1) > 1e-9:
        raise ValueError(f"{what} must be a probability vector (nonnegative, summing to 1)")
    return x


def expected_payoff(payoff_matrix, row_strategy, column_strategy) -> float:
    """The row player's expected payoff :math:`x^\\top A y` of a pair of mixed strategies.

    Parameters
    ----------
    payoff_matrix : array_like, shape (m, n)
    row_strategy : array_like, shape (m,)
    column_strategy : array_like, shape (n,)
    """
    A = _check_matrix(payoff_matrix)
    x = _check_law(row_strategy, A.shape[0], "row_strategy")
    y = _check_law(column_strategy, A.shape[1], "column_strategy")
    return float(x @ A @ y)


def duality_gap(payoff_matrix, row_strategy, column_strategy) -> float:
    """Sum of the two best-response gains, :math:`\\max_i (A y)_i - \\min_j (x^\\top A)_j \\ge 0`.

    It is 0 exactly at a Nash equilibrium, and bounds the distance of both guaranteed payoffs to
    the value of the game.
    """
    A = _check_matrix(payoff_matrix)
    x = _check_law(row_strategy, A.shape[0], "row_strategy")
    y = _check_law(column_strategy, A.shape[1], "column_strategy")
    return float((A @ y).max() - (x @ A).min())


@dataclass(frozen=True, eq=False)
class MatrixGameResult:
    """Result of :func:`regret_matching`.

    Attributes
    ----------
    row_strategy : ndarray, shape (m,)
        Average strategy of the row player.
    column_strategy : ndarray, shape (n,)
        Average strategy of the column player.
    value : float
        Expected payoff of the two averages.
    gaps : ndarray, shape (iterations,)
        ``gaps[k]`` is the duality gap of the averages after k + 1 rounds.
    """

    row_strategy: np.ndarray
    column_strategy: np.ndarray
    value: float
    gaps: np.ndarray


def regret_matching(payoff_matrix, iterations, rng=None) -> MatrixGameResult:
    """Regret matching for both players of a zero-sum matrix game (Chapter 15).

    At round k both players play the regret-matching laws of their cumulative regrets
    (uniform at the first round), then add the regrets of the round: the row player's regret of
    row i is :math:`(A y_k)_i - x_k^\\top A y_k`, and symmetrically for the column player with
    payoffs :math:`-A`.  The averages of :math:`x_k` and :math:`y_k` converge to a Nash
    equilibrium at rate :math:`O(1/\\sqrt{k})`.

    Parameters
    ----------
    payoff_matrix : array_like, shape (m, n)
        Payoffs of the row player.
    iterations : int
        Number of rounds.
    rng : numpy.random.Generator or int, optional
        ``None``: the regrets use the expected payoffs against the opponent's law (deterministic).
        Otherwise each player draws an action from its law at every round and the regrets use
        the opponent's drawn action (regret matching from sampled play).

    Returns
    -------
    MatrixGameResult
    """
    A = _check_matrix(payoff_matrix)
    T = _check_iterations(iterations)
    m, n = A.shape
    gen = None if rng is None else as_generator(rng)
    draws = None if gen is None else gen.random((T, 2))
    uniform_x, uniform_y = np.full(m, 1.0 / m), np.full(n, 1.0 / n)
    Rx, Ry = np.zeros(m), np.zeros(n)
    sum_x, sum_y = np.zeros(m), np.zeros(n)
    gaps = np.empty(T)
    for k in range(T):
        x = _rm_vector(Rx, uniform_x)
        y = _rm_vector(Ry, uniform_y)
        if gen is None:
            u_row = A @ y                       # payoff of each row against y
            u_col = -(x @ A)                    # column player's payoff of each column against x
        else:                                   # inverse-CDF draws of one action per player
            i = int(np.searchsorted(inverse_cdf_table(x), draws[k, 0], side="right"))
            j = int(np.searchsorted(inverse_cdf_table(y), draws[k, 1], side="right"))
            u_row = A[:, j]
            u_col = -A[i, :]
        Rx += u_row - x @ u_row
        Ry += u_col - y @ u_col
        sum_x += x
        sum_y += y
        gaps[k] = ((A @ sum_y).max() - (sum_x @ A).min()) / (k + 1)
    x_bar, y_bar = sum_x / T, sum_y / T
    return MatrixGameResult(row_strategy=x_bar, column_strategy=y_bar, value=float(x_bar @ A @ y_bar), gaps=gaps)


# =============================================================================== game trees

@dataclass(frozen=True, eq=False)
class GameTree:
    """A two-player zero-sum game with a chance deal of private information and public actions.

    Parameters
    ----------
    chance : array_like, shape (K,)
        Probabilities of the K deals.
    player : array_like of int, shape (N,)
        Player (0 or 1) acting at each decision node.  Nodes are public histories listed so
        that a parent comes before its children; node 0 is the root.
    child : array_like of int, shape (N, A)
        ``child[n, a] >= 0`` is the decision node reached by action a at node n; a negative
        entry ``-1 - z`` means the terminal history z.
    payoff : array_like, shape (K, Z)
        Payoff of player 0 at each terminal history for each deal.
    infoset : array_like of int, shape (K, N)
        Information set of the acting player at node n in deal k.  An information set lives at a
        single node and belongs to the player acting there.
    infoset_names, node_names, terminal_names, deal_names, action_names : sequences of str

    Attributes
    ----------
    infoset_player : ndarray of int, shape (I,)
        Owner of each information set.
    infoset_node : ndarray of int, shape (I,)
        The public history (node) of each information set.
    """

    chance: np.ndarray
    player: np.ndarray
    child: np.ndarray
    payoff: np.ndarray
    infoset: np.ndarray
    infoset_names: tuple[str, ...]
    node_names: tuple[str, ...]
    terminal_names: tuple[str, ...]
    deal_names: tuple[str, ...]
    action_names: tuple[str, ...]
    infoset_player: np.ndarray
    infoset_node: np.ndarray

    def __init__(self, chance, player, child, payoff, infoset, infoset_names: Sequence[str],
                 node_names: Sequence[str], terminal_names: Sequence[str], deal_names: Sequence[str],
                 action_names: Sequence[str]):
        chance = np.array(chance, dtype=np.float64)
        player = np.array(player, dtype=np.int64)
        child = np.array(child, dtype=np.int64)
        payoff = np.array(payoff, dtype=np.float64)
        infoset = np.array(infoset, dtype=np.int64)
        if chance.ndim != 1 or np.any(chance < 0) or abs(chance.sum() - 1) > 1e-9:
            raise ValueError("chance must be a probability vector over the deals")
        K = chance.size
        if player.ndim != 1 or not np.isin(player, (0, 1)).all():
            raise ValueError("player must be a 1-d array of 0s and 1s (one entry per decision node)")
        N = player.size
        if child.ndim != 2 or child.shape[0] != N:
            raise ValueError(f"child must have shape (N, A) = ({N}, A), got {child.shape}")
        if payoff.ndim != 2 or payoff.shape[0] != K or not np.all(np.isfinite(payoff)):
            raise ValueError(f"payoff must be a finite array of shape (K, Z) with K = {K}, got {payoff.shape}")
        Z = payoff.shape[1]
        nodes = np.arange(N)[:, None]
        if np.any((child >= 0) & (child <= nodes)) or np.any(child >= N) or np.any(child < -Z):
            raise ValueError("child must point to later decision nodes (parents first) or to terminals -1-z")
        hit = np.concatenate([child[child >= 0], -1 - child[child < 0] + N])
        if np.bincount(hit, minlength=N + Z)[1:].tolist() != [1] * (N + Z - 1):
            raise ValueError("every node but the root and every terminal must have exactly one parent")
        if infoset.shape != (K, N):
            raise ValueError(f"infoset must have shape (K, N) = ({K}, {N}), got {infoset.shape}")
        n_sets = len(infoset_names)
        if infoset.min() < 0 or infoset.max() >= n_sets or np.unique(infoset).size != n_sets:
            raise ValueError(f"infoset must use every index 0..{n_sets - 1} of infoset_names")
        where = np.full(n_sets, -1)
        where[infoset] = np.broadcast_to(np.arange(N), (K, N))
        if not np.array_equal(where[infoset], np.broadcast_to(np.arange(N), (K, N))):
            raise ValueError("an information set must lie at a single public history (node)")
        for name, value, size in [("node_names", node_names, N), ("terminal_names", terminal_names, Z),
                                  ("deal_names", deal_names, K), ("action_names", action_names, child.shape[1])]:
            if len(value) != size:
                raise ValueError(f"{name} must have {size} entries, got {len(value)}")
        values = dict(chance=chance, player=player, child=child, payoff=payoff, infoset=infoset,
                      infoset_names=tuple(map(str, infoset_names)), node_names=tuple(map(str, node_names)),
                      terminal_names=tuple(map(str, terminal_names)), deal_names=tuple(map(str, deal_names)),
                      action_names=tuple(map(str, action_names)), infoset_player=player[where],
                      infoset_node=where)
        for name, value in values.items():
            if isinstance(value, np.ndarray):
                value.flags.writeable = False
            object.__setattr__(self, name, value)
        object.__setattr__(self, "_plan", _Plan(self))

    @property
    def n_infosets(self) -> int:
        """I, the number of information sets (of both players)."""
        return len(self.infoset_names)

    @property
    def n_actions(self) -> int:
        """A, the number of actions at every decision node."""
        return self.child.shape[1]

    def infoset_index(self, name: str) -> int:
        """Index of the information set called ``name``."""
        try:
            return self.infoset_names.index(name)
        except ValueError:
            raise ValueError(f"no information set named {name!r}") from None

    def __repr__(self) -> str:
        return (f"GameTree(deals={self.chance.size}, nodes={self.player.size}, terminals={self.payoff.shape[1]}, "
                f"infosets={self.n_infosets}, actions={self.n_actions})")


class _Plan:
    """Precomputed index arrays for vectorized passes over a :class:`GameTree`."""

    def __init__(self, game: GameTree):
        K, N = game.infoset.shape
        child = game.child
        self.parent = np.full(N, -1)
        self.parent_action = np.full(N, -1)
        nodes, actions = np.nonzero(child >= 0)
        self.parent[child[nodes, actions]] = nodes
        self.parent_action[child[nodes, actions]] = actions
        depth = np.zeros(N, dtype=np.int64)
        for n in range(1, N):
            depth[n] = depth[self.parent[n]] + 1
        self.levels = [np.flatnonzero(depth == d) for d in range(int(depth.max()) + 1)]
        self.is_terminal = child < 0                                        # (N, A)
        # values of the terminal children, (K, N, A); 0 where the child is a decision node
        z = np.where(self.is_terminal, -1 - child, 0)
        self.terminal_value = np.where(self.is_terminal[None], game.payoff[:, z], 0.0)
        self.child_node = np.where(self.is_terminal, 0, child)
        # aggregation matrix: rows are information sets, columns the (deal, node) pairs
        self.member = np.zeros((game.n_infosets, K * N))
        self.member[game.infoset.ravel(), np.arange(K * N)] = 1.0
        self.sign = np.where(game.player == 0, 1.0, -1.0)                  # (N,) utility sign of the actor
        self.owner0 = game.player == 0
        # per level, top-down: (nodes, their parents, the parents' actions, parent owned by player 0)
        self.down = [(lv, self.parent[lv], self.parent_action[lv], self.owner0[self.parent[lv]])
                     for lv in self.levels[1:]]
        # per level, bottom-up: (nodes, (node, action) pairs leading to decision nodes, those children)
        self.up = []
        for lv in self.levels[::-1]:
            nn, aa = np.nonzero(~self.is_terminal[lv])
            self.up.append((lv, lv[nn], aa, child[lv[nn], aa]))
        self.player_mask = {players: np.isin(game.infoset_player, players)[:, None]
                            for players in [(0, 1), (0,), (1,)]}


def kuhn_poker() -> GameTree:
    """Kuhn poker as a :class:`GameTree` (see the module docstring for the rules).

    Deals are the 6 ordered pairs of distinct cards among J, Q, K (first player's card first),
    each with probability 1/6.  Actions: ``"p"`` (pass: check or fold, index 0) and ``"b"`` (bet:
    bet or call, index 1).  Decision nodes are the public histories ``""`` (first player),
    ``"p"``, ``"b"`` (second player) and ``"pb"`` (first player); the terminal histories are
    ``"pp"``, ``"pbp"``, ``"pbb"``, ``"bp"``, ``"bb"``.  Information sets are named
    ``"<card>:<history>"``, e.g. ``"J:"``, ``"K:pb"`` (first player), ``"Q:p"``, ``"J:b"`` (second).

    Returns
    -------
    GameTree
        6 deals, 4 decision nodes, 5 terminals, 12 information sets, 2 actions.
    """
    cards = "JQK"
    deals = list(permutations(range(3), 2))
    nodes = ["", "p", "b", "pb"]
    terminals = ["pp", "pbp", "pbb", "bp", "bb"]
    player = [0, 1, 1, 0]

    def to(history):
        return nodes.index(history) if history in nodes else -1 - terminals.index(history)

    child = [[to(h + "p"), to(h + "b")] for h in nodes]
    payoff = np.zeros((len(deals), len(terminals)))
    for k, (c0, c1) in enumerate(deals):
        win = 1.0 if c0 > c1 else -1.0
        payoff[k] = [win * 1, -1.0, win * 2, 1.0, win * 2]              # pp, pbp, pbb, bp, bb
    names = []
    for n, h in enumerate(nodes):
        if player[n] == 0:
            names += [f"{c}:{h}" for c in cards]
    for n, h in enumerate(nodes):
        if player[n] == 1:
            names += [f"{c}:{h}" for c in cards]
    infoset = np.array([[names.index(f"{cards[deal[player[n]]]}:{h}") for n, h in enumerate(nodes)]
                        for deal in deals])
    return GameTree(chance=np.full(len(deals), 1 / len(deals)), player=player, child=child, payoff=payoff,
                    infoset=infoset, infoset_names=names, node_names=nodes, terminal_names=terminals,
                    deal_names=[cards[a] + cards[b] for a, b in deals], action_names=("p", "b"))


def uniform_profile(game: GameTree) -> np.ndarray:
    """The profile playing every action with the same probability, shape (I, A)."""
    return np.full((game.n_infosets, game.n_actions), 1.0 / game.n_actions)


def _check_profile(game: GameTree, profile) -> np.ndarray:
    sigma = np.asarray(profile, dtype=np.float64)
    if sigma.shape != (game.n_infosets, game.n_actions):
        raise ValueError(f"a profile must have shape (I, A) = ({game.n_infosets}, {game.n_actions}), "
                         f"got {sigma.shape}")
    if not np.all(np.isfinite(sigma)) or np.any(sigma < 0):
        raise ValueError("a profile must hold nonnegative finite probabilities")
    sums = sigma.sum(-1)
    bad = np.abs(sums - 1) > 1e-9
    if bad.any():
        i = int(np.argmax(bad))
        raise ValueError(f"the law at information set {game.infoset_names[i]!r} sums to {float(sums[i])!r}, not 1")
    return sigma


# ------------------------------------------------------------------------------ passes

def _reaches(game: GameTree, node_sigma: np.ndarray) -> np.ndarray:
    """Reach probabilities of each player's own actions, shape (2, K, N)."""
    K, N = game.infoset.shape
    reach = np.ones((2, K, N))
    for level, par, act, mine in game._plan.down:
        prob = node_sigma[:, par, act]                                     # (K, |level|)
        reach[0][:, level] = reach[0][:, par] * np.where(mine, prob, 1.0)
        reach[1][:, level] = reach[1][:, par] * np.where(mine, 1.0, prob)
    return reach


def _values(game: GameTree, node_sigma: np.ndarray):
    """Node values u (K, N) and child values (K, N, A) for player 0 under the node strategies."""
    plan = game._plan
    u = np.zeros(game.infoset.shape)
    cv = plan.terminal_value.copy()
    for level, inner_nodes, inner_actions, children in plan.up:
        if inner_nodes.size:
            cv[:, inner_nodes, inner_actions] = u[:, children]
        u[:, level] = (node_sigma[:, level] * cv[:, level]).sum(-1)
    return u, cv


def expected_value(game: GameTree, profile) -> float:
    """Expected payoff of the first player when both follow ``profile``.

    Parameters
    ----------
    game : GameTree
    profile : array_like, shape (I, A)

    Returns
    -------
    float
        :math:`\\sum_k` chance(k) times the value of the root in deal k.
    """
    sigma = _check_profile(game, profile)
    u, _ = _values(game, sigma[game.infoset])
    return float(game.chance @ u[:, 0])


@dataclass(frozen=True, eq=False)
class BestResponse:
    """Result of :func:`best_response`.

    Attributes
    ----------
    player : int
    value : float
        The responder's expected payoff (its own sign: the second player's payoff is the
        opposite of the first player's).
    profile : ndarray, shape (I, A)
        The input profile with the responder's information sets replaced by a pure best
        response (lowest action index among ties).
    """

    player: int
    value: float
    profile: np.ndarray


def best_response(game: GameTree, profile, player: int) -> BestResponse:
    """An exact best response of ``player`` to the other player's part of ``profile``.

    Processed deepest node first: at each information set of the responder, the action chosen
    maximizes the sum over the deals of chance times the opponent's reach times the value of the
    child (already computed under the best response below).  With perfect recall, this is the
    best response's choice.

    Parameters
    ----------
    game : GameTree
    profile : array_like, shape (I, A)
    player : {0, 1}
    """
    if player not in (0, 1):
        raise ValueError(f"player must be 0 or 1, got {player!r}")
    sigma = _check_profile(game, profile).copy()
    plan = game._plan
    K, N = game.infoset.shape
    reach = _reaches(game, sigma[game.infoset])[1 - player]                 # opponent's reach (K, N)
    weight = game.chance[:, None] * reach                                   # (K, N)
    s = 1.0 if player == 0 else -1.0
    u = np.zeros((K, N))
    for level in plan.levels[::-1]:
        sub = plan.child_node[level]
        inner = ~plan.is_terminal[level]
        cv = np.where(inner[None], u[:, sub], plan.terminal_value[:, level])  # (K, L, A)
        mine = game.player[level] == player
        if mine.any():
            nodes = level[mine]
            scores = np.zeros((game.n_infosets, game.n_actions))
            np.add.at(scores, game.infoset[:, nodes], s * weight[:, nodes, None] * cv[:, mine])
            sets = np.unique(game.infoset[:, nodes])
            choice = np.argmax(scores[sets], axis=1)
            sigma[sets] = np.eye(game.n_actions)[choice]
        u[:, level] = np.einsum("kna,kna->kn", sigma[game.infoset[:, level]], cv)
    return BestResponse(player=player, value=float(s * (game.chance @ u[:, 0])), profile=sigma)


def exploitability(game: GameTree, profile) -> float:
    """Sum of the two players' best-response gains (often called NashConv).

    :math:`\\max_{\\sigma_0'} u(\\sigma_0', \\sigma_1) - \\min_{\\sigma_1'} u(\\sigma_0, \\sigma_1')`,
    with u the first player's expected payoff; it is nonnegative and 0 exactly at a Nash
    equilibrium.  Half of it is the average gain per player.
    """
    return best_response(game, profile, 0).value + best_response(game, profile, 1).value


# ------------------------------------------------------------------------------ CFR

class _CFRState:
    """Cumulative regrets and strategy sums of a CFR run, advanced one iteration at a time."""

    def __init__(self, game: GameTree, variant: str, rng):
        if variant not in CFR_VARIANTS:
            raise ValueError(f"variant must be one of {CFR_VARIANTS}, got {variant!r}")
        self.game, self.variant = game, variant
        self.rng = None if rng is None else as_generator(rng)
        self.regret = np.zeros((game.n_infosets, game.n_actions))
        self.strategy_sum = np.zeros((game.n_infosets, game.n_actions))
        self.t = 0

    def _update(self, players):
        game, plan = self.game, self.game._plan
        sigma = _rm(self.regret)
        node_sigma = sigma[game.infoset]                                    # (K, N, A)
        reach = _reaches(game, node_sigma)
        u, cv = _values(game, node_sigma)
        if self.rng is None:
            weight = game.chance
        else:  # chance sampling: one deal, weighted by chance / (sampling probability) = 1
            weight = np.zeros_like(game.chance)
            weight[self.rng.choice(game.chance.size, p=game.chance)] = 1.0
        opp = np.where(plan.owner0[None], reach[1], reach[0])               # (K, N) opponent's reach
        own = np.where(plan.owner0[None], reach[0], reach[1])
        gain = plan.sign[None, :, None] * (cv - u[..., None])               # actor's advantage
        inst = plan.member @ (weight[:, None, None] * opp[..., None] * gain).reshape(-1, game.n_actions)
        w_avg = 1.0 if self.variant == "vanilla" else float(self.t + 1)
        active = (weight > 0).astype(float)[:, None]
        own_reach = plan.member @ (active * own).ravel()                    # (I,)
        mask = plan.player_mask[players]
        self.regret += np.where(mask, inst, 0.0)
        if self.variant == "plus":
            np.maximum(self.regret, 0.0, out=self.regret)
        self.strategy_sum += np.where(mask, w_avg * own_reach[:, None] * sigma, 0.0)

    def step(self):
        if self.variant == "vanilla":
            self._update((0, 1))
        else:  # CFR+ alternates: the second player responds to the first player's new regrets
            self._update((0,))
            self._update((1,))
        self.t += 1

    def average(self) -> np.ndarray:
        total = self.strategy_sum.sum(-1, keepdims=True)
        uniform = np.full_like(self.strategy_sum, 1.0 / self.game.n_actions)
        return np.where(total > 0, self.strategy_sum / np.where(total > 0, total, 1.0), uniform)


def cfr(game: GameTree, iterations: int, rng=None, variant: str = "vanilla") -> np.ndarray:
    """Counterfactual regret minimization; returns the average strategy profile (Chapter 15).

    At each iteration the current strategy is the regret-matching law of the cumulative
    counterfactual regrets at every information set.  The counterfactual value of an action at
    a node is the value of its child weighted by the probability that chance and the opponent
    lead there; summed over the nodes (deals) of an information set, its excess over the value
    of the current strategy is the instantaneous regret.  The average strategy weights each
    iteration's law by the owner's own probability of reaching the information set, and
    converges to a Nash equilibrium (exploitability :math:`O(1/\\sqrt{T})` for vanilla CFR).

    Parameters
    ----------
    game : GameTree
    iterations : int
    rng : numpy.random.Generator or int, optional
        ``None``: every deal is visited at every iteration (deterministic).  Otherwise one deal
        is drawn at each iteration (chance-sampling Monte Carlo CFR).
    variant : {"vanilla", "plus"}
        ``"vanilla"``: simultaneous updates, uniform averaging.  ``"plus"`` (CFR+): regrets
        floored at 0 after each update, alternating updates of the two players, average weighted
        by the iteration number; much faster convergence in practice.

    Returns
    -------
    ndarray, shape (I, A)
        The average strategy profile.
    """
    T = _check_iterations(iterations)
    state = _CFRState(game, variant, rng)
    for _ in range(T):
        state.step()
    return state.average()


@dataclass(frozen=True, eq=False)
class CFRCurve:
    """Result of :func:`cfr_curve`.

    Attributes
    ----------
    iterations : ndarray of int, shape (C,)
        The checkpoints.
    exploitability : ndarray, shape (C,)
        Exploitability of the average profile at each checkpoint.
    value : ndarray, shape (C,)
        First player's expected payoff of the average profile at each checkpoint.
    profile : ndarray, shape (I, A)
        The average profile at the last checkpoint.
    """

    iterations: np.ndarray
    exploitability: np.ndarray
    value: np.ndarray
    profile: np.ndarray


def cfr_curve(game: GameTree, checkpoints, rng=None, variant: str = "vanilla") -> CFRCurve:
    """One CFR run, with the average profile evaluated after each number of iterations in ``checkpoints``.

    Parameters
    ----------
    game : GameTree
    checkpoints : sequence of int
        Strictly increasing positive iteration counts.
    rng, variant
        As in :func:`cfr`.
    """
    marks = np.asarray(checkpoints)
    if marks.ndim != 1 or marks.size == 0 or not np.issubdtype(marks.dtype, np.integer) or marks[0] < 1 \
            or np.any(np.diff(marks) <= 0):
        raise ValueError("checkpoints must be a non-empty strictly increasing sequence of positive integers")
    state = _CFRState(game, variant, rng)
    expl, vals = np.empty(marks.size), np.empty(marks.size)
    for c, mark in enumerate(marks):
        while state.t < mark:
            state.step()
        avg = state.average()
        expl[c] = exploitability(game, avg)
        vals[c] = expected_value(game, avg)
    return CFRCurve(iterations=marks.astype(np.int64), exploitability=expl, value=vals, profile=state.average())
