"""``python -m pipeline.report.beyond``: each improvement, the global LSPI baseline, the Gymnasium
check and the DP limits, side by side (make reproduce-beyond).

    python -m pipeline.report.beyond                          # conf/reproduce/beyond.yaml
    python -m pipeline.report.beyond launcher=joblib          # the stages on any Hydra launcher
    python -m pipeline.report.beyond --budget beyond_tiny --out D   # tests
    python -m pipeline.report.beyond --render                 # redraw from reports/beyond_data/ only

The same story as `pipeline.report.reproduce`: **configuration** from conf/reproduce/beyond.yaml
(every variant is a list of ``python -m pipeline`` overrides on the default run's seeded
trials, so every row is paired by seed with the paper's configuration); **compute** every
variant's trials, every baseline trial and every limit as nodes of the one stage graph, in one
run; **data** into ``reports/beyond_data/`` (rewritten whole) and ``reports/limits.json``;
**render** ``reports/beyond.md``, ``beyond.png``/``.pdf`` and ``best_*_summary.json`` from the
data alone. Times go to ``reports/timing.json`` only.
"""

# (python -m pipeline.* imports the package pipeline first: one BLAS thread, before numpy)

from __future__ import annotations

import json
import os
import shutil
import sys
from pathlib import Path

import numpy as np
import polars as pl
from omegaconf import OmegaConf

from pipeline import config as _config
from pipeline import graph
from pipeline.cache import Cache
from pipeline.io import atomic_write, write_json, write_parquet, write_text
from pipeline.parallel import process_map
from pipeline.paths import Paths
from pipeline.report.budget import load_budget
from pipeline.report.cli import Clock, common_overrides, report_parser, require_inputs, run_report
from pipeline.report.stats import paired_ci, paired_success_ci
from pipeline.summary import paper

DATA = "beyond_data"

# =============================================================================================
# Compute: the nodes of every row
# =============================================================================================


def _composed(job: tuple[str, list[str]]):
    """A variant's plan ("plan": [TaskPlan]) or a gym variant's checked config ("gym")."""
    from pipeline.experiment import plan

    kind, overrides = job
    cfg = _config.compose(overrides)
    return plan(cfg) if kind == "plan" else _config.check(cfg)[0][1]


def plan_nodes(spec, common: tuple[str, ...]) -> dict:
    """Every node of the report: {"pendulum"|"doors": {variant: [TaskPlan]}, "global": [nodes],
    "gym": {variant: [nodes]}, "limits": {name: node}}. The variants' configs are composed and
    checked over the machine's cores (`pipeline.parallel.process_map`): most of a cached run."""
    from pipeline.params import model_params, seed_doc, seed_for

    trials = int(spec.trials)
    extra = {k: [str(o) for o in (spec.get("overrides") or {}).get(k, [])] for k in ("pendulum", "doors")}
    variants = [(kind, str(v.name), [*map(str, v.overrides), f"trials={trials}", *common, *extra[kind]])
                for kind in ("pendulum", "doors") for v in spec[kind]]
    gym = spec.gym
    jobs = [("plan", o) for _, _, o in variants] + [("gym", [str(o) for o in v.overrides]) for v in gym.variants]
    done = process_map(_composed, jobs)
    nodes: dict = {"pendulum": {}, "doors": {}, "global": [], "gym": {}, "limits": {}}
    for (kind, name, _), plans in zip(variants, done[:len(variants)], strict=True):
        nodes[kind][name] = plans
    g = OmegaConf.to_container(spec.global_lspi)
    data = {"n_episodes": int(spec.global_data.n_episodes), "n_steps": int(spec.global_data.n_steps)}
    duration = float(nodes["pendulum"]["literal"][0].cfg.eval.duration)  # the rows it is paired with
    for i in range(trials):
        nodes["global"].append(graph.node("global_lspi", {
            "settings": g, "data": data, "seed": seed_doc(seed_for(0, i, "generate")), "duration": duration}))
    for v, cfg in zip(gym.variants, done[len(variants):], strict=True):
        model = model_params(cfg, float(gym.dt))
        nodes["gym"][str(v.name)] = [graph.node("gym_check", {
            "env": str(gym.env), "n_episodes": int(gym.n_episodes), "test_episodes": int(gym.test_episodes),
            "seed": seed_doc(seed_for(0, i, "generate")), "test_seed": 10_000 + 100 * i, "model": model})
            for i in range(int(gym.trials))]
    for lim in spec.limits:
        args = {k: v for k, v in OmegaConf.to_container(lim).items() if k not in ("name", "task")}
        nodes["limits"][str(lim.name)] = graph.node("dp_limit", {"task": str(lim.task), "arguments": args})
    return nodes


def _targets(nodes: dict) -> list[graph.Node]:
    out = [n for kind in ("pendulum", "doors") for plans in nodes[kind].values() for p in plans for n in p.targets]
    out += nodes["global"] + [n for ns in nodes["gym"].values() for n in ns] + list(nodes["limits"].values())
    return out


# =============================================================================================
# Data: reports/beyond_data/ and reports/limits.json, from the entries
# =============================================================================================


def write_data(spec, nodes: dict, outcome: graph.Outcome, reports: Path) -> None:
    from pipeline.experiment import read_simulated
    from pipeline.report.baseline_stages import read

    tmp = reports / f".{DATA}.{os.getpid()}.tmp"
    shutil.rmtree(tmp, ignore_errors=True)
    tmp.mkdir(parents=True)
    summaries = {}
    for kind in ("pendulum", "doors"):
        frames = []
        for name, plans in nodes[kind].items():
            results = [read_simulated(p, outcome, entries=False) for p in plans]  # (the tables only)
            summaries[(kind, name)] = [r.summary for r in results]
            frames += [r.trials.with_columns(pl.lit(name).alias("variant")) for r in results]
        write_parquet(tmp / f"{kind}.parquet", pl.concat(frames, how="diagonal_relaxed"))
    write_parquet(tmp / "global.parquet", pl.DataFrame(
        [{"trial": i, **read(outcome[n])} for i, n in enumerate(nodes["global"])]))
    write_parquet(tmp / "gym.parquet", pl.DataFrame(
        [{"variant": v, "trial": i, **read(outcome[n])} for v, ns in nodes["gym"].items() for i, n in enumerate(ns)]))
    limits = {name: read(outcome[n]) for name, n in nodes["limits"].items()}
    variants = {kind: [OmegaConf.to_container(v) for v in spec[kind]] for kind in ("pendulum", "doors")}
    write_json(tmp / "rows.json", {"variants": variants, "global_lspi": OmegaConf.to_container(spec.global_lspi),
                                   "global_data": OmegaConf.to_container(spec.global_data),
                                   "gym": OmegaConf.to_container(spec.gym), "targets": OmegaConf.to_container(spec.targets),
                                   "summaries": {f"{k}/{n}": s for (k, n), s in summaries.items()}})
    final = reports / DATA
    old = reports / f".{DATA}.old.{os.getpid()}"
    if final.exists():
        os.rename(final, old)
    os.rename(tmp, final)
    shutil.rmtree(old, ignore_errors=True)
    write_json(reports / "limits.json", {
        "what": "DP limit per task: finite-horizon value iteration with the known model on a grid over "
                "the true state; mean/sd over the paper's test starts of sum(j*dt) (pipeline stage dp_limit)",
        "command": "make reproduce-beyond (conf/reproduce/beyond.yaml, limits)", "tasks": limits})


# =============================================================================================
# Formatting (the intervals: pipeline.report.stats)
# =============================================================================================


def _ms(v) -> str:
    """mean ± s.d.; one trial has no s.d. (–), not 0."""
    v = np.asarray(v, dtype=float)
    return f"{v.mean():.2f} ± {v.std(ddof=1):.2f}" if v.size > 1 else f"{v.mean():.2f} ± –"


def _ci(a, b) -> str:
    """Δ [95 % t-interval]; one pair has no interval (–), not nan."""
    m, lo, hi = paired_ci(a, b)
    return f"{m:+.2f} [{lo:+.2f}, {hi:+.2f}]" if np.size(a) > 1 else f"{m:+.2f} [–, –]"


# =============================================================================================
# Render: beyond.md, beyond.png/.pdf and the best_* summaries, from the data alone
# =============================================================================================


def _by_trial(frame: pl.DataFrame, variant: str, label: str) -> dict[str, np.ndarray]:
    sub = frame.filter((pl.col("variant") == variant) & (pl.col("label") == label)).sort("trial")
    return {k: sub[k].cast(pl.Float64).to_numpy() for k in ("cost", "t_up", "success", "converged", "n_iter", "n_models")
            if k in sub.columns and len(sub)}


def write_summaries(reports: Path, rows: dict, limits: dict) -> None:
    """<name>_summary.json for each `+experiment=<name>` variant: its summary.json entries (paper
    numbers in them) with the DP limit beside them; no paths or times (the same bytes)."""
    for kind, v in (("pendulum", "best"), ("doors", "best_doors")):
        entries = rows["summaries"].get(f"{kind}/{v}")
        if entries is None:
            continue
        variant = next(x for x in rows["variants"][kind] if x["name"] == v)
        name = variant["overrides"][0].split("=", 1)[1]
        tasks = [{**e, "limit": limits.get(e["label"], limits.get(e["task"]))} for e in entries]
        doc = {"experiment": name, "command": f"python -m pipeline {' '.join(variant['overrides'])}", "tasks": tasks}
        write_json(reports / f"{name}_summary.json", doc)


FRAMES = ("pendulum", "doors", "global", "gym")  # beyond_data/<name>.parquet


def render(reports: Path) -> None:
    """beyond.md, beyond.png/.pdf and the best_* summaries from beyond_data/ and limits.json;
    nothing is written unless every input is there."""
    data = reports / DATA
    require_inputs([data / "rows.json", *(data / f"{n}.parquet" for n in FRAMES), reports / "limits.json"],
                   f"compute them with `python -m pipeline.report.beyond --out {reports.parent}` (no --render), "
                   f"or restore them (the committed ones: git checkout -- reports/{DATA} reports/limits.json)")
    rows = json.loads((data / "rows.json").read_text())
    pend, doors = pl.read_parquet(data / "pendulum.parquet"), pl.read_parquet(data / "doors.parquet")
    glob, gym = pl.read_parquet(data / "global.parquet"), pl.read_parquet(data / "gym.parquet")
    limits = json.loads((reports / "limits.json").read_text())["tasks"]
    write_summaries(reports, rows, limits)
    write_text(reports / "beyond.md", report(rows, pend, doors, glob, gym, limits))
    plot(reports, rows, pend, doors, glob, limits)


def report(rows: dict, pend: pl.DataFrame, doors: pl.DataFrame, glob: pl.DataFrame, gym: pl.DataFrame,
           limits: dict) -> str:
    P = paper()
    pv, dv = rows["variants"]["pendulum"], rows["variants"]["doors"]
    trials = int(pend["trial"].max()) + 1
    lit = _by_trial(pend, "literal", "pendulum")
    L = ["# Beyond the paper: improvements, a global baseline and the limit", "",
         "Written by `make reproduce-beyond` (`python -m pipeline.report.beyond`, the rows of "
         f"conf/reproduce/beyond.yaml). {trials} seeded trials per row (the default run's trials, so rows are "
         "paired by seed); mean ± s.d. over trials; Δ = variant − its base (literal unless said), the mean of "
         "the paired differences with its 95 % t-interval; for success rates an exact (McNemar, Clopper-Pearson) "
         "interval. Measured times are in timing.json. Docs: docs/beyond.md.", "",
         f"## Pendulum ({int(pend['n_samples'].max())} babbling samples per data set)", "",
         "| variant | cost | t_up (s) | converged | iterations | K | Δ cost [95 % CI] | Δ t_up [95 % CI] | what |",
         "|---|---|---|---|---|---|---|---|---|"]
    p = P["pendulum"]
    L.append(f"| paper (Sec. IV-A) | {p['cost'][0]:.2f} ± {p['cost'][1]:.2f} | {p['t_up'][0]:.2f} ± {p['t_up'][1]:.2f} "
             f"| – | – | {p['n_models']} | – | – | the published numbers |")
    for v in pv:
        t = _by_trial(pend, v["name"], "pendulum")
        base = v.get("base", "literal")
        b = _by_trial(pend, base, "pendulum") if base else None
        delta = "– | –" if b is None else f"{_ci(t['cost'], b['cost'])} | {_ci(t['t_up'], b['t_up'])}"
        what = v["what"] + (f" (Δ against {base})" if base not in ("literal", "") else "")
        L.append(f"| {v['name']} | {_ms(t['cost'])} | {_ms(t['t_up'])} | {int(t['converged'].sum())}/{len(t['cost'])} "
                 f"| {t['n_iter'].mean():.0f} | {t['n_models'].mean():.0f} | {delta} | {what} |")
    g = {k: glob[k].cast(pl.Float64).to_numpy() for k in ("cost", "t_up", "converged", "n_iter", "n_models")}
    gs = rows["global_lspi"]
    L.append(f"| global LSPI | {_ms(g['cost'])} | {_ms(g['t_up'])} | {int(g['converged'].sum())}/{len(g['cost'])} "
             f"| {g['n_iter'].mean():.0f} | {g['n_models'].mean():.0f} features "
             f"| {_ci(g['cost'], lit['cost'])} | {_ci(g['t_up'], lit['t_up'])} | baselines.global_lspi: "
             f"{gs['n_centres']}x{gs['n_centres']} RBF grid x quadratic in u, {gs['sensor']} angle, gamma {gs['gamma']} |")
    for name, what in (("pendulum", "the undiscounted test metric"),
                       *[(k, f"solved with gamma {k.split('=')[1]} per sample, scored undiscounted")
                         for k in limits if k.startswith("pendulum@")]):
        if name in limits:
            lp = limits[name]
            L.append(f"| limit{'' if name == 'pendulum' else ' ' + name.split('@')[1]} (DP, known model) | "
                     f"{lp['cost_mean']:.2f} ± {lp['cost_sd']:.2f} | {lp['t_up_mean']:.2f} ± {lp['t_up_sd']:.2f} "
                     f"| – | – | – | – | – | {what} (s.d. over the 10 starts; limits.json `{name}`) |")
    tg = rows["targets"]["pendulum"]
    L += ["", f"Targets for best: t_up ≥ {tg['t_up_mean']} s, cost ≤ {tg['cost_mean']}, s.d. of t_up ≤ "
          f"{tg['t_up_sd']} s, every fit converged.", "",
          "| trials | t_up (s) | cost | s.d. of t_up (s) | converged | median t_up (s) | median cost | trials with t_up < 7 s |",
          "|---|---|---|---|---|---|---|---|"]
    for name in [v["name"] for v in pv if v["name"].startswith("best") and ("seed" in v["name"] or v["name"] == "best")]:
        bt = _by_trial(pend, name, "pendulum")
        spread = f"{bt['t_up'].std(ddof=1):.2f}" if bt["t_up"].size > 1 else "–"  # one trial: no s.d.
        L.append(f"| {name} | {bt['t_up'].mean():.2f} | {bt['cost'].mean():.2f} | {spread} "
                 f"| {int(bt['converged'].sum())}/{len(bt['cost'])} | {np.median(bt['t_up']):.2f} "
                 f"| {np.median(bt['cost']):.2f} | {int((bt['t_up'] < 7).sum())} |")
    # doors: one row per (door, variant), each against its base on the same seeds
    labels = [lab for lab in P if lab.startswith("door") and lab in set(doors["label"].to_list())]
    L += ["", "## Doors", "",
          "Success needs |q| ≥ π/2 and |q̇| < 0.05 rad/s at the end of the test run; the cost is averaged over all "
          "trials, failures included. Δ success: percentage points against the row's base on the same seeds, with an "
          "exact interval from the discordant pairs (McNemar, Clopper-Pearson). Limits: the DP optimum of the cost "
          "alone (it may leave the door moving, so it need not succeed) and the DP with success required (a "
          "terminal cost asking the door to end open and at rest); both are the known-model optimum, not a target "
          "a learner on 3000 babbling samples must meet.", "",
          "| door | variant | success | cost | Δ success [95 % exact] | Δ cost [95 % CI] | what |",
          "|---|---|---|---|---|---|---|"]
    for lab in labels:
        pp = P.get(lab, {})
        base_lab = lab.replace("_extra", "")
        lt, ls = limits.get(base_lab, {}), limits.get(f"{base_lab}+success", {})
        L.append(f"| {lab} | paper | {pp.get('success', '–')} % | {pp.get('cost', ['–'])[0]} | – | – | Table I |")
        for v in dv:
            t = _by_trial(doors, v["name"], lab)
            if not t:
                continue
            base = v.get("base", "")
            b = _by_trial(doors, base, lab) if base else None
            if b:
                ds = paired_success_ci(t["success"] >= 0.5, b["success"] >= 0.5)
                delta = f"{ds[0]:+.0f} [{ds[1]:+.0f}, {ds[2]:+.0f}] | {_ci(t['cost'], b['cost'])}"
            else:
                delta = "– | –"
            L.append(f"| {lab} | {v['name']} | {100 * t['success'].mean():.0f} % | {_ms(t['cost'])} | {delta} | "
                     f"{v['what']}{f' (Δ against {base})' if base else ''} |")
        for name, lim in (("limit, cost only (DP)", lt), ("limit, success required (DP)", ls)):
            if "cost_mean" in lim:
                L.append(f"| {lab} | {name} | {100 * lim['success_rate']:.0f} % | {lim['cost_mean']:.2f} | – | – | "
                         "known model, s.d. 0 (one test start) |")
    gy = rows["gym"]
    L += ["", f"## Generality: Gymnasium {gy['env']} ({gy['n_episodes']} babbling episodes, "
          f"{gy['trials']} trials, {gy['test_episodes']} test episodes each; return, higher is better)", "",
          "| variant | return | converged | K | Δ return [95 % CI] |", "|---|---|---|---|---|"]
    gl = gym.filter(pl.col("variant") == gy["variants"][0]["name"]).sort("trial")["return"].to_numpy()
    for v in gy["variants"]:
        sub = gym.filter(pl.col("variant") == v["name"]).sort("trial")
        r = sub["return"].to_numpy()
        delta = "–" if v["name"] == gy["variants"][0]["name"] else _ci(r, gl)
        L.append(f"| {v['name']} | {_ms(r)} | {int(sub['converged'].sum())}/{len(sub)} | {sub['n_models'].mean():.0f} | {delta} |")
    L += ["", "Rows are reproducible one by one: every pendulum/door row is `python -m pipeline` with the overrides "
          "listed in conf/reproduce/beyond.yaml; the per-trial data are in beyond_data/."]
    return "\n".join(L) + "\n"


def plot(reports: Path, rows: dict, pend: pl.DataFrame, doors: pl.DataFrame, glob: pl.DataFrame, limits: dict) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    P = paper()
    names = [v["name"] for v in rows["variants"]["pendulum"]]
    limit = limits.get("pendulum")
    labels = ["paper", *names, "global LSPI"] + (["limit"] if limit else [])
    trials = int(pend["trial"].max()) + 1
    fig = plt.figure(figsize=(17, 5.8))
    grid = fig.add_gridspec(1, 3, width_ratios=(1, 1, 1.1))
    axes = [fig.add_subplot(grid[0, 0])]
    axes.append(fig.add_subplot(grid[0, 1], sharey=axes[0]))
    door_ax = fig.add_subplot(grid[0, 2])
    for ax, key in zip(axes, ("t_up", "cost"), strict=True):
        means, sds = [P["pendulum"][key][0]], [P["pendulum"][key][1]]
        for n in names:
            v = _by_trial(pend, n, "pendulum")[key]
            means.append(v.mean())
            sds.append(v.std(ddof=1) if v.size > 1 else 0.0)
        gv = glob[key].to_numpy()
        means.append(gv.mean())
        sds.append(gv.std(ddof=1) if gv.size > 1 else 0.0)
        if limit:
            means.append(limit[f"{key}_mean"])
            sds.append(0.0)
        colors = ["0.6"] + ["C0" if n.startswith("literal") else "C2" if n.startswith("best") and "-" not in n
                            and "+" not in n else "C1" for n in names] + ["C4"] + (["k"] if limit else [])
        ax.barh(range(len(labels)), means, xerr=sds, color=colors, capsize=2)
        ax.set_xlabel({"t_up": "t_up (s), higher is better", "cost": "cost (sum of j dt), lower is better"}[key])
        ax.grid(axis="x", alpha=0.3)
    axes[0].set_yticks(range(len(labels)), labels)
    axes[0].invert_yaxis()
    plt.setp(axes[1].get_yticklabels(), visible=False)
    axes[0].set_title(f"pendulum ({trials} trials per row)")
    door_labels = [lab for lab in P if lab.startswith("door") and lab in set(doors["label"].to_list())]
    bars = [("paper", {lab: P.get(lab, {}).get("success", float("nan")) for lab in door_labels}, "0.6")]
    bars += [(v["name"], {lab: 100 * _by_trial(doors, v["name"], lab)["success"].mean() for lab in door_labels},
              "C2" if v["name"].startswith("best") else "C0" if v["name"].startswith("table1") else "C1")
             for v in rows["variants"]["doors"]]
    success_limit = {lab: 100 * limits[f"{lab.replace('_extra', '')}+success"]["success_rate"]
                     for lab in door_labels if f"{lab.replace('_extra', '')}+success" in limits}
    if success_limit:
        bars.append(("limit (DP, success required)", success_limit, "k"))
    width = 0.8 / len(bars)
    for r, (name, rates, color) in enumerate(bars):  # a colour per family, hatched for another seed
        door_ax.bar(np.arange(len(door_labels)) + (r - (len(bars) - 1) / 2) * width,
                    [rates.get(lab, float("nan")) for lab in door_labels], width, label=name, color=color,
                    hatch="///" if "seed" in name else None, edgecolor="white" if "seed" in name else None)
    door_ax.set_xticks(range(len(door_labels)),
                       [lab.replace("door_", "").replace("_", " ") for lab in door_labels], rotation=20)
    door_ax.set_ylabel(f"success (%), {trials} trials per bar")
    door_ax.set_ylim(0, 135)
    door_ax.set_yticks(range(0, 101, 20))
    door_ax.set_title("doors")
    door_ax.legend(fontsize=8, loc="upper center", ncol=3)
    door_ax.grid(axis="y", alpha=0.3)
    fig.suptitle("Paper, literal reproduction, each variant, global LSPI and the DP limit (mean ± s.d. over trials)")
    fig.tight_layout()
    for ext in ("png", "pdf"):
        atomic_write(reports / f"beyond.{ext}", lambda f, ext=ext: fig.savefig(
            f, dpi=110, format=ext, metadata={"CreationDate": None} if ext == "pdf" else {"Software": None}))
    plt.close(fig)


# =============================================================================================
# The whole report, and the command line
# =============================================================================================


def beyond(out: Path | None = None, budget: str = "beyond", launcher: graph.Launcher | None = None,
           cache: Path | None = None) -> Path:
    """Compute (or find) every row, write the data, time, render; returns the reports folder."""
    out, common = common_overrides(out, cache)
    spec = load_budget(budget, "beyond")
    paths = Paths.from_config(_config.compose(list(common)).paths)
    clock = Clock(paths.cache)
    nodes = plan_nodes(spec, common)
    outcome = graph.run(Cache(paths.cache), _targets(nodes), launcher, needed_only=True)
    write_data(spec, nodes, outcome, paths.reports)
    clock.record(paths.reports / "timing.json", "reproduce_beyond", outcome, launcher)
    render(paths.reports)
    return paths.reports


def main(argv: list[str] | None = None) -> int:
    ap = report_parser("python -m pipeline.report.beyond", " ".join(__doc__.split("\n\n")[0].split()),
                       "beyond", "beyond_data")
    a = ap.parse_args(argv)

    def redraw(reports: Path) -> None:  # --render reads no budget, but refuses one that is not there
        load_budget(a.budget, "beyond")
        render(reports)

    return run_report(a, lambda launcher: beyond(a.out, a.budget, launcher, a.cache), redraw,
                      "wrote {reports}/beyond.md and beyond.png/.pdf in {seconds} s")


if __name__ == "__main__":
    sys.exit(main())
