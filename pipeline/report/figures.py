"""The figures of `pipeline.report.reproduce`: plain functions from arrays and frames to PNG + PDF.

Each function takes the numbers to draw (nothing here runs a stage or reads the cache) and
the path stem to write; it writes ``<stem>.png`` and ``<stem>.pdf`` and returns both paths.
The files are byte-identical from run to run: the Agg backend, no timestamps or software
strings in the metadata, a fixed SVG hash salt and fixed fonts.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from pathlib import Path

import matplotlib

matplotlib.use("Agg")

import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from matplotlib.patches import Ellipse  # noqa: E402

# Fixed rendering: same bytes on every run (no dates, no version strings, no random ids).
STYLE = {
    "font.size": 10,
    "axes.titlesize": 10,
    "axes.labelsize": 10,
    "legend.fontsize": 8,
    "xtick.labelsize": 9,
    "ytick.labelsize": 9,
    "figure.dpi": 100,
    "savefig.dpi": 150,
    "svg.hashsalt": "lwlspi-reports",
    "pdf.compression": 6,
    "path.simplify": False,
}
PNG_METADATA = {"Software": None}
PDF_METADATA = {"Creator": None, "Producer": None, "CreationDate": None, "ModDate": None}

W_ISOLINE = 0.1  # Fig. 3(b): the activation w_k = 0.1 isoline of every local model
PAPER_COLOUR = "tab:red"
OURS_COLOUR = "tab:blue"


def _save(fig, stem: Path) -> list[Path]:
    stem = Path(stem)
    stem.parent.mkdir(parents=True, exist_ok=True)
    out = []
    for ext, meta in (("png", PNG_METADATA), ("pdf", PDF_METADATA)):
        path = stem.with_suffix(f".{ext}")
        tmp = path.with_name(f".{path.name}.tmp")
        fig.savefig(tmp, format=ext, metadata=meta, bbox_inches=None)
        tmp.replace(path)
        out.append(path)
    plt.close(fig)
    return out


def _figure(width: float, height: float, **kwargs):
    with plt.rc_context(STYLE):
        return plt.subplots(figsize=(width, height), layout="constrained", **kwargs)


def isoline_radius(sigma2, w: float = W_ISOLINE) -> np.ndarray:
    """Half-axes of the w_k(y) = w isoline of exp(-sum_i (y_i - c_i)^2 / 2 sigma2_i): sqrt(2 sigma2 ln(1/w))."""
    return np.sqrt(2.0 * np.asarray(sigma2, dtype=float) * math.log(1.0 / w))


# =============================================================================================
# Fig. 3: the pendulum
# =============================================================================================


def fig3b(stem: Path, train_y: np.ndarray, centres: np.ndarray, sigma2, test_y: np.ndarray,
          labels: Sequence[str] = ("q [rad]", "q̇ [rad/s]"), note: str = "") -> list[Path]:
    """Phase plot: training data, local model centres with their w = 0.1 isolines, one test run.

    train_y : (N, 2) observations of the data set; centres : (K, 2); sigma2 : scalar or (2,)
    test_y : (T+1, 2) observations of the test run from q = -pi.
    """
    with plt.rc_context(STYLE):
        fig, ax = _figure(6.4, 5.2)
        ax.plot(train_y[:, 0], train_y[:, 1], ".", color="0.75", ms=1.5, zorder=1,
                label=f"training data ({len(train_y)} samples)")
        rx, ry = np.broadcast_to(isoline_radius(sigma2), (2,))
        for k, c in enumerate(centres):
            ax.add_patch(Ellipse(tuple(c), 2 * rx, 2 * ry, fill=False, lw=0.5, color="0.45", zorder=2,
                                 label=f"$w_k = {W_ISOLINE}$ isolines (axes not to scale)" if k == 0 else None))
        ax.plot(centres[:, 0], centres[:, 1], "+", color="k", ms=5, mew=0.8, zorder=3,
                label=f"local model centres (K = {len(centres)})")
        ax.plot(test_y[:, 0], test_y[:, 1], "-", color=OURS_COLOUR, lw=1.2, zorder=4,
                label="test run from q = -π (learnt policy)")
        ax.plot(test_y[-1:, 0], test_y[-1:, 1], "o", color=OURS_COLOUR, ms=4, zorder=5)
        ax.set_xlabel(labels[0])
        ax.set_ylabel(labels[1])
        ax.set_title("Fig. 3(b): pendulum phase plot, one trial" + (f" ({note})" if note else ""))
        fig.legend(loc="outside lower center", ncols=2, framealpha=0.9)
        return _save(fig, stem)


def fig3c(stem: Path, iteration: np.ndarray, mean: np.ndarray, sd: np.ndarray, n_trials: int,
          paper: tuple[float, float]) -> list[Path]:
    """Cost of the policy after each iteration (iteration 0 = pi_0 = 0), mean ± s.d. over trials."""
    with plt.rc_context(STYLE):
        fig, ax = _figure(6.4, 3.8)
        ax.fill_between(iteration, mean - sd, mean + sd, color=OURS_COLOUR, alpha=0.2, lw=0)
        ax.plot(iteration, mean, "o-", color=OURS_COLOUR, ms=3,
                label=f"ours, mean ± s.d. over {n_trials} trials")
        pm, ps = paper
        ax.axhline(pm, color=PAPER_COLOUR, ls="--", lw=1, label=f"paper, final policy {pm} ± {ps}")
        ax.axhspan(pm - ps, pm + ps, color=PAPER_COLOUR, alpha=0.08, lw=0)
        ax.set_xlabel("LWLSPI iteration")
        ax.set_ylabel("cost (∫ j dt per 10 s run, mean of 10 starts)")
        ax.set_title("Fig. 3(c): pendulum cost after each iteration")
        ax.set_xticks(iteration[:: max(1, len(iteration) // 10)])
        ax.legend(loc="upper right")
        return _save(fig, stem)


# =============================================================================================
# Fig. 4: the pendulum against the number of data and the noise level
# =============================================================================================


def fig4(stem: Path, x: np.ndarray, stats: dict[str, tuple[np.ndarray, np.ndarray]], xlabel: str,
         title: str, n_trials: int, paper_x: float, paper: dict[str, tuple[float, float]],
         log_x: bool = False) -> list[Path]:
    """Two panels, cost and t_up against x: ours (mean ± s.d. over trials) and the paper's point.

    stats : {"cost": (mean, sd), "t_up": (mean, sd)}, arrays over x.
    """
    names = {"cost": "cost (∫ j dt per run)", "t_up": "$t_{up}$ [s]"}
    with plt.rc_context(STYLE):
        fig, axes = _figure(8.4, 3.6, ncols=2)
        for ax, key in zip(axes, ("cost", "t_up"), strict=True):
            m, s = stats[key]
            ax.errorbar(x, m, yerr=s, fmt="o-", color=OURS_COLOUR, ms=4, capsize=3,
                        label=f"ours, mean ± s.d. ({n_trials} trials per point)")
            pm, ps = paper[key]
            ax.errorbar([paper_x], [pm], yerr=[ps], fmt="s", color=PAPER_COLOUR, ms=5, capsize=3,
                        label="paper (Sec. IV-A, at its settings)")
            if log_x:
                ax.set_xscale("log")
                ax.set_xticks(x, [f"{v:g}" for v in x])
                ax.minorticks_off()
            ax.set_xlabel(xlabel)
            ax.set_ylabel(names[key])
            ax.legend(loc="best")
        fig.suptitle(title)
        return _save(fig, stem)


CURVE_STYLE = {"y+j": ("o-", "tab:blue", "noise on y and j (the paper)"),
               "y": ("s--", "tab:orange", "noise on y only"),
               "j": ("^:", "tab:green", "noise on j only")}


def fig4b(stem: Path, curves: dict[str, tuple[np.ndarray, dict[str, tuple[np.ndarray, np.ndarray]]]],
          clean: dict[str, tuple[float, float]], zero_cost: float | None, n_trials: int,
          paper: dict[str, tuple[float, float]], title: str) -> list[Path]:
    """Two panels, cost and t_up against the noise level on a log axis, one curve per noise.on.

    curves : {"y+j" | "y" | "j": (levels, {"cost": (mean, sd), "t_up": (mean, sd)})}
    clean : {"cost": (mean, sd), "t_up": (mean, sd)} without noise (a band: a log axis has no 0)
    zero_cost : the cost of pi_0 = 0 (a dotted line), or None
    """
    names = {"cost": "cost (∫ j dt per run)", "t_up": "$t_{up}$ [s]"}
    with plt.rc_context(STYLE):
        fig, axes = _figure(8.4, 3.9, ncols=2)
        for ax, key in zip(axes, ("cost", "t_up"), strict=True):
            cm, cs = clean[key]
            ax.axhline(cm, color="0.3", lw=1, label="ours, no noise (mean ± s.d.)")
            ax.axhspan(cm - cs, cm + cs, color="0.3", alpha=0.08, lw=0)
            pm, ps = paper[key]
            ax.axhline(pm, color=PAPER_COLOUR, ls="--", lw=1, label=f"paper, no noise ({pm} ± {ps})")
            if key == "cost" and zero_cost is not None:
                ax.axhline(zero_cost, color="k", ls=":", lw=1, label="policy π0 = 0")
            for curve, (x, stats) in curves.items():
                fmt, colour, label = CURVE_STYLE.get(curve, ("o-", "k", curve))
                m, sd = stats[key]
                ax.errorbar(x, m, yerr=sd, fmt=fmt, color=colour, ms=4, capsize=2, lw=1,
                            label=f"ours, {label}")
            ax.set_xscale("log")
            ax.set_xlabel("noise level (noise variance / data variance)")
            ax.set_ylabel(names[key])
        handles, labels = axes[0].get_legend_handles_labels()
        fig.legend(handles, labels, loc="outside lower center", ncols=3)
        fig.suptitle(f"{title} (mean ± s.d., {n_trials} trials per point)")
        return _save(fig, stem)


# =============================================================================================
# Fig. 5: door phase portraits
# =============================================================================================


def fig5(stem: Path, panels: Sequence[dict], n_cols: int = 3) -> list[Path]:
    """One phase portrait (q, q̇) per door.

    panels : dicts with ``title``, ``train`` (N, 2) training states (q, q̇), ``run`` (T+1, 2) the
        test run of the learnt policy, ``open`` (list of q at which the door is fully open),
        ``obstacle`` (q or None), ``xlim`` (the admissible range of q, or None), ``outcome`` (text, e.g. "success").
    """
    n_rows = math.ceil(len(panels) / n_cols)
    with plt.rc_context(STYLE):
        fig, axes = _figure(3.3 * n_cols, 2.9 * n_rows, nrows=n_rows, ncols=n_cols, squeeze=False)
        for ax, p in zip(axes.flat, panels, strict=False):
            ax.plot(p["train"][:, 0], p["train"][:, 1], ".", color="0.75", ms=1, zorder=1,
                    label="training samples")
            for i, q in enumerate(p["open"]):
                ax.axvline(q, color="k", ls="--", lw=0.8, zorder=2,
                           label="fully open, |q| = π/2" if i == 0 else None)
            if p.get("obstacle") is not None:
                ax.axvline(p["obstacle"], color="tab:red", lw=1.2, zorder=2, label="obstacle, q = π/3")
            run = p["run"]
            ax.plot(run[:, 0], run[:, 1], "-", color="k", lw=1.2, zorder=3, label="learnt policy")
            ax.plot(run[-1:, 0], run[-1:, 1], "o", color="k", ms=4, zorder=4, label="final state")
            if p.get("xlim") is not None:
                pad = 0.05 * (p["xlim"][1] - p["xlim"][0])
                ax.set_xlim(p["xlim"][0] - pad, p["xlim"][1] + pad)
            ax.set_title(f"{p['title']} ({p['outcome']})")
            ax.set_xlabel("q [rad]")
            ax.set_ylabel("q̇ [rad/s]")
        for ax in list(axes.flat)[len(panels):]:
            ax.set_visible(False)
        handles, labels = [], []
        for ax in axes.flat:
            for h, lab in zip(*ax.get_legend_handles_labels(), strict=True):
                if lab not in labels:
                    handles.append(h)
                    labels.append(lab)
        fig.legend(handles, labels, loc="outside lower center", ncols=len(labels))
        fig.suptitle("Fig. 5: door phase portraits, trial 0 of each row of Table I")
        return _save(fig, stem)
