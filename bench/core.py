"""Speed of the exact core, measured side by side in one run.

Run:  python bench/core.py      (needs the extra ``bench``: pymdptoolbox and gymnasium)

Prints each figure and its ratio to the reference it is compared with:
1. backward induction, random stationary MDP S=1000, A=2, H=100, against the bare numpy loop
   ``P.reshape(S*A, S) @ V`` (the floor) and pymdptoolbox's FiniteHorizon on the same arrays;
2. simulation of 100 000 trajectories, S=48, A=4, H=50 (transitions per second), against a
   per-step loop over Gymnasium's CliffWalking-v1;
3. exact return law on a 4 x 12 grid-sized MDP with integer rewards for H = 25, 50, 100, 200,
   with the growth exponent of the time from H = 100 to 200.
"""

from __future__ import annotations

import contextlib
import io
import time
import warnings

import numpy as np

from course.dp import backward_induction
from course.laws import return_distribution
from course.mdp import FiniteMDP
from course.simulate import simulate


def best_time(fn, repeat=5):
    """Smallest wall-clock time of ``repeat`` calls (the least disturbed run)."""
    times = []
    for _ in range(repeat):
        start = time.perf_counter()
        fn()
        times.append(time.perf_counter() - start)
    return min(times)


def random_stationary(rng, S, A, H, *, n_next=None, integer_rewards=False):
    """Random kernel (dense, or ``n_next`` successors per pair) and rewards."""
    if n_next is None:
        P = rng.random((S, A, S))
    else:
        P = np.zeros((S, A, S))
        idx = rng.integers(0, S, (S, A, n_next))
        np.put_along_axis(P, idx, rng.random((S, A, n_next)) + 0.1, axis=2)
    P /= P.sum(-1, keepdims=True)
    r = rng.integers(-1, 2, (S, A, S)).astype(float) if integer_rewards else rng.random((S, A))
    mu = np.full(S, 1.0 / S)
    return FiniteMDP(P, r, mu, horizon=H)


def bench_backward_induction(rng):
    S, A, H = 1000, 2, 100
    mdp = random_stationary(rng, S, A, H)
    P, R = np.ascontiguousarray(mdp.P[0]), np.ascontiguousarray(mdp.expected_reward[0])

    def bare():
        PM, V = P.reshape(S * A, S), np.zeros(S)
        for _ in range(H):
            V = (R + (PM @ V).reshape(S, A)).max(axis=1)
        return V

    ours = best_time(lambda: backward_induction(mdp))
    floor = best_time(bare)
    print(f"backward_induction S={S} A={A} H={H}: ours {ours * 1e3:8.1f} ms | bare numpy loop "
          f"{floor * 1e3:8.1f} ms | ratio {ours / floor:5.2f}x (target <= 1.5x)")
    try:
        import mdptoolbox.mdp
    except ImportError:
        print("  pymdptoolbox not installed: pip install -e '.[bench]'")
        return
    Ptb = np.ascontiguousarray(P.transpose(1, 0, 2))  # (A, S, S) as the toolbox wants

    def toolbox():
        with warnings.catch_warnings(), contextlib.redirect_stdout(io.StringIO()):
            warnings.simplefilter("ignore")  # it warns (by print) that discount 1 may not converge
            fh = mdptoolbox.mdp.FiniteHorizon(Ptb, R, 1.0, H)
            fh.run()
        return fh

    tb = best_time(toolbox, repeat=3)
    fh = toolbox()
    same = np.allclose(fh.V[:, 0], backward_induction(mdp).V[0])
    print(f"  pymdptoolbox FiniteHorizon {tb * 1e3:8.1f} ms | ours / toolbox {ours / tb:5.2f}x "
          f"(target <= 1x) | same values: {same}")


def bench_simulate(rng):
    S, A, H, n = 48, 4, 50, 100_000
    mdp = random_stationary(rng, S, A, H, n_next=4)
    policy = rng.integers(0, A, (H, S))
    seconds = best_time(lambda: simulate(mdp, policy, n, np.random.default_rng(1)), repeat=3)
    ours = n * H / seconds
    print(f"simulate n={n} S={S} A={A} H={H}: {seconds * 1e3:8.1f} ms, {ours:.3g} transitions/s "
          f"(target >= 1e7)")
    try:
        import gymnasium as gym
    except ImportError:
        print("  gymnasium not installed: pip install -e '.[bench]'")
        return
    env = gym.make("CliffWalking-v1")
    actions = np.random.default_rng(2).integers(0, 4, 200_000)

    def gym_loop(steps=20_000):
        env.reset(seed=0)
        for i in range(steps):
            _, _, terminated, truncated, _ = env.step(int(actions[i]))
            if terminated or truncated or i % H == H - 1:
                env.reset()
        return steps

    gym_rate = 20_000 / best_time(gym_loop, repeat=3)
    print(f"  gymnasium CliffWalking-v1 per-step loop: {gym_rate:.3g} transitions/s | "
          f"ratio {ours / gym_rate:6.0f}x (target >= 50x)")


def bench_return_distribution(rng):
    S, A = 48, 4
    base = random_stationary(rng, S, A, 1, n_next=4, integer_rewards=True)
    policy_rng = np.random.default_rng(3)
    times = {}
    for H in (25, 50, 100, 200):
        mdp = base.replace(horizon=H)
        policy = policy_rng.integers(0, A, (H, S))
        times[H] = best_time(lambda: return_distribution(mdp, policy), repeat=3)
        law = return_distribution(mdp, policy)
        print(f"return_distribution S={S} A={A} H={H:3d}: {times[H] * 1e3:8.1f} ms, "
              f"{len(law.atoms)} atoms (at most {2 * H + 1})")
    exponent = np.log(times[200] / times[100]) / np.log(2)
    print(f"  time at H=100 {times[100]:.3f} s (target < 1 s); growth exponent 100 -> 200: "
          f"{exponent:.2f} (target <= 2.5)")


def main():
    rng = np.random.default_rng(0)
    bench_backward_induction(rng)
    bench_simulate(rng)
    bench_return_distribution(rng)


if __name__ == "__main__":
    main()
