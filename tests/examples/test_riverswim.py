"""Riverswim (Example 1.5): the kernel as described in words, and values by independent recursions."""

from __future__ import annotations

import numpy as np
import pytest

from course.dp import backward_induction, evaluate
from course.examples.riverswim import LEFT, RIGHT, riverswim


def _moves(s, a, N, p, q):
    """Transitions (next state, probability) read off the text of Example 1.5, merged by hand."""
    if a == "L":
        return [(max(s - 1, 0), 1.0)]
    out = {}
    for s2, prob in [(min(s + 1, N), p), (s, q), (max(s - 1, 0), 1.0 - p - q)]:
        out[s2] = out.get(s2, 0.0) + prob
    return list(out.items())


def _hand_values(N, p, q, H, left_reward, staying_pays=True):
    """Backward recursion with plain loops over states and the two named actions."""
    V = [0.0] * (N + 1)
    table = []
    for _ in range(H):
        new = []
        for s in range(N + 1):
            best = -np.inf
            for a in ("L", "R"):
                total = 0.0
                for s2, prob in _moves(s, a, N, p, q):
                    reward = 1.0 if s2 == N and (staying_pays or s != N) else 0.0
                    if s == 0 and a == "L":
                        reward += left_reward
                    total += prob * (reward + V[s2])
                best = max(best, total)
            new.append(best)
        V = new
        table.append(V)
    return np.array(table[::-1])          # row t = value with H - t steps left


@pytest.mark.parametrize("N,p,q", [(1, 0.3, 0.6), (3, 0.3, 0.6), (4, 0.05, 0.6), (5, 0.4, 0.0), (2, 1.0, 0.0)])
def test_rows_are_stochastic_and_match_the_text(N, p, q):
    mdp = riverswim(N, p, q, H=4)
    P = np.asarray(mdp.P[0])
    np.testing.assert_allclose(P.sum(-1), 1.0, atol=1e-12)
    assert np.all(P >= 0)
    for s in range(N + 1):
        for a, name in [(LEFT, "L"), (RIGHT, "R")]:
            expected = np.zeros(N + 1)
            for s2, prob in _moves(s, name, N, p, q):
                expected[s2] += prob
            np.testing.assert_allclose(P[s, a], expected, atol=1e-15)
    assert P[0, RIGHT, 0] == pytest.approx(1 - p)
    assert P[N, RIGHT, N] == pytest.approx(p + q)
    assert mdp.state_names == tuple(str(i) for i in range(N + 1))
    assert mdp.action_names == ("L", "R")
    assert mdp.mu[0] == 1.0


@pytest.mark.parametrize("N,p,q,H,left", [(1, 0.3, 0.6, 3, 0.0), (2, 0.35, 0.6, 6, 0.0),
                                          (3, 0.3, 0.6, 8, 0.05), (3, 0.1, 0.7, 10, 0.2)])
@pytest.mark.parametrize("staying", [True, False])
def test_optimal_values_equal_a_hand_recursion(N, p, q, H, left, staying):
    mdp = riverswim(N, p, q, H, left_reward=left, reward_when_staying=staying)
    sol = backward_induction(mdp)
    np.testing.assert_allclose(sol.V[:H], _hand_values(N, p, q, H, left, staying), atol=1e-12)
    assert sol.value == pytest.approx(sol.V[0, 0])


@pytest.mark.parametrize("N,p,q", [(1, 0.3, 0.5), (3, 0.3, 0.6), (6, 0.5, 0.2)])
def test_reaching_the_far_bank_in_exactly_N_steps(N, p, q):
    # With H < N the far state cannot be reached; with H = N the only way is N successes in a row.
    if N > 1:
        assert backward_induction(riverswim(N, p, q, H=N - 1)).value == 0.0
    assert backward_induction(riverswim(N, p, q, H=N)).value == pytest.approx(p ** N, rel=1e-12)
    always_right = np.full((N, N + 1), RIGHT)
    assert evaluate(riverswim(N, p, q, H=N), always_right)[0, 0] == pytest.approx(p ** N, rel=1e-12)


@pytest.mark.parametrize("p,q", [(0.3, 0.6), (0.5, 0.1)])
def test_two_steps_by_hand(p, q):
    # N = 1, H = 2 from state 0: swim right twice (swimming left never pays).
    # Staying in N pays: p * (1 + (p + q)) + (1 - p) * p = p (2 + q).
    assert backward_induction(riverswim(1, p, q, 2)).value == pytest.approx(p * (2 + q))
    # Only entering N pays: p * 1 + (1 - p) * p = p (2 - p).
    assert backward_induction(riverswim(1, p, q, 2, reward_when_staying=False)).value == pytest.approx(p * (2 - p))


def test_left_reward_tempts_to_stay_left():
    # A large left reward makes L optimal in state 0 at every time; with none, R is optimal there
    # as soon as the far bank can be reached before the horizon.
    N, p, q, H = 3, 0.3, 0.6, 12
    assert np.all(backward_induction(riverswim(N, p, q, H, left_reward=1.0)).policy[:, 0] == LEFT)
    policy = backward_induction(riverswim(N, p, q, H)).policy
    assert np.all(policy[: H - N + 1, 0] == RIGHT)
    assert backward_induction(riverswim(N, p, q, H, left_reward=1.0)).value == pytest.approx(H)


@pytest.mark.parametrize("kwargs", [dict(N=0, p=0.3, q=0.6, H=3), dict(N=2, p=0.6, q=0.6, H=3),
                                    dict(N=2, p=-0.1, q=0.6, H=3), dict(N=2, p=0.3, q=0.6, H=0),
                                    dict(N=2, p=0.3, q=0.6, H=3, left_reward=np.nan),
                                    dict(N=2, p=0.3, q=0.6, H=3, initial_state=3)])
def test_bad_parameters_are_rejected(kwargs):
    with pytest.raises(ValueError):
        riverswim(**kwargs)


@pytest.mark.parametrize("args, kw", [((5, 0.3, 0.6, 12), {}), ((3, 0.5, 0.5, 4), dict(left_reward=1.0)),
                                      ((1, 0.5, 0.5, 2), dict(reward_when_staying=False)),
                                      ((4, 0.2, 0.0, 3), dict(left_reward=0.5, reward_when_staying=False))])
def test_sparse_form_is_the_same_model(args, kw):
    from course import backward_induction, return_distribution

    dense, sparse = riverswim(*args, **kw, sparse=False), riverswim(*args, **kw, sparse=True)
    assert sparse.is_sparse and not dense.is_sparse
    support = dense.P > 0
    np.testing.assert_array_equal(sparse.P, dense.P)
    np.testing.assert_array_equal(np.where(support, sparse.r, 0), np.where(support, dense.r, 0))
    np.testing.assert_allclose(sparse.expected_reward, dense.expected_reward, rtol=0, atol=1e-15)
    a, b = backward_induction(dense), backward_induction(sparse)
    np.testing.assert_allclose(b.V, a.V, rtol=0, atol=1e-12)
    assert return_distribution(sparse, a.policy).allclose(return_distribution(dense, a.policy))
    assert riverswim(500, 0.3, 0.6, 2).is_sparse and not riverswim(5, 0.3, 0.6, 2).is_sparse


@pytest.mark.parametrize("N,p,q,H", [(1, 0.3, 0.6, 6), (3, 0.35, 0.6, 12), (5, 0.35, 0.6, 20), (4, 0.6, 0.1, 9)])
def test_the_two_reward_conventions(N, p, q, H):
    # What session H07 says about the kit's convention against the book's literal one.
    kit, book = riverswim(N, p, q, H), riverswim(N, p, q, H, reward_when_staying=False)
    np.testing.assert_array_equal(kit.P, book.P)
    # every step that starts below N pays the same: they agree up to the first arrival in N
    np.testing.assert_array_equal(np.asarray(kit.r[0])[:N], np.asarray(book.r[0])[:N])
    # with the book's reward, in N with at least two decisions left, stepping back is strictly better
    sol = backward_induction(book)
    assert np.all(sol.Q[: H - 1, N, LEFT] > sol.Q[: H - 1, N, RIGHT])
    # with the kit's, holding on is strictly better there
    assert np.all(backward_induction(kit).policy[:, N] == RIGHT)
    assert sol.value < backward_induction(kit).value
