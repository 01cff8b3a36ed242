"""What the report commands share: their arguments, launcher parsing, error path and timing.

``python -m pipeline.report.reproduce``, ``.beyond`` and ``.peers`` each plan their own nodes
and render their own report; the command line around that is the same for all three and lives
here: ``--out --cache --budget --parts --render`` and ``launcher=NAME hydra.launcher.*``
overrides (``report_parser``), one error path (``run_report``: a config or launch error is one
line and exit 2), and ``reports/timing.json``, the only file a re-run changes (``write_timing``).
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from collections.abc import Callable
from pathlib import Path

from pipeline import config as _config
from pipeline import graph
from pipeline.io import write_json
from pipeline.paths import CONF_DIR, Paths, default_out

__all__ = ["Clock", "MissingInput", "cache_is_empty", "common_overrides", "cpu_model", "cpu_seconds",
           "parse_launcher", "report_parser", "require_inputs", "run_report", "write_timing"]


class MissingInput(FileNotFoundError):
    """A file that ``--render`` draws from is not there (nothing has been written yet)."""


def require_inputs(files, fix: str) -> None:
    """Refuse, before anything is written, when one of `files` (the inputs of a render) is
    missing: one line naming the first missing file and `fix`."""
    missing = [Path(f) for f in files if not Path(f).is_file()]
    if missing:
        more = f" (and {len(missing) - 1} other input(s))" if len(missing) > 1 else ""
        raise MissingInput(f"cannot render: {missing[0]} is missing{more}, so nothing was written; fix: {fix}")


def common_overrides(out: Path | None, cache: Path | None) -> tuple[Path, tuple[str, ...]]:
    """paths.out (resolved) and the overrides every run of a report gets: paths.out, paths.cache."""
    out = Path(out or default_out()).expanduser().resolve()
    common = (f"paths.out={out}",) + ((f"paths.cache={Path(cache).expanduser().resolve()}",) if cache else ())
    return out, common


def parse_launcher(args: list[str], parts: int | None) -> graph.Launcher | None:
    """`launcher=NAME` and hydra.* overrides from a command line; None = in this process."""
    name = None
    rest = []
    for a in args:
        if a.startswith("launcher="):
            name = a.split("=", 1)[1]
        elif a.lstrip("+~").startswith("hydra."):
            rest.append(a)
        else:
            raise _config.ConfigError(f"unexpected argument {a!r}: give launcher=NAME and hydra.launcher.* "
                                      "overrides only (e.g. launcher=joblib hydra.launcher.n_jobs=2)")
    names = sorted(p.stem for p in (CONF_DIR / "launcher").glob("*.yaml"))
    if name is not None and name not in names:
        raise _config.ConfigError(f"launcher must be one of {', '.join(names)}, got {name!r}")
    if name is None and rest:
        raise _config.ConfigError("hydra.* overrides need a launcher, e.g. launcher=joblib")
    return None if name is None else graph.Launcher(name, tuple(rest), parts)


def report_parser(prog: str, description: str, budget: str | None, data: str,
                  shown: str | None = None) -> argparse.ArgumentParser:
    """The arguments of every report command; ``data``: the folder of reports/ it renders from;
    ``shown``: the default budget as --help says it (default `budget`)."""
    ap = argparse.ArgumentParser(prog=prog, description=description)
    ap.add_argument("--out", type=Path, default=None,
                    help="paths.out: the root of .cache/ and reports/ (default: the project root, or the current folder)")
    ap.add_argument("--cache", type=Path, default=None,
                    help="paths.cache (default <out>/.cache); an empty folder times a cold run")
    ap.add_argument("--budget", default=budget,
                    help=f"a budget of this command: a name of conf/reproduce/ or the path of your own budget "
                         f"file (.yaml; docs/reports.md, 'Your own budget'); with --render it is checked, not run "
                         f"(default {shown or budget})")
    ap.add_argument("--parts", type=int, default=None,
                    help="with a launcher: how many jobs each wave is dealt into (default: 4 per worker with "
                         "joblib, 32 otherwise)")
    ap.add_argument("--render", action="store_true", help=f"only redraw the report from reports/{data}/")
    ap.add_argument("overrides", nargs="*", help="launcher=NAME and hydra.launcher.* overrides")
    return ap


def run_report(args: argparse.Namespace, compute: Callable[[graph.Launcher | None], Path],
               render: Callable[[Path], None], done: str) -> int:
    """Compute and render (or ``--render`` only) with one error path; ``done`` is printed at the end
    with ``{reports}`` and ``{seconds}`` filled in. Returns the exit status."""
    t0 = time.perf_counter()
    try:
        launcher = parse_launcher(args.overrides, args.parts)
        if args.render:
            reports = Paths.under(args.out or default_out()).reports
            render(reports)
        else:
            reports = compute(launcher)
    except (_config.ConfigError, graph.LaunchError, MissingInput) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    except Exception as e:  # gymnasium's DependencyNotInstalled: a task's simulator is missing here
        if type(e).__name__ != "DependencyNotInstalled":
            raise
        print(f"error: {str(e).splitlines()[0]}; fix: run it with the interpreter that has the Gymnasium "
              "tasks' extra (the main .venv, as make reproduce-peers does), or pip install 'lwlspi[gym-tasks]'",
              file=sys.stderr)
        return 2
    print(done.format(reports=reports, seconds=f"{time.perf_counter() - t0:.0f}"))
    return 0


# =============================================================================================
# Timing (reports/timing.json: the only file a re-run changes)
# =============================================================================================


def cpu_model() -> str:
    """The CPU's name and vector ISA (non-converging runs differ between CPU types: docs/reports.md)."""
    import platform

    try:
        info = Path("/proc/cpuinfo").read_text().splitlines()
    except OSError:
        return platform.processor() or platform.machine()
    name = next((x.split(":", 1)[1].strip() for x in info if x.startswith("model name")), platform.machine())
    flags = set(next((x.split(":", 1)[1].split() for x in info if x.startswith("flags")), []))
    isa = "AVX-512" if "avx512f" in flags else "AVX2" if "avx2" in flags else ""
    return f"{name}, {isa}" if isa else name


def write_timing(path: Path, key: str, seconds: float, cpu_seconds: float, outcome: graph.Outcome,
                 launcher: graph.Launcher, cold: bool) -> dict:
    """Record one timed run under `key` in timing.json (and as `key`_cold when it started cold)."""
    old = {}
    if path.is_file():
        try:
            old = json.loads(path.read_text())
        except ValueError:
            old = {}
    this = {"seconds": round(seconds, 1), "cpu_seconds": round(cpu_seconds, 1),
            "stages_computed": outcome.counter.computed, "stages_cached": outcome.counter.cached,
            "by_stage": outcome.counter.by_stage, "launcher": launcher.name or "in-process",
            "cpus": os.cpu_count(), "load_average_1min_at_end": round(os.getloadavg()[0], 2),
            "cpu_model": cpu_model(), "cold_start": cold}
    old[key] = this
    if cold:
        old[f"{key}_cold"] = this
    write_json(path, old)
    return old


class Clock:
    """The clock of one report run, started when made: wall and CPU seconds (the launcher's
    workers included), and whether the cache held no entry then (a cold run)."""

    def __init__(self, cache: Path) -> None:
        self.t0, self.c0 = time.perf_counter(), cpu_seconds()
        self.cold = cache_is_empty(cache)

    def record(self, path: Path, key: str, outcome: graph.Outcome, launcher: graph.Launcher | None) -> dict:
        """Write the run so far into timing.json under `key` (see write_timing)."""
        return write_timing(path, key, time.perf_counter() - self.t0, cpu_seconds() - self.c0, outcome,
                            launcher or graph.Launcher(), self.cold)


def cpu_seconds() -> float:
    """CPU-seconds of this process and of its waited-for children (the launcher's workers)."""
    t = os.times()
    return t.user + t.system + t.children_user + t.children_system


def cache_is_empty(cache: Path) -> bool:
    """True when the cache holds no entry at all (a cold start): no ``<stage>/<key>/`` folder."""
    if not cache.is_dir():
        return True
    return not any(p.is_dir() and not p.name.startswith(".")
                   for stage in cache.iterdir() if stage.is_dir() and not stage.name.startswith(".")
                   for p in stage.iterdir())
