"""FQI (Extra-Trees, Ernst 2005) on the paper pendulum: quality and fit time per trial.

    python benchmarks/probe_fqi.py [--trials 5] [--n-iter 100] [--n-jobs 2] [--sensor raw]
                                   [--task pendulum | --task Pendulum-v1] [--out F.json]

Data of trial i is exactly the pipeline's (seed 0): ``sims.babble`` of 20 x 400 samples,
hold 1, from ``SeedSequence(0, spawn_key=(i, 0))``. Each fitted policy runs from the
paper's 10 test starts for 400 samples (10 s); cost and t_up are the means over the starts
(``sims.metrics``). Settings are those of the issue's probe: gamma 0.95 per sample, 11
torques, 100 iterations, Ernst's forest (50 trees, K = all inputs, n_min = 2).
``--sensor`` picks the pendulum's observation (raw: the paper's unwrapped angle; cos_sin:
best_pendulum's (cos q, sin q, q')); the babbled states are the same for every sensor.
``--task Pendulum-v1`` (or another Gymnasium id) instead babbles 8000 uniform-random
transitions through ``pipeline.data.gym_adapter`` (40 episodes of 200 steps, reset seeds
from the trial's generator) and scores the mean return over 50 fresh episodes (reset seeds
10^6 + 1000 i + 0..49); cost = -reward, as the adapter defines it.
Run on purpose; nothing here is a test.
"""

import os

# ---- BLAS threading is set once, before numpy is imported -----------------------------
os.environ.setdefault("OMP_NUM_THREADS", "1")
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
os.environ.setdefault("MKL_NUM_THREADS", "1")

# pipeline before numpy: it pins the numpy / OpenBLAS kernels (see pipeline/__init__.py)
from pipeline.data.gym_adapter import babble_env, run_policy  # noqa: E402

# isort: split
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
    parser.add_argument("--task", default="pendulum", help="pendulum, or a Gymnasium id")
    parser.add_argument("--out", type=Path, default=None, help="write the rows as JSON here")
    args = parser.parse_args(argv)

    # ---- configuration ----------------------------------------------------------------
    gym_task = args.task != "pendulum"
    if gym_task:
        import gymnasium

        env = gymnasium.make(args.task)
        u_min, u_max = env.action_space.low.astype(float), env.action_space.high.astype(float)
        scores = ("return",)
    else:
        env = sims.make_system("pendulum", sensor=args.sensor)
        u_min, u_max, starts = env.u_min, env.u_max, env.test_starts()
        scores = ("cost", "t_up")
    rows = []
    print(f"FQI on {args.task} gamma={args.gamma} n_actions={args.n_actions} n_iter={args.n_iter} "
          f"n_jobs={args.n_jobs}" + ("" if gym_task else f" sensor={args.sensor}, 10 test starts x 400 samples"))
    print(f"{'trial':>5} " + " ".join(f"{k:>8}" for k in scores) + f" {'fit [s]':>8} {'s/iter':>7}")
    for i in range(args.trials):
        # ---- data: trial i of the pipeline, seed 0
        rng = np.random.default_rng(np.random.SeedSequence(0, spawn_key=(i, 0)))
        d = babble_env(env, rng, 40, 200) if gym_task else sims.babble(env, rng, 20, 400, hold=1)
        # ---- fit
        model = FQI(gamma=args.gamma, u_min=u_min, u_max=u_max, n_actions=args.n_actions,
                    n_iter=args.n_iter, n_jobs=args.n_jobs, random_state=i)
        t0 = time.perf_counter()
        model.fit(d.observation, d.action, d.next_observation, d.cost, d.terminated)
        fit_s = time.perf_counter() - t0
        # ---- evaluate
        if gym_task:
            res = run_policy(env, model.policy, 50, seed=10**6 + 1000 * i)
            row = {"trial": i, "return": float(res["returns"].mean())}
        else:
            m = sims.metrics(env, sims.rollout(env, model.policy, starts, 400))
            row = {"trial": i, "cost": float(m["cost"].mean()), "t_up": float(m["t_up"].mean())}
        row |= {"fit_seconds": fit_s,
                "seconds_per_iteration": float(np.median([h["seconds"] for h in model.history_])),
                "q_change_max_last": model.history_[-1]["q_change_max"]}
        rows.append(row)
        print(f"{i:>5} " + " ".join(f"{row[k]:>8.3f}" for k in scores)
              + f" {fit_s:>8.1f} {row['seconds_per_iteration']:>7.3f}", flush=True)

    # ---- report -----------------------------------------------------------------------
    for key in (*scores, "fit_seconds"):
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
