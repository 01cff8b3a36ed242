"""One line, naming the fix, for a Slurm sweep that cannot be submitted or whose job ended without
a result (instead of submitit's long traceback).

`SlurmErrors` is a Hydra callback registered by ``conf/launcher/submitit_slurm.yaml``: when a
multirun starts in the launching process, it wraps the submitit Slurm launcher's ``launch`` so
that

- an ``sbatch`` refusal (a wrong partition, account, QOS, time or memory limit) or a missing
  ``sbatch`` prints ``error: ...`` with the ``hydra.launcher.*`` key to change, and exits 2;
- a job cancelled (``scancel``), timed out or killed before it wrote its result prints which job,
  its state and its log, and that re-running the same command finishes the sweep (the cache
  keeps every finished stage), and exits 1;
- a job that can never start (pending for a reason Slurm keeps until the request changes, such as
  ``PartitionConfig``: more CPUs, memory or time than the partition allows) is seen by a watcher
  that asks ``squeue`` every ``LWLSPI_SLURM_POLL`` seconds (default 30); the sweep's jobs are
  cancelled, and the line names the job, the reason and the keys to lower, exit 2 (before, the
  command waited for ever without a word).

`explain` is the message itself, for callers that launch Slurm jobs by other means.
"""

from __future__ import annotations

import functools
import os
import re
import subprocess
import sys
import threading
from pathlib import Path
from typing import Any

from hydra.experimental.callback import Callback

_SETTINGS = "conf/launcher/submitit_slurm.yaml"

# (pattern in sbatch's stderr, the fix); {partitions} is filled from sinfo
_SBATCH_FIXES = [
    (r"invalid partition|No partition specified|default partition",
     "set hydra.launcher.partition=NAME to a partition of this cluster{partitions}"),
    (r"Invalid account",
     "set hydra.launcher.account=NAME to one of your accounts "
     "(sacctmgr show associations user=$USER format=account,partition)"),
    (r"Invalid qos|QOS",
     "set hydra.launcher.qos=NAME to a QOS you may use, or null (sacctmgr show qos)"),
    (r"time limit",
     "lower hydra.launcher.timeout_min to the partition's limit (sinfo -o '%P %l')"),
    (r"Memory specification|node configuration is not available|More processors requested",
     "lower hydra.launcher.mem_gb or cpus_per_task to what the nodes have (sinfo -o '%P %c %m')"),
]


# squeue's reasons for a pending job that stay until the request (or the cluster's limits) change:
# the job would wait for ever
_NEVER_STARTS = {
    "PartitionConfig", "PartitionNodeLimit", "PartitionTimeLimit", "BadConstraints",
    "InvalidAccount", "InvalidQOS", "DependencyNeverSatisfied",
    "QOSMaxCpuPerJobLimit", "QOSMaxMemoryPerJob", "QOSMaxWallDurationPerJobLimit",
    "QOSMaxNodePerJobLimit", "AssocMaxCpuPerJobLimit", "AssocMaxWallDurationPerJobLimit",
    "AssocMaxNodesPerJobLimit",
}
_LIMIT_FIX = ("lower hydra.launcher.cpus_per_task, mem_gb, nodes or timeout_min to what the partition "
              "allows (sinfo -o '%P %c %m %l'), or choose another hydra.launcher.partition/qos")


class _Watcher(threading.Thread):
    """Asks squeue, every `interval` seconds, for the state of the jobs submitit has submitted
    (the folders ``<job id>`` / ``<job id>_<task>`` under the submitit folder). A job pending for
    one of `_NEVER_STARTS` at two polls in a row is `stuck` = (job id, reason), and every job of the
    sweep is cancelled, which ends submitit's wait."""

    def __init__(self, submitit_folder: str, interval: float):
        super().__init__(daemon=True, name="slurm-watcher")
        self.jobs = Path(submitit_folder.replace("%j", "_")).parent
        self.interval, self.done, self.stuck = interval, threading.Event(), None

    def _ids(self) -> list[str]:
        try:
            return sorted(p.name for p in self.jobs.iterdir() if re.fullmatch(r"\d+(_\d+)?", p.name))
        except OSError:
            return []

    def run(self) -> None:
        seen: set[tuple[str, str]] = set()
        while not self.done.wait(self.interval):
            ids = self._ids()
            if not ids:
                continue
            try:
                out = subprocess.run(["squeue", "-h", "-r", "-j", ",".join(ids), "-o", "%i %T %r"],
                                     capture_output=True, text=True, timeout=30).stdout
            except (OSError, subprocess.SubprocessError):
                continue
            now = {(job, reason) for job, state, reason in
                   (ln.split(None, 2) for ln in out.splitlines() if len(ln.split(None, 2)) == 3)
                   if state == "PENDING" and reason.strip("()") in _NEVER_STARTS}
            stuck = sorted(now & seen)
            if stuck:
                self.stuck = stuck[0]
                subprocess.run(["scancel", *sorted({i.split("_")[0] for i in ids})],
                               capture_output=True, timeout=30)
                return
            seen = now


def _partitions() -> str:
    try:
        out = subprocess.run(["sinfo", "-h", "-o", "%R"], capture_output=True, text=True,
                             timeout=10, check=True).stdout.split()
    except (OSError, subprocess.SubprocessError):
        return ""
    return f" (sinfo lists: {', '.join(sorted(set(out)))})" if out else ""


def _sbatch_stderr(exc: BaseException) -> str | None:
    """sbatch's stderr if `exc` is submitit's report of a failed sbatch call, else None."""
    cause = exc.__cause__
    if isinstance(cause, subprocess.CalledProcessError) and cause.cmd and str(cause.cmd[0]) == "sbatch":
        return str(exc)
    return None


def explain(exc: BaseException, submitit_folder: str | None = None) -> tuple[str, int] | None:
    """(one-line message, exit status) for a Slurm submission or job failure, else None."""
    from submitit.core.utils import FailedJobError, FailedSubmissionError, UncompletedJobError

    no_slurm = (isinstance(exc, FileNotFoundError) and "sbatch" in str(exc)) or (
        type(exc) is RuntimeError and 'Could not detect "srun"' in str(exc))
    if no_slurm:
        return ("sbatch/srun not found: launcher=submitit_slurm needs a Slurm login node "
                "(here: launcher=submitit_local, or a test cluster: scripts/slurm-local.sh start)", 2)
    stderr = _sbatch_stderr(exc)
    if stderr is not None or isinstance(exc, FailedSubmissionError):
        text = " ".join((stderr or str(exc)).split())
        reason = [ln.strip() for ln in (stderr or str(exc)).splitlines() if ln.strip()]
        reason = reason[0].removeprefix("sbatch: error: ") if reason else text
        for pattern, fix in _SBATCH_FIXES:
            if re.search(pattern, text, flags=re.IGNORECASE):
                fix = fix.format(partitions=_partitions() if "{partitions}" in fix else "")
                return f"sbatch refused the sweep: {reason}: {fix}", 2
        return (f"sbatch refused the sweep: {reason}: check hydra.launcher.partition/account/qos/"
                f"timeout_min/mem_gb (on the command line or in {_SETTINGS})", 2)
    folder = submitit_folder or ""
    if isinstance(exc, FailedJobError):  # a Python exception inside a job
        lines = [ln.strip() for ln in str(exc).splitlines() if ln.strip() and not ln.startswith("-")]
        last = next((ln for ln in reversed(lines) if re.match(r"[\w.]+(Error|Exception)\b", ln)),
                    lines[-1] if lines else "?")
        where = f"; the jobs' logs: {Path(folder).parent}" if folder else ""
        from pipeline.errors import TIMEOUT_FIX, slurm_timeout

        if slurm_timeout(last, last):  # the job's own time limit, its traceback's last line
            return f"a Slurm job of the sweep reached its time limit{where}: {TIMEOUT_FIX}", 2
        return f"a Slurm job of the sweep failed: {last}{where}", 1
    if isinstance(exc, UncompletedJobError):  # cancelled, timed out, killed, node failure
        text = str(exc)
        job = re.search(r"Job (\S+)", text)
        state = re.search(r"\(state: ([^)]*)\)", text)
        job_id = job.group(1) if job else "?"
        log = f"; its logs: {folder.replace('%j', job_id)}" if folder and job else ""
        return (f"Slurm job {job_id} ended without a result (state: "
                f"{state.group(1) if state else 'unknown'}){log}; re-run the same command to finish "
                "the sweep (finished stages come from the cache)", 1)
    return None


class _WithoutSbatchLines:
    """sys.stderr without the lines submitit echoes from a failed sbatch ("sbatch: ...")."""

    def __init__(self, stream):
        self._stream, self._pending = stream, ""

    def write(self, text: str) -> int:
        self._pending += text
        *lines, self._pending = self._pending.split("\n")
        for line in lines:
            if not line.startswith("sbatch: "):
                self._stream.write(line + "\n")
        return len(text)

    def flush(self) -> None:
        if self._pending and not self._pending.startswith("sbatch: "):
            self._stream.write(self._pending)
        self._pending = ""
        self._stream.flush()

    def __getattr__(self, name: str) -> Any:
        return getattr(self._stream, name)


def _wrap(launch):
    @functools.wraps(launch)
    def launch_with_one_line_errors(self, *args: Any, **kwargs: Any):
        stderr = sys.stderr
        sys.stderr = _WithoutSbatchLines(stderr)
        folder = getattr(self, "params", {}).get("submitit_folder")
        watcher = None
        if folder:
            watcher = _Watcher(str(folder), float(os.environ.get("LWLSPI_SLURM_POLL", "30")))
            watcher.start()
        try:
            return launch(self, *args, **kwargs)
        except Exception as exc:
            sys.stderr.flush()
            sys.stderr = stderr
            explained = explain(exc, folder)
            if watcher is not None and watcher.stuck is not None:
                job, reason = watcher.stuck
                explained = (f"Slurm job {job} can never start (pending, reason {reason.strip('()')}); "
                             f"the sweep's jobs were cancelled: {_LIMIT_FIX}", 2)
            if explained is None:
                raise
            message, status = explained
            print(f"error: {message}", file=sys.stderr, flush=True)
            raise SystemExit(status) from None
        finally:
            if watcher is not None:
                watcher.done.set()
            if sys.stderr is not stderr:
                sys.stderr.flush()
                sys.stderr = stderr
    launch_with_one_line_errors.one_line_errors = True
    return launch_with_one_line_errors


class SlurmErrors(Callback):
    """Hydra callback: one-line errors from the submitit Slurm launcher (see the module docstring)."""

    def on_multirun_start(self, config: Any, **kwargs: Any) -> None:
        from hydra_plugins.hydra_submitit_launcher.submitit_launcher import SlurmLauncher

        if not getattr(SlurmLauncher.launch, "one_line_errors", False):
            SlurmLauncher.launch = _wrap(SlurmLauncher.launch)
