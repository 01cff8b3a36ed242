"""``python -m pipeline.report.reproduce``: the paper's Figures 3-5 and Table I, into reports/.

    python -m pipeline.report.reproduce                        # make reproduce (conf/reproduce/paper.yaml)
    python -m pipeline.report.reproduce --tiny --out D         # a tiny budget into D/reports (tests)
    python -m pipeline.report.reproduce launcher=joblib        # the stages on any Hydra launcher
    python -m pipeline.report.reproduce launcher=submitit_slurm hydra.launcher.partition=cpu
    python -m pipeline.report.reproduce --render               # redraw reports/ from reports/data only

A short story in three parts:

1. **Configuration.** Which runs, with which overrides, comes from conf/reproduce/*.yaml and the
   experiment files (their grids, their descriptions); nothing is retyped here.
2. **Compute.** Every run is planned as nodes of the one stage graph (`pipeline.experiment.plan`)
   and all of them are run at once (`pipeline.graph.run`), in this process or in waves on a
   Hydra launcher. Whatever is cached is not recomputed; the result is read from the entries.
3. **Data, then render.** `reports/data/` is written whole from the entries: the per-trial metrics
   of every run, the arrays the figures draw and the runs' settings. Every figure, table and
   number of the text is then rendered from `reports/data/` alone (`render`), so the text can
   hold no number that the runs did not produce. Measured times go to `reports/timing.json` only.
"""

# (python -m pipeline.* imports the package pipeline first: one BLAS thread, before numpy)

from __future__ import annotations

import json
import os
import shutil
import sys
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import polars as pl
from omegaconf import DictConfig, OmegaConf

from pipeline import config as _config
from pipeline import graph
from pipeline.cache import Cache
from pipeline.io import write_csv, write_json, write_parquet, write_text
from pipeline.parallel import process_map
from pipeline.paths import CONF_DIR, Paths
from pipeline.report.budget import load_budget
from pipeline.report.cli import Clock, common_overrides, report_parser, require_inputs, run_report
from pipeline.report.stats import clopper_pearson, paired_success, t_interval
from pipeline.summary import mean_sd, paper

# =============================================================================================
# Configuration: the runs of the reproduction (conf/reproduce/*.yaml)
# =============================================================================================

TABLE1_ROWS = {  # label -> the name in the paper's Table I
    "door_pull": "Pull door", "door_push": "Push door", "door_pull_closer": "Pull w/ closer",
    "door_push_obstacle": "Push w/ obstacle", "door_swing": "Swing door",
    "door_swing_extra": "Swing door (extra data)",
}


def load_spec(budget: str = "paper") -> DictConfig:
    """conf/reproduce/<budget>.yaml (or the budget file at the path `budget`), its `defaults` file
    (a name of conf/reproduce/) merged under it; unchecked (`pipeline.report.budget.load_budget` checks)."""
    given = Path(budget).expanduser()
    path = given if given.suffix in (".yaml", ".yml") and given.is_file() else CONF_DIR / "reproduce" / f"{budget}.yaml"
    if not path.is_file():
        names = sorted(p.stem for p in (CONF_DIR / "reproduce").glob("*.yaml"))
        raise _config.ConfigError(f"no budget file {path}: give one of {', '.join(names)} or the path of a "
                                  "budget file (docs/reports.md)")
    spec = OmegaConf.load(path)
    base = spec.pop("defaults", None)
    if base is not None:
        spec = OmegaConf.merge(load_spec(str(base)), spec)
    spec.budget = budget
    return spec


@dataclass(frozen=True)
class Run:
    """One run of the reproduction: `python -m pipeline <overrides>`."""

    name: str
    experiment: str
    kind: str                   # pendulum | doors
    overrides: tuple[str, ...]
    group: str                  # the spec entry it comes from (fig3, fig4_data, ..., sensitivity)
    sweep_key: str | None = None
    x: float | None = None      # its value of the swept key
    base: str | None = None     # sensitivity: the run it is compared with


def _merge(*groups) -> tuple[str, ...]:
    """Merge 'key=value' lists left to right (a later key wins), keeping first-seen order."""
    merged: dict[str, str] = {}
    for group in groups:
        for text in group:
            key, _, value = str(text).partition("=")
            merged.pop(key, None)
            merged[key] = value
    return tuple(f"{k}={v}" for k, v in merged.items())


def grid(spec: DictConfig, experiment: str, key: str) -> list[float]:
    """The sweep grid of an experiment: the spec's `grids` entry, else its hydra.sweeper.params."""
    if experiment in (spec.get("grids") or {}):
        return [float(v) for v in spec.grids[experiment]]
    exp = OmegaConf.load(CONF_DIR / "experiment" / f"{experiment}.yaml")
    params = OmegaConf.select(exp, "hydra.sweeper.params") or {}
    text = str(params.get(key) or "")  # the key holds dots: not a path
    if not text:
        raise _config.ConfigError(f"experiment {experiment} declares no grid for {key} "
                                  "(hydra.sweeper.params) and the reproduce spec gives none")
    return [float(v) for v in text.split(",")]


def experiment_keys(experiment: str) -> set[str]:
    """The keys an experiment file changes: its own values and its tasks' overrides (not its
    name, description, tasks list or hydra.* sweep)."""
    exp = OmegaConf.to_container(OmegaConf.load(CONF_DIR / "experiment" / f"{experiment}.yaml"))
    keys = {k for k in _flat({k: v for k, v in exp.items()
                              if k not in ("experiment", "description", "tasks", "hydra", "defaults")})}
    for entry in exp.get("tasks") or []:
        keys |= {str(o).partition("=")[0].lstrip("+~") for o in (entry or {}).get("overrides") or []}
    return keys


def _budget(extra: tuple[str, ...], experiment: str) -> list[str]:
    """The budget's overrides of a kind, but those of a key the experiment changes: the command
    line would beat the experiment's own value (sens_doors_iter1's model.max_iter=1)."""
    own = experiment_keys(experiment)
    return [o for o in extra if o.partition("=")[0].lstrip("+~") not in own]


def plan_runs(spec: DictConfig, common: tuple[str, ...]) -> list[Run]:
    """Every run of the spec, in the order they are reported; the budget's overrides of a kind
    leave alone the keys a run's experiment changes (`_budget`)."""
    extra = {kind: tuple(str(o) for o in spec.overrides[kind]) for kind in ("pendulum", "doors")}
    head = (f"trials={int(spec.trials)}",) + common
    runs: list[Run] = []
    for r in spec.runs:
        base = _merge([f"+experiment={r.experiment}"], head, _budget(extra[r.kind], str(r.experiment)),
                      [str(o) for o in r.get("overrides") or []])
        if r.get("sweep") is None:
            runs.append(Run(str(r.name), str(r.experiment), str(r.kind), base, str(r.name)))
            continue
        for x in grid(spec, str(r.experiment), str(r.sweep)):
            value = int(x) if float(x).is_integer() and r.sweep.endswith("n_episodes") else x
            runs.append(Run(f"{r.name}_{x:g}", str(r.experiment), str(r.kind),
                            _merge(base, [f"{r.sweep}={value}"]), str(r.name), str(r.sweep), float(x)))
    for s in spec.sensitivity:
        runs.append(Run(str(s.experiment), str(s.experiment), str(s.kind),
                        _merge([f"+experiment={s.experiment}"], head, _budget(extra[s.kind], str(s.experiment))),
                        "sensitivity",
                        base=str(s.base)))
    return runs


# =============================================================================================
# Compute: every run's nodes in one graph
# =============================================================================================


@dataclass
class Collected:
    """One run, computed: its config and its tasks' results (entries, trial frames)."""

    run: Run
    cfg: DictConfig
    tasks: list  # pipeline.experiment.TaskResult
    plans: list  # pipeline.experiment.TaskPlan per task: its label and checked config

    @property
    def trials(self) -> pl.DataFrame:
        return pl.concat([t.trials for t in self.tasks], how="diagonal_relaxed").with_columns(
            pl.lit(self.run.name).alias("run"))

    @property
    def per_iteration(self) -> pl.DataFrame | None:
        frames = [t.per_iteration for t in self.tasks if t.per_iteration is not None]
        return pl.concat(frames, how="diagonal_relaxed") if frames else None


def readings_node(readings: DictConfig, p) -> graph.Node:
    """The `pendulum_readings` node of the spec's `readings` on the fits of one pendulum task
    (a `pipeline.experiment.TaskPlan`): evaluation only, so no fit is repeated."""
    from pipeline.params import eval_params, system_params

    ev = eval_params(p.cfg)
    params = {"system": system_params(p.cfg), "control_every": ev["control_every"],
              "gamma": p.gamma_sample, "trials": len(p.trials),
              **{k: list(OmegaConf.to_container(readings[k]))
                 for k in ("starts", "horizons", "cost", "action_term", "t_up_angle")}}
    return graph.node("pendulum_readings", params, {f"fit/{i}": t["fit"] for i, t in enumerate(p.trials)})


def _composed_plan(overrides: list[str]):
    """A run's config and its plan (one item of `process_map`: most of a cached run's time)."""
    from pipeline.experiment import plan

    cfg = _config.compose(overrides)
    return cfg, plan(cfg)


def compute(runs: list[Run], launcher: graph.Launcher | None = None, readings: DictConfig | None = None
            ) -> tuple[dict[str, Collected], graph.Outcome, pl.DataFrame | None]:
    """Plan every run, run the whole graph once, and read every run back from its entries
    (and the readings study's table, when the spec has one)."""
    import pipeline.report.stages as report_stages
    from pipeline.experiment import read_simulated

    composed = process_map(_composed_plan, [r.overrides for r in runs])
    cfgs = {r.name: cfg for r, (cfg, _) in zip(runs, composed, strict=True)}
    plans = {r.name: p for r, (_, p) in zip(runs, composed, strict=True)}
    cache = Cache(Paths.from_config(next(iter(cfgs.values())).paths).cache)
    targets = [n for ps in plans.values() for p in ps for n in p.targets]
    study = readings_node(readings, plans[str(readings.run)][0]) if readings is not None else None
    outcome = graph.run(cache, targets + ([study] if study is not None else []), launcher)
    collected = {r.name: Collected(r, cfgs[r.name], [read_simulated(p, outcome) for p in plans[r.name]],
                                   plans[r.name])
                 for r in runs}
    table = pl.read_parquet(outcome[study].file(report_stages.READINGS)) if study is not None else None
    return collected, outcome, table


# =============================================================================================
# Data: reports/data/, written whole from the entries
# =============================================================================================


def _settings(c: Collected) -> dict:
    """What the text says about a run's settings, from its resolved config (one per task)."""
    from pipeline.params import plain, system_params
    from pipeline.stages import make_system

    out = {}
    for p in c.plans:
        one = p.cfg
        env = make_system(system_params(one))
        out[p.label] = {"task": str(one.task.name), "system": plain(one.task.system),
                        "dt": float(env.dt), "seed": int(one.seed), "trials": int(one.trials),
                        "task_params": plain(one.task.params), "data": plain(one.data),
                        "noise": plain(one.noise), "physics": _physics(env),
                        "model": {k: plain(one.model[k]) for k in ("sigma2", "w_min", "gamma",
                                                                    "gamma_period", "max_iter", "tol", "ridge",
                                                                    "rcond", "singular", "policy_improvement")},
                        "eval": {k: plain(one.eval[k]) for k in ("duration", "control_every")}}
    return out


def _physics(env) -> dict:
    """A system's resolved physical and task parameters (sims' dataclass, derived values, the
    task's thresholds and test starts), as the text quotes them."""
    import dataclasses

    import sims

    p = {k: (list(v) if isinstance(v, tuple) else v) for k, v in dataclasses.asdict(env.params).items()}
    starts = np.asarray(env.test_starts(), dtype=float)
    p.update(n_starts=int(starts.shape[0]), start_angles=starts[:, 0].tolist(),
             u_min=env.u_min.tolist(), u_max=env.u_max.tolist(), n_obs=int(env.n_obs))
    if isinstance(env, sims.Pendulum):
        p.update(upright_angle=float(sims.UPRIGHT_ANGLE), sensor=env.sensor)
    else:
        p.update(inertia=float(env.params.hinge_inertia), handle_radius=float(env.params.handle_arm),
                 open_angle=float(sims.OPEN_ANGLE), rest_speed=float(sims.REST_SPEED))
    return p


def _fig3b_arrays(c: Collected) -> dict[str, pl.DataFrame]:
    """Trial 0 of the Fig. 3 run: its training observations, its centres, its test run from q = -pi."""
    import sims
    from lwlspi import LWLSPI
    from pipeline.data.dataset import read_dataset
    from pipeline.stages import DATASET, POLICY

    task = c.tasks[0]
    y = read_dataset(task.file(0, "noise", DATASET)).arrays()[0]
    model = LWLSPI.load(task.file(0, "fit", POLICY))
    obs = np.load(task.file(0, "evaluate", "observation.npy"))
    starts = np.asarray(sims.make_system("pendulum", **dict(c.cfg.task.params)).test_starts())
    i0 = int(np.argmin(starts[:, 0]))  # the start q = -pi
    sigma2 = np.broadcast_to(np.asarray(model.sigma2, dtype=float), (y.shape[1],))
    cols = [f"y{i}" for i in range(y.shape[1])]
    return {
        "fig3b_data": pl.DataFrame(y, schema=cols),
        "fig3b_centres": pl.DataFrame(model.centres_, schema=cols).with_columns(
            *[pl.lit(float(s)).alias(f"sigma2_{i}") for i, s in enumerate(sigma2)]),
        "fig3b_run": pl.DataFrame(obs[i0], schema=cols),
    }


def _fig5_arrays(c: Collected) -> pl.DataFrame:
    """Trial 0 of every door: its babbling (q, qdot) and its test run."""
    from pipeline.data.dataset import read_dataset
    from pipeline.stages import DATASET

    frames = []
    for task in c.tasks:
        train = read_dataset(task.file(0, "noise", DATASET)).frame["state"].to_numpy()[:, :2]
        run = np.load(task.file(0, "evaluate", "state.npy"))[0][:, :2]
        for kind, arr in (("train", train), ("run", run)):
            frames.append(pl.DataFrame({"label": task.label, "task": task.task, "kind": kind,
                                        "q": arr[:, 0], "qdot": arr[:, 1],
                                        "success": bool(task.trials["success"][0] >= 0.5)}))
    return pl.concat(frames)


def _babble_extent(collected: dict[str, Collected]) -> pl.DataFrame:
    """Per door run, task and trial: how far the babbling data reach (max |q| of the states)."""
    from pipeline.data.dataset import read_dataset
    from pipeline.stages import DATASET

    rows = []
    for name, c in collected.items():
        if c.run.kind != "doors":
            continue
        for task in c.tasks:
            for i in range(len(task.entries)):
                q = read_dataset(task.file(i, "noise", DATASET)).frame["state"].to_numpy()[:, 0]
                rows.append({"run": name, "label": task.label, "trial": i, "max_abs_q": float(np.abs(q).max())})
    return pl.DataFrame(rows)


def write_data(collected: dict[str, Collected], data_dir: Path, readings: pl.DataFrame | None = None) -> None:
    """reports/data/, rewritten whole: written into a fresh folder, then swapped in."""
    tmp = data_dir.with_name(f".{data_dir.name}.{os.getpid()}.tmp")
    shutil.rmtree(tmp, ignore_errors=True)
    tmp.mkdir(parents=True)
    opts = {"compression": "zstd", "statistics": False}
    for name, c in collected.items():
        write_parquet(tmp / f"{name}.parquet", c.trials, **opts)
    fig3 = collected["fig3"]
    write_parquet(tmp / "fig3_per_iteration.parquet", fig3.per_iteration, **opts)
    for name, frame in _fig3b_arrays(fig3).items():
        write_parquet(tmp / f"{name}.parquet", frame, **opts)
    write_parquet(tmp / "fig5.parquet", _fig5_arrays(collected["table1"]), **opts)
    write_parquet(tmp / "babble.parquet", _babble_extent(collected), **opts)
    if readings is not None:
        write_parquet(tmp / "readings.parquet", readings, **opts)
    runs = [{"name": c.run.name, "experiment": c.run.experiment, "kind": c.run.kind,
             "group": c.run.group, "sweep_key": c.run.sweep_key, "x": c.run.x, "base": c.run.base,
             "description": c.cfg.get("description"),
             "overrides": [o for o in c.run.overrides if not o.startswith("paths.")],
             "task_overrides": _task_overrides(c), "settings": _settings(c)}
            for c in collected.values()]
    write_json(tmp / "runs.json", {"runs": runs})
    old = data_dir.with_name(f".{data_dir.name}.old.{os.getpid()}")
    if data_dir.exists():
        os.rename(data_dir, old)
    os.rename(tmp, data_dir)
    shutil.rmtree(old, ignore_errors=True)


def _task_overrides(c: Collected) -> dict[str, list[str]]:
    """Per task label: the overrides its experiment file applies (what a sensitivity run changes)."""
    exp = OmegaConf.load(CONF_DIR / "experiment" / f"{c.run.experiment}.yaml")
    tasks = exp.get("tasks")
    if tasks is None:
        flat = _flat(OmegaConf.to_container(exp))
        return {t.label: [f"{k}={v}" for k, v in flat.items() if k not in ("experiment", "description")]
                for t in c.tasks}
    out = {}
    for entry in tasks:
        out[str(entry.get("label") or entry.task)] = [str(t) for t in entry.get("overrides") or []]
    return out


def _flat(d: dict, prefix: str = "") -> dict:
    out = {}
    for k, v in d.items():
        if isinstance(v, dict):
            out.update(_flat(v, f"{prefix}{k}."))
        else:
            out[f"{prefix}{k}"] = v
    return out


# =============================================================================================
# Render: tables and aggregates from reports/data/ alone
# =============================================================================================


def _paired(base: pl.DataFrame, variant: pl.DataFrame, column: str) -> dict:
    """Mean paired difference variant - base of `column` (joined on the trial) and its t-interval."""
    joined = base.select("trial", pl.col(column).alias("b")).join(
        variant.select("trial", pl.col(column).alias("v")), on="trial", how="inner")
    m, lo, hi = t_interval((joined["v"] - joined["b"]).to_list())
    return {f"d_{column}_mean": m, f"d_{column}_lo": lo, f"d_{column}_hi": hi, "pairs": len(joined)}


def door_row(frame: pl.DataFrame) -> dict:
    """Success %, opening time of the successful trials and cost (mean ± s.d.) of one door."""
    success = frame["success"].to_numpy() >= 0.5
    t_mean, t_sd = mean_sd(frame.filter(pl.Series(success))["open_time"].to_list())
    c_mean, c_sd = mean_sd(frame["cost"].to_list())
    s_mean, s_sd = mean_sd(frame.filter(pl.Series(success))["cost"].to_list())
    lo, hi = clopper_pearson(int(success.sum()), len(frame))
    _, c_lo, c_hi = t_interval(frame["cost"].to_list())
    return {"trials": len(frame), "success_pct": 100.0 * float(success.mean()),
            "success_lo": 100.0 * lo, "success_hi": 100.0 * hi,
            "open_time_mean": t_mean, "open_time_sd": t_sd, "cost_mean": c_mean, "cost_sd": c_sd,
            "cost_lo": c_lo, "cost_hi": c_hi,
            "cost_success_mean": s_mean, "cost_success_sd": s_sd,
            "n_models_mean": float(frame["n_models"].mean()), "converged": int(frame["converged"].sum())}


def pendulum_row(frame: pl.DataFrame) -> dict:
    c_mean, c_sd = mean_sd(frame["cost"].to_list())
    t_mean, t_sd = mean_sd(frame["t_up"].to_list())
    k_mean, k_sd = mean_sd(frame["n_models"].to_list())
    _, c_lo, c_hi = t_interval(frame["cost"].to_list())
    _, t_lo, t_hi = t_interval(frame["t_up"].to_list())
    return {"trials": len(frame), "cost_mean": c_mean, "cost_sd": c_sd, "cost_lo": c_lo, "cost_hi": c_hi,
            "t_up_mean": t_mean, "t_up_sd": t_sd, "t_up_lo": t_lo, "t_up_hi": t_hi,
            "n_models_mean": k_mean, "n_models_sd": k_sd, "n_samples": int(frame["n_samples"][0])}


def table1(frame: pl.DataFrame) -> pl.DataFrame:
    """Table I, ours beside the paper's, from the per-trial frame of the table1 run."""
    numbers = paper()
    rows = []
    for label, door in TABLE1_ROWS.items():
        sub = frame.filter(pl.col("label") == label)
        p = numbers[label]
        rows.append({"label": label, "door": door, **door_row(sub),
                     "n_samples": int(sub["n_samples"][0]),
                     "paper_success_pct": float(p["success"]),
                     "paper_open_time_mean": p["open_time"][0], "paper_open_time_sd": p["open_time"][1],
                     "paper_cost_mean": p["cost"][0], "paper_cost_sd": p["cost"][1]})
    return pl.DataFrame(rows)


def sensitivity(data: Data) -> pl.DataFrame:
    """One row per (sensitivity run, task label) beside the same label of its baseline run, with
    the paired differences (variant - baseline, trial by trial: the same seeds) and their intervals."""
    rows = []
    for run in data.runs_in("sensitivity"):
        frame = data.frame(run["name"])
        base_frame = data.frame(run["base"])
        for label in frame["label"].unique(maintain_order=True).to_list():
            sub = frame.filter(pl.col("label") == label)
            task = str(sub["task"][0])
            row = {"run": run["name"], "label": label, "task": task, "what": run["description"],
                   "overrides": " ".join(run["task_overrides"].get(label, []))}
            if task == "pendulum":
                base_sub = base_frame
                ours, base = pendulum_row(sub), pendulum_row(base_sub)
                keys = ("cost_mean", "cost_sd", "cost_lo", "cost_hi", "t_up_mean", "t_up_sd", "t_up_lo",
                        "t_up_hi", "n_models_mean")
                paired = {**_paired(base_sub, sub, "cost"), **_paired(base_sub, sub, "t_up")}
            else:
                base_sub = base_frame.filter(pl.col("label") == label)
                ours, base = door_row(sub), door_row(base_sub)
                keys = ("success_pct", "success_lo", "success_hi", "open_time_mean", "open_time_sd",
                        "cost_mean", "cost_sd", "cost_lo", "cost_hi")
                joined = base_sub.select("trial", pl.col("success").alias("b")).join(
                    sub.select("trial", pl.col("success").alias("v")), on="trial", how="inner")
                paired = {**_paired(base_sub, sub, "cost"),
                          **paired_success(joined["b"].to_numpy() >= 0.5, joined["v"].to_numpy() >= 0.5)}
            row["trials"] = ours["trials"]
            for k in keys:
                row[k] = ours[k]
                row[f"base_{k}"] = base[k]
            row.update(paired)
            rows.append(row)
    return pl.DataFrame(rows, infer_schema_length=None)


READING_KEYS = ("starts", "horizon", "cost_reading", "action_term", "t_up_angle")


def readings_table(frame: pl.DataFrame, numbers: dict) -> pl.DataFrame:
    """The readings study, one row per cell: mean cost and t_up over the trials, their
    CONFIDENCE t-intervals, and whether each interval holds the paper's mean (and both do)."""
    rows = []
    pc, pt = numbers["pendulum"]["cost"][0], numbers["pendulum"]["t_up"][0]
    for key, sub in frame.group_by(list(READING_KEYS), maintain_order=True):
        c, c_lo, c_hi = t_interval(sub["cost"].to_list())
        t, t_lo, t_hi = t_interval(sub["t_up"].to_list())
        cost_in = c_lo is not None and c_lo <= pc <= c_hi
        t_in = t_lo is not None and t_lo <= pt <= t_hi
        rows.append({**dict(zip(READING_KEYS, key, strict=True)), "trials": len(sub),
                     "cost_mean": c, "cost_lo": c_lo, "cost_hi": c_hi, "t_up_mean": t, "t_up_lo": t_lo,
                     "t_up_hi": t_hi, "cost_holds_paper": cost_in, "t_up_holds_paper": t_in,
                     "both_hold_paper": cost_in and t_in})
    return pl.DataFrame(rows, infer_schema_length=None)


class Data:
    """reports/data/, read back: the runs' settings and frames."""

    def __init__(self, data_dir: Path):
        self.dir = Path(data_dir)
        self.runs = json.loads((self.dir / "runs.json").read_text())["runs"]

    def frame(self, name: str) -> pl.DataFrame:
        return pl.read_parquet(self.dir / f"{name}.parquet")

    def runs_in(self, group: str) -> list[dict]:
        return [r for r in self.runs if r["group"] == group]

    def run(self, name: str) -> dict:
        return next(r for r in self.runs if r["name"] == name)

    def settings(self, name: str, label: str | None = None) -> dict:
        s = self.run(name)["settings"]
        return s[label] if label is not None else next(iter(s.values()))


def fig3c_stats(per_it: pl.DataFrame) -> pl.DataFrame:
    return (per_it.group_by("iteration").agg(pl.col("cost").mean().alias("cost_mean"),
                                             pl.col("cost").std(ddof=1).alias("cost_sd"),
                                             pl.col("t_up").mean().alias("t_up_mean"),
                                             pl.col("t_up").std(ddof=1).alias("t_up_sd"),
                                             pl.len().alias("trials"))
            .sort("iteration"))


def noise_on(run: dict) -> str:
    """Which measurements a run corrupts: "y+j", "y" or "j" (from its settings)."""
    on = next(iter(run["settings"].values()))["noise"].get("on") or ["y", "j"]
    return "+".join(sorted(on, key=["y", "j"].index))


def fig4_frame(data: Data) -> pl.DataFrame:
    """Fig. 4's points: the data grid (`fig4_data`) and the noise grids (every group whose runs
    sweep noise.level: one curve per noise.on)."""
    rows = []
    for run in data.runs:
        if run["group"] == "fig4_data":
            r = pendulum_row(data.frame(run["name"]))
            rows.append({"axis": "n_samples", "curve": "clean", "x": float(r["n_samples"]), **r})
        elif run["sweep_key"] == "noise.level":
            r = pendulum_row(data.frame(run["name"]))
            rows.append({"axis": "noise_level", "curve": noise_on(run), "x": run["x"], **r})
    return pl.DataFrame(rows)


ARRAYS = ("fig3_per_iteration", "fig3b_data", "fig3b_centres", "fig3b_run", "fig5", "babble")  # beside the runs'


def render_inputs(reports: Path, readings: bool = False) -> list[Path]:
    """Every file of reports/data/ that `render` reads: runs.json, each run's frame and the
    arrays of the figures, and readings.parquet when the budget made `readings` (timing.json is
    optional)."""
    runs_json = reports / "data" / "runs.json"
    if not runs_json.is_file():
        return [runs_json]
    names = [r["name"] for r in json.loads(runs_json.read_text())["runs"]] + list(ARRAYS)
    names += ["readings"] if readings else []
    return [runs_json, *(reports / "data" / f"{n}.parquet" for n in dict.fromkeys(names))]


def render(reports: Path, readings: bool = False) -> None:
    """Every figure, table and the README of reports/, from reports/data/ and timing.json;
    nothing is written unless every input is there (`render_inputs`; `readings`: the budget has
    a readings study, so readings.parquet is one of them)."""
    from pipeline.report import figures
    from pipeline.report import text as report_text

    require_inputs(render_inputs(reports, readings),
                   f"compute {reports / 'data'} with `python -m pipeline.report.reproduce --out {reports.parent}` "
                   "(no --render), or restore it (the committed one: git checkout -- reports/data)")
    data = Data(reports / "data")
    numbers = paper()
    fig3 = data.frame("fig3")
    draws: list = []  # the figures, drawn at the end over the machine's cores (each a second or more)

    def draw(fn, *args, **kwargs) -> None:
        draws.append((fn, args, kwargs))

    trials = int(data.settings("fig3")["trials"])

    # --- Fig. 3(b): trial 0's data, centres and test run
    y = data.frame("fig3b_data").to_numpy()
    cent = data.frame("fig3b_centres")
    sig_cols = [c for c in cent.columns if c.startswith("sigma2_")]
    sigma2 = [float(cent[c][0]) for c in sig_cols] if len(cent) else [0.0]
    sigma2_v = sigma2[0] if len(set(sigma2)) == 1 else sigma2
    centres = cent.drop(sig_cols).to_numpy()
    run_y = data.frame("fig3b_run").to_numpy()
    sensor = str(data.settings("fig3")["task_params"].get("sensor", "raw"))
    draw(figures.fig3b, reports / "fig3b", y, centres, sigma2_v, run_y, note=f"trial 0, {sensor} angle")
    trial0 = fig3.sort("trial").row(0, named=True)  # the trial the arrays come from
    fig3b = {"n_models": int(trial0["n_models"]), "sigma2": sigma2_v,
             "y_sd": [float(v) for v in y.std(axis=0)],
             "q_range": [float(y[:, 0].min()), float(y[:, 0].max())],
             "radius": float(np.atleast_1d(figures.isoline_radius(sigma2_v))[0]), "sensor": sensor}

    # --- Fig. 3(c)
    f3c = fig3c_stats(data.frame("fig3_per_iteration"))
    draw(figures.fig3c, reports / "fig3c", f3c["iteration"].to_numpy(), f3c["cost_mean"].to_numpy(),
                  f3c["cost_sd"].fill_null(0.0).to_numpy(), int(f3c["trials"].max()),
                  tuple(numbers["pendulum"]["cost"]))

    # --- Fig. 4
    fig4 = fig4_frame(data)
    p = {k: tuple(numbers["pendulum"][k]) for k in ("cost", "t_up")}
    sub = fig4.filter(pl.col("axis") == "n_samples").sort("x")
    stats = {k: (sub[f"{k}_mean"].to_numpy(), sub[f"{k}_sd"].to_numpy()) for k in ("cost", "t_up")}
    draw(figures.fig4, reports / "fig4a", sub["x"].to_numpy(), stats, "number of data N (samples)",
                 "Fig. 4(a): pendulum vs number of data", trials, float(pendulum_row(fig3)["n_samples"]), p,
                 log_x=True)
    noise = fig4.filter(pl.col("axis") == "noise_level")
    curves = {}
    for curve in noise["curve"].unique(maintain_order=True).to_list():
        sub = noise.filter(pl.col("curve") == curve).sort("x")
        curves[curve] = (sub["x"].to_numpy(),
                         {k: (sub[f"{k}_mean"].to_numpy(), sub[f"{k}_sd"].to_numpy()) for k in ("cost", "t_up")})
    clean = pendulum_row(fig3)
    zero = f3c.filter(pl.col("iteration") == 0)
    draw(figures.fig4b, reports / "fig4b", curves, {k: (clean[f"{k}_mean"], clean[f"{k}_sd"]) for k in ("cost", "t_up")},
                  float(zero["cost_mean"][0]) if zero.height else None, trials, p,
                  "Fig. 4(b): pendulum vs noise")

    # --- Fig. 5 and Table I
    import sims

    f5 = data.frame("fig5")
    panels, fig5 = [], []
    for label in f5["label"].unique(maintain_order=True).to_list():
        sub = f5.filter(pl.col("label") == label)
        task = str(sub["task"][0])
        bounds = sims.door_phase_bounds(task.removeprefix("door_"))
        train = sub.filter(pl.col("kind") == "train").select("q", "qdot").to_numpy()
        state = sub.filter(pl.col("kind") == "run").select("q", "qdot").to_numpy()
        ok = bool(sub["success"][0])
        opens = [q for q in (-bounds.q_open, bounds.q_open) if bounds.q_min <= q <= bounds.q_max]
        panels.append({"title": TABLE1_ROWS[label], "train": train, "run": state, "open": opens,
                       "obstacle": getattr(bounds, "q_jam", None),
                       "xlim": (bounds.q_min, bounds.q_max), "outcome": "success" if ok else "failure"})
        fig5.append({"label": label, "success": ok, "q_final": float(state[-1, 0]),
                     "max_abs_q_data": float(np.abs(train[:, 0]).max())})
    draw(figures.fig5, reports / "fig5", panels)
    t1 = table1(data.frame("table1"))
    write_csv(reports / "table1.csv", t1)
    write_text(reports / "table1.md", report_text.table1_markdown(t1, trials, data.settings("table1", "door_pull")))
    sens = sensitivity(data)
    write_csv(reports / "sensitivity.csv", sens)
    readings = readings_table(data.frame("readings"), numbers) if (data.dir / "readings.parquet").is_file() else None
    if readings is not None:
        write_csv(reports / "readings.csv", readings)

    process_map(_draw, draws)
    timing = json.loads((reports / "timing.json").read_text()) if (reports / "timing.json").is_file() else None
    context = {
        "trials": trials, "data": data, "paper": numbers, "pendulum": pendulum_row(fig3),
        "fig3b": fig3b, "fig3c": f3c, "fig4": fig4, "fig5": fig5, "table1": t1,
        "sensitivity": sens, "timing": timing, "readings": readings, "babble": data.frame("babble"),
        "fits": {r["name"]: _fit_stats(data.frame(r["name"]), r) for r in data.runs},
    }
    write_text(reports / "README.md", report_text.readme(context))


def _draw(job) -> None:
    fn, args, kwargs = job
    fn(*args, **kwargs)


def _fit_stats(frame: pl.DataFrame, run: dict) -> dict:
    """Fits that converged, out of the run's fits (its trials setting x its tasks)."""
    return {"converged": int(frame["converged"].sum()),
            "fits": sum(int(s["trials"]) for s in run["settings"].values()),
            "n_iter_mean": float(frame["n_iter"].mean())}


# =============================================================================================
# The whole reproduction, and the command line
# =============================================================================================


def reproduce(out: Path | None = None, budget: str = "paper", launcher: graph.Launcher | None = None,
              cache: Path | None = None) -> Path:
    """Compute (or find), write reports/data/, time, render; returns the reports folder."""
    out, common = common_overrides(out, cache)
    spec = load_budget(budget, "reproduce")
    runs = plan_runs(spec, common)
    paths = Paths.from_config(_config.compose(runs[0].overrides).paths)
    clock = Clock(paths.cache)
    collected, outcome, readings = compute(runs, launcher, spec.get("readings"))
    write_data(collected, paths.reports / "data", readings)
    clock.record(paths.reports / "timing.json", "reproduce", outcome, launcher)
    render(paths.reports, spec.get("readings") is not None)
    return paths.reports


def main(argv: list[str] | None = None) -> int:
    parser = report_parser("python -m pipeline.report.reproduce", __doc__.split("\n")[0], None, "data",
                           shown="paper; tiny with --tiny")
    parser.add_argument("--tiny", action="store_true", help="a tiny budget (conf/reproduce/tiny.yaml), for tests")
    args = parser.parse_args(argv)
    budget = args.budget or ("tiny" if args.tiny else "paper")

    def redraw(reports: Path) -> None:  # --render: the budget says whether a readings study was made
        render(reports, load_budget(budget, "reproduce").get("readings") is not None)

    return run_report(args, lambda launcher: reproduce(args.out, budget, launcher, args.cache), redraw,
                      "reports written to {reports} in {seconds} s (see {reports}/README.md)")


if __name__ == "__main__":
    sys.exit(main())


__all__ = ["Data", "Run", "compute", "load_spec", "main", "plan_runs", "render", "reproduce"]
