"""FiniteMDP: shapes, stationary storage, and validation messages (Definition 1.10)."""

import numpy as np
import pytest

from course.mdp import FiniteMDP


def stochastic(rng, *shape):
    P = rng.random(shape)
    return P / P.sum(-1, keepdims=True)


def test_stationary_input_is_a_view_not_h_copies():
    rng = np.random.default_rng(0)
    P = stochastic(rng, 5, 2, 5)
    mdp = FiniteMDP(P, rng.random((5, 2)), np.full(5, 0.2), horizon=100)
    assert mdp.P.shape == (100, 5, 2, 5) and mdp.stationary
    assert mdp.P.strides[0] == 0  # no H copies in memory
    assert all(mdp.P[t].flags.c_contiguous for t in (0, 57, 99))
    np.testing.assert_array_equal(mdp.P[42], P)


def test_model_is_isolated_from_later_edits_of_the_inputs():
    rng = np.random.default_rng(1)
    P, r = stochastic(rng, 3, 2, 3), rng.random((3, 2))
    mdp = FiniteMDP(P, r, np.array([1.0, 0, 0]), horizon=4)
    P[0, 0] = [1, 0, 0]
    r[0, 0] = 99.0
    assert mdp.P[0, 0, 0, 1] > 0 and mdp.r[0, 0, 0, 0] != 99.0
    with pytest.raises(ValueError):
        mdp.P[0, 0, 0, 0] = 1.0  # read-only


@pytest.mark.parametrize("reward_shape", ["SA", "HSA", "SAS", "HSAS"])
def test_expected_reward_matches_definition(reward_shape):
    rng = np.random.default_rng(2)
    H, S, A = 3, 4, 2
    P = stochastic(rng, H, S, A, S)
    full = rng.random((H, S, A, S))
    r = {"SA": full[0, :, :, 0], "HSA": full[..., 0], "SAS": full[0], "HSAS": full}[reward_shape]
    mdp = FiniteMDP(P, r, np.full(S, 1 / S))
    r4 = np.broadcast_to(r if r.ndim == 4 else (r[None] if r.shape == (S, A, S) else
                         (r[..., None] if r.ndim == 3 else r[None, ..., None])), (H, S, A, S))
    np.testing.assert_allclose(mdp.r, r4)
    # r_t(s, a) = sum_s2 P_t(s2 | s, a) r_t(s, a, s2), Definition 1.10
    expected = np.array([[[P[t, s, a] @ r4[t, s, a] for a in range(A)] for s in range(S)] for t in range(H)])
    np.testing.assert_allclose(mdp.expected_reward, expected)
    assert mdp.reward_depends_on_next_state == (reward_shape in ("SAS", "HSAS"))


def test_stationary_with_time_dependent_reward():
    rng = np.random.default_rng(3)
    P, r = stochastic(rng, 2, 3, 2), rng.random((4, 2, 3))  # (H, S, A) with S != A
    mdp = FiniteMDP(P, r, np.array([0.5, 0.5]), horizon=4)
    np.testing.assert_allclose(mdp.expected_reward, r)


def test_errors_name_the_problem():
    rng = np.random.default_rng(4)
    P = stochastic(rng, 2, 3, 2, 3)
    mu = np.array([1.0, 0, 0])
    bad = P.copy()
    bad[1, 2, 0, 1] += 0.1
    with pytest.raises(ValueError, match=r"row \(t=1, s=2, a=0\) sums to 1\.1"):
        FiniteMDP(bad, np.zeros((3, 2)), mu)
    bad = P.copy()
    bad[0, 1, 1] = [1.5, -0.5, 0]
    with pytest.raises(ValueError, match=r"negative probability -0\.5 at \(t=0, s=1, a=1\)"):
        FiniteMDP(bad, np.zeros((3, 2)), mu)
    bad = P.copy()
    bad[0, 0, 0, 0] = np.nan
    with pytest.raises(ValueError, match="P has a non-finite entry nan at index"):
        FiniteMDP(bad, np.zeros((3, 2)), mu)
    with pytest.raises(ValueError, match=r"P must have shape"):
        FiniteMDP(P[..., :2], np.zeros((3, 2)), mu)
    with pytest.raises(ValueError, match="needs horizon"):
        FiniteMDP(P[0], np.zeros((3, 2)), mu)
    with pytest.raises(ValueError, match="horizon=5 does not match"):
        FiniteMDP(P, np.zeros((3, 2)), mu, horizon=5)
    with pytest.raises(ValueError, match="r must have shape"):
        FiniteMDP(P, np.zeros((2, 3)), mu)
    with pytest.raises(ValueError, match="r has a non-finite entry"):
        FiniteMDP(P, np.full((3, 2), np.inf), mu)
    with pytest.raises(ValueError, match="mu must be a probability vector"):
        FiniteMDP(P, np.zeros((3, 2)), np.array([0.5, 0.2, 0.2]))
    with pytest.raises(ValueError, match=r"mu must have shape \(3,\)"):
        FiniteMDP(P, np.zeros((3, 2)), np.array([1.0]))
    with pytest.raises(ValueError, match="state 1 has no admissible action at t=0"):
        FiniteMDP(P, np.zeros((3, 2)), mu, allowed=np.array([[1, 1], [0, 0], [1, 0]], dtype=bool))
    with pytest.raises(ValueError, match="allowed must be a boolean mask"):
        FiniteMDP(P, np.zeros((3, 2)), mu, allowed=np.ones((3, 2)))
    with pytest.raises(ValueError, match="state_names must have 3 entries"):
        FiniteMDP(P, np.zeros((3, 2)), mu, state_names=["a"])
    with pytest.raises(ValueError, match="must be a numeric array"):
        FiniteMDP("abc", np.zeros((3, 2)), mu)


def test_replace_horizon_and_names():
    rng = np.random.default_rng(5)
    mdp = FiniteMDP(stochastic(rng, 2, 2, 2), rng.random((2, 2, 2)), np.array([1.0, 0]), horizon=3,
                    state_names=["low", "high"], action_names=["wait", "go"])
    longer = mdp.replace(horizon=10)
    assert longer.horizon == 10 and longer.state_names == ("low", "high")
    np.testing.assert_array_equal(longer.r[9], mdp.r[0])
    assert mdp.state_index("high") == 1
    with pytest.raises(ValueError, match="no state named 'mid'"):
        mdp.state_index("mid")
    timedep = FiniteMDP(np.broadcast_to(mdp.P[0], (3, 2, 2, 2)), mdp.r, mdp.mu)
    with pytest.raises(ValueError, match="only a stationary MDP"):
        timedep.replace(horizon=4)
