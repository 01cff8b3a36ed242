"""Where every file of the pipeline lives. Stages never build paths by hand.

Everything is under ``paths.out`` (default: the project root of a source checkout; the
current folder for an installed package)::

    <out>/.cache/<stage>/<key>/...        content-addressed stage outputs (pipeline.cache)
    <out>/.cache/<stage>/.locks/<key>.lock
    <out>/datasets/<task>/<key16>.parquet generated data sets (hard links into the cache)
    <out>/reports/latest/<name>/          the latest summary.json + metrics.parquet per task or experiment
    <out>/runs/runs.parquet               the run table (pipeline.runs)
    <out>/runs/.runs.lock, .latest.lock   its lock; the lock of reports/latest/ + the table
    <out>/outputs/<date>/<time>-<task>/   one folder per run (Hydra's run dir)
    <out>/multirun/<date>/<time>/<job>/   one folder per sweep job, aggregate.parquet at the top
"""

from __future__ import annotations

import re
from dataclasses import dataclass
from pathlib import Path

PROJECT_ROOT = Path(__file__).resolve().parent.parent  # the source checkout (or site-packages)
SOURCE_CHECKOUT = (PROJECT_ROOT / "pyproject.toml").is_file() and (PROJECT_ROOT / "conf" / "config.yaml").is_file()


def _conf_dir() -> Path:
    """conf/ of the checkout, or the copy a non-editable install puts under <prefix>/share/lwlspi/."""
    if SOURCE_CHECKOUT:
        return PROJECT_ROOT / "conf"
    import site
    import sys

    for prefix in (sys.prefix, site.getuserbase(), sys.base_prefix):
        candidate = Path(prefix) / "share" / "lwlspi" / "conf"
        if (candidate / "config.yaml").is_file():
            return candidate
    return PROJECT_ROOT / "conf"  # not found: the error then names this path


CONF_DIR = _conf_dir()


def default_out() -> Path:
    """The default paths.out: the project root of a source checkout, else the current folder
    (an installed package never writes into site-packages)."""
    return PROJECT_ROOT if SOURCE_CHECKOUT else Path.cwd()

# Files of a run folder.
RUN_CONFIG = "config.yaml"             # the resolved config of the run
RUN_METRICS = "metrics.parquet"        # one row per (task, trial)
RUN_PER_ITERATION = "per_iteration.parquet"  # one row per (task, trial, iteration), if asked
RUN_PROVENANCE = "provenance.json"     # git revision, package versions, cache keys
RUN_SUMMARY = "summary.json"           # one entry per task run
RUN_ERROR = "error.json"               # a failed run: error type, message, time (records.record_failure)
RUN_POLICY_DIR = "policies"            # hard links of the fitted policies: <label>/trial<i>.npz
RUN_ROLLOUT_DIR = "rollouts"           # hard links of the evaluation rollouts: <label>/trial<i>/
AGGREGATE = "aggregate.parquet"        # a sweep's per-trial rows, at the top of its folder
AGGREGATE_SUMMARY = "aggregate_summary.parquet"  # a sweep's per-job summary rows


_SAFE = re.compile(r"^[A-Za-z0-9][A-Za-z0-9._+=,@-]*$")


def safe_name(name: str, what: str = "name") -> str:
    """`name` if it can be one folder or file name under paths.out (letters, digits and
    ``. _ + = , @ -``, not starting with a dot); otherwise ValueError naming the fix."""
    text = str(name)
    if not _SAFE.match(text) or text in (".", "..") or len(text) > 200:
        raise ValueError(f"{what} {text!r} cannot be a file name under paths.out: use letters, "
                         "digits and . _ + = , @ - only (no /, no leading dot), e.g. my_run")
    return text


@dataclass(frozen=True)
class Paths:
    """The output folders of one config (``cfg.paths``)."""

    out: Path
    cache: Path
    datasets: Path
    reports: Path
    runs: Path

    @classmethod
    def from_config(cls, paths_cfg) -> Paths:
        """From the ``paths`` config node (anything with attributes out, cache, ...)."""
        return cls(**{name: Path(str(getattr(paths_cfg, name))).expanduser().resolve()
                      for name in ("out", "cache", "datasets", "reports", "runs")})

    @classmethod
    def under(cls, out: str | Path) -> Paths:
        """The default layout under one root folder."""
        out = Path(out).expanduser().resolve()
        return cls(out=out, cache=out / ".cache", datasets=out / "datasets",
                   reports=out / "reports", runs=out / "runs")

    def stage_dir(self, stage: str) -> Path:
        return self.cache / stage

    def dataset_export(self, task: str, key: str) -> Path:
        return self.datasets / safe_name(task, "task name") / f"{key[:16]}.parquet"

    def report_dir(self, name: str) -> Path:
        return self.reports / "latest" / safe_name(name, "run name")

    @property
    def run_table(self) -> Path:
        return self.runs / "runs.parquet"

    @property
    def run_table_lock(self) -> Path:
        return self.runs / ".runs.lock"

    @property
    def latest_lock(self) -> Path:
        """Held while a run swaps its pair into reports/latest/ and adds its row to the table."""
        return self.runs / ".latest.lock"
