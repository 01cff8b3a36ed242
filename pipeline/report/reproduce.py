"""``python -m pipeline.report.reproduce``: the paper's Figures 3-5 and Table I, regenerated into reports/.

    python -m pipeline.report.reproduce                 # everything, 20 trials per point (make reproduce)
    python -m pipeline.report.reproduce --jobs 1        # one process (same bytes, slower)
    python -m pipeline.report.reproduce --tiny --out D  # a tiny budget into D/reports (tests)
    python -m pipeline.report.reproduce --beyond        # pipeline.report.beyond.main(reports dir) instead

Every number comes from `pipeline.stages.run_experiment` and its content-hash cache: the
runs are listed below (`plan`), computed once (in `--jobs` worker processes, each task of a
run a job of its own), then read back from the cache in this process, in a fixed order,
and drawn (`pipeline.report.figures`) and written up (`pipeline.report.text`). A second run finds
every stage in the cache and rewrites the same bytes; only the measured wall time changes.

Outputs under ``<paths.out>/reports/``: fig3b, fig3c, fig4a, fig4b, fig5 (.png and .pdf),
table1.md, table1.csv, sensitivity.csv, data/*.parquet (the per-trial metrics of every
run), timing.json and README.md. See docs/reports.md.
"""

# (python -m pipeline.* imports the package pipeline first: one BLAS thread, before numpy)

from __future__ import annotations

import argparse
import json
import multiprocessing
import sys
import time
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import polars as pl

from pipeline import config as _config
from pipeline.paths import PROJECT_ROOT, Paths

# =============================================================================================
# Configuration: the budget and the runs of the reproduction
# =============================================================================================


@dataclass(frozen=True)
class Budget:
    """How much to run. `FULL` is the paper's budget; `TINY` is for tests."""

    name: str
    trials: int
    fig4_episodes: tuple[int, ...]       # Fig. 4(a) grid: trajectories of 400 samples
    fig4_noise: tuple[float, ...]        # Fig. 4(b) grid: noise variance / data variance
    paper_episodes: int = 20             # the paper's point (8000 samples); reuses the Fig. 3 run
    pendulum: tuple[str, ...] = ()       # extra overrides of every pendulum run
    doors: tuple[str, ...] = ()          # extra overrides of every door run


FULL = Budget("full", trials=20, fig4_episodes=(2, 5, 10, 20, 30), fig4_noise=(0.0, 0.001, 0.01, 0.05, 0.2))
TINY = Budget("tiny", trials=2, fig4_episodes=(1, 2), fig4_noise=(0.0, 0.1), paper_episodes=2,
              pendulum=("data.n_episodes=2", "model.max_iter=2", "eval.duration=2.0"),
              doors=("data.n_steps=120", "model.max_iter=2", "eval.duration=1.0"))

# The sensitivity runs (conf/experiment/sens_*.yaml): each changes one modelling reading the
# paper leaves open; README.md compares each with its baseline run, row by row.
SENSITIVITY = {
    "sens_pendulum_wrapped": "pendulum observation with the wrapped angle (task.params.sensor=wrapped)",
    "sens_doors_hold1": "door babbling with a fresh force every sample, as in the paper (data.hold=1)",
    "sens_doors_gamma_sample": "door gamma = 0.9 per 5 ms sample, as in the paper (model.gamma_period=null)",
    "sens_doors_chord": "door gap as the uncapped chord 2 w sin(|q|/2) (task.params.gap=chord)",
    "sens_doors_iter1": "door policy after one iteration (model.max_iter=1)",
    "sens_doors_handle": "door handle at 0.7 m from the hinge instead of the free edge (task.params.handle_radius=0.7)",
    "sens_doors_stops": "door stops perfectly inelastic, restitution 0 instead of 0.1 (task.params.restitution=0.0)",
}


@dataclass(frozen=True)
class Run:
    """One call of run_experiment: a name, its overrides (as for ``python -m pipeline``)."""

    name: str
    overrides: tuple[str, ...]
    kind: str  # fig3 | fig4_data | fig4_noise | table1 | sensitivity


def _overrides(*groups) -> tuple[str, ...]:
    """Merge 'key=value' lists left to right (a later key wins), keeping first-seen order."""
    merged: dict[str, str] = {}
    for group in groups:
        for text in group:
            key, _, value = text.partition("=")
            merged.pop(key, None)
            merged[key] = value
    return tuple(f"{k}={v}" for k, v in merged.items())


def plan(budget: Budget, out: Path, cache: Path | None = None) -> list[Run]:
    """Every run of the reproduction, in the order they are read back and reported.

    cache : another paths.cache (e.g. an empty folder, to time a cold run); the numbers do
        not depend on it (a key holds no path).
    """
    common = (f"trials={budget.trials}", f"paths.out={out}") + ((f"paths.cache={cache}",) if cache else ())
    pend = _overrides(common, budget.pendulum)
    doors = _overrides(common, budget.doors)
    runs = [Run("fig3", _overrides(["+experiment=fig3"], pend), "fig3")]
    for n in budget.fig4_episodes:
        if n != budget.paper_episodes:  # the paper's point is the Fig. 3 run
            runs.append(Run(f"fig4_data_{n}", _overrides(["+experiment=fig4_data"], pend,
                                                         [f"data.n_episodes={n}"]), "fig4_data"))
    for level in budget.fig4_noise:
        if level != 0.0:
            runs.append(Run(f"fig4_noise_{level:g}", _overrides(["+experiment=fig4_noise"], pend,
                                                               [f"noise.level={level}"]), "fig4_noise"))
    runs.append(Run("table1", _overrides(["+experiment=table1"], doors), "table1"))
    for name in SENSITIVITY:
        base = pend if "pendulum" in name else doors
        runs.append(Run(name, _overrides([f"+experiment={name}"], base), "sensitivity"))
    return runs


# =============================================================================================
# Execution: every task of every run as an independent job, then read back from the cache
# =============================================================================================


def _jobs(runs: list[Run]) -> list[tuple[float, tuple[str, ...], int]]:
    """(estimated cost, overrides, task index) for every task of every run, costliest first."""
    jobs = []
    for run in runs:
        for i, (_, one) in enumerate(_config.check(_config.compose(run.overrides))):
            n = one.data.n_samples or one.data.n_episodes * one.data.n_steps
            per_trial = (2.5 if one.task.system == "pendulum" else 3.0) * n / (8000 if one.task.system == "pendulum" else 3000)
            if one.eval.per_iteration:
                per_trial += 0.45 * (one.model.max_iter + 1)
            jobs.append((per_trial * one.trials, run.overrides, i))
    return sorted(jobs, key=lambda j: -j[0])


def _run_job(overrides: tuple[str, ...], index: int) -> tuple[int, int]:
    """Compute (or find) every stage of one task of one run: (stages computed, stages cached)."""
    from pipeline.stages import run_experiment

    label_cfg = _config.check(_config.compose(overrides))[index][1]
    res = run_experiment(label_cfg, run_dir=None)
    return sum(t.computed for t in res.tasks), sum(t.cached for t in res.tasks)


def pin_sources() -> dict[str, str]:
    """The source digests of every stage's code, taken once, at the start of the reproduction.

    A stage's cache key holds the digest of the sources it runs (pipeline.cache.source_digest,
    memoised per process). Taking them once here, and handing the same digests to every
    worker, keeps all runs of one reproduction on one code version even when a source file
    is edited while it runs (the checkout is shared): the edit is picked up by the next
    reproduction, not half-way through this one.
    """
    from pipeline import cache
    from pipeline.stages import SOURCES

    for modules in SOURCES.values():
        for name in modules:
            cache.source_digest([name])
    return dict(cache._SOURCE_DIGESTS)


def _init_worker(digests: dict[str, str]) -> None:
    from pipeline import cache

    cache._SOURCE_DIGESTS.update(digests)


def compute(runs: list[Run], n_jobs: int) -> tuple[int, int]:
    """Fill the cache for every run, the jobs costliest first, over n_jobs processes.

    Returns (stages computed, stages found in the cache). A stage shared by two jobs (the
    same data set in two runs) is computed once: the second job waits on its cache lock.
    """
    jobs = _jobs(runs)
    digests = pin_sources()
    if n_jobs <= 1:
        counts = [_run_job(ov, i) for _, ov, i in jobs]
    else:
        with ProcessPoolExecutor(n_jobs, mp_context=multiprocessing.get_context("spawn"),
                                 initializer=_init_worker, initargs=(digests,)) as pool:
            counts = [f.result() for f in [pool.submit(_run_job, ov, i) for _, ov, i in jobs]]
    return sum(c for c, _ in counts), sum(c for _, c in counts)


@dataclass
class Collected:
    """What the report needs from one run: its config and the Results of run_experiment."""

    run: Run
    results: object
    cfg: object
    paths: Paths
    extra: dict = field(default_factory=dict)


def collect(runs: list[Run]) -> dict[str, Collected]:
    """Every run read back through run_experiment (each stage a cache hit after `compute`)."""
    from pipeline.stages import run_experiment

    out = {}
    for run in runs:
        cfg = _config.compose(run.overrides)
        res = run_experiment(cfg, run_dir=None)
        out[run.name] = Collected(run, res, cfg, Paths.from_config(cfg.paths))
        late = sum(t.computed for t in res.tasks)
        if late:  # compute() filled the cache for this very config: a stage changed its key
            print(f"warning: run {run.name}: {late} stage(s) computed while collecting "
                  "(their key changed after compute)", file=sys.stderr)
    return out


# =============================================================================================
# Tables: per-trial frames and their aggregates (the numbers of every figure and table)
# =============================================================================================

_PATH_COLUMNS = ("policy", "evaluation")
TABLE1_ROWS = {  # label -> the name in the paper's Table I
    "door_pull": "Pull door", "door_push": "Push door", "door_pull_closer": "Pull w/ closer",
    "door_push_obstacle": "Push w/ obstacle", "door_swing": "Swing door",
    "door_swing_extra": "Swing door (extra data)",
}


def trial_frame(c: Collected) -> pl.DataFrame:
    """The per-trial metrics of a run without the (machine-specific) cache paths."""
    frame = c.results.trials
    return frame.drop([col for col in _PATH_COLUMNS if col in frame.columns]).with_columns(
        pl.lit(c.run.name).alias("run"))


def _mean_sd(values) -> tuple[float | None, float | None]:
    from pipeline.stages import _mean_sd as stages_mean_sd

    return stages_mean_sd(values)


def door_row(frame: pl.DataFrame) -> dict:
    """Success %, opening time of the successful trials and cost (mean ± s.d.) of one door."""
    success = frame["success"].to_numpy() >= 0.5
    t_mean, t_sd = _mean_sd(frame.filter(pl.Series(success))["open_time"].to_list())
    c_mean, c_sd = _mean_sd(frame["cost"].to_list())
    s_mean, s_sd = _mean_sd(frame.filter(pl.Series(success))["cost"].to_list())
    return {"trials": len(frame), "success_pct": 100.0 * float(success.mean()),
            "open_time_mean": t_mean, "open_time_sd": t_sd, "cost_mean": c_mean, "cost_sd": c_sd,
            "cost_success_mean": s_mean, "cost_success_sd": s_sd,
            "n_models_mean": float(frame["n_models"].mean()), "converged": int(frame["converged"].sum())}


def pendulum_row(frame: pl.DataFrame) -> dict:
    c_mean, c_sd = _mean_sd(frame["cost"].to_list())
    t_mean, t_sd = _mean_sd(frame["t_up"].to_list())
    k_mean, k_sd = _mean_sd(frame["n_models"].to_list())
    return {"trials": len(frame), "cost_mean": c_mean, "cost_sd": c_sd, "t_up_mean": t_mean,
            "t_up_sd": t_sd, "n_models_mean": k_mean, "n_models_sd": k_sd,
            "n_samples": int(frame["n_samples"][0])}


def table1(frame: pl.DataFrame) -> pl.DataFrame:
    """Table I, ours beside the paper's, from the per-trial frame of the table1 run."""
    from pipeline.stages import PAPER

    rows = []
    for label, door in TABLE1_ROWS.items():
        sub = frame.filter(pl.col("label") == label)
        paper = PAPER[label]
        rows.append({"label": label, "door": door, **door_row(sub),
                     "n_samples": int(sub["n_samples"][0]),
                     "paper_success_pct": float(paper["success"]),
                     "paper_open_time_mean": paper["open_time"][0], "paper_open_time_sd": paper["open_time"][1],
                     "paper_cost_mean": paper["cost"][0], "paper_cost_sd": paper["cost"][1]})
    return pl.DataFrame(rows)


def sensitivity(collected: dict[str, Collected]) -> pl.DataFrame:
    """One row per (sensitivity run, task label) beside the same label of its baseline run."""
    base_door = trial_frame(collected["table1"])
    base_pend = trial_frame(collected["fig3"])
    rows = []
    for name, what in SENSITIVITY.items():
        if name not in collected:
            continue
        frame = trial_frame(collected[name])
        for label in frame["label"].unique(maintain_order=True).to_list():
            sub = frame.filter(pl.col("label") == label)
            task = str(sub["task"][0])
            row = {"run": name, "label": label, "task": task, "what": what,
                   "overrides": " ".join(_run_overrides(collected[name], label))}
            if task == "pendulum":
                ours, base = pendulum_row(sub), pendulum_row(base_pend)
                keys = ("cost_mean", "cost_sd", "t_up_mean", "t_up_sd", "n_models_mean")
            else:
                ours = door_row(sub)
                base = door_row(base_door.filter(pl.col("label") == task))
                keys = ("success_pct", "open_time_mean", "open_time_sd", "cost_mean", "cost_sd")
            row["trials"] = ours["trials"]
            for k in keys:
                row[k] = ours[k]
                row[f"base_{k}"] = base[k]
            rows.append(row)
    return pl.DataFrame(rows, infer_schema_length=None)


def _run_overrides(c: Collected, label: str) -> list[str]:
    """The overrides a sensitivity task applies over its baseline (from its experiment file)."""
    from omegaconf import OmegaConf

    exp = OmegaConf.load(_config.CONF_DIR / "experiment" / f"{c.run.name}.yaml")
    tasks = exp.get("tasks")
    if tasks is None:
        return [f"{k}={v}" for k, v in _flat(OmegaConf.to_container(exp)).items()
                if k not in ("experiment",)]
    for entry in tasks:
        if str(entry.get("label") or entry.task) == label:
            return [str(t) for t in entry.get("overrides") or []]
    return []


def _flat(d: dict, prefix: str = "") -> dict:
    out = {}
    for k, v in d.items():
        if isinstance(v, dict):
            out.update(_flat(v, f"{prefix}{k}."))
        else:
            out[f"{prefix}{k}"] = v
    return out


# =============================================================================================
# Figures: arrays from the cached files of the runs
# =============================================================================================


def _cache_file(c: Collected, task_index: int, trial: int, stage: str, name: str) -> Path:
    key = c.results.tasks[task_index].keys[trial][stage]
    return c.paths.stage_dir(stage) / key / name


def draw_fig3b(c: Collected, reports: Path) -> dict:
    from lwlspi import LWLSPI
    from pipeline.data.dataset import read_dataset
    from pipeline.report import figures
    from pipeline.stages import DATASET

    task = c.results.tasks[0]
    ds = read_dataset(_cache_file(c, 0, 0, "noise", DATASET))
    model = LWLSPI.load(task.trials["policy"][0])
    obs = np.load(Path(task.trials["evaluation"][0]) / "observation.npy")
    starts = np.asarray(__import__("sims").make_system("pendulum", **dict(c.cfg.task.params)).test_starts())
    i0 = int(np.argmin(starts[:, 0]))  # the start q = -pi
    sensor = str(c.cfg.task.params.get("sensor", "raw"))
    figures.fig3b(reports / "fig3b", ds.arrays()[0], model.centres_, model.sigma2, obs[i0],
                  note=f"trial 0, {sensor} angle")
    y = ds.arrays()[0]
    return {"n_models": int(model.centres_.shape[0]), "sigma2": model.sigma2,
            "y_sd": [float(v) for v in y.std(axis=0)],
            "q_range": [float(y[:, 0].min()), float(y[:, 0].max())],
            "radius": float(np.atleast_1d(figures.isoline_radius(model.sigma2))[0]), "sensor": sensor}


def draw_fig3c(c: Collected, reports: Path) -> pl.DataFrame:
    from pipeline.report import figures
    from pipeline.stages import PAPER

    per_it = c.results.per_iteration
    stats = (per_it.group_by("iteration").agg(pl.col("cost").mean().alias("cost_mean"),
                                              pl.col("cost").std(ddof=1).alias("cost_sd"),
                                              pl.col("t_up").mean().alias("t_up_mean"),
                                              pl.col("t_up").std(ddof=1).alias("t_up_sd"),
                                              pl.len().alias("trials"))
             .sort("iteration"))
    figures.fig3c(reports / "fig3c", stats["iteration"].to_numpy(), stats["cost_mean"].to_numpy(),
                  stats["cost_sd"].fill_null(0.0).to_numpy(), int(stats["trials"].max()),
                  PAPER["pendulum"]["cost"])
    return stats


def draw_fig4(collected: dict[str, Collected], budget: Budget, reports: Path) -> pl.DataFrame:
    from pipeline.report import figures
    from pipeline.stages import PAPER

    rows = []
    base = pendulum_row(trial_frame(collected["fig3"]))
    for n in budget.fig4_episodes:
        r = base if n == budget.paper_episodes else pendulum_row(trial_frame(collected[f"fig4_data_{n}"]))
        rows.append({"axis": "n_samples", "x": float(r["n_samples"]), **r})
    for level in budget.fig4_noise:
        r = base if level == 0.0 else pendulum_row(trial_frame(collected[f"fig4_noise_{level:g}"]))
        rows.append({"axis": "noise_level", "x": float(level), **r})
    frame = pl.DataFrame(rows)
    paper = {k: PAPER["pendulum"][k] for k in ("cost", "t_up")}
    for axis, stem, xlabel, title, paper_x, log_x in (
            ("n_samples", "fig4a", "number of data N (samples)", "Fig. 4(a): pendulum vs number of data",
             float(base["n_samples"]), True),
            ("noise_level", "fig4b", "noise level (noise variance / data variance)",
             "Fig. 4(b): pendulum vs noise on y and j", 0.0, False)):
        sub = frame.filter(pl.col("axis") == axis).sort("x")
        stats = {k: (sub[f"{k}_mean"].to_numpy(), sub[f"{k}_sd"].to_numpy()) for k in ("cost", "t_up")}
        figures.fig4(reports / stem, sub["x"].to_numpy(), stats, xlabel, title, budget.trials,
                     paper_x, paper, log_x=log_x)
    return frame


def draw_fig5(c: Collected, reports: Path) -> list[dict]:
    import sims
    from pipeline.data.dataset import read_dataset
    from pipeline.report import figures
    from pipeline.stages import DATASET

    panels, info = [], []
    for ti, task in enumerate(c.results.tasks):
        kind = str(task.task).removeprefix("door_")
        bounds = sims.door_phase_bounds(kind)
        ds = read_dataset(_cache_file(c, ti, 0, "noise", DATASET))
        train = ds.frame["state"].to_numpy()[:, :2]
        state = np.load(Path(task.trials["evaluation"][0]) / "state.npy")[0][:, :2]
        ok = bool(task.trials["success"][0] >= 0.5)
        opens = [q for q in (-bounds.q_open, bounds.q_open) if bounds.q_min <= q <= bounds.q_max]
        panels.append({"title": TABLE1_ROWS[task.label], "train": train, "run": state, "open": opens,
                       "obstacle": getattr(bounds, "q_jam", None),
                       "xlim": (bounds.q_min, bounds.q_max), "outcome": "success" if ok else "failure"})
        info.append({"label": task.label, "success": ok, "q_final": float(state[-1, 0]),
                     "max_abs_q_data": float(np.abs(train[:, 0]).max())})
    figures.fig5(reports / "fig5", panels)
    return info


# =============================================================================================
# Writing
# =============================================================================================


def _write_parquet(frame: pl.DataFrame, path: Path) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.tmp")
    frame.write_parquet(tmp, compression="zstd", statistics=False)
    tmp.replace(path)


def _write_text(text: str, path: Path) -> None:
    tmp = path.with_name(f".{path.name}.tmp")
    tmp.write_text(text)
    tmp.replace(path)


def _write_csv(frame: pl.DataFrame, path: Path) -> None:
    tmp = path.with_name(f".{path.name}.tmp")
    frame.write_csv(tmp)
    tmp.replace(path)


def cache_is_empty(cache: Path) -> bool:
    """True when the cache holds no entry at all (a cold start): no ``<stage>/<key>/`` folder."""
    if not cache.is_dir():
        return True
    return not any(p.is_dir() and not p.name.startswith(".")
                   for stage in cache.iterdir() if stage.is_dir() for p in stage.iterdir())


def _timing(reports: Path, seconds: float, computed: int, cached: int, n_jobs: int, budget: str,
            cold: bool) -> dict:
    """timing.json: this run, and the last run that started from an empty cache (a cold run).

    Within one cold run some stages are still found in the cache: runs that share a data set
    (e.g. Fig. 4's noise levels share Fig. 3's babbling data) compute it once.
    """
    path = reports / "timing.json"
    old = {}
    if path.is_file():
        try:
            old = json.loads(path.read_text())
        except ValueError:
            old = {}
    import os

    t = os.times()
    cpu = t.user + t.system + t.children_user + t.children_system  # this process and its workers
    this = {"seconds": round(seconds, 1), "cpu_seconds": round(cpu, 1),
            "stages_computed": computed, "stages_cached": cached,
            "jobs": n_jobs, "budget": budget, "cpus": os.cpu_count(),
            "load_average_1min_at_end": round(os.getloadavg()[0], 2), "cpu_model": _cpu_model()}
    this["cold_start"] = cold
    timing = {"this_run": this, "cold": this if cold else old.get("cold")}
    _write_text(json.dumps(timing, indent=1, sort_keys=True) + "\n", path)
    return timing


def _cpu_model() -> str:
    """The CPU's name (non-converging runs differ between CPU types: docs/reports.md)."""
    import platform

    try:
        info = Path("/proc/cpuinfo").read_text().splitlines()
    except OSError:
        return platform.processor() or platform.machine()
    name = next((x.split(":", 1)[1].strip() for x in info if x.startswith("model name")), platform.machine())
    flags = set(next((x.split(":", 1)[1].split() for x in info if x.startswith("flags")), []))
    isa = "AVX-512" if "avx512f" in flags else "AVX2" if "avx2" in flags else ""
    return f"{name}, {isa}" if isa else name


def reproduce(out: Path = PROJECT_ROOT, budget: Budget = FULL, n_jobs: int = 2,
              cache: Path | None = None) -> Path:
    """Run, collect, draw and write everything; returns the reports folder."""
    from pipeline.report import text as report_text

    t0 = time.perf_counter()
    out = Path(out).expanduser().resolve()
    runs = plan(budget, out, None if cache is None else Path(cache).expanduser().resolve())
    cache_root = Paths.from_config(_config.compose(runs[0].overrides).paths).cache
    cold = cache_is_empty(cache_root)
    computed, cached = compute(runs, n_jobs)
    collected = collect(runs)
    reports = collected["fig3"].paths.reports
    (reports / "data").mkdir(parents=True, exist_ok=True)

    # --- per-trial data of every run
    for name, c in collected.items():
        _write_parquet(trial_frame(c), reports / "data" / f"{name}.parquet")
    _write_parquet(collected["fig3"].results.per_iteration, reports / "data" / "fig3_per_iteration.parquet")

    # --- figures and tables
    fig3b = draw_fig3b(collected["fig3"], reports)
    fig3c = draw_fig3c(collected["fig3"], reports)
    fig4 = draw_fig4(collected, budget, reports)
    fig5 = draw_fig5(collected["table1"], reports)
    t1 = table1(trial_frame(collected["table1"]))
    _write_csv(t1, reports / "table1.csv")
    _write_text(report_text.table1_markdown(t1, budget.trials), reports / "table1.md")
    sens = sensitivity(collected)
    _write_csv(sens, reports / "sensitivity.csv")

    timing = _timing(reports, time.perf_counter() - t0, computed, cached, n_jobs, budget.name, cold)
    context = {
        "budget": budget, "runs": runs, "pendulum": pendulum_row(trial_frame(collected["fig3"])),
        "fig3b": fig3b, "fig3c": fig3c, "fig4": fig4, "fig5": fig5, "table1": t1,
        "sensitivity": sens, "timing": timing,
        "fits": {name: _fit_stats(trial_frame(c)) for name, c in collected.items()},
        "limits": _limits(reports),
    }
    _write_text(report_text.readme(context), reports / "README.md")
    return reports


def _fit_stats(frame: pl.DataFrame) -> dict:
    return {"converged": int(frame["converged"].sum()), "fits": len(frame),
            "n_iter_mean": float(frame["n_iter"].mean())}


def _limits(reports: Path) -> dict | None:
    path = reports / "limits.json"
    if not path.is_file():
        return None
    try:
        return json.loads(path.read_text())
    except ValueError:
        return None


# =============================================================================================
# Command line
# =============================================================================================


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m pipeline.report.reproduce", description=__doc__.split("\n")[0])
    parser.add_argument("--out", type=Path, default=PROJECT_ROOT,
                        help="paths.out: the root of .cache/ and reports/ (default: the project root)")
    parser.add_argument("--cache", type=Path, default=None,
                        help="paths.cache (default <out>/.cache); an empty folder times a cold run")
    parser.add_argument("--jobs", type=int, default=2, help="worker processes for the runs (default 2)")
    parser.add_argument("--tiny", action="store_true", help="a tiny budget (2 trials, small data), for tests")
    parser.add_argument("--beyond", action="store_true",
                        help="run pipeline.report.beyond.main(<out>/reports) instead of the paper's results")
    args = parser.parse_args(argv)
    if args.jobs < 1:
        parser.error(f"--jobs must be >= 1, got {args.jobs}")
    if args.beyond:
        try:
            from pipeline.report import beyond
        except ModuleNotFoundError as e:
            if e.name != "pipeline.report.beyond":
                raise
            print("error: --beyond needs pipeline/beyond.py, which does not exist yet "
                  "(another module's work); run `make reproduce` for the paper's results", file=sys.stderr)
            return 2
        beyond.main(Path(args.out).expanduser().resolve() / "reports")
        return 0
    t0 = time.perf_counter()
    reports = reproduce(args.out, TINY if args.tiny else FULL, args.jobs, args.cache)
    print(f"reports written to {reports} in {time.perf_counter() - t0:.0f} s "
          f"(see {reports / 'README.md'})")
    return 0


if __name__ == "__main__":
    sys.exit(main())


__all__ = ["FULL", "TINY", "Budget", "Run", "main", "plan", "reproduce"]
