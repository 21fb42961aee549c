"""Gymnasium interop: FiniteMDP.from_gymnasium and course.gym.as_env, values computed both ways.

Independent truths used here:

* a plain-Python backward induction written directly on Gymnasium's table ``env.unwrapped.P``,
  with Gymnasium's own rule (no reward after a transition flagged ``terminated``), instead of
  the absorbing states of the converted MDP;
* Monte Carlo rollouts in the original environments built by ``gymnasium.make``, so that the
  randomness is Gymnasium's own sampler;
* closed forms: CliffWalking's shortest safe path has 13 steps at reward -1 (Sutton and Barto,
  Example 6.6), and the 4x4 non-slippery FrozenLake has a hole-free path of 6 moves.

Statistical tolerances come from the number n of episodes.  A mean of returns in an interval
of width R is checked with the smaller of Hoeffding's half-width R sqrt(log(4/delta) / (2n)) and
the empirical Bernstein half-width sqrt(2 V_n log(8/delta) / n) + 7 R log(8/delta) / (3 (n-1))
(Maurer and Pontil, 2009, Theorem 4), each at level delta/2; a law is checked with the
Dvoretzky-Kiefer-Wolfowitz inequality in Massart's form, sup |F_n - F| <= sqrt(log(2/delta) / (2n)).
delta = 1e-6, and the seeds are fixed.
"""

import copy
import importlib
import math
import sys
import warnings
from types import SimpleNamespace

import gymnasium
import numpy as np
import pytest
from gymnasium.envs.toy_text import cliffwalking, frozen_lake
from gymnasium.error import ResetNeeded
from gymnasium.utils.env_checker import check_env

from bruteforce import random_mdp, random_policy
from course.dp import backward_induction, evaluate
from course.examples.riverswim import riverswim
from course.gym import MDPEnv, as_env
from course.laws import return_distribution
from course.mdp import FiniteMDP
from course.simulate import next_states

DELTA = 1e-6


# ------------------------------------------------------------------------ independent references

def gymnasium_values(table, S: int, A: int, H: int):
    """Plain backward induction on Gymnasium's table and Gymnasium's termination rule.

    ``V[t][s]`` is the best expected reward of an episode started in ``s`` with ``H - t`` steps
    left, where a transition flagged ``terminated`` ends the episode (no reward afterwards).
    """
    V = [[0.0] * S for _ in range(H + 1)]
    for t in range(H - 1, -1, -1):
        for s in range(S):
            V[t][s] = max(sum(p * (reward + (0.0 if done else V[t + 1][s2]))
                              for p, s2, reward, done in table[s][a])
                          for a in range(A))
    return np.array(V)


def gymnasium_policy_values(table, policy, S: int, A: int):
    """Same recursion for a randomized Markov policy ``policy[t][s][a]`` (expectation, no max)."""
    H = len(policy)
    V = [[0.0] * S for _ in range(H + 1)]
    for t in range(H - 1, -1, -1):
        for s in range(S):
            V[t][s] = sum(policy[t][s][a] * sum(p * (reward + (0.0 if done else V[t + 1][s2]))
                                                for p, s2, reward, done in table[s][a])
                          for a in range(A))
    return np.array(V)


def terminal_states(table):
    """States that some transition enters with ``terminated=True``."""
    return {s2 for rows in table.values() for entries in rows.values()
            for p, s2, _, done in entries if done and p > 0}


def gymnasium_returns(env, policy, n: int, seed: int) -> np.ndarray:
    """Returns of n episodes of a time-dependent policy (H, S), stopped at termination or H steps."""
    H = policy.shape[0]
    out = np.empty(n)
    for i in range(n):
        state, _ = env.reset(seed=seed) if i == 0 else env.reset()
        total = 0.0
        for t in range(H):
            state, reward, terminated, truncated, _ = env.step(int(policy[t, state]))
            total += reward
            assert not truncated  # the horizons used here are below Gymnasium's time limits
            if terminated:
                break
        out[i] = total
    return out


def mean_tolerance(x: np.ndarray, low: float, high: float, delta: float = DELTA) -> float:
    """Half-width of a level-(1 - delta) confidence interval for the mean of i.i.d. x in [low, high]."""
    n, R = x.size, high - low
    hoeffding = R * math.sqrt(math.log(4 / delta) / (2 * n))
    L = math.log(8 / delta)
    bernstein = math.sqrt(2 * x.var(ddof=1) * L / n) + 7 * R * L / (3 * (n - 1))
    return min(hoeffding, bernstein)


def dkw_tolerance(n: int, delta: float = DELTA) -> float:
    return math.sqrt(math.log(2 / delta) / (2 * n))


def assert_same_law(samples: np.ndarray, law) -> None:
    """Every sample is an atom of ``law``, and the empirical CDF is within the DKW band."""
    atoms, probs = np.asarray(law.atoms), np.asarray(law.probs)
    on_atom = np.isclose(samples[:, None], atoms[None, :], rtol=1e-9, atol=1e-9)
    assert on_atom.any(axis=1).all(), "a Gymnasium return is not in the support of the exact law"
    empirical = (samples[:, None] <= atoms[None, :] + 1e-9).mean(axis=0)
    # both CDFs are step functions jumping only at the atoms: the sup is reached there
    gap = np.abs(empirical - np.cumsum(probs)).max()
    assert gap <= dkw_tolerance(samples.size), gap


# ------------------------------------------------------------------------ toy-text environments

SMALL_MAP = frozen_lake.generate_random_map(size=5, seed=3)

TOY_TEXT = {
    "frozenlake4x4-slippery": (dict(id="FrozenLake-v1"), 15),
    "frozenlake4x4-dry": (dict(id="FrozenLake-v1", is_slippery=False), 8),
    "frozenlake8x8-slippery": (dict(id="FrozenLake-v1", map_name="8x8"), 25),
    "frozenlake-random-map": (dict(id="FrozenLake-v1", desc=SMALL_MAP, success_rate=0.6), 12),
    "cliffwalking": (dict(id="CliffWalking-v1"), 16),
}


@pytest.mark.parametrize("name", list(TOY_TEXT))
def test_optimal_values_match_a_plain_backward_induction_on_the_table(name):
    kwargs, H = TOY_TEXT[name]
    env = gymnasium.make(**kwargs)
    mdp = FiniteMDP.from_gymnasium(env, H)
    table = env.unwrapped.P
    S, A = mdp.n_states, mdp.n_actions
    assert (S, A) == (env.observation_space.n, env.action_space.n)
    sol = backward_induction(mdp)
    reference = gymnasium_values(table, S, A, H)
    # an episode can start in any non-terminal state: both models describe it
    live = np.setdiff1d(np.arange(S), sorted(terminal_states(table)))
    np.testing.assert_allclose(sol.V[:, live], reference[:, live], rtol=1e-12, atol=1e-12)
    mu = np.asarray(env.unwrapped.initial_state_distrib)
    assert sol.value == pytest.approx(float(mu @ reference[0]), rel=1e-12, abs=1e-12)
    # a policy that also plays bad actions, after the end too: nothing is paid after termination
    policy = random_policy(len(name), mdp)
    reference = gymnasium_policy_values(table, policy.tolist(), S, A)
    np.testing.assert_allclose(evaluate(mdp, policy)[:, live], reference[:, live], rtol=1e-12, atol=1e-12)


def test_wrapped_and_unwrapped_environments_give_the_same_mdp():
    env = gymnasium.make("FrozenLake-v1")
    a, b = FiniteMDP.from_gymnasium(env, 5), FiniteMDP.from_gymnasium(env.unwrapped, 5)
    np.testing.assert_array_equal(a.P, b.P)
    np.testing.assert_array_equal(a.r, b.r)
    np.testing.assert_array_equal(a.mu, b.mu)


#: (make arguments, H, n, bounds of the return).  FrozenLake pays 1 on reaching the goal and
#: nothing else, and the goal ends the episode, so its return lies in [0, 1].
MONTE_CARLO = {
    "frozenlake4x4-slippery": (dict(id="FrozenLake-v1"), 20, 10_000, (0.0, 1.0)),
    "frozenlake8x8-slippery": (dict(id="FrozenLake-v1", map_name="8x8"), 40, 4000, (0.0, 1.0)),
    "frozenlake-random-map": (dict(id="FrozenLake-v1", desc=SMALL_MAP, success_rate=0.6), 12, 4000,
                              (0.0, 1.0)),
}


@pytest.mark.parametrize("name", list(MONTE_CARLO))
def test_optimal_policy_earns_its_value_in_the_original_environment(name):
    kwargs, H, n, (low, high) = MONTE_CARLO[name]
    env = gymnasium.make(**kwargs)
    mdp = FiniteMDP.from_gymnasium(env, H)
    sol = backward_induction(mdp)
    returns = gymnasium_returns(env, sol.policy, n, seed=11)
    assert low <= returns.min() and returns.max() <= high
    assert abs(returns.mean() - sol.value) <= mean_tolerance(returns, low, high)


@pytest.mark.parametrize("H", [5, 6, 10])
def test_dry_frozen_lake_rollouts_earn_exactly_the_value(H):
    """Deterministic moves and a deterministic policy: every episode returns the value itself."""
    env = gymnasium.make("FrozenLake-v1", is_slippery=False)
    sol = backward_induction(FiniteMDP.from_gymnasium(env, H))
    np.testing.assert_array_equal(gymnasium_returns(env, sol.policy, 5, seed=2), sol.value)


@pytest.mark.parametrize("H", [1, 5, 12, 13, 14, 30])
def test_cliff_walking_value_is_the_shortest_safe_path(H):
    env = gymnasium.make("CliffWalking-v1")
    mdp = FiniteMDP.from_gymnasium(env, H)
    sol = backward_induction(mdp)
    # -1 per step; the goal is 13 steps away along the cliff edge, and nothing is paid after it
    assert sol.value == -min(H, 13)
    # deterministic dynamics and policy: every episode earns exactly the value
    returns = gymnasium_returns(env, sol.policy, 3, seed=0)
    np.testing.assert_array_equal(returns, sol.value)
    assert return_distribution(mdp, sol.policy).atoms.tolist() == [-min(H, 13)]


@pytest.mark.parametrize("H, value", [(5, 0.0), (6, 1.0), (9, 1.0)])
def test_dry_frozen_lake_succeeds_exactly_when_the_path_fits(H, value):
    mdp = FiniteMDP.from_gymnasium(gymnasium.make("FrozenLake-v1", is_slippery=False), H)
    assert backward_induction(mdp).value == value


@pytest.mark.parametrize("schedule", [(1, 0, 0), (10, -5, -1)])
def test_law_of_the_return_matches_gymnasium_rollouts(schedule):
    """The whole law, not only the mean: with (10, -5, -1) the return also counts the steps."""
    H, n = 15, 4000
    env = gymnasium.make("FrozenLake-v1", reward_schedule=schedule)
    mdp = FiniteMDP.from_gymnasium(env, H)
    sol = backward_induction(mdp)
    law = return_distribution(mdp, sol.policy)
    returns = gymnasium_returns(env, sol.policy, n, seed=5)
    assert_same_law(returns, law)
    if schedule == (1, 0, 0):
        # P(W = 1) is the probability of reaching the goal within H steps, which is the value
        success = float(law.probs[np.isclose(law.atoms, 1.0)].sum())
        assert success == pytest.approx(sol.value, rel=1e-12)
        assert abs(np.mean(returns == 1.0) - success) <= dkw_tolerance(n)


def test_frozen_lake_tables_become_absorbing_goals_and_holes():
    env = gymnasium.make("FrozenLake-v1", is_slippery=True)
    mdp = FiniteMDP.from_gymnasium(env, 3)
    desc = env.unwrapped.desc.astype(str)
    ends = np.flatnonzero(np.isin(desc.ravel(), ["G", "H"]))
    for s in ends:
        np.testing.assert_array_equal(mdp.P[0, s, :, s], 1.0)
        np.testing.assert_array_equal(mdp.r[0, s], 0.0)
    # slippery moves: 1/3 each; at the left edge "left" and "up" from S both stay in place
    assert mdp.P[0, 0, frozen_lake.LEFT, 0] == pytest.approx(2 / 3)
    assert mdp.P[0, 0, frozen_lake.LEFT, 4] == pytest.approx(1 / 3)
    # the goal pays 1 on entry: from (3, 2), "right" reaches it with probability 1/3
    assert mdp.expected_reward[0, 14, frozen_lake.RIGHT] == pytest.approx(1 / 3)


def test_names_follow_the_gymnasium_sources():
    lake = FiniteMDP.from_gymnasium(gymnasium.make("FrozenLake-v1"), 2)
    assert lake.state_names[0] == "S(0,0)" and lake.state_names[5] == "H(1,1)"
    assert lake.state_names[15] == "G(3,3)" and lake.state_names[1] == "F(0,1)"
    for const, name in [(frozen_lake.LEFT, "left"), (frozen_lake.DOWN, "down"),
                        (frozen_lake.RIGHT, "right"), (frozen_lake.UP, "up")]:
        assert lake.action_names[const] == name
    cliff = FiniteMDP.from_gymnasium(gymnasium.make("CliffWalking-v1"), 2)
    assert cliff.state_names[36] == "S(3,0)" and cliff.state_names[47] == "G(3,11)"
    assert cliff.state_names[37] == "C(3,1)" and cliff.state_names[0] == "(0,0)"
    for const, name in [(cliffwalking.UP, "up"), (cliffwalking.RIGHT, "right"),
                        (cliffwalking.DOWN, "down"), (cliffwalking.LEFT, "left")]:
        assert cliff.action_names[const] == name
    taxi_env = gymnasium.make("Taxi-v4").unwrapped
    taxi = FiniteMDP.from_gymnasium(taxi_env, 2)
    assert taxi.state_names[taxi_env.encode(2, 3, 4, 1)] == "(2,3) taxi->G"
    assert taxi.action_names == ("south", "north", "east", "west", "pickup", "dropoff")


# ------------------------------------------------------------------------ Taxi

def test_taxi_builds_and_its_values_match_the_plain_backward_induction():
    H = 22  # long enough to deliver from most starts
    env = gymnasium.make("Taxi-v4")
    base = env.unwrapped
    mdp = FiniteMDP.from_gymnasium(env, H)
    assert (mdp.n_states, mdp.n_actions) == (500, 6)
    np.testing.assert_allclose(mdp.P[0].sum(-1), 1.0, rtol=0, atol=1e-12)
    # initial law: uniform on passenger at a pad (not in the taxi) and destination elsewhere
    starts = [s for s in range(500) if base.decode(s)[2] < 4 and base.decode(s)[2] != base.decode(s)[3]]
    assert len(starts) == 300
    np.testing.assert_allclose(mdp.mu[starts], 1 / 300)
    assert mdp.mu.sum() == pytest.approx(1.0)
    # the terminal states are the four "delivered, taxi on the destination pad" states
    delivered = sorted(base.encode(*base.locs[d], d, d) for d in range(4))
    assert sorted(terminal_states(base.P)) == delivered
    sol = backward_induction(mdp)
    reference = gymnasium_values(base.P, 500, 6, H)
    np.testing.assert_allclose(sol.V[0, starts], reference[0, starts], rtol=1e-12, atol=1e-12)
    assert sol.value == pytest.approx(float(mdp.mu @ reference[0]), rel=1e-12)
    assert sol.V[0, starts].max() > 0  # some deliveries fit in the horizon: a non-trivial check
    policy = random_policy(1, mdp)
    reference = gymnasium_policy_values(base.P, policy.tolist(), 500, 6)
    np.testing.assert_allclose(evaluate(mdp, policy)[0, starts], reference[0, starts], rtol=1e-12, atol=1e-12)
    # deterministic dynamics: each episode earns exactly the value of its start state
    for seed in range(40):
        state, _ = env.reset(seed=seed)
        start, total = state, 0.0
        for t in range(H):
            state, reward, terminated, _, _ = env.step(int(sol.policy[t, state]))
            total += reward
            if terminated:
                break
        assert total == sol.V[0, start]


def test_rainy_taxi_builds_with_three_outcomes_per_move():
    mdp = FiniteMDP.from_gymnasium(gymnasium.make("Taxi-v4", is_rainy=True), 4)
    np.testing.assert_allclose(mdp.P[0].sum(-1), 1.0, rtol=0, atol=1e-12)
    assert (mdp.P[0] > 0).sum(-1).max() == 3


# ------------------------------------------------------------------------ as_env

def _check_quietly(env):
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        check_env(env)


CHECKED = {
    "stationary": lambda: random_mdp(0, 4, 3, 5, stationary=True),
    "time-dependent": lambda: random_mdp(1, 3, 2, 4),
    "reward-on-state-action": lambda: random_mdp(2, 3, 2, 3, reward_on_next=False),
    "horizon-one": lambda: random_mdp(3, 2, 2, 1),
    "riverswim-named": lambda: riverswim(5, 0.3, 0.6, 10),
    "frozenlake": lambda: FiniteMDP.from_gymnasium(gymnasium.make("FrozenLake-v1"), 6),
}


@pytest.mark.parametrize("name", list(CHECKED))
@pytest.mark.parametrize("render_mode", [None, "ansi"])
def test_as_env_passes_the_gymnasium_environment_checker(name, render_mode):
    env = as_env(CHECKED[name](), render_mode=render_mode)
    assert isinstance(env, gymnasium.Env)
    _check_quietly(env)


def test_as_env_spaces_render_and_spec():
    mdp = riverswim(5, 0.3, 0.6, 3)
    env = as_env(mdp, render_mode="ansi")
    assert env.observation_space == gymnasium.spaces.Discrete(mdp.n_states)
    assert env.action_space == gymnasium.spaces.Discrete(mdp.n_actions)
    state, info = env.reset(seed=0)
    assert info["t"] == 0 and env.render().startswith(f"t=0/3 state={mdp.state_names[state]}")
    _, _, _, _, info = env.step(1)
    assert info["t"] == 1 and "after R" in env.render()
    assert as_env(mdp).render() is None
    # gymnasium.make on the spec adds the usual wrappers around the same dynamics
    wrapped = gymnasium.make(env.spec)
    assert isinstance(wrapped.unwrapped, MDPEnv) and wrapped.unwrapped.mdp is mdp
    for e in (wrapped, as_env(mdp)):
        e.reset(seed=4)
    assert [wrapped.step(1)[0] for _ in range(3)] == [e.step(1)[0] for _ in range(3)]


@pytest.mark.parametrize("seed", range(4))
def test_round_trip_through_the_toy_text_table(seed):
    H = 4
    mdp = random_mdp(seed, 5, 3, H, stationary=True, reward_on_next=seed % 2 == 0,
                     integer_rewards=seed == 3)
    env = as_env(mdp)
    back = FiniteMDP.from_gymnasium(env, H)
    np.testing.assert_allclose(back.P, mdp.P, rtol=0, atol=1e-15)
    np.testing.assert_allclose(back.mu, mdp.mu, rtol=1e-15, atol=0)  # renormalized: last-bit changes
    possible = np.asarray(mdp.P) > 0
    np.testing.assert_array_equal(np.where(possible, back.r, 0), np.where(possible, mdp.r, 0))
    np.testing.assert_allclose(back.expected_reward, mdp.expected_reward, rtol=1e-14, atol=1e-15)
    assert back.state_names == mdp.state_names and back.action_names == mdp.action_names
    # and the converted model has the same values
    np.testing.assert_allclose(backward_induction(back).V, backward_induction(mdp).V, atol=1e-13)


def test_table_lists_the_possible_next_states_in_order():
    mdp = riverswim(4, 0.3, 0.6, 2)
    table = as_env(mdp).P
    for s in range(mdp.n_states):
        for a in range(mdp.n_actions):
            entries = table[s][a]
            nxt = [e[1] for e in entries]
            assert nxt == sorted(nxt) == np.flatnonzero(mdp.P[0, s, a] > 0).tolist()
            assert all(e[3] is False for e in entries)
            assert sum(e[0] for e in entries) == pytest.approx(1.0)


def test_rollouts_of_as_env_match_exact_evaluation_of_a_time_dependent_mdp():
    H, n = 4, 6000
    mdp = random_mdp(7, 4, 3, H)  # time-dependent kernels and rewards
    policy = random_policy(8, mdp)  # randomized Markov policy (H, S, A)
    env = as_env(mdp)
    rng = np.random.default_rng(9)
    returns = np.empty(n)
    for i in range(n):
        state, info = env.reset(seed=100 + i) if i == 0 else env.reset()
        total, terminated, t = 0.0, False, 0
        while not terminated:
            assert info["t"] == t
            action = rng.choice(mdp.n_actions, p=policy[t, state])
            state, reward, terminated, truncated, info = env.step(action)
            assert not truncated
            total += reward
            t += 1
        assert t == H  # the horizon ends the episode
        returns[i] = total
    value = float(mdp.mu @ evaluate(mdp, policy)[0])
    r = np.asarray(mdp.r)
    assert abs(returns.mean() - value) <= mean_tolerance(returns, H * r.min(), H * r.max())
    assert_same_law(returns, return_distribution(mdp, policy))


def test_same_seed_same_trajectory():
    mdp = random_mdp(5, 6, 2, 8)

    def trajectory(seed):
        env = as_env(mdp)
        states = [env.reset(seed=seed)[0]]
        for t in range(mdp.horizon):
            states.append(env.step(t % 2)[0])
        return states

    assert trajectory(3) == trajectory(3)
    assert len({tuple(trajectory(seed)) for seed in range(6)}) > 1


def test_reset_can_start_in_a_given_state():
    mdp = random_mdp(6, 4, 2, 3)
    env = as_env(mdp)
    for s in range(4):
        state, info = env.reset(seed=0, options={"state": s})
        assert state == s and info["prob"] == 1.0
    state, info = env.reset(seed=0, options={})
    assert info["prob"] == mdp.mu[state]


def test_as_env_rejects_misuse():
    mdp = random_mdp(4, 3, 2, 2, masked=True)
    env = as_env(mdp)
    with pytest.raises(ResetNeeded, match="reset"):
        env.step(0)
    state, info = env.reset(seed=1)
    for bad in (2, -1, 1.0, True, "0"):
        with pytest.raises(ValueError, match="action"):
            env.step(bad)
    forbidden = np.flatnonzero(~np.asarray(mdp.allowed[0, state]))
    if forbidden.size:
        with pytest.raises(ValueError, match="forbidden"):
            env.step(int(forbidden[0]))
    np.testing.assert_array_equal(info["action_mask"], mdp.allowed[0, state])
    terminated = False
    while not terminated:
        _, _, terminated, _, info = env.step(int(np.argmax(info["action_mask"])))
    with pytest.raises(ResetNeeded, match="horizon"):
        env.step(0)
    with pytest.raises(ValueError, match="unknown reset options"):
        env.reset(options={"start": 0})
    with pytest.raises(ValueError, match=r"options\['state'\]"):
        env.reset(options={"state": 3})
    with pytest.raises(ValueError, match="render_mode"):
        as_env(mdp, render_mode="human")
    with pytest.raises(ValueError, match="FiniteMDP"):
        as_env("not an mdp")


def test_steps_are_the_inverse_cdf_map_of_the_simulator():
    """Each step is s' = f_t(s, a, U) of Proposition 1.12, U the next uniform of np_random."""
    mdp = random_mdp(10, 5, 3, 6)
    env = as_env(mdp)
    state, _ = env.reset(seed=12)
    visited = set()
    for t in range(mdp.horizon):
        action = int(np.flatnonzero(mdp.allowed[t, state])[t % int(mdp.allowed[t, state].sum())])
        u = copy.deepcopy(env.np_random).random()  # the uniform that the step is about to draw
        expected = int(next_states(mdp, t, [state], [action], [u])[0])
        nxt, reward, _, _, info = env.step(action)
        assert nxt == expected
        assert reward == mdp.r[t, state, action, nxt] and info["prob"] == mdp.P[t, state, action, nxt]
        visited.add(nxt)
        state = nxt
    assert len(visited) > 1


def test_a_kernel_given_with_equal_time_slices_has_the_stationary_table():
    stationary = random_mdp(3, 4, 2, 3, stationary=True)
    P = np.repeat(np.asarray(stationary.P[0])[None], 3, axis=0)
    r = np.repeat(np.asarray(stationary.r[0])[None], 3, axis=0)
    timed = FiniteMDP(P, r, stationary.mu)
    assert not timed.stationary
    assert as_env(timed).P == as_env(stationary).P


def test_time_dependent_mdp_has_no_table():
    env = as_env(random_mdp(0, 3, 2, 3))
    with pytest.raises(AttributeError, match="time-dependent"):
        env.P
    with pytest.raises(ValueError, match="no transition table.*time-dependent"):
        FiniteMDP.from_gymnasium(env, 3)
    rng = np.random.default_rng(0)
    P = rng.random((3, 2, 3))
    P /= P.sum(-1, keepdims=True)
    varying = FiniteMDP(P, rng.random((3, 3, 2)), np.full(3, 1 / 3), horizon=3)  # r_t(s, a) depends on t
    with pytest.raises(AttributeError, match="rewards depend on t"):
        as_env(varying).P


# ------------------------------------------------------------------------ from_gymnasium on hand-made tables

def fake_env(table, mu, S=None, A=None, **extra):
    """A duck-typed environment: no Gymnasium class involved."""
    S = len(table) if S is None else S
    A = len(table[0]) if A is None else A
    return SimpleNamespace(P=table, observation_space=SimpleNamespace(n=S),
                           action_space=SimpleNamespace(n=A), initial_state_distrib=mu, **extra)


def chain_table():
    """0 -a-> 1 (reward 1) or stay (reward 0); 1 -a-> 2, terminal, reward 5; a repeated entry."""
    return {
        0: {0: [(0.25, 0, 0.0, False), (0.25, 0, 0.0, False), (0.5, 1, 1.0, False)]},
        1: {0: [(1.0, 2, 5.0, True)]},
        2: {0: [(1.0, 0, 7.0, False)]},  # never used: state 2 ends the episode
    }


def test_duck_typed_table_with_repeated_entries_and_termination():
    H = 3
    mdp = FiniteMDP.from_gymnasium(fake_env(chain_table(), [1.0, 0.0, 0.0]), H)
    np.testing.assert_array_equal(mdp.P[0, 0, 0], [0.5, 0.5, 0.0])
    np.testing.assert_array_equal(mdp.P[0, 2, 0], [0.0, 0.0, 1.0])  # absorbing
    assert mdp.r[0, 2, 0, 2] == 0.0 and mdp.r[0, 1, 0, 2] == 5.0
    # by hand, H = 3 from state 0: (stay, stay, move)=1/8 -> 1; (stay, move, end)=1/4 -> 6;
    # (move, end, -)=1/2 -> 6; (stay, stay, stay)=1/8 -> 0
    law = return_distribution(mdp, np.zeros((H, 3), dtype=int))
    assert law.atoms.tolist() == [0.0, 1.0, 6.0]
    np.testing.assert_allclose(law.probs, [1 / 8, 1 / 8, 3 / 4])
    assert mdp.state_names == ("s0", "s1", "s2")


def good_table():
    return {0: {0: [(1.0, 1, 0.0, False)], 1: [(1.0, 0, 1.0, False)]},
            1: {0: [(1.0, 0, 0.0, False)], 1: [(1.0, 1, 1.0, False)]}}


def with_entry(s, a, entries):
    table = good_table()
    table[s][a] = entries
    return table


BAD_TABLES = {
    "no table": (SimpleNamespace(observation_space=SimpleNamespace(n=2), action_space=SimpleNamespace(n=2),
                                 initial_state_distrib=[1, 0]), "no transition table"),
    "box observations": (fake_env(good_table(), [1, 0], S=SimpleNamespace(shape=(2,))), "Discrete"),
    "too many states": (fake_env(good_table(), [1, 0, 0], S=3), "lists 2 states"),
    "sum below 1": (fake_env(with_entry(0, 1, [(0.5, 0, 1.0, False), (0.4, 1, 1.0, False)]), [1, 0]),
                    r"P\[0\]\[1\] sum to 0.9"),
    "negative probability": (fake_env(with_entry(1, 0, [(1.5, 0, 0.0, False), (-0.5, 1, 0.0, False)]),
                                      [1, 0]), "negative probability"),
    "empty row": (fake_env(with_entry(1, 1, []), [1, 0]), r"P\[1\]\[1\] is empty"),
    "short entry": (fake_env(with_entry(0, 0, [(1.0, 1, 0.0)]), [1, 0]), "not a tuple of 4 numbers"),
    "next state out of range": (fake_env(with_entry(0, 0, [(1.0, 2, 0.0, False)]), [1, 0]),
                                "next state outside"),
    "two rewards": (fake_env(with_entry(0, 0, [(0.5, 1, 0.0, False), (0.5, 1, 3.0, False)]), [1, 0]),
                    "twice with different rewards"),
    "no initial law": (fake_env(good_table(), None), "initial_state_distrib"),
    "initial law sum": (fake_env(good_table(), [0.5, 0.4]), "sums to 0.9"),
    "mixed termination": (fake_env(with_entry(0, 1, [(0.5, 1, 0.0, True), (0.5, 0, 0.0, False)]),
                                   [1, 0]), "not a property of the next state"),
    "start is terminal": (fake_env(with_entry(1, 0, [(1.0, 0, 0.0, True)]), [1, 0]),
                          "initial law puts mass on state 0"),
    "fickle taxi": (gymnasium.make("Taxi-v4", fickle_passenger=True), "fickle_passenger"),
    "blackjack": (gymnasium.make("Blackjack-v1"), "observation_space must be Discrete"),
    "slippery cliff": (gymnasium.make("CliffWalkingSlippery-v1"), "twice with different rewards"),
}


@pytest.mark.parametrize("name", list(BAD_TABLES))
def test_from_gymnasium_names_the_problem(name):
    env, message = BAD_TABLES[name]
    with pytest.raises(ValueError, match=message):
        FiniteMDP.from_gymnasium(env, 3)


@pytest.mark.parametrize("horizon", [0, -2, 2.5, True, "3"])
def test_from_gymnasium_rejects_a_bad_horizon(horizon):
    with pytest.raises(ValueError, match="horizon"):
        FiniteMDP.from_gymnasium(fake_env(good_table(), [1, 0]), horizon)


def test_termination_is_only_checked_where_episodes_go():
    """Taxi-like: an unreachable state enters a terminal state without the flag; that is fine."""
    table = {0: {0: [(1.0, 1, 1.0, True)]},
             1: {0: [(1.0, 1, 0.0, True)]},
             2: {0: [(1.0, 1, 9.0, False)]}}  # state 2 is never reached from mu
    mdp = FiniteMDP.from_gymnasium(fake_env(table, [1.0, 0.0, 0.0]), 4)
    assert backward_induction(mdp).value == 1.0
    with pytest.raises(ValueError, match="not a property of the next state"):
        FiniteMDP.from_gymnasium(fake_env(table, [0.5, 0.0, 0.5]), 4)


def test_without_gymnasium_the_import_says_what_to_install(monkeypatch):
    monkeypatch.setitem(sys.modules, "gymnasium", None)  # makes `import gymnasium` fail
    monkeypatch.delitem(sys.modules, "course.gym")
    with pytest.raises(ImportError, match=r"pip install 'cr15-course-kit\[gym\]'"):
        importlib.import_module("course.gym")
    with pytest.raises(ImportError, match="course.gym needs gymnasium"):
        FiniteMDP.from_gymnasium(fake_env(good_table(), [1, 0]), 2)
    # the rest of the kit does not need it
    assert backward_induction(random_mdp(0, 2, 2, 2)).V.shape == (3, 2)
