"""Sparse kernels (FiniteMDP.from_successors): the same model, the same results (Definition 1.10).

Every algorithm that takes a FiniteMDP is run on the dense and the sparse storage of random
MDPs; results must agree (exactly where the computation is the same, within rounding where
sums are taken in another order).  Also: the successor-list constructor and its errors, the
dense views of a sparse MDP and their size limit, the memory options of simulate and
backward_induction, the certified Wasserstein-1 bound of the atom budget of
return_distribution, and the atom budget of the threshold and CVaR planners.
"""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings, strategies as st

import course.kernels
from bruteforce import random_mdp
from course import (FiniteMDP, backward_induction, evaluate, moments, exponential_moments,
                    occupation_measures, return_distribution, simulate, state_marginals)
from course.laws import ApproximateLaw, log_exponential_moments, return_distribution_table

FAST = settings(max_examples=25, deadline=None)


@st.composite
def dense_and_sparse(draw, max_S=5, max_H=4):
    seed = draw(st.integers(0, 2 ** 31 - 1))
    S, A, H = draw(st.integers(1, max_S)), draw(st.integers(1, 3)), draw(st.integers(1, max_H))
    flags = [draw(st.booleans()) for _ in range(4)]
    rng = np.random.default_rng(seed)
    mdp = random_mdp(rng, S, A, H, integer_rewards=flags[0], stationary=flags[1],
                     reward_on_next=flags[2], masked=flags[3] and A > 1)
    policy = rng.integers(0, A, (H, S))
    allowed = np.asarray(mdp.allowed)
    ok = np.take_along_axis(allowed, policy[..., None], axis=2)[..., 0]
    policy = np.where(ok, policy, np.argmax(allowed, axis=2))
    return mdp, mdp.to_sparse(), policy, rng


@FAST
@given(dense_and_sparse())
def test_same_model_entry_for_entry(case):
    dense, sparse, _, _ = case
    assert sparse.is_sparse and not dense.is_sparse
    np.testing.assert_array_equal(sparse.P, dense.P)
    support = dense.P > 0
    np.testing.assert_array_equal(np.where(support, sparse.r, 0), np.where(support, dense.r, 0))
    np.testing.assert_allclose(sparse.expected_reward, dense.expected_reward, rtol=1e-12, atol=1e-12)
    assert sparse.reward_depends_on_next_state == dense.reward_depends_on_next_state
    assert sparse.stationary == dense.stationary
    back = sparse.to_dense()
    np.testing.assert_array_equal(back.P, dense.P)
    np.testing.assert_allclose(back.expected_reward, dense.expected_reward, rtol=1e-12, atol=1e-12)


@pytest.mark.parametrize("stationary_kernel", [True, False])
def test_round_trips_with_ambiguous_shapes(stationary_kernel):
    # H = S = A = K = 2: an (H, S, A) reward has the shape of an (S, A, S) or (S, A, K) one
    rng = np.random.default_rng(14)
    P = rng.random((2, 2, 2))
    P /= P.sum(-1, keepdims=True)
    r = rng.random((2, 2, 2))
    dense = (FiniteMDP(P, r, [0.5, 0.5], horizon=2) if stationary_kernel
             else FiniteMDP(np.broadcast_to(P, (2, 2, 2, 2)), r, [0.5, 0.5]))
    sparse = dense.to_sparse()
    for other in (sparse, sparse.to_dense()):
        assert other.reward_depends_on_next_state == dense.reward_depends_on_next_state
        np.testing.assert_allclose(other.expected_reward, dense.expected_reward, rtol=1e-12)
        np.testing.assert_allclose(backward_induction(other).V, backward_induction(dense).V, rtol=1e-12)


@FAST
@given(dense_and_sparse())
def test_dynamic_programming_agrees(case):
    dense, sparse, policy, _ = case
    np.testing.assert_allclose(evaluate(sparse, policy), evaluate(dense, policy), rtol=1e-12, atol=1e-12)
    a, b = backward_induction(dense), backward_induction(sparse)
    np.testing.assert_allclose(b.V, a.V, rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(b.Q, a.Q, rtol=1e-12, atol=1e-12)
    # tied actions may be broken differently only within the tie tolerance: same values either way
    np.testing.assert_allclose(evaluate(dense, b.policy), a.V, rtol=1e-9, atol=1e-9)
    np.testing.assert_allclose(state_marginals(sparse, policy), state_marginals(dense, policy), atol=1e-14)
    np.testing.assert_allclose(occupation_measures(sparse, policy), occupation_measures(dense, policy),
                               atol=1e-14)
    c = backward_induction(sparse, keep_q=False)
    assert c.Q is None
    np.testing.assert_array_equal(c.V, b.V)
    np.testing.assert_array_equal(c.policy, b.policy)


@FAST
@given(dense_and_sparse())
def test_simulation_draws_the_same_trajectories(case):
    dense, sparse, policy, rng = case
    seed = int(rng.integers(1 << 30))
    a, b = simulate(dense, policy, 200, seed), simulate(sparse, policy, 200, seed)
    np.testing.assert_array_equal(a.states, b.states)
    np.testing.assert_array_equal(a.actions, b.actions)
    np.testing.assert_allclose(a.rewards, b.rewards, rtol=1e-15, atol=0)
    c = simulate(sparse, policy, 200, seed, compact=True)
    assert c.states.dtype == np.int16 and c.actions.dtype == np.int16
    np.testing.assert_array_equal(c.states, a.states)
    d = simulate(sparse, policy, 200, seed, returns_only=True)
    assert d.states is None and d.rewards is None
    np.testing.assert_array_equal(d.returns, b.returns)


@FAST
@given(dense_and_sparse())
def test_return_laws_and_moments_agree(case):
    dense, sparse, policy, _ = case
    assert return_distribution(sparse, policy).allclose(return_distribution(dense, policy), atol=1e-9)
    s1, p1 = return_distribution_table(dense, policy)
    s2, p2 = return_distribution_table(sparse, policy)
    np.testing.assert_allclose(s2, s1, rtol=1e-9, atol=1e-9)
    np.testing.assert_allclose(p2, p1, atol=1e-12)
    np.testing.assert_allclose(moments(sparse, policy, 3), moments(dense, policy, 3), rtol=1e-10, atol=1e-10)
    for beta in (-2.0, 0.5):
        np.testing.assert_allclose(exponential_moments(sparse, policy, beta),
                                   exponential_moments(dense, policy, beta), rtol=1e-12)
        np.testing.assert_allclose(log_exponential_moments(sparse, policy, beta),
                                   log_exponential_moments(dense, policy, beta), rtol=1e-12, atol=1e-12)


@settings(max_examples=10, deadline=None)
@given(dense_and_sparse(max_S=3, max_H=3))
def test_risk_planning_agrees(case):
    from course.memory_planning import optimize_cvar, optimize_threshold
    from course.risk_planning import entropic_backward_induction, entropic_evaluate, entropic_front

    dense, sparse, policy, _ = case
    a, b = entropic_backward_induction(dense, -1.0), entropic_backward_induction(sparse, -1.0)
    np.testing.assert_allclose(b.V, a.V, rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(entropic_evaluate(sparse, policy, 2.0), entropic_evaluate(dense, policy, 2.0),
                               rtol=1e-12, atol=1e-12)
    fa, fb = entropic_front(dense, -2.0, 2.0), entropic_front(sparse, -2.0, 2.0)
    assert [p.value_low for p in fb] == pytest.approx([p.value_low for p in fa], rel=1e-9, abs=1e-9)
    u = float(backward_induction(dense).value)
    assert optimize_threshold(sparse, u).value == pytest.approx(optimize_threshold(dense, u).value, abs=1e-12)
    assert optimize_cvar(sparse, 0.5).value == pytest.approx(optimize_cvar(dense, 0.5).value, rel=1e-12, abs=1e-12)


@settings(max_examples=15, deadline=None)
@given(dense_and_sparse(max_S=4, max_H=4), st.integers(1, 30))
def test_risk_planning_within_an_atom_budget_agrees(case, K):
    from course.memory_planning import optimize_cvar, optimize_threshold

    dense, sparse, _, _ = case
    u = float(backward_induction(dense).value)
    a, b = optimize_threshold(dense, u, max_atoms=K), optimize_threshold(sparse, u, max_atoms=K)
    # the same candidate sums, hence the same kept sums, merges and bound
    assert b.threshold_shift == a.threshold_shift
    for x, y in zip(a.sums, b.sums):
        np.testing.assert_array_equal(y, x)
    assert b.value == pytest.approx(a.value, abs=1e-12)
    for x, y in zip(a.V, b.V):
        np.testing.assert_allclose(y, x, atol=1e-12)
    c, d = optimize_cvar(dense, 0.3, max_atoms=K), optimize_cvar(sparse, 0.3, max_atoms=K)
    assert d.error_bound == c.error_bound
    assert d.value == pytest.approx(c.value, rel=1e-12, abs=1e-12)
    np.testing.assert_allclose(d.objective, c.objective, rtol=1e-12, atol=1e-12)
    # the policies of both act alike on the same trajectories
    seed = int(K)
    assert np.array_equal(simulate(dense, a.policy, 50, seed).actions, simulate(sparse, b.policy, 50, seed).actions)


def test_learning_algorithms_draw_the_same_samples():
    from course.montecarlo import likelihood_ratio_second_moments
    from course.td import q_learning, td0

    rng = np.random.default_rng(3)
    dense = random_mdp(rng, 4, 2, 3, stationary=True)
    sparse = dense.to_sparse()
    policy = rng.integers(0, 2, (3, 4))
    a, b = td0(dense, policy, 30, 7), td0(sparse, policy, 30, 7)
    np.testing.assert_allclose(np.asarray(b.V), np.asarray(a.V), atol=1e-12)
    a, b = q_learning(dense, 30, 7), q_learning(sparse, 30, 7)
    np.testing.assert_allclose(np.asarray(b.Q), np.asarray(a.Q), atol=1e-12)
    uniform = np.full((3, 4, 2), 0.5)
    np.testing.assert_allclose(likelihood_ratio_second_moments(sparse, policy, uniform),
                               likelihood_ratio_second_moments(dense, policy, uniform), atol=1e-12)


# ------------------------------------------------------------------ the constructor

def test_from_successors_normalizes_padding_repeats_and_order():
    # row (0, 0): 2 twice (added), padding with -1; row (1, 0): unsorted
    next_states = np.array([[[2, 0, 2, -1]], [[2, 1, 0, 0]], [[2, 2, 2, 2]]])
    probs = np.array([[[0.25, 0.5, 0.25, 0.0]], [[0.1, 0.2, 0.7, 0.0]], [[1.0, 0, 0, 0]]])
    r = np.array([[[1.0, 0.0, 1.0, 9.0]], [[3.0, 2.0, 1.0, 1.0]], [[0.0, 0, 0, 0]]])
    mdp = FiniteMDP.from_successors(next_states, probs, r, [1.0, 0, 0], horizon=2)
    P = np.array([[[0.5, 0.0, 0.5]], [[0.7, 0.2, 0.1]], [[0.0, 0.0, 1.0]]])
    np.testing.assert_array_equal(mdp.P[1], P)
    assert mdp.r[0, 1, 0, 2] == 3.0 and mdp.r[0, 0, 0, 2] == 1.0
    succ, prob = mdp.successors(0)
    assert succ.shape == (3, 1, 3) and prob[2, 0, 1] == 0.0 and list(succ[1, 0]) == [0, 1, 2]
    dense = FiniteMDP(P, np.where(P > 0, mdp.r[0], 0), [1.0, 0, 0], horizon=2)
    np.testing.assert_allclose(mdp.expected_reward, dense.expected_reward)
    # a canonical input is kept as a view, not copied
    canon_succ, canon_prob = np.array(succ, dtype=np.intp), np.array(prob)
    canon = FiniteMDP.from_successors(canon_succ, canon_prob, np.ones((3, 1)), [1.0, 0, 0], horizon=5)
    assert np.shares_memory(canon.successors(3)[0], canon_succ)
    assert np.shares_memory(canon.successors(3)[1], canon_prob)
    assert canon.kernel_nbytes == canon_succ.nbytes + canon_prob.nbytes
    longer = mdp.replace(horizon=4)
    assert longer.is_sparse and longer.horizon == 4
    np.testing.assert_array_equal(longer.P[3], mdp.P[0])


def test_from_successors_errors_name_the_problem():
    ns, p = np.zeros((2, 1, 2), dtype=int), np.array([[[0.5, 0.5]], [[1.0, 0.0]]])
    with pytest.raises(ValueError, match="need horizon"):
        FiniteMDP.from_successors(ns, p, np.zeros((2, 1)), [1.0, 0])
    with pytest.raises(ValueError, match="sums to"):
        FiniteMDP.from_successors(ns, p * 0.9, np.zeros((2, 1)), [1.0, 0], horizon=2)
    with pytest.raises(ValueError, match="is not a state"):
        FiniteMDP.from_successors(ns + 5, p, np.zeros((2, 1)), [1.0, 0], horizon=2)
    with pytest.raises(ValueError, match="different rewards"):
        FiniteMDP.from_successors(ns, p, np.array([[[0.0, 1.0]], [[0.0, 0.0]]]), [1.0, 0], horizon=2)
    with pytest.raises(ValueError, match="integer array"):
        FiniteMDP.from_successors(ns.astype(float), p, np.zeros((2, 1)), [1.0, 0], horizon=2)
    with pytest.raises(ValueError, match="same shape"):
        FiniteMDP.from_successors(ns[..., :1], p, np.zeros((2, 1)), [1.0, 0], horizon=2)


def test_dense_view_of_a_big_sparse_mdp_is_refused(monkeypatch):
    S = 50
    ns = np.stack([np.arange(S), (np.arange(S) + 1) % S], axis=-1)[:, None, :]
    mdp = FiniteMDP.from_successors(ns, np.full((S, 1, 2), 0.5), np.ones((S, 1)), np.full(S, 1 / S), horizon=3)
    monkeypatch.setattr(course.kernels, "DENSE_LIMIT_BYTES", 1000)
    with pytest.raises(ValueError, match=r"mdp.successors\(t\).*mdp.expect\(t, V\)"):
        mdp.P
    assert mdp.r.shape == (3, S, 1, S)  # a reward on (s, a) is a broadcast view: always available
    assert backward_induction(mdp).value == pytest.approx(3.0)


def test_big_dense_inputs_are_viewed_not_copied(monkeypatch):
    import course.mdp

    rng = np.random.default_rng(0)
    P = rng.random((6, 2, 6))
    P /= P.sum(-1, keepdims=True)
    monkeypatch.setattr(course.mdp, "COPY_LIMIT_BYTES", 100)
    mdp = FiniteMDP(P, rng.random((6, 2)), np.full(6, 1 / 6), horizon=3)
    assert np.shares_memory(mdp.P, P) and not mdp.P.flags.writeable
    assert not np.shares_memory(FiniteMDP(P, rng.random((6, 2)), np.full(6, 1 / 6), horizon=3,
                                          copy=True).P, P)


# ------------------------------------------------------------------ the atom budget

@pytest.mark.parametrize("seed", range(8))
@pytest.mark.parametrize("sparse", [False, True])
def test_atom_budget_bound_is_certified_and_not_loose(seed, sparse):
    rng = np.random.default_rng(seed)
    H = 6
    mdp = random_mdp(rng, 4, 2, H, integer_rewards=False, stationary=seed % 2 == 0,
                     reward_on_next=seed % 3 != 0)
    if sparse:
        mdp = mdp.to_sparse()
    policy = rng.random((H, 4, 2))
    policy /= policy.sum(-1, keepdims=True)
    exact = return_distribution(mdp, policy)
    for K in (8, 30, 100):
        approx = return_distribution(mdp, policy, max_atoms=K)
        assert isinstance(approx, ApproximateLaw) and len(approx.atoms) <= K
        true = approx.wasserstein1(exact)
        assert true <= approx.w1_bound * (1 + 1e-9) + 1e-12
        if len(exact.atoms) > 2 * K:
            assert approx.w1_bound <= 6 * true
    support, probs, bound = return_distribution_table(mdp, policy, max_atoms=10)
    assert support.size <= 10 and bound.shape == (4,)
    for s in range(4):
        row = return_distribution(mdp, policy, state=s)
        assert return_distribution(mdp, policy, state=s, max_atoms=10).wasserstein1(row) <= bound[s] + 1e-12


def test_atom_budget_is_exact_when_it_is_not_needed():
    rng = np.random.default_rng(1)
    mdp = random_mdp(rng, 3, 2, 4, integer_rewards=True)
    policy = rng.integers(0, 2, (4, 3))
    exact = return_distribution(mdp, policy)
    approx = return_distribution(mdp, policy, max_atoms=1000)
    assert approx.w1_bound <= 1e-12 and approx.allclose(exact)
    with pytest.raises(ValueError, match="max_atoms"):
        return_distribution(mdp, policy, max_atoms=0)
    with pytest.raises(ValueError, match="not both"):
        return_distribution(mdp, policy, max_atoms=5, grid=np.arange(5.0))
    import pickle

    again = pickle.loads(pickle.dumps(approx))
    assert again == approx and again.w1_bound == approx.w1_bound
    assert type(approx.shift(1.0)) is not ApproximateLaw


# ------------------------------------------------------------------ the other algorithms

def _same(a, b, rtol=1e-10):
    """Recursive comparison of results (arrays, numbers, dataclasses, tuples, laws)."""
    import dataclasses

    if dataclasses.is_dataclass(a):
        for f in dataclasses.fields(a):
            _same(getattr(a, f.name), getattr(b, f.name), rtol)
    elif isinstance(a, (list, tuple)):
        assert len(a) == len(b)
        for x, y in zip(a, b):
            _same(x, y, rtol)
    elif isinstance(a, (np.ndarray, float, int, np.floating, np.integer)):
        np.testing.assert_allclose(np.asarray(b, dtype=float), np.asarray(a, dtype=float), rtol=rtol, atol=rtol)
    elif a is None or isinstance(a, str):
        assert a == b
    else:  # a result of a kind not compared here must not pass unchecked
        raise AssertionError(f"_same cannot compare a {type(a).__name__}")


def test_other_algorithms_give_the_same_results_on_the_sparse_form():
    from course import average_reward, discounted, exploration, policy_gradient, regularized
    from course.approximation import fitted_backward_induction, one_hot_features

    rng = np.random.default_rng(11)
    S, A, H = 4, 2, 3
    dense = random_mdp(rng, S, A, H, stationary=True, reward_on_next=False)
    sparse = dense.to_sparse()
    policy = rng.integers(0, A, (H, S))
    theta = rng.normal(size=(H, S, A))
    runs = [
        lambda m: discounted.value_iteration(m, 0.9),
        lambda m: discounted.policy_evaluation(m, policy[0], 0.9),
        lambda m: average_reward.average_reward_of(m, policy[0]),
        lambda m: policy_gradient.exact_gradient(m, theta),
        lambda m: policy_gradient.policy_cvar(m, theta, 0.3),
        lambda m: policy_gradient.exact_cvar_gradient(m, theta, 0.3),
        lambda m: policy_gradient.expected_utility_gradient(m, theta, np.exp),
        lambda m: regularized.soft_backward_induction(m, 0.5),
        lambda m: regularized.regularized_value(m, policy, 0.5),
        lambda m: fitted_backward_induction(m, one_hot_features(S)),
        lambda m: fitted_backward_induction(m, one_hot_features(S), n_samples=5, rng=3),
        lambda m: exploration.evaluate_batch(m, np.stack([policy, policy[::-1]])),
    ]
    for run in runs:
        _same(run(dense), run(sparse))


def test_gym_interop_on_the_sparse_form():
    pytest.importorskip("gymnasium")
    from course.gym import as_env, toy_text_table

    rng = np.random.default_rng(12)
    dense = random_mdp(rng, 3, 2, 4, stationary=True)
    sparse = dense.to_sparse()
    table_d, table_s = toy_text_table(dense), toy_text_table(sparse)
    for s in table_d:
        for a in table_d[s]:
            assert [x[1] for x in table_s[s][a]] == [x[1] for x in table_d[s][a]]
            np.testing.assert_allclose([x[0] for x in table_s[s][a]], [x[0] for x in table_d[s][a]])
    env_d, env_s = as_env(dense), as_env(sparse)
    env_d.reset(seed=5), env_s.reset(seed=5)
    for a in [0, 1, 1, 0]:
        assert env_d.step(a)[:3] == env_s.step(a)[:3]


def test_stationary_lists_with_rewards_that_depend_on_time():
    rng = np.random.default_rng(13)
    S, A, K, H = 4, 2, 3, 5
    succ = rng.integers(0, S, (S, A, K))
    probs = rng.random((S, A, K))
    probs /= probs.sum(-1, keepdims=True)
    r = np.stack([rng.random(S)[succ] for _ in range(H)])      # a function of (t, s2)
    sparse = FiniteMDP.from_successors(succ, probs, r, np.full(S, 0.25), horizon=H)
    assert sparse.stationary and sparse.reward_depends_on_next_state
    dense = sparse.to_dense()
    for t in range(H):
        P = np.zeros((S, A, S))
        R = np.zeros((S, A, S))
        for s in range(S):
            for a in range(A):
                for k in range(K):
                    P[s, a, succ[s, a, k]] += probs[s, a, k]
                    R[s, a, succ[s, a, k]] = r[t, s, a, k]
        np.testing.assert_allclose(dense.P[t], P, atol=1e-15)
        np.testing.assert_array_equal(np.where(P > 0, sparse.r[t], 0), np.where(P > 0, R, 0))
        np.testing.assert_allclose(sparse.expected_reward[t], (P * R).sum(-1), atol=1e-14)
    policy = rng.integers(0, A, (H, S))
    assert return_distribution(sparse, policy).allclose(return_distribution(dense, policy))
    a, b = simulate(dense, policy, 100, 4), simulate(sparse, policy, 100, 4)
    np.testing.assert_array_equal(a.states, b.states)
    np.testing.assert_allclose(a.rewards, b.rewards, rtol=1e-15)


def test_the_rank_by_rank_expectation_of_big_kernels_agrees(monkeypatch):
    rng = np.random.default_rng(15)
    dense = random_mdp(rng, 5, 3, 4, stationary=True)
    sparse = dense.to_sparse()
    expected = backward_induction(dense)
    monkeypatch.setattr(course.kernels, "K_MAJOR_FROM", 1)
    V = rng.random(5)
    np.testing.assert_allclose(sparse.expect(0, V), dense.expect(0, V), rtol=1e-14)
    got = backward_induction(sparse)
    np.testing.assert_allclose(got.V, expected.V, rtol=1e-12)
    np.testing.assert_allclose(got.Q, expected.Q, rtol=1e-12)
    np.testing.assert_allclose(backward_induction(sparse, keep_q=False).V, expected.V, rtol=1e-12)
