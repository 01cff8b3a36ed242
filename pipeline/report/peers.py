"""``python -m pipeline.report.peers``: LWLSPI, FQI and the d3rlpy peers on the same batches
(make reproduce-peers).

    python -m pipeline.report.peers                               # conf/reproduce/peers.yaml
    python -m pipeline.report.peers launcher=joblib hydra.launcher.n_jobs=2
    python -m pipeline.report.peers --budget peers_tiny --out D   # tests
    python -m pipeline.report.peers --render                      # redraw from reports/peers_data/

**Configuration** from conf/reproduce/peers.yaml: the paper's tasks as `python -m pipeline`
overrides (their LWLSPI trials are the pipeline's own, and FQI and d3rlpy read trial i's `noise`
dataset, so every method of a row learns from the same batch), the Gymnasium tasks (a gym_data
batch per trial, shared by gym_lwlspi, FQI and d3rlpy), each method's settings. **Compute**
every node in one `graph.run`. **Data** into ``reports/peers_data/`` (rewritten whole).
**Render** ``reports/peers.md`` and ``peers.png``/``.pdf`` from the data alone; fit times go
to ``reports/timing.json`` only.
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
from pipeline.paths import Paths
from pipeline.report.budget import budget_file, load_budget
from pipeline.report.cli import Clock, common_overrides, report_parser, require_inputs, run_report
from pipeline.report.stats import paired_ci, paired_success_ci, t_interval

DATA = "peers_data"
NOT_RUN = "not computed: the run was stopped for time (make reproduce-peers resumes it from the cache)"
METHODS = ("LWLSPI", "FQI", "FQI-h", "td3+bc", "iql", "cql")
FQI_METHODS = ("FQI", "FQI-h")  # FQI-h: FQI with the per-sample discount of the LWLSPI fit (paper tasks)

# =============================================================================================
# Compute: the nodes of every row
# =============================================================================================


def _fqi_params(spec) -> dict:
    """FQI's own parameters (the keys of its nodes): the spec's fqi block without the planning
    switch horizon_matched, so that switching FQI-h on or off leaves the FQI rows' keys alone."""
    f = OmegaConf.to_container(spec.fqi)
    f.pop("horizon_matched", None)
    f["n_actions_per_dim"] = {str(k): int(v) for k, v in f["n_actions_per_dim"].items()}
    return f


def _left_out(spec) -> bool:
    """Whether the budget's d3rlpy peers are left out: it asks for some, with only_if_venv, and
    .venv-peers is missing."""
    from pipeline.report.peer_stages import peers_available

    return bool(spec.peers.methods) and spec.peers.get("only_if_venv", False) and not peers_available()


def _peer_nodes(spec, task_doc: dict, data: list[graph.Node], n: int) -> dict[str, list[graph.Node]]:
    p = spec.peers
    if n == 0 or _left_out(spec):
        return {}
    return {str(m): [graph.node("peer_trial", {"task": task_doc, "method": str(m), "n_steps": int(p.n_steps),
                                               "eval_every": int(p.eval_every), "seed": i,
                                               "n_threads": int(p.n_threads)}, {"data": data[i]})
                     for i in range(n)] for m in p.methods}


def plan_nodes(spec, common: tuple[str, ...]) -> dict:
    """{task label: {"kind", "task": task doc, "LWLSPI": [nodes], "FQI": [nodes], peer: [nodes]}}."""
    from pipeline.experiment import plan
    from pipeline.params import model_params, seed_doc, seed_for

    fqi = _fqi_params(spec)
    seed = int(spec.seed)
    rows: dict = {}
    for t in spec.paper:
        n = max(int(t.trials), int(t.peer_trials))
        cfg = _config.compose([*map(str, t.overrides), f"trials={n}", f"seed={seed}", *common,
                               *map(str, (spec.get("paper_overrides") or []))])
        for p in plan(cfg):
            ev = p.trials[0]["evaluate"].params
            doc = {"kind": "sim", "system": ev["system"],
                   "eval": {"duration": ev["eval"]["duration"], "control_every": ev["eval"]["control_every"]}}
            data = [tr["noise"] for tr in p.trials]
            horizon = {}
            if spec.fqi.get("horizon_matched", False):  # FQI again with LWLSPI's discount per sample
                fh = {**fqi, "gamma": float(p.trials[0]["fit"].params["model"]["gamma_sample"])}
                horizon = {"FQI-h": [graph.node("fqi_trial", {"task": doc, "fqi": fh, "random_state": i},
                                                {"data": data[i]}) for i in range(int(t.trials))]}
            rows[p.label] = {"kind": "sim", "task": doc, "tier": int(t.get("tier", 1)), "LWLSPI": [tr["evaluate"] for tr in p.trials[: int(t.trials)]],
                             "fit": [tr["fit"] for tr in p.trials[: int(t.trials)]],
                             "FQI": [graph.node("fqi_trial", {"task": doc, "fqi": fqi, "random_state": i},
                                                {"data": data[i]}) for i in range(int(t.trials))],
                             **horizon, **_peer_nodes(spec, doc, data, int(t.peer_trials))}
    g = spec.gym_lwlspi
    gcfg = _config.check(_config.compose([*map(str, g.overrides)]))[0][1]
    for t in spec.gym:
        import gymnasium as gym

        from pipeline.data.gym_adapter import sample_period

        env = str(t.env)
        n = max(int(t.trials), int(t.peer_trials))
        doc = {"kind": "gym", "env": env, "test_episodes": int(t.test_episodes), "test_seed": int(spec.gym_test_seed)}
        data = [graph.node("gym_data", {"env": env, "n_transitions": int(t.n_transitions),
                                        "seed": seed_doc(seed_for(seed, i, "generate"))}) for i in range(n)]
        model = model_params(gcfg, float(sample_period(gym.make(env))))
        rows[env] = {"kind": "gym", "task": doc, "tier": int(t.get("tier", 1)),
                     "LWLSPI": [graph.node("gym_lwlspi", {"task": doc, "model": model,
                                                            "max_models": int(g.max_models)}, {"data": data[i]})
                                for i in range(int(t.trials))],
                     "FQI": [graph.node("fqi_trial", {"task": doc, "fqi": fqi, "random_state": i}, {"data": data[i]})
                             for i in range(int(t.trials))],
                     **_peer_nodes(spec, doc, data, int(t.peer_trials))}
    return dict(sorted(rows.items(), key=lambda kv: kv[1]["kind"] != "gym"))  # Pendulum-v1 first


def _targets(rows: dict) -> list[graph.Node]:
    """Every node: LWLSPI's rows of every task first (seconds to minutes each), then the others tier
    by tier (a task's `tier` in the spec, default 1) and in a tier data set by data set (trial 0
    of every row first), so a run stopped early leaves every task's LWLSPI rows and whole pairs."""
    out = [((m not in ("LWLSPI", "fit"), r["tier"], i), n) for r in rows.values() for m in (*METHODS, "fit")
           for i, n in enumerate(r.get(m, []))]
    return [n for _, n in sorted(out, key=lambda t: t[0])]


# =============================================================================================
# Data: reports/peers_data/, from the entries
# =============================================================================================


def _lwlspi_sim(entry) -> dict:
    from pipeline.stages import STARTS, trial_values

    starts = pl.read_parquet(entry.file(STARTS))
    return trial_values({k: starts[k].to_numpy() for k in starts.columns if k != "start"})


def _profile_seconds(entry) -> float | None:
    try:
        return float(json.loads((entry.path.parent / ".profile" / f"{entry.path.name}.json").read_text())["wall_s"])
    except (OSError, ValueError, KeyError):
        return None


def write_data(spec, rows: dict, outcome: graph.Outcome, reports: Path, how: str = "") -> dict:
    """peers_data/trials.parquet, curves.parquet, rows.json; returns the fit seconds (for timing.json)."""
    from pipeline.report.peer_stages import CURVE, TIMING, read

    trials, curves, seconds = [], [], {}
    for label, r in rows.items():
        for method in METHODS:
            for i, n in enumerate(r.get(method, [])):
                e = outcome.entries.get(n.key)
                if e is None or (method == "LWLSPI" and r["kind"] == "sim" and r["fit"][i].key not in outcome.entries):
                    trials.append({"task": label, "method": method, "trial": i, "failed": NOT_RUN})
                    continue
                if method == "LWLSPI" and r["kind"] == "sim":
                    res = _lwlspi_sim(e)
                    fit = outcome[r["fit"][i]]
                    res.update({k: v for k, v in read(fit, "fit.json").items()
                                if k in ("converged", "n_iter", "n_models", "n_samples")})
                    sec = _profile_seconds(fit)
                else:
                    res = read(e)
                    sec = read(e, TIMING).get("fit_seconds")
                    if method not in ("LWLSPI", *FQI_METHODS):
                        for c in read(e, CURVE):
                            curves.append({"task": label, "method": method, "trial": i, **c})
                trials.append({"task": label, "method": method, "trial": i, "failed": res.pop("failed", None),
                               **{k: float(v) for k, v in res.items() if isinstance(v, (int, float, bool))}})
                seconds.setdefault(label, {}).setdefault(method, []).append(sec)
    tmp = reports / f".{DATA}.{os.getpid()}.tmp"
    shutil.rmtree(tmp, ignore_errors=True)
    tmp.mkdir(parents=True)
    write_parquet(tmp / "trials.parquet", pl.DataFrame(trials, infer_schema_length=None))
    curve_frame = pl.DataFrame(curves, infer_schema_length=None) if curves else pl.DataFrame(
        {"task": [], "method": [], "trial": [], "step": []}, schema={"task": pl.String, "method": pl.String,
                                                                    "trial": pl.Int64, "step": pl.Int64})
    write_parquet(tmp / "curves.parquet", curve_frame)
    write_json(tmp / "rows.json", {"spec": OmegaConf.to_container(spec), "order": list(rows), "how": how,
                                   "tasks": {label: {"kind": r["kind"], "task": r["task"],
                                                     "methods": [m for m in METHODS if r.get(m)]}
                                             for label, r in rows.items()}})
    final, old = reports / DATA, reports / f".{DATA}.old.{os.getpid()}"
    if final.exists():
        os.rename(final, old)
    os.rename(tmp, final)
    shutil.rmtree(old, ignore_errors=True)
    return seconds


# =============================================================================================
# Render: peers.md and peers.png/.pdf, from the data alone
# =============================================================================================


def _metrics(kind: str, label: str) -> list[str]:
    if kind == "gym":
        return ["return"]
    return ["cost", "success"] if label.startswith("door") else ["cost", "t_up"]


def _values(frame: pl.DataFrame, label: str, method: str, key: str) -> np.ndarray:
    sub = frame.filter((pl.col("task") == label) & (pl.col("method") == method)).sort("trial")
    if key not in sub.columns:
        return np.full(len(sub), np.nan)
    return sub[key].cast(pl.Float64).fill_null(float("nan")).to_numpy()


def _ms(v: np.ndarray, pct: bool = False) -> str:
    v = v[np.isfinite(v)]
    if v.size == 0:
        return "–"
    if pct:
        return f"{100 * v.mean():.0f} % ({int(v.sum())}/{v.size})"
    return f"{v.mean():.2f} ± {v.std(ddof=1) if v.size > 1 else 0.0:.2f}"


def _delta(a: np.ndarray, b: np.ndarray, success: bool) -> str:
    n = min(a.size, b.size)
    a, b = a[:n], b[:n]
    ok = np.isfinite(a) & np.isfinite(b)
    if ok.sum() < 2:
        return "–"
    if success:
        m, lo, hi = paired_success_ci(a[ok] > 0.5, b[ok] > 0.5)
        return f"{m:+.0f} pp [{lo:+.0f}, {hi:+.0f}] ({int(ok.sum())})"
    m, lo, hi = paired_ci(a[ok], b[ok])
    return f"{m:+.2f} [{lo:+.2f}, {hi:+.2f}] ({int(ok.sum())})"


def verdict(trials: pl.DataFrame, label: str = "Pendulum-v1", n: int = 3) -> dict | None:
    """Issue 15's Pendulum-v1 target: LWLSPI's mean return over its first n data seeds inside or
    above FQI's 95 % t-interval (over FQI's data sets)."""
    lw, fq = _values(trials, label, "LWLSPI", "return"), _values(trials, label, "FQI", "return")
    lw, fq = lw[:n][np.isfinite(lw[:n])], fq[np.isfinite(fq)]
    if lw.size == 0 or fq.size < 2:
        return None
    m, lo, hi = t_interval(fq.tolist())
    mean = float(lw.mean())
    return {"lwlspi_mean": mean, "lwlspi_n": int(lw.size), "fqi_mean": m, "fqi_low": lo, "fqi_high": hi,
            "fqi_n": int(fq.size), "met": bool(mean >= lo), "short_by": float(max(0.0, lo - mean))}


def render(reports: Path) -> None:
    data = reports / DATA
    require_inputs([data / "rows.json", data / "trials.parquet", data / "curves.parquet"],
                   f"compute them with `python -m pipeline.report.peers --out {reports.parent}` (no --render), "
                   f"or restore them (the committed ones: git checkout -- reports/{DATA})")
    rows = json.loads((data / "rows.json").read_text())
    trials, curves = pl.read_parquet(data / "trials.parquet"), pl.read_parquet(data / "curves.parquet")
    write_text(reports / "peers.md", report(rows, trials, curves))
    plot(reports, rows, trials, curves)


def _method_label(spec: dict, method: str) -> str:
    f, p = spec["fqi"], spec["peers"]
    if method == "LWLSPI":
        return "LWLSPI"
    if method == "FQI":
        return f"FQI (extra trees, γ {f['gamma']}, {f['n_iter']} it.)"
    if method == "FQI-h":
        return f"FQI-h (the same, γ of the LWLSPI fit per sample, {f['n_iter']} it.)"
    return f"d3rlpy {method.upper().replace('TD3+BC', 'TD3+BC')} ({_steps(int(p['n_steps']))})"


def _steps(n: int) -> str:
    """A step count as written in the labels: 20 -> "20 steps", 3000 -> "3k steps", 3500 -> "3.5k steps"."""
    return f"{n} steps" if n < 1000 else f"{n / 1000:g}k steps"


def report(rows: dict, trials: pl.DataFrame, curves: pl.DataFrame) -> str:
    spec = rows["spec"]
    f, p, g = spec["fqi"], spec["peers"], spec["gym_lwlspi"]
    ran = set(trials["method"].to_list()) if "method" in trials.columns else set()
    peers_ran = any(m in ran for m in p["methods"])
    L = [f"# The field, side by side: LWLSPI, FQI{' and d3rlpy' if peers_ran else ''} on the same batches", "",
         f"Written by `make reproduce-peers` (`python -m pipeline.report.peers --budget {spec['budget']}`, "
         f"{budget_file(spec['budget'])}) from reports/peers_data/ alone. Every method of a row learns "
         "from the same batch: trial i of the paper's tasks is the pipeline's seeded babbling of trial i (the "
         "`noise` dataset its LWLSPI fit reads), trial i of a Gymnasium task is the gym_data batch of seed i. "
         "All methods are scored by the same code on the same test starts or test episodes. Mean ± s.d. over "
         "data sets; Δ = method − LWLSPI, the mean of the paired differences over the data sets both have, "
         "with its 95 % t-interval (for success rates an exact McNemar / Clopper-Pearson interval, in "
         "percentage points); (n) = pairs. Fit times (training only, wall seconds on shared cores) are in "
         "reports/timing.json (`reproduce_peers_fit_seconds`), not here: they depend on the machine's load.", "",
         *([rows["how"], ""] if rows.get("how") else []),
         "## Tuning effort", "",
         "- **LWLSPI**: on the paper's systems, the repository's experiment files "
         f"({', '.join('`' + ' '.join(t['overrides']) + '`' for t in spec['paper'])}), whose switches were "
         "chosen earlier on seed 0 of these very systems and test starts (docs/beyond.md): tuned there, by "
         "hand, on the data seeds used here. On the Gymnasium tasks, none per task: every task gets the same "
         "generic switches: "
         f"`{' '.join(g['overrides'])}` (observations standardised, sigma2 in data-variance units on every "
         f"dimension, blended evaluation), with γ {gcfg_gamma(g)} per environment step. Only what the method "
         "reads from the data (the scale of each dimension, its centres) differs between tasks.",
         f"- **FQI**: Ernst, Geurts & Wehenkel (2005)'s settings on every task, none tuned: {f['n_estimators']} "
         f"extra trees, K = all inputs, n_min = {f['min_samples_split']}, γ {f['gamma']} per step, "
         f"{f['n_iter']} iterations, {f['n_actions_per_dim']['1']} actions (1-D command) or "
         f"{f['n_actions_per_dim']['2']} per dimension (2-D: "
         f"{f['n_actions_per_dim']['2'] ** 2} actions, for compute)."
         + (" **FQI-h** (the paper's tasks): the same FQI with the discount per sample of the task's LWLSPI "
            "fit instead of γ per step: a γ per step is a horizon counted in samples, and the doors sample "
            "so fast that Ernst's γ looks only a small fraction of a second ahead; FQI-h looks as far ahead "
            "as LWLSPI does (its γ is set per second of time on the doors). One choice, made before it "
            "was run, not tuned."
            if f.get("horizon_matched") else ""),
         *([f"- **d3rlpy** ({', '.join(p['methods'])}): d3rlpy 2.8.1's reproduction-script hyper-parameters "
            "(baselines/peers.py), γ 0.99, untouched; "
            f"{p['n_steps']} gradient steps (the papers: 0.5-1M) because of the compute cap, scored every "
            f"{p['eval_every']} steps (the curves of the plot show whether they flattened)."] if peers_ran else []),
         ""]
    L += ["## Results", ""]
    L += summary(rows, trials)
    for label in rows["order"]:
        t = rows["tasks"][label]
        keys = _metrics(t["kind"], label)
        lw = {k: _values(trials, label, "LWLSPI", k) for k in keys}
        L += [f"### {label}", "", "| method | data sets | " + " | ".join(keys) + " | " +
              " | ".join(f"Δ {k} [95 % CI] (n)" for k in keys) + " | failed |",
              "|---|---|" + "---|" * (2 * len(keys) + 1)]
        for m in t["methods"]:
            sub = trials.filter((pl.col("task") == label) & (pl.col("method") == m))
            fails = [x for x in sub["failed"].to_list() if x and x != NOT_RUN]
            not_run = sum(x == NOT_RUN for x in sub["failed"].to_list())
            vals = {k: _values(trials, label, m, k) for k in keys}
            cells = [_ms(vals[k], pct=k == "success") for k in keys]
            deltas = ["–" if m == "LWLSPI" else _delta(vals[k], lw[k], k == "success") for k in keys]
            fail = f"{len(fails)}: {fails[0]}" if fails else "0"
            done = f"{len(sub) - not_run}" + (f" (+{not_run} not run)" if not_run else "")
            L.append(f"| {_method_label(spec, m)} | {done} | " + " | ".join(cells) + " | " + " | ".join(deltas)
                     + f" | {fail} |")
        L.append("")
    v = verdict(trials)
    if v is not None:
        L += ["## Pendulum-v1: the issue's target", "",
              f"LWLSPI's mean return over its first {v['lwlspi_n']} data seeds is **{v['lwlspi_mean']:.1f}**; FQI's "
              f"mean over {v['fqi_n']} data sets is {v['fqi_mean']:.1f}, 95 % t-interval "
              f"[{v['fqi_low']:.1f}, {v['fqi_high']:.1f}]. Target (inside or above that interval): "
              + ("**met**." if v["met"] else f"**not met**, short by {v['short_by']:.1f} of the interval's low end."),
              ""]
    if len(curves):
        L += ["## Learning curves of the d3rlpy peers (mean over data sets)", "",
              "| task | method | metric | " + " | ".join(f"{s}" for s in sorted(set(curves["step"].to_list()))) + " |",
              "|---|---|---|" + "---|" * len(set(curves["step"].to_list()))]
        steps = sorted(set(curves["step"].to_list()))
        for (label, m), sub in sorted(curves.group_by(["task", "method"]), key=lambda kv: kv[0]):
            for k in _metrics(rows["tasks"][label]["kind"], label):
                if k not in sub.columns:
                    continue
                means = {s: sub.filter(pl.col("step") == s)[k].mean() for s in steps}
                L.append(f"| {label} | {m} | {k} | " + " | ".join("–" if means[s] is None else f"{means[s]:.2f}"
                                                                for s in steps) + " |")
        L.append("")
    return "\n".join(L) + "\n"


def summary(rows: dict, trials: pl.DataFrame) -> list[str]:
    """One line per task: each method's headline metric (mean over its data sets, their number)."""
    methods = [m for m in METHODS if any(m in t["methods"] for t in rows["tasks"].values())]
    L = ["The whole field at a glance: each task's headline metric, mean over data sets (number of data "
         "sets); the per-task sections below give the spread, the paired differences and the failures.", "",
         "| task | metric | " + " | ".join(methods) + " |", "|---|---|" + "---|" * len(methods)]
    for label in rows["order"]:
        t = rows["tasks"][label]
        key = _metrics(t["kind"], label)[-1]
        cells = []
        for m in methods:
            v = _values(trials, label, m, key) if m in t["methods"] else np.array([])
            v = v[np.isfinite(v)]
            cells.append("–" if v.size == 0 else (f"{100 * v.mean():.0f} % ({v.size})" if key == "success"
                                                 else f"{v.mean():.2f} ({v.size})"))
        L.append(f"| {label} | {key} | " + " | ".join(cells) + " |")
    return L + [""]


def gcfg_gamma(g: dict) -> str:
    gam = [o for o in g["overrides"] if o.startswith("model.gamma=")]
    return gam[-1].split("=", 1)[1] if gam else "(the experiment's)"


def plot(reports: Path, rows: dict, trials: pl.DataFrame, curves: pl.DataFrame) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    tasks = [(label, rows["tasks"][label]) for label in rows["order"]]
    curve_tasks = sorted(set(curves["task"].to_list())) if len(curves) else []
    n = len(tasks) + len(curve_tasks)
    cols = min(4, n)
    nrows = -(-n // cols)
    fig, axes = plt.subplots(nrows, cols, figsize=(4.2 * cols, 3.4 * nrows), squeeze=False)
    colors = {m: f"C{i}" for i, m in enumerate(METHODS)}
    for ax, (label, t) in zip(axes.flat, tasks, strict=False):
        key = _metrics(t["kind"], label)[-1]
        for x, m in enumerate(t["methods"]):
            v = _values(trials, label, m, key)
            v = v[np.isfinite(v)]
            if v.size:
                ax.bar(x, v.mean(), color=colors[m], alpha=0.6)
                ax.plot(np.full(v.size, x) + np.linspace(-0.15, 0.15, v.size), v, "k.", ms=4)
            else:
                ax.text(x, 0, "none", ha="center", va="bottom", fontsize=7, color="0.4")
        ax.set_xticks(range(len(t["methods"])), t["methods"], rotation=20, fontsize=8)
        ax.set_title(f"{label}: {key}", fontsize=9)
        ax.grid(axis="y", alpha=0.3)
    for ax, label in zip(list(axes.flat)[len(tasks):], curve_tasks, strict=False):
        key = _metrics(rows["tasks"][label]["kind"], label)[-1]
        for m in rows["tasks"][label]["methods"]:
            if m in ("LWLSPI", *FQI_METHODS):
                v = _values(trials, label, m, key)
                v = v[np.isfinite(v)]
                if v.size:
                    ax.axhline(v.mean(), color=colors[m], ls="--", label=f"{m} (mean)")
                continue
            sub = curves.filter((pl.col("task") == label) & (pl.col("method") == m))
            if key not in sub.columns:
                continue
            for i, (_, tr) in enumerate(sorted(sub.group_by("trial"), key=lambda kv: kv[0])):
                tr = tr.sort("step")
                ax.plot(tr["step"].to_numpy(), tr[key].to_numpy(), color=colors[m], alpha=0.7,
                        label=m if i == 0 else None)
        ax.set_title(f"{label}: d3rlpy {key} vs gradient steps", fontsize=9)
        ax.set_xlabel("gradient steps", fontsize=8)
        ax.legend(fontsize=7)
        ax.grid(alpha=0.3)
    for ax in list(axes.flat)[n:]:
        ax.axis("off")
    fig.suptitle("Same batches, same tests: bars = mean over data sets, dots = data sets "
                 "(higher is better except cost)", fontsize=10)
    fig.tight_layout()
    for ext in ("png", "pdf"):
        atomic_write(reports / f"peers.{ext}", lambda fh, ext=ext: fig.savefig(
            fh, dpi=100, format=ext, metadata={"CreationDate": None} if ext == "pdf" else {"Software": None}))
    plt.close(fig)


# =============================================================================================
# The whole report, and the command line
# =============================================================================================


def _signature(n: graph.Node) -> str:
    """A node's identity without the code version: its stage, params and inputs' signatures."""
    from pipeline.cache import digest

    return digest({"stage": n.stage, "params": n.params,
                   "inputs": {k: _signature(v) for k, v in sorted(n.inputs.items())}})


def _plan_keys(path: Path) -> dict[str, str]:
    """signature -> key of every node of a plan.json (a run's wave, written by graph.run with a
    launcher): the keys that run computed, whatever the code has become since."""
    nodes = graph.nodes_from_plan(json.loads(Path(path).read_text()))
    return {_signature(n): n.key for n in nodes.values()}


def _cache_keys(root: Path) -> dict[str, str]:
    """signature -> key of every cache entry (the newest where several code versions computed the
    same stage on the same params and inputs), from the manifests' params and input keys."""
    from pipeline.cache import MANIFEST, digest

    metas, mtimes = {}, {}
    for m in Path(root).glob(f"*/*/{MANIFEST}"):
        try:
            doc = json.loads(m.read_text())
        except (OSError, ValueError):
            continue
        metas[doc["key"]] = (doc["stage"], doc.get("meta", {}))
        mtimes[doc["key"]] = m.stat().st_mtime
    sigs: dict[str, str | None] = {}

    def sig(key: str) -> str | None:
        if key not in sigs:
            sigs[key] = None
            if key in metas:
                st, meta = metas[key]
                ins = {k: sig(v) for k, v in sorted(meta.get("inputs", {}).items())}
                if all(v is not None for v in ins.values()):
                    sigs[key] = digest({"stage": st, "params": meta.get("params"), "inputs": ins})
        return sigs[key]

    out: dict[str, str] = {}
    for key in sorted(metas, key=lambda k: mtimes[k]):
        if (s_ := sig(key)) is not None:
            out[s_] = key
    return out


def peers(out: Path | None = None, budget: str = "peers", launcher: graph.Launcher | None = None,
          cache: Path | None = None, available: bool = False, plan: Path | None = None) -> Path:
    """Compute (or find) every row, write the data, time, render; returns the reports folder."""
    out, common = common_overrides(out, cache)
    spec = load_budget(budget, "peers")
    if plan is not None and not available:
        raise _config.ConfigError("--plan is read only with --available (it finds the entries a stopped run "
                                  "computed); add --available, or leave --plan out")
    if plan is not None and str(plan) != "any" and not Path(plan).is_file():
        raise _config.ConfigError(f"--plan {plan}: no such file; give the plan.json of a launcher run "
                                  "(<cache>/.graph/<time>/plan.json) or 'any'")
    from pipeline.report.peer_stages import PEERS_PYTHON, peers_available

    methods = [str(m) for m in spec.peers.methods]
    if methods and not spec.peers.get("only_if_venv", False) and not peers_available() and not available:
        raise _config.ConfigError(
            f"the budget {budget_file(budget)} asks for the d3rlpy peers ({', '.join(methods)}) and "
            f"{PEERS_PYTHON} is missing: build it with `make peers-venv` (several GB), or set "
            "peers.only_if_venv: true in the budget to leave the peers out")
    paths = Paths.from_config(_config.compose(list(common)).paths)
    clock = Clock(paths.cache)
    rows = plan_nodes(spec, common)
    if available:  # what the cache holds, nothing computed (a run stopped for time)
        cache_ = Cache(paths.cache)
        alias = (_cache_keys(paths.cache) if str(plan) == "any" else _plan_keys(plan)) if plan else {}
        found = {n.key: e for n in graph.closure(_targets(rows))
                 if (e := cache_.lookup(n.stage, alias.get(_signature(n), n.key))) is not None}
        outcome = graph.Outcome(found, graph.Counter())
    else:
        outcome = graph.run(Cache(paths.cache), _targets(rows), launcher)
    partial = available and any(n.key not in outcome.entries for n in _targets(rows))  # the cache held all?
    none = available and not any(n.key in outcome.entries for n in _targets(rows))
    how = ("**Nothing run yet.** This report was written by `--available` from a cache that holds none of its "
           "rows: every row is *not run* (`make reproduce-peers` computes them)." if none else
           "**A partial run.** This report was written by `--available` from what the cache held when the run "
           "was stopped for time: rows marked *not run* were not computed (`make reproduce-peers` resumes them)."
           if partial else "")
    how += (" Entries were found by their stage, parameters and inputs (`--plan any`): the run computed them "
            "before other code in the working tree changed, which changed their keys." if available and plan else "")
    if _left_out(spec):
        left = (f"The d3rlpy peers ({', '.join(methods)}) are left out: {PEERS_PYTHON} is missing "
                "(`make peers-venv` builds it; the budget sets peers.only_if_venv: true).")
        print(f"note: {left}", file=sys.stderr)
        how += " " + left
    how = how.strip()
    seconds = write_data(spec, rows, outcome, paths.reports, how)
    timing = paths.reports / "timing.json"
    if not available:
        clock.record(timing, f"reproduce_peers_{budget}" if budget != "peers" else "reproduce_peers", outcome,
                     launcher)
    doc = json.loads(timing.read_text()) if timing.is_file() else {}
    doc[f"reproduce_{budget}_fit_seconds"] = {
        "what": "per task, per method: training wall seconds of each data set (null: failed or not measured); "
                "LWLSPI on the paper's tasks: the fit stage's wall time from the cache profile",
        "tasks": seconds}
    write_json(timing, doc)
    render(paths.reports)
    return paths.reports


def main(argv: list[str] | None = None) -> int:
    ap = report_parser("python -m pipeline.report.peers", __doc__.split("\n")[0], "peers", "peers_data")
    ap.add_argument("--available", action="store_true",
                    help="compute nothing: write the data of the rows the cache holds (the others marked not run)")
    ap.add_argument("--plan", type=Path, default=None,
                    help="with --available: find the entries by the keys of this plan.json (a run started "
                         "before the code changed), or 'any': by params and inputs, any code version")
    a = ap.parse_args(argv)

    def redraw(reports: Path) -> None:  # --render reads no budget, but refuses one that is not there
        load_budget(a.budget, "peers")
        render(reports)

    return run_report(a, lambda launcher: peers(a.out, a.budget, launcher, a.cache, a.available, a.plan),
                      redraw, "wrote {reports}/peers.md and peers.png/.pdf in {seconds} s")


if __name__ == "__main__":
    sys.exit(main())
