"""Beyond the paper: each improvement, the global LSPI baseline and the DP limit, side by side.

    python -m pipeline.report.reproduce --beyond        # make reproduce-beyond: writes reports/beyond.*
    python -m pipeline.report.beyond [--trials N] [--jobs J] [--out DIR]

Every LWLSPI variant is a list of ``python -m pipeline`` overrides, run through
`pipeline.stages.run_experiment` and its content-hash cache: the same seeded trials as the
default run (trial i babbles with SeedSequence(seed, spawn_key=(i, 0))), so every variant
is paired with the paper's configuration by seed. The global LSPI baseline
(`baselines.global_lspi`) and the Gymnasium check are not pipeline stages; their per-trial
results are cached as JSON under ``<paths.out>/.cache/beyond/`` (written atomically, keyed
by the content hash of the settings and of the sources they run).

Outputs: ``reports/beyond.md`` (tables with 95 % t-intervals of the paired differences),
``reports/beyond.png`` / ``.pdf`` and ``reports/best_pendulum_summary.json`` /
``best_doors_summary.json`` (what ``python -m pipeline +experiment=best_*`` prints). The limit column comes from ``reports/limits.json``
(benchmarks/limits.py).
"""

# (python -m pipeline.* imports the package pipeline first: one BLAS thread, before numpy)

from __future__ import annotations

import argparse
import json
import os
import sys
import time
import warnings
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from pipeline.paths import PROJECT_ROOT

# =============================================================================================
# Configuration: the variants (each a list of pipeline overrides) and the baselines
# =============================================================================================

BEST_PENDULUM = ("+experiment=best_pendulum",)
BEST_DOORS = ("+experiment=best_doors",)


@dataclass(frozen=True)
class Variant:
    name: str
    overrides: tuple[str, ...]
    what: str
    base: str = "literal"  # the row its paired differences are taken against (same seeds); "" = none


PENDULUM = [
    Variant("literal", (), base="", what="the paper's configuration: raw angle, gamma 0.85 per sample, sigma2 0.125, local LSTD, last iterate"),
    # --- each switch alone, on the paper's configuration
    Variant("select_train", ("++model.extra.select_iterate=train",), "keep the iterate with the smallest Bellman residual on the data"),
    Variant("select_heldout", ("++model.extra.select_iterate=heldout",), "the same on 20 % held-out transitions (not fitted)"),
    Variant("damping_0.5", ("++model.extra.damping=0.5", "model.max_iter=50"), "averaged policy updates, bar theta = (theta + bar theta_old) / 2"),
    Variant("gamma_0.9", ("model.gamma=0.9",), "longer horizon alone: gamma 0.9 per sample"),
    Variant("wrapped", ("++task.params.sensor=wrapped",), "angle wrapped to [-pi, pi)"),
    Variant("cos_sin", ("++task.params.sensor=cos_sin",), "angle as (cos q, sin q)"),
    # --- the ladder to the best configuration
    Variant("cos_sin+std", ("++task.params.sensor=cos_sin", "++model.extra.obs_scale=std", "model.sigma2=0.05"),
            "+ observations standardised, sigma2 = 0.05 data variances"),
    Variant("cos_sin+std+blended", ("++task.params.sensor=cos_sin", "++model.extra.obs_scale=std", "model.sigma2=0.05",
                                    "++model.extra.evaluation=blended", "model.max_iter=1000"),
            "+ blended successor value in the TD target"),
    Variant("cos_sin+std+blended+gamma_0.9", ("++task.params.sensor=cos_sin", "++model.extra.obs_scale=std", "model.sigma2=0.05",
                                              "++model.extra.evaluation=blended", "model.max_iter=1000", "model.gamma=0.9"),
            "+ gamma 0.9 per sample"),
    Variant("best", BEST_PENDULUM, "+ sigma2 0.08 data variances for cos q, sin q and 0.03 for qdot: "
            "conf/experiment/best_pendulum.yaml"),
    # --- variations of the best configuration
    Variant("best-local", BEST_PENDULUM + ("++model.extra.evaluation=local",), "best, but the paper's local LSTD"),
    Variant("best+gamma_0.95", BEST_PENDULUM + ("model.gamma=0.95",), "best with gamma 0.95"),
    Variant("best+damping_0.5", BEST_PENDULUM + ("++model.extra.damping=0.5",), "best with averaged updates"),
    Variant("best+select_heldout", BEST_PENDULUM + ("++model.extra.select_iterate=heldout",), "best, iterate chosen on held-out data"),
    Variant("best+raw_weights", BEST_PENDULUM + ("++model.extra.normalise_weights=false",),
            "best with raw activations as the weights of (13) (the policy still blends normalised weights)"),
    # --- the choices above were made on seed 0's 20 data sets; seed 1 gives 20 fresh ones
    Variant("literal, seed 1", ("seed=1",), "the paper's configuration on 20 fresh data sets (validation)", base=""),
    Variant("best, seed 1", BEST_PENDULUM + ("seed=1",), "best on the same 20 fresh data sets (validation)",
            base="literal, seed 1"),
]

DOORS = [
    Variant("table1", ("+experiment=table1",), "the documented reading (hold 10, gamma per 50 ms), local LSTD"),
    Variant("best_doors", BEST_DOORS, "conf/experiment/best_doors.yaml: hold 20, one iteration"),
    Variant("hold20+select", ("+experiment=table1", "data.hold=20", "++model.extra.select_iterate=train"),
            "hold 20, 20 iterations, the iterate with the smallest Bellman residual on the data"),
]

# The global LSPI baseline: the observation reading where it did best in exploration.
GLOBAL = {"sensor": "wrapped", "gamma": 0.85, "n_centres": 15, "width": 1.0, "max_iter": 20}
GYM = {"env": "Pendulum-v1", "dt": 0.05, "n_episodes": 40, "trials": 5, "test_episodes": 10}  # dt: Pendulum-v1's

CODE = ("sims", "lwlspi", "baselines", "pipeline.report.beyond", "pipeline.data.gym_adapter")


# =============================================================================================
# Running: LWLSPI variants through the pipeline; the baselines through a small JSON cache
# =============================================================================================


def _run_variant(overrides: tuple[str, ...], out: str, trials: int) -> tuple[list[dict], list[dict]]:
    """All tasks of one variant (through the pipeline cache): one row per (task, trial), and the
    run's summary.json entries (one per task)."""
    from pipeline import config
    from pipeline.stages import run_experiment

    cfg = config.compose([*overrides, f"paths.out={out}", f"trials={trials}"])
    res = run_experiment(cfg, run_dir=None)
    rows = [{k: v for k, v in row.items() if k not in ("policy", "evaluation")}
            for row in res.trials.iter_rows(named=True)]
    return rows, res.summary


def write_summaries(out_dir: Path, runs: dict[tuple[str, ...], list[dict]], limits: dict | None) -> None:
    """<name>_summary.json for each `python -m pipeline +experiment=<name>` run in `runs`
    (overrides -> its summary.json entries): no run folder, paths or times (same bytes), each
    entry with the paper's numbers (already in it) and the DP limit beside them."""
    from pipeline.records import _atomic_write, _nan_to_none

    lim = (limits or {}).get("tasks", {})
    for overrides, entries in runs.items():
        name = overrides[0].split("=", 1)[1]
        tasks = [{**e, "limit": lim.get(e["label"], lim.get(e["task"]))} for e in entries]
        doc = {"experiment": name, "command": f"python -m pipeline {' '.join(overrides)}",
               "tasks": _nan_to_none(tasks)}
        text = json.dumps(doc, indent=1, sort_keys=True) + "\n"
        _atomic_write(out_dir / f"{name}_summary.json", lambda p, text=text: p.write_text(text))


def _cached(cache: Path, doc: dict, compute) -> dict:
    from pipeline.cache import code_version, digest
    from pipeline.records import _atomic_write

    key = digest({"doc": doc, "code": code_version(1, CODE)})
    path = cache / f"{key}.json"
    if path.is_file():
        return json.loads(path.read_text())
    value = compute()
    _atomic_write(path, lambda p: p.write_text(json.dumps(value, sort_keys=True)))
    return value


def _global_trial(i: int, settings: dict) -> dict:
    import sims
    from baselines.global_lspi import GlobalLSPI
    from pipeline.stages import seed_for

    env = sims.make_system("pendulum", sensor=settings["sensor"])
    tr = sims.babble(env, np.random.default_rng(seed_for(0, i, "generate")), 20, 400)
    t0 = time.perf_counter()
    m = GlobalLSPI(gamma=settings["gamma"], u_min=env.u_min, u_max=env.u_max, n_centres=settings["n_centres"],
                   width=settings["width"], max_iter=settings["max_iter"])
    m.fit(tr.observation, tr.action, tr.next_observation, tr.cost, tr.terminated)
    fit_s = time.perf_counter() - t0
    met = sims.metrics(env, sims.rollout(env, m.policy, env.test_starts(), 400))
    return {"trial": i, "cost": float(met["cost"].mean()), "t_up": float(met["t_up"].mean()),
            "converged": bool(m.converged_), "n_iter": m.n_iter_, "n_models": m.n_features_,
            "fit_seconds": fit_s, "seconds_per_iter": float(np.median([h["seconds"] for h in m.history_]))}


def _gym_trial(i: int, settings: dict, variant: str) -> dict:
    import gymnasium as gym

    from lwlspi import LWLSPI
    from pipeline.data.gym_adapter import babble_env, run_policy
    from pipeline.stages import _model, seed_for

    env = gym.make(settings["env"])
    tr = babble_env(env, np.random.default_rng(seed_for(0, i, "generate")), settings["n_episodes"])
    lo, hi = env.action_space.low.astype(float), env.action_space.high.astype(float)
    if variant == "literal":  # the paper's settings, as a user would take them over
        m = LWLSPI(sigma2=0.125, w_min=0.03, gamma=0.85, u_min=lo, u_max=hi)
    else:  # the best_pendulum model, unchanged (Pendulum-v1 observes cos q, sin q, qdot already)
        m = _model(best_pendulum_params(settings["dt"]), (lo, hi))
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        m.fit(tr.observation, tr.action, tr.next_observation, tr.cost, terminal=tr.terminated)
    r = run_policy(env, m.policy, settings["test_episodes"], seed=10_000 + 100 * i)
    return {"trial": i, "return": float(np.mean(r["returns"])), "converged": bool(m.converged_),
            "n_iter": m.n_iter_, "n_models": int(m.centres_.shape[0])}


def best_pendulum_params(dt: float) -> dict:
    """`pipeline.stages.model_params` of conf/experiment/best_pendulum.yaml for a system sampled
    every dt seconds (the Gymnasium check builds its model from these with `stages._model`)."""
    from pipeline import config
    from pipeline.stages import model_params

    return model_params(config.check(config.compose(list(BEST_PENDULUM)))[0][1], dt)


def time_fits(trial: int = 0) -> list[dict]:
    """Wall time of one fit of literal, best and global LSPI on the same trial's data (not cached:
    the pipeline stores no timings, so its bytes stay reproducible)."""
    import sims
    from baselines.global_lspi import GlobalLSPI
    from lwlspi import LWLSPI
    from pipeline import config
    from pipeline.stages import _model, model_params, seed_for

    out = []
    for name, overrides in (("literal", ()), ("best", BEST_PENDULUM)):
        cfg = config.check(config.compose(list(overrides)))[0][1]
        env = sims.make_system("pendulum", **dict(cfg.task.params))
        tr = sims.babble(env, np.random.default_rng(seed_for(0, trial, "generate")), 20, 400)
        m: LWLSPI = _model(model_params(cfg, env.dt), (env.u_min, env.u_max))
        t0 = time.perf_counter()
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            m.fit(tr.observation, tr.action, tr.next_observation, tr.cost, tr.terminated)
        wall = time.perf_counter() - t0
        out.append({"name": name, "fit_s": wall, "n_iter": m.n_iter_,
                    "ms_iter": 1e3 * float(np.median([h["seconds"] for h in m.history_]))})
    env = sims.make_system("pendulum", sensor=GLOBAL["sensor"])
    tr = sims.babble(env, np.random.default_rng(seed_for(0, trial, "generate")), 20, 400)
    g = GlobalLSPI(gamma=GLOBAL["gamma"], u_min=env.u_min, u_max=env.u_max, n_centres=GLOBAL["n_centres"],
                   width=GLOBAL["width"], max_iter=GLOBAL["max_iter"])
    t0 = time.perf_counter()
    g.fit(tr.observation, tr.action, tr.next_observation, tr.cost, tr.terminated)
    out.append({"name": "global LSPI", "fit_s": time.perf_counter() - t0, "n_iter": g.n_iter_,
                "ms_iter": 1e3 * float(np.median([h["seconds"] for h in g.history_]))})
    return out


def discounted_limit(gamma: float = 0.9) -> dict:
    """The DP controller that optimises the gamma-discounted cost (best_pendulum's horizon) on
    the known model, scored on the undiscounted test metric; grid refined as for the limit."""
    from baselines.dp import limit_metrics

    r = limit_metrics("pendulum", refine=True, discount=gamma)
    return {"gamma": gamma, **{k: float(r[k]) for k in ("cost_mean", "cost_sd", "t_up_mean", "t_up_sd")}}


def _baseline_job(kind: str, i: int, cache: str, variant: str = "") -> dict:
    if kind == "global":
        return _cached(Path(cache), {"kind": "global", "trial": i, **GLOBAL}, lambda: _global_trial(i, GLOBAL))
    switches = best_pendulum_params(GYM["dt"]) if variant == "best" else {}  # the yaml is part of the key
    return _cached(Path(cache), {"kind": "gym", "trial": i, "variant": variant, "switches": switches, **GYM},
                   lambda: _gym_trial(i, GYM, variant))


# =============================================================================================
# Statistics
# =============================================================================================


def paired_ci(a, b, level: float = 0.95) -> tuple[float, float, float]:
    """Mean of the paired differences a - b and its t-interval: (mean, low, high)."""
    from scipy import stats

    d = np.asarray(a, dtype=float) - np.asarray(b, dtype=float)
    n = d.size
    m = float(d.mean())
    if n < 2:
        return m, float("nan"), float("nan")
    half = float(stats.t.ppf(0.5 + level / 2, n - 1) * d.std(ddof=1) / np.sqrt(n))
    return m, m - half, m + half


def _ms(v) -> str:
    v = np.asarray(v, dtype=float)
    return f"{v.mean():.2f} ± {v.std(ddof=1) if v.size > 1 else 0.0:.2f}"


def _ci(a, b) -> str:
    m, lo, hi = paired_ci(a, b)
    return f"{m:+.2f} [{lo:+.2f}, {hi:+.2f}]"


# =============================================================================================
# Report
# =============================================================================================


def _by_trial(rows, task):
    rows = sorted((r for r in rows if r["label"] == task), key=lambda r: r["trial"])
    return {k: np.array([r[k] for r in rows], dtype=float) for k in ("cost", "t_up", "success", "converged",
                                                                      "n_iter", "n_models", "seconds_per_iter")
            if rows and k in rows[0]}


def write_report(out_dir: Path, pend: dict, doors: dict, glob: list[dict], gym: dict, limits: dict | None,
                 trials: int, wall: float, timing: list[dict], discounted: dict | None = None) -> None:
    from pipeline.stages import PAPER

    lim = (limits or {}).get("tasks", {})
    lit = _by_trial(pend["literal"], "pendulum")
    L = ["# Beyond the paper: improvements, a global baseline and the limit", "",
         f"Written by `python -m pipeline.report.reproduce --beyond` (pipeline/beyond.py) in {wall:.0f} s. "
         f"{trials} seeded trials per row (the default run's trials, so rows are paired by seed); "
         "mean ± s.d. over trials; Δ = variant − literal, mean of the paired differences with its "
         "95 % t-interval (the seed-1 rows: against literal on seed 1). Docs: docs/beyond.md.", "",
         "## Pendulum (8000 babbling samples, 10 test starts, 10 s)", "",
         "| variant | cost | t_up (s) | converged | iterations | K | Δ cost [95 % CI] | Δ t_up [95 % CI] | what |",
         "|---|---|---|---|---|---|---|---|---|"]
    p = PAPER["pendulum"]
    L.append(f"| paper (Sec. IV-A) | {p['cost'][0]:.2f} ± {p['cost'][1]:.2f} | {p['t_up'][0]:.2f} ± {p['t_up'][1]:.2f} "
             "| – | – | 88 | – | – | the published numbers |")
    names = [v.name for v in PENDULUM]
    for v in PENDULUM:
        t = _by_trial(pend[v.name], "pendulum")
        b = _by_trial(pend[v.base], "pendulum") if v.base else None
        delta = "– | –" if b is None else f"{_ci(t['cost'], b['cost'])} | {_ci(t['t_up'], b['t_up'])}"
        L.append(f"| {v.name} | {_ms(t['cost'])} | {_ms(t['t_up'])} | {int(t['converged'].sum())}/{len(t['cost'])} "
                 f"| {t['n_iter'].mean():.0f} | {t['n_models'].mean():.0f} | {delta} | {v.what} |")
    g = {k: np.array([r[k] for r in glob], dtype=float) for k in glob[0]}
    L.append(f"| global LSPI | {_ms(g['cost'])} | {_ms(g['t_up'])} | {int(g['converged'].sum())}/{len(g['cost'])} "
             f"| {g['n_iter'].mean():.0f} | {g['n_models'].mean():.0f} features "
             f"| {_ci(g['cost'], lit['cost'])} | {_ci(g['t_up'], lit['t_up'])} | baselines.global_lspi: "
             f"{GLOBAL['n_centres']}x{GLOBAL['n_centres']} RBF grid x quadratic in u, {GLOBAL['sensor']} angle, "
             f"gamma {GLOBAL['gamma']} (fit {g['fit_seconds'].mean():.1f} s) |")
    if "pendulum" in lim:
        lp = lim["pendulum"]
        L.append(f"| limit (DP, known model) | {lp['cost_mean']:.2f} ± {lp['cost_sd']:.2f} | {lp['t_up_mean']:.2f} ± "
                 f"{lp['t_up_sd']:.2f} | – | – | – | – | – | reports/limits.json (sd over the 10 starts) |")
    if discounted:
        d = discounted
        L.append(f"| limit at gamma {d['gamma']} (DP, known model) | {d['cost_mean']:.2f} ± {d['cost_sd']:.2f} "
                 f"| {d['t_up_mean']:.2f} ± {d['t_up_sd']:.2f} | – | – | – | – | – | the best any controller can do "
                 f"when it optimises best's discounted cost (gamma {d['gamma']} per sample), scored undiscounted "
                 "(sd over the 10 starts) |")
    L += ["", "Targets for best: t_up ≥ 8.0 s, cost ≤ −7.5, s.d. of t_up ≤ 0.5 s, ≥ 19/20 converged.", "",
          "| trials | t_up (s) | cost | s.d. of t_up (s) | converged | median t_up (s) | median cost | trials with t_up < 7 s |",
          "|---|---|---|---|---|---|---|---|"]
    for name, what in (("best", "seed 0 (the choices were made here)"), ("best, seed 1", "seed 1 (fresh data sets)")):
        bt = _by_trial(pend[name], "pendulum")
        L.append(f"| {what} | {bt['t_up'].mean():.2f} | {bt['cost'].mean():.2f} | {bt['t_up'].std(ddof=1):.2f} "
                 f"| {int(bt['converged'].sum())}/{len(bt['cost'])} | {np.median(bt['t_up']):.2f} "
                 f"| {np.median(bt['cost']):.2f} | {int((bt['t_up'] < 7).sum())} |")
    L += ["",
          "Fit time on trial 0's data (this machine, one BLAS thread, other jobs running; "
          "benchmarks/bench_variants.py times every switch):", "",
          "| model | fit (s) | iterations | ms / iteration (median) |", "|---|---|---|---|"]
    L += [f"| {t['name']} | {t['fit_s']:.2f} | {t['n_iter']} | {t['ms_iter']:.1f} |" for t in timing]
    L += [""]
    # doors
    L += ["## Doors (3000 samples; swing_extra 21000)", "",
          "| door | " + " | ".join(f"{v.name} success | {v.name} cost" for v in DOORS)
          + f" | Δ success (points) {DOORS[1].name} − {DOORS[0].name} [95 % CI] | Δ cost [95 % CI] | paper | limit |",
          "|---|" + "---|---|" * len(DOORS) + "---|---|---|---|"]
    labels = sorted({r["label"] for r in doors[DOORS[0].name]}, key=lambda s: list(PAPER).index(s) if s in PAPER else 99)
    for lab in labels:
        cells = []
        for v in DOORS:
            t = _by_trial(doors[v.name], lab)
            cells.append(f"{100 * t['success'].mean():.0f} % | {_ms(t['cost'])}" if t else "– | –")
        pp = PAPER.get(lab, {})
        lt = lim.get(lab, lim.get(lab.replace("_extra", ""), {}))
        limit = f"{lt['cost_mean']:.2f}" if "cost_mean" in lt else "–"
        a, b = _by_trial(doors[DOORS[1].name], lab), _by_trial(doors[DOORS[0].name], lab)
        ds = paired_ci(100 * a["success"], 100 * b["success"])
        cells.append(f"{ds[0]:+.0f} [{ds[1]:+.0f}, {ds[2]:+.0f}] | {_ci(a['cost'], b['cost'])}")
        L.append(f"| {lab} | " + " | ".join(cells) + f" | {pp.get('success', '–')} %, {pp.get('cost', ['–'])[0]} | {limit} |")
    L += ["", f"## Generality: Gymnasium {GYM['env']} ({GYM['n_episodes']} babbling episodes of 200 steps, "
          f"{GYM['trials']} trials, {GYM['test_episodes']} test episodes each; return, higher is better)", "",
          "| variant | return | converged | K | Δ return [95 % CI] |", "|---|---|---|---|---|"]
    gl = np.array([r["return"] for r in gym["literal"]])
    for name, rows in gym.items():
        r = np.array([x["return"] for x in rows])
        conv = sum(x["converged"] for x in rows)
        k = np.mean([x["n_models"] for x in rows])
        L.append(f"| {name} | {_ms(r)} | {conv}/{len(rows)} | {k:.0f} | {'–' if name == 'literal' else _ci(r, gl)} |")
    L += ["", "Rows are reproducible one by one: every pendulum/door row is `python -m pipeline` with the overrides "
          "listed in pipeline/beyond.py (PENDULUM, DOORS)."]
    (out_dir / "beyond.md").write_text("\n".join(L) + "\n")
    _plot(out_dir, pend, names, g, lim.get("pendulum"), doors, labels)


def _plot(out_dir: Path, pend: dict, names: list[str], g: dict, limit: dict | None, doors: dict,
          door_labels: list[str]) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from pipeline.stages import PAPER

    labels = ["paper", *names, "global LSPI"] + (["limit"] if limit else [])
    fig = plt.figure(figsize=(17, 5.8))
    grid = fig.add_gridspec(1, 3, width_ratios=(1, 1, 1.1))
    axes = [fig.add_subplot(grid[0, 0])]
    axes.append(fig.add_subplot(grid[0, 1], sharey=axes[0]))
    door_ax = fig.add_subplot(grid[0, 2])
    for ax, key in zip(axes, ("t_up", "cost"), strict=True):
        means, sds = [PAPER["pendulum"][key][0]], [PAPER["pendulum"][key][1]]
        for n in names:
            v = _by_trial(pend[n], "pendulum")[key]
            means.append(v.mean())
            sds.append(v.std(ddof=1))
        means.append(g[key].mean())
        sds.append(g[key].std(ddof=1))
        if limit:
            means.append(limit[f"{key}_mean"])
            sds.append(0.0)
        colors = ["0.6"] + ["C0" if n.startswith("literal") else "C2" if n in ("best", "best, seed 1") else "C1"
                            for n in names] + ["C4"] \
            + (["k"] if limit else [])
        ax.barh(range(len(labels)), means, xerr=sds, color=colors, capsize=2)
        ax.set_xlabel({"t_up": "t_up (s), higher is better", "cost": "cost (sum of j dt), lower is better"}[key])
        ax.grid(axis="x", alpha=0.3)
    axes[0].set_yticks(range(len(labels)), labels)
    axes[0].invert_yaxis()
    plt.setp(axes[1].get_yticklabels(), visible=False)
    axes[0].set_title("pendulum (20 trials per row)")
    # doors: success rate per door, paper and each door variant (the limit opens every door)
    rows = [("paper", {lab: PAPER.get(lab, {}).get("success", float("nan")) for lab in door_labels}, "0.6")]
    rows += [(v.name, {lab: 100 * _by_trial(doors[v.name], lab)["success"].mean() for lab in door_labels},
              "C2" if v.name == "best_doors" else "C0" if v.name == "table1" else "C1") for v in DOORS]
    width = 0.8 / len(rows)
    for r, (name, rates, color) in enumerate(rows):
        door_ax.bar(np.arange(len(door_labels)) + (r - (len(rows) - 1) / 2) * width,
                    [rates[lab] for lab in door_labels], width, label=name, color=color)
    door_ax.axhline(100, color="k", lw=1, ls="--", label="limit (DP): 100 %")
    door_ax.set_xticks(range(len(door_labels)),
                       [lab.replace("door_", "").replace("_", " ") for lab in door_labels], rotation=20)
    door_ax.set_ylabel("success (%), 20 trials per bar")
    door_ax.set_ylim(0, 135)
    door_ax.set_yticks(range(0, 101, 20))
    door_ax.set_title("doors")
    door_ax.legend(fontsize=8, loc="upper center", ncol=3)
    door_ax.grid(axis="y", alpha=0.3)
    fig.suptitle("Paper, literal reproduction, each variant, global LSPI and the DP limit (mean ± s.d. over trials)")
    fig.tight_layout()
    for ext in ("png", "pdf"):
        tmp = out_dir / f".beyond.{os.getpid()}.{ext}"
        fig.savefig(tmp, dpi=110, format=ext, metadata={"CreationDate": None} if ext == "pdf" else None)
        os.replace(tmp, out_dir / f"beyond.{ext}")
    plt.close(fig)


# =============================================================================================
# Entry points
# =============================================================================================


def main(out_dir, trials: int = 20, jobs: int = 2) -> Path:
    """Run (or read from the cache) every row and write out_dir/beyond.md, .png, .pdf."""
    t0 = time.perf_counter()
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    out = str(out_dir.parent)
    cache = str(Path(out) / ".cache" / "beyond")
    with ProcessPoolExecutor(max_workers=jobs) as pool:
        fut_p = {v.name: pool.submit(_run_variant, v.overrides, out, trials) for v in PENDULUM}
        fut_d = {v.name: pool.submit(_run_variant, v.overrides, out, trials) for v in DOORS}
        fut_g = [pool.submit(_baseline_job, "global", i, cache) for i in range(trials)]
        fut_y = {name: [pool.submit(_baseline_job, "gym", i, cache, name) for i in range(GYM["trials"])]
                 for name in ("literal", "best")}
        pend_runs = {k: f.result() for k, f in fut_p.items()}
        door_runs = {k: f.result() for k, f in fut_d.items()}
        glob = [f.result() for f in fut_g]
        gym = {k: [f.result() for f in fs] for k, fs in fut_y.items()}
    discounted = _cached(Path(cache), {"kind": "dp", "system": "pendulum", "gamma": 0.9}, discounted_limit)
    limits_path = out_dir / "limits.json"
    limits = json.loads(limits_path.read_text()) if limits_path.is_file() else None
    pend = {k: rows for k, (rows, _) in pend_runs.items()}
    doors = {k: rows for k, (rows, _) in door_runs.items()}
    write_summaries(out_dir, {BEST_PENDULUM: pend_runs["best"][1], BEST_DOORS: door_runs["best_doors"][1]}, limits)
    timing = time_fits()
    write_report(out_dir, pend, doors, glob, gym, limits, trials, time.perf_counter() - t0, timing, discounted)
    print(f"wrote {out_dir / 'beyond.md'} and beyond.png/.pdf in {time.perf_counter() - t0:.0f} s")
    return out_dir / "beyond.md"


def _cli(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m pipeline.report.beyond", description=__doc__.split("\n")[0])
    ap.add_argument("--out", type=Path, default=PROJECT_ROOT, help="paths.out (reports go to OUT/reports)")
    ap.add_argument("--trials", type=int, default=20)
    ap.add_argument("--jobs", type=int, default=2)
    a = ap.parse_args(argv)
    main(a.out.expanduser().resolve() / "reports", trials=a.trials, jobs=a.jobs)
    return 0


if __name__ == "__main__":
    sys.exit(_cli())
