"""Summaries: one task's trials as mean ± s.d., beside the paper's numbers; the printed lines.

The paper's numbers are read from conf/paper.yaml, the one place they are written down.
"""

from __future__ import annotations

import functools
from typing import Any

import numpy as np
import polars as pl
import yaml

from pipeline.paths import CONF_DIR

PAPER_FILE = CONF_DIR / "paper.yaml"


@functools.cache
def _paper() -> dict:
    return yaml.safe_load(PAPER_FILE.read_text())


def paper() -> dict:
    """The paper's numbers per task label: {"cost": [mean, sd], "t_up": ..., "success": %, ...}."""
    import copy

    return copy.deepcopy(_paper())


def mean_sd(values) -> tuple[float | None, float | None]:
    """Mean and sample s.d. (ddof=1; 0 for one value) over the values that are not None; None
    if there are none. A NaN or infinite value makes both NaN: a trial's number is never left
    out of a mean that still counts it (callers pick the trials a mean is over, e.g. the open
    time of the successful ones)."""
    v = np.asarray([x for x in values if x is not None], dtype=float)
    if v.size == 0:
        return None, None
    if not np.isfinite(v).all():
        return float("nan"), float("nan")
    return float(v.mean()), float(v.std(ddof=1)) if v.size > 1 else 0.0


def _success(trials: pl.DataFrame) -> np.ndarray:
    """The trials' success as booleans (a rate of at least 0.5 is a success); a trial without a
    value (null or NaN) is an error, not a failure."""
    col = trials["success"].cast(pl.Float64)
    missing = [i for i, v in enumerate(col.to_list()) if v is None or v != v]
    if missing:
        raise ValueError(f"trials {missing} have no success value (null or NaN): a trial's success "
                         "must be known; fix the per-trial frame")
    return col.to_numpy() >= 0.5


def summarise(label: str, task: str, trials: pl.DataFrame) -> dict:
    """One summary.json entry from a task's per-trial frame (mean ± s.d. across trials)."""
    out: dict[str, Any] = {"label": label, "task": task, "trials": len(trials)}
    out["cost_mean"], out["cost_sd"] = mean_sd(trials["cost"].to_list())
    out["converged"] = int(trials["converged"].sum())
    if "t_up" in trials.columns:
        out["t_up_mean"], out["t_up_sd"] = mean_sd(trials["t_up"].to_list())
    if "success" in trials.columns:
        success = _success(trials)
        out["success_rate"] = float(success.mean()) if success.size else None
        opened = trials.filter(pl.Series(success))["open_time"].to_list()  # of successful trials
        out["open_time_mean"], out["open_time_sd"] = mean_sd(opened)
    out["n_models_mean"], out["n_models_sd"] = mean_sd(trials["n_models"].to_list())
    numbers = paper()
    if label in numbers or task in numbers:
        out["paper"] = numbers.get(label, numbers.get(task))
    return out


def _pm(mean, sd, unit="") -> str:
    return "n/a" if mean is None else f"{mean:.2f} ± {sd:.2f}{unit}"


def _cycle(cycle) -> str:
    """The printed note of a policy-iteration cycle (fit.json's ``cycle``), with the switches
    that deal with it; "" without one."""
    if not cycle:
        return ""
    at = cycle.get("detected_at")
    return (f" (a cycle of period {cycle.get('period')}{f' from iteration {at}' if at else ''}: "
            "model.stop_on_cycle=true stops there, model.select_iterate=train keeps the best iterate)")


def format_summary(s: dict) -> list[str]:
    """The printed lines of one summary entry."""
    if s["task"] == "from_dataset":
        td = s["td_rmse_heldout"]
        held = s["heldout_episodes"]
        held = (f"{held[:10]}"[:-1] + f", ... ({len(held)} episodes)]") if len(held) > 10 else f"{held}"
        period = s.get("sample_period")
        return [
            f"{s['label']}: offline fit on {s['n_samples']} samples ({s['n_episodes']} episodes) of {s['data_path']}",
            *([f"  sample period {period:g} s, discount per sample {s['gamma_sample']:.6g}"] if period else []),
            f"  models K = {s['n_models']}, data support per model min {s['support_min']:.3g} / median {s['support_median']:.3g}",
            f"  held-out TD error (RMS, episodes {held}): "
            + (f"n/a ({'one episode only' if s['n_episodes'] < 2 else 'eval.holdout_fraction=0: none held out'})"
               if td is None else f"{td:.4g} (training episodes {s['td_rmse_train']:.4g})"),
            f"  policy on the action bounds at {100 * s['on_bounds_fraction']:.1f} % of the recorded y",
            f"  converged: {'yes' if s['converged'] else 'no'} after {s['n_iter']} iterations" + _cycle(s.get("cycle")),
            f"  policy: {s['policy_path']}",
        ]
    paper = s.get("paper", {})
    head = f"{s['label']}: {s['trials']} trials, {s.get('n_samples', '?')} samples each, {s['converged']}/{s['trials']} fits converged, K = {_pm(s['n_models_mean'], s['n_models_sd'])}"
    cost = f"  cost  {_pm(s['cost_mean'], s['cost_sd']):>16}"
    if "cost" in paper:
        cost += f"   (paper {_pm(*paper['cost'])})"
    lines = [head, cost]
    if "t_up_mean" in s:
        t = f"  t_up  {_pm(s['t_up_mean'], s['t_up_sd'], ' s'):>16}"
        if "t_up" in paper:
            t += f"   (paper {_pm(*paper['t_up'], ' s')})"
        lines.append(t)
    if "success_rate" in s:
        rate = s["success_rate"]
        succ = f"  success {'n/a' if rate is None else f'{100 * rate:3.0f}':>5} %"
        if "success" in paper:
            succ += f"          (paper {paper['success']} %)"
        lines.append(succ)
        t = f"  open time {_pm(s['open_time_mean'], s['open_time_sd'], ' s'):>12}"
        if "open_time" in paper:
            t += f"   (paper {_pm(*paper['open_time'], ' s')})"
        lines.append(t)
    return lines
