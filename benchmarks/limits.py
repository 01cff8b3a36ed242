"""The DP limit of every task of Sec. IV, written to reports/limits.json.

    OMP_NUM_THREADS=1 .venv/bin/python benchmarks/limits.py [--out reports/limits.json]

For the pendulum and each of the five doors: finite-horizon dynamic programming
with the known model on a grid over the true state (baselines.dp), optimising the
undiscounted test metric, the grid refined until the mean test cost moves by less
than 1 %. Also written, as separate entries:

- doors with success required: the same problem with a terminal cost that asks
  the door to end open and at rest (the cost-only optimum lets it drift at the end);
- the paper's discounts: gamma = 0.85 per pendulum sample (refined), gamma = 0.9 per
  door sample (coarsest level only), each solved discounted and scored undiscounted.

Takes a few minutes on one core.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import time
from pathlib import Path

import numpy as np
import scipy

from baselines.dp import limit_metrics

DOORS = ("door_pull", "door_push", "door_swing", "door_pull_closer", "door_push_obstacle")

# ----------------------------------------------------------------------------
# Configuration
# ----------------------------------------------------------------------------

RUNS = [
    # (entry name, task, keyword arguments of limit_metrics)
    ("pendulum", "pendulum", {}),
    *[(d, d, {}) for d in DOORS],
    *[(f"{d}+success", d, {"require_success": True}) for d in DOORS],
    ("pendulum@gamma=0.85", "pendulum", {"discount": 0.85}),
    *[(f"{d}@gamma=0.9", d, {"discount": 0.9, "refine": False}) for d in DOORS],
]


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", default="reports/limits.json")
    parser.add_argument("--only", nargs="*", help="entry names to compute (default: all)")
    args = parser.parse_args(argv)

    # ------------------------------------------------------------------------
    # Compute
    # ------------------------------------------------------------------------
    t0 = time.perf_counter()
    entries = {}
    for name, task, kwargs in RUNS:
        if args.only and name not in args.only:
            continue
        entries[name] = limit_metrics(task, verbose=True, **kwargs)

    # ------------------------------------------------------------------------
    # Report
    # ------------------------------------------------------------------------
    print("\nentry                              cost      sd     t_up / success   grid            wall")
    for name, r in entries.items():
        extra = (f"t_up {r['t_up_mean']:5.2f} s" if "t_up_mean" in r
                 else f"success {r['success_rate']:4.0%}")
        print(f"{name:32s} {r['cost_mean']:8.4f} {r['cost_sd']:6.3f}   {extra:15s}  "
              f"{'x'.join(map(str, r['grid'])):>9s} x{r['n_actions']:<4d} {r['wall_time_s']:6.1f} s")
    out = {
        "what": "DP limit per task: finite-horizon value iteration with the known model on a "
                "grid over the true state; mean/sd over the paper's test starts of sum(j*dt)",
        "command": "OMP_NUM_THREADS=1 OPENBLAS_NUM_THREADS=1 .venv/bin/python benchmarks/limits.py"
                   + ("" if args.out == "reports/limits.json" else f" --out {args.out}")
                   + (f" --only {' '.join(args.only)}" if args.only else ""),
        "environment": {
            "python": sys.version.split()[0],
            "numpy": np.__version__,
            "scipy": scipy.__version__,
            "machine": platform.machine(),
            "omp_num_threads": os.environ.get("OMP_NUM_THREADS"),
        },
        "total_wall_time_s": time.perf_counter() - t0,
        "tasks": entries,
    }
    path = Path(args.out)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(path.suffix + ".tmp")
    tmp.write_text(json.dumps(out, indent=1) + "\n")
    tmp.replace(path)
    print(f"wrote {path}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
