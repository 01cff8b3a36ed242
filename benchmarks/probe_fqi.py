"""FQI (Extra-Trees, Ernst 2005) on the paper pendulum: quality and fit time per trial.

    python benchmarks/probe_fqi.py [--trials 5] [--n-iter 100] [--n-jobs 2] [--sensor raw]
                                   [--out F.json]

Data of trial i is exactly the pipeline's (seed 0): ``sims.babble`` of 20 x 400 samples,
hold 1, from ``SeedSequence(0, spawn_key=(i, 0))``. Each fitted policy runs from the
paper's 10 test starts for 400 samples (10 s); cost and t_up are the means over the starts
(``sims.metrics``). Settings are those of the issue's probe: gamma 0.95 per sample, 11
torques, 100 iterations, Ernst's forest (50 trees, K = all inputs, n_min = 2).
``--sensor`` picks the pendulum's observation (raw: the paper's unwrapped angle; cos_sin:
best_pendulum's (cos q, sin q, q')); the babbled states are the same for every sensor.
Run on purpose; nothing here is a test.
"""

import os

# ---- BLAS threading is set once, before numpy is imported -----------------------------
os.environ.setdefault("OMP_NUM_THREADS", "1")
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
os.environ.setdefault("MKL_NUM_THREADS", "1")

import argparse  # noqa: E402
import json  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402

import sims  # noqa: E402
from baselines.fqi import FQI  # noqa: E402


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--trials", type=int, default=5)
    parser.add_argument("--n-iter", type=int, default=100)
    parser.add_argument("--gamma", type=float, default=0.95)
    parser.add_argument("--n-actions", type=int, default=11)
    parser.add_argument("--n-jobs", type=int, default=2)
    parser.add_argument("--sensor", default="raw", choices=sims.SENSORS)
    parser.add_argument("--out", type=Path, default=None, help="write the rows as JSON here")
    args = parser.parse_args(argv)

    # ---- configuration ----------------------------------------------------------------
    env = sims.make_system("pendulum", sensor=args.sensor)
    starts = env.test_starts()
    rows = []
    print(f"FQI gamma={args.gamma} n_actions={args.n_actions} n_iter={args.n_iter} "
          f"n_jobs={args.n_jobs} sensor={args.sensor}, {len(starts)} test starts x 400 samples")
    print(f"{'trial':>5} {'cost':>8} {'t_up [s]':>9} {'fit [s]':>8} {'s/iter':>7}")
    for i in range(args.trials):
        # ---- data: trial i of the pipeline, seed 0
        rng = np.random.default_rng(np.random.SeedSequence(0, spawn_key=(i, 0)))
        d = sims.babble(env, rng, 20, 400, hold=1)
        # ---- fit
        model = FQI(gamma=args.gamma, u_min=env.u_min, u_max=env.u_max, n_actions=args.n_actions,
                    n_iter=args.n_iter, n_jobs=args.n_jobs, random_state=i)
        t0 = time.perf_counter()
        model.fit(d.observation, d.action, d.next_observation, d.cost, d.terminated)
        fit_s = time.perf_counter() - t0
        # ---- evaluate
        m = sims.metrics(env, sims.rollout(env, model.policy, starts, 400))
        row = {"trial": i, "cost": float(m["cost"].mean()), "t_up": float(m["t_up"].mean()),
               "fit_seconds": fit_s,
               "seconds_per_iteration": float(np.median([h["seconds"] for h in model.history_])),
               "q_change_max_last": model.history_[-1]["q_change_max"]}
        rows.append(row)
        print(f"{i:>5} {row['cost']:>8.3f} {row['t_up']:>9.2f} {fit_s:>8.1f} "
              f"{row['seconds_per_iteration']:>7.3f}", flush=True)

    # ---- report -----------------------------------------------------------------------
    for key in ("cost", "t_up", "fit_seconds"):
        v = np.array([r[key] for r in rows])
        print(f"{key}: {v.mean():.3f} +- {v.std(ddof=1) if len(v) > 1 else 0.0:.3f} (s.d. over trials)")
    if args.out is not None:
        tmp = args.out.with_suffix(args.out.suffix + ".tmp")
        tmp.write_text(json.dumps({"settings": vars(args) | {"out": str(args.out)}, "rows": rows},
                                  indent=1))
        tmp.replace(args.out)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
