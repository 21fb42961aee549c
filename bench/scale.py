"""Research-scale figures of the exact core on sparse kernels, side by side with a bare CSR peer.

Run:  python bench/scale.py      (needs the extra ``bench`` for scipy, used by the peer only)

Prints, for each case, our time, the time of a bare ``scipy.sparse`` CSR backward-induction
loop on the same kernel (``V = max_a (R + (P_csr @ V).reshape(S, A))``, H times) and the ratio:
1. windy hike 100 x 200 (S = 19 803), H = 500: build (sparse successor lists) + backward
   induction; target under 3 s and 2 GiB (peak of traced allocations and the process peak);
2. random sparse MDP S = 10^6, A = 2, 3 successors, H = 50: backward induction, target at most
   1.5 x the bare CSR loop;
3. simulation on a sparse MDP S = 10^4: transitions per second, target >= 1e7;
4. return law with max_atoms = 2000, S = 20, real rewards, H = 100: target under 5 s and a
   certified W1 bound at most 1% of the range of the return; beside it, the measured W1 to the
   exact law (H = 10, where the exact law fits) and to 10^6 simulated returns (H = 100), with the
   sampling noise of the latter (W1 between two samples of 10^6); both must be below the bound;
5. optimize_threshold and optimize_cvar with max_atoms: the windy hike S = 763, H = 50 (integer
   rewards: the budget is not needed, the result must be the exact one; target under 10 s and
   4 GiB) and real rewards S = 20, H = 100 (where the exact planners raise), with time, peak
   traced memory and the proven error (threshold shift D, CVaR error bound);
6. two cases of the issue that ran out of memory before: optimize_threshold on the windy hike
   S = 763, H = 50, and simulate n = 10^6, H = 100 (returns only).
Times are the minimum over repeats (the machine is shared).
"""

from __future__ import annotations

import resource
import time
import tracemalloc

import numpy as np

from course.distribution import Distribution
from course.dp import backward_induction
from course.examples.windy_hike import windy_hike
from course.laws import return_distribution
from course.mdp import FiniteMDP
from course.memory_planning import ThresholdSolution, optimize_cvar, optimize_threshold
from course.simulate import simulate


def best_time(fn, repeat=3):
    """Smallest wall-clock time of ``repeat`` calls, and the last result."""
    times, out = [], None
    for _ in range(repeat):
        start = time.perf_counter()
        out = fn()
        times.append(time.perf_counter() - start)
    return min(times), out


def peak_bytes(fn):
    """Peak of the memory traced by tracemalloc (numpy reports its buffers) during ``fn()``."""
    tracemalloc.start()
    try:
        fn()
        return tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()


def csr_peer(mdp: FiniteMDP):
    """A bare scipy CSR loop on the kernel of a stationary sparse MDP (its build is not timed)."""
    import scipy.sparse as sp

    succ, prob = mdp.successors(0)
    S, A, K = succ.shape
    csr = sp.csr_matrix((np.ascontiguousarray(prob).reshape(-1), np.asarray(succ).reshape(-1),
                         np.arange(0, S * A * K + 1, K)), shape=(S * A, S))
    R = np.ascontiguousarray(mdp.expected_reward[0])
    H = mdp.horizon

    def run():
        V = np.zeros(S)
        for _ in range(H):
            V = (R + (csr @ V).reshape(S, A)).max(axis=1)
        return V

    return run


def gib(x: float) -> str:
    return f"{x / 2 ** 30:.2f} GiB"


def bench_windy_hike():
    m, n, H = 100, 200, 500

    def build_and_solve():
        mdp = windy_hike(m, n, p=0.1, H=H, sparse=True)
        return mdp, backward_induction(mdp, keep_q=False)

    ours, (mdp, sol) = best_time(build_and_solve)
    build, _ = best_time(lambda: windy_hike(m, n, p=0.1, H=H, sparse=True))
    peak = peak_bytes(build_and_solve)
    peer, V = best_time(csr_peer(mdp))
    same = np.allclose(V, sol.V[0], atol=1e-12)
    print(f"windy hike {m}x{n} S={mdp.n_states} H={H}: build + backward induction ours {ours:6.3f} s "
          f"(build {build:5.3f} s) | bare CSR loop {peer:6.3f} s | ratio {ours / peer:5.2f}x | "
          f"peak traced {gib(peak)} (target < 3 s, < 2 GiB) | same values: {same}")


def random_sparse(rng, S, A, K, H, reward_on_next=False):
    succ = rng.integers(0, S, (S, A, K))
    probs = rng.random((S, A, K)) + 0.1
    probs /= probs.sum(-1, keepdims=True)
    r = rng.random(S)[succ] if reward_on_next else rng.random((S, A))  # on next: the reward of entering s2
    return FiniteMDP.from_successors(succ, probs, r, np.full(S, 1.0 / S), horizon=H)


def bench_random_sparse(rng):
    S, A, K, H = 10 ** 6, 2, 3, 50
    build, mdp = best_time(lambda: random_sparse(rng, S, A, K, H), repeat=1)
    ours, sol = best_time(lambda: backward_induction(mdp, keep_q=False))
    peer, V = best_time(csr_peer(mdp))
    print(f"random sparse S={S} A={A} K={K} H={H}: backward induction ours {ours:6.3f} s | bare CSR loop "
          f"{peer:6.3f} s | ratio {ours / peer:5.2f}x (target <= 1.5x) | build {build:5.2f} s | "
          f"same values: {np.allclose(V, sol.V[0])}")


def bench_simulate(rng):
    S, A, K, H, n = 10 ** 4, 4, 3, 100, 100_000
    mdp = random_sparse(rng, S, A, K, H, reward_on_next=True)
    policy = rng.integers(0, A, (H, S))
    full, _ = best_time(lambda: simulate(mdp, policy, n, np.random.default_rng(1), compact=True))
    lean, traj = best_time(lambda: simulate(mdp, policy, n, np.random.default_rng(1), returns_only=True))
    print(f"simulate sparse S={S} A={A} K={K} H={H} n={n}: {n * H / full:.3g} transitions/s (compact record), "
          f"{n * H / lean:.3g} transitions/s (returns only) (target >= 1e7); mean return {traj.returns.mean():.4f}")


def measured_w1(law, mdp, policy, n, seed):
    """W1 of ``law`` to the empirical law of n simulated returns, and the noise floor of that W1.

    The noise floor is the W1 between two independent samples of n returns: the measured W1 is
    within W1(exact, sample) of the true one, and that term is about the floor divided by sqrt 2.
    """
    one = simulate(mdp, policy, n, seed, returns_only=True).returns
    two = simulate(mdp, policy, n, seed + 1, returns_only=True).returns
    first = Distribution.from_samples(one)
    return law.wasserstein1(first), first.wasserstein1(Distribution.from_samples(two))


def bench_law(rng):
    S, A, K, H, budget = 20, 2, 3, 100, 2000
    mdp = random_sparse(rng, S, A, K, H)
    policy = rng.integers(0, A, (H, S))
    seconds, law = best_time(lambda: return_distribution(mdp, policy, max_atoms=budget))
    span = law.max() - law.min()
    print(f"return law S={S} A={A} H={H} real rewards, max_atoms={budget}: {seconds:6.3f} s (target < 5 s), "
          f"{len(law)} atoms, certified W1 bound {law.w1_bound:.3g} = {100 * law.w1_bound / span:.3f}% of "
          f"the range {span:.3g} of the return (target <= 1%)")
    # measured W1 beside the bound: to the exact law where it fits (H = 10: 2.5e5 exact atoms), else to a sample
    H_short = 10
    short = mdp.replace(horizon=H_short)
    exact = return_distribution(short, policy[:H_short])
    approx = return_distribution(short, policy[:H_short], max_atoms=budget)
    true = approx.wasserstein1(exact)
    print(f"  H={H_short} ({len(exact)} exact atoms): measured W1 to the exact law {true:.3g} | certified bound "
          f"{approx.w1_bound:.3g} | bound / measured {approx.w1_bound / true:5.2f}x | below: {true <= approx.w1_bound}")
    n = 10 ** 6
    seconds, (w1, floor) = best_time(lambda: measured_w1(law, mdp, policy, n, 11), repeat=1)
    print(f"  H={H}: measured W1 to {n} simulated returns {w1:.3g} (sampling noise floor: W1 between two "
          f"samples {floor:.3g}) | certified bound {law.w1_bound:.3g} | bound / measured {law.w1_bound / w1:5.2f}x | "
          f"below: {w1 <= law.w1_bound} ({seconds:.1f} s to simulate)")


def planner_error(sol) -> str:
    """The proven error of a budgeted planner's solution, also as a share of the range of the sums."""
    if isinstance(sol, ThresholdSolution):
        name, bound, span = "threshold shift D", sol.threshold_shift, np.ptp(sol.sums[-1])
    else:
        name, bound, span = "CVaR error bound", sol.error_bound, np.ptp(sol.candidates)
    return f"{name} {bound:.3g} ({100 * bound / max(float(span), 1e-300):.2f}% of the range of the final sums)"


def bench_planners(rng):
    """optimize_threshold and optimize_cvar within an atom budget, beside the exact planners."""
    hike = windy_hike(20, 40, p=0.1, H=50)  # S = 763, sparse, integer rewards: the budget is not needed
    real = random_sparse(rng, 20, 2, 3, 100)
    u_real = float(backward_induction(real).value)  # the probability of reaching the best mean
    cases = [("optimize_threshold(u=1)", "windy hike", hike, lambda m, **kw: optimize_threshold(m, 1.0, **kw), 2000),
             ("optimize_cvar(0.1)", "windy hike", hike, lambda m, **kw: optimize_cvar(m, 0.1, **kw), 2000),
             (f"optimize_threshold(u={u_real:.1f})", "real rewards", real,
              lambda m, **kw: optimize_threshold(m, u_real, **kw), 2000),
             ("optimize_cvar(0.1)", "real rewards", real, lambda m, **kw: optimize_cvar(m, 0.1, **kw), 200)]
    for name, label, mdp, solve, budget in cases:
        seconds, sol = best_time(lambda: solve(mdp, max_atoms=budget), repeat=1)
        peak = peak_bytes(lambda: solve(mdp, max_atoms=budget))
        try:
            exact_s, exact = best_time(lambda: solve(mdp), repeat=1)
            exact_text = (f"exact {exact_s:6.3f} s, ratio {seconds / exact_s:5.2f}x, "
                          f"same value: {exact.value == sol.value}")
        except ValueError as err:
            exact_text = f"exact raises: {str(err)[:62]}..."
        print(f"{name} {label} S={mdp.n_states} H={mdp.horizon} max_atoms={budget}: {seconds:6.3f} s, peak traced "
              f"{gib(peak)} | {exact_text} | value {sol.value:.4f}, {planner_error(sol)}")
    print("  (targets: S=763 H=50 under 10 s and 4 GiB)")


def bench_former_failures():
    """Cases of the issue that ran out of memory with dense kernels only."""
    mdp = windy_hike(20, 40, p=0.1, H=50)  # S = 763, sparse by default from 400 states on
    seconds, sol = best_time(lambda: optimize_threshold(mdp, 1.0), repeat=1)
    peak = peak_bytes(lambda: optimize_threshold(mdp, 1.0))
    print(f"optimize_threshold windy hike S={mdp.n_states} H=50 (sparse={mdp.is_sparse}): {seconds:6.3f} s, "
          f"peak traced {gib(peak)}, P(W >= 1) = {sol.value:.4f}")
    small = windy_hike(4, 6, p=0.1, H=100)
    policy = np.zeros((100, small.n_states), dtype=np.int64)
    n = 10 ** 6
    peak = peak_bytes(lambda: simulate(small, policy, n, 1, returns_only=True))
    seconds, _ = best_time(lambda: simulate(small, policy, n, 1, returns_only=True), repeat=1)
    print(f"simulate n={n} H=100 returns only: {seconds:6.3f} s, peak traced {gib(peak)} "
          f"(the full int64 record takes {gib(n * (101 * 8 + 100 * 8 + 100 * 8))})")


def main():
    rng = np.random.default_rng(0)
    bench_windy_hike()
    bench_random_sparse(rng)
    bench_simulate(rng)
    bench_law(rng)
    bench_planners(rng)
    bench_former_failures()
    print(f"process peak resident memory: {gib(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024)}")


if __name__ == "__main__":
    main()
