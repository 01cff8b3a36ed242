"""Simulator speed, quoted as a ratio against a baseline measured in the same run.

    python benchmarks/bench_sims.py

The baseline simulates the same babbling episodes one at a time (a batch of one);
the measured code simulates all episodes of a data set as one batch. Wall times
on these shared machines are noisy: read the ratios, not the milliseconds.
"""

import os

for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import time  # noqa: E402

import numpy as np  # noqa: E402

import sims  # noqa: E402


def best_of(fn, repeats=5):
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return min(times)


def main():
    cases = [("pendulum", 20, 400, 1), ("door_pull_closer", 5, 600, 10), ("door_push_obstacle", 5, 600, 10)]
    print(f"{'system':<20} {'batched ms':>11} {'one-by-one ms':>14} {'speed-up':>9}")
    for name, n_episodes, n_steps, hold in cases:
        system = sims.make_system(name)

        def batched(system=system, n_episodes=n_episodes, n_steps=n_steps, hold=hold):
            sims.babble(system, np.random.default_rng(0), n_episodes, n_steps, hold=hold)

        def one_by_one(system=system, n_episodes=n_episodes, n_steps=n_steps, hold=hold):
            for e in range(n_episodes):
                sims.babble(system, np.random.default_rng(e), 1, n_steps, hold=hold)

        t_b, t_1 = best_of(batched), best_of(one_by_one)
        print(f"{name:<20} {1e3 * t_b:>11.1f} {1e3 * t_1:>14.1f} {t_1 / t_b:>8.1f}x")

    pend = sims.make_system("pendulum")
    zero = lambda y: np.zeros((y.shape[0], 1))  # noqa: E731
    t_roll = best_of(lambda: sims.rollout(pend, zero, pend.test_starts(), 400))
    t_roll1 = best_of(lambda: [sims.rollout(pend, zero, x0[None], 400) for x0 in pend.test_starts()])
    print(f"{'pendulum 10 test runs':<20} {1e3 * t_roll:>11.1f} {1e3 * t_roll1:>14.1f} {t_roll1 / t_roll:>8.1f}x")


if __name__ == "__main__":
    main()
