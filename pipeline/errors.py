"""The one path for the user's mistakes: which errors are theirs, and the line each one gets.

An error caused by the user's data, config or environment is reported as one line naming the
file or key, the problem and the fix, with exit status 2 and no traceback (set
HYDRA_FULL_ERROR=1 to see it anyway). Anything else is a bug: it keeps its traceback, exits
with 1, and the user is asked to report it.
"""

from __future__ import annotations

import errno
import os
import re
import sys
from pathlib import Path

from hydra.experimental.callback import Callback

# OSErrors that come from the user's environment (a disk, a permission), not from the code.
ENVIRONMENT_ERRNOS = {
    errno.ENOSPC: "the disk is full: free space or point paths.out (or paths.cache) elsewhere",
    errno.EDQUOT: "the disk quota is exceeded: free space or point paths.out elsewhere",
    errno.EROFS: "the file system is read-only: point paths.out to a writable folder",
    errno.EACCES: "permission denied: point paths.out to a folder you can write",
    errno.EPERM: "operation not permitted: point paths.out to a folder you can write",
    errno.ENOTDIR: "a path component is a file, not a folder: check paths.out and the paths under it",
    errno.EISDIR: "a folder is where a file was expected: check the paths given",
    errno.ENAMETOOLONG: "a file name is too long: use a shorter name or paths.out",
}

REPORT = ("this is a bug in lwlspi, not in your input: please report it as an issue of the project, "
          "with the traceback above and the run folder's pipeline.log")


def _user_types() -> tuple[type, ...]:
    from lwlspi import DataValueError, DimensionError, DivergenceError
    from pipeline.config import ConfigError
    from pipeline.data.dataset import DatasetError
    from pipeline.graph import LaunchError

    types = [ConfigError, DatasetError, LaunchError, DataValueError, DimensionError, DivergenceError]
    try:
        from pipeline.runs import RunTableError

        types.append(RunTableError)
    except ImportError:  # pragma: no cover - older run table module
        pass
    return tuple(types)


_OURS = ("pipeline", "lwlspi", "sims", "baselines")


def one_line_warnings() -> None:
    """On the command line, a warning of ours prints as one line ``Category: message`` (no
    file:line, no source line); other packages' warnings keep Python's format."""
    import warnings

    if getattr(warnings.formatwarning, "_lwlspi", False):
        return
    default = warnings.formatwarning

    def fmt(message, category, filename, lineno, line=None):
        if category.__module__.split(".")[0] in _OURS:
            return f"{category.__name__}: {message}\n"
        return default(message, category, filename, lineno, line)

    fmt._lwlspi = True
    warnings.formatwarning = fmt


_OS_ERROR = re.compile(r"\(os error (\d+)\)")  # how Rust (polars) and Arrow quote an errno
_SHORT_WRITE = re.compile(r"^(\d+) requested and (\d+) written$")  # numpy's write to a full disk


def environment_errno(error: BaseException) -> int | None:
    """The errno of ENVIRONMENT_ERRNOS behind an error, also where a library reports it in its own
    exception's text (polars' ComputeError "... (os error 28)", Arrow's "No space left on
    device"), and ENOSPC for numpy's errno-less short write ("1620 requested and 1008 written")."""
    if isinstance(error, OSError) and error.errno in ENVIRONMENT_ERRNOS:
        return error.errno
    text = str(error)
    m = _OS_ERROR.search(text)
    if m and int(m.group(1)) in ENVIRONMENT_ERRNOS:
        return int(m.group(1))
    for code in ENVIRONMENT_ERRNOS:
        if os.strerror(code) in text:
            return code
    if isinstance(error, OSError) and error.errno is None and _SHORT_WRITE.match(text):
        return errno.ENOSPC
    return None


def closed_pipe() -> int:
    """After a BrokenPipeError on stdout (``python -m pipeline.cache du | head``): the reader has
    what it wanted. stdout is pointed at /dev/null so that nothing is flushed into the closed
    pipe at exit; returns the exit status, 0."""
    devnull = os.open(os.devnull, os.O_WRONLY)
    os.dup2(devnull, sys.stdout.fileno())
    os.close(devnull)
    return 0


TIMEOUT_FIX = ("raise hydra.launcher.timeout_min (submitit stops a job hydra.launcher.signal_delay_s "
               "seconds before its limit); the finished stages are cached, so the same command goes on")


def slurm_timeout(kind: str, message: str) -> bool:
    """Whether an exception, by its type name and its text, is submitit ending a job at its
    Slurm time limit ("UncompletedJobError ... timed-out"), in the job or reported back from it."""
    return "UncompletedJobError" in kind and "timed-out" in message


def user_message(error: BaseException) -> str | None:
    """The one line for an error of the user's, or None for a bug."""
    if slurm_timeout(type(error).__name__, str(error)):  # in a Slurm job
        return f"the Slurm job reached its time limit: {TIMEOUT_FIX}"
    code = environment_errno(error)
    if code is not None:
        name = errno.errorcode.get(code, str(code))
        filename = getattr(error, "filename", None)
        where = f" ({filename})" if filename else ""
        short = " (a write stopped short)" if _SHORT_WRITE.match(str(error)) else ""
        return f"{name}{where}{short}: {ENVIRONMENT_ERRNOS[code]}"
    if isinstance(error, _user_types()):
        lines = [x.strip() for x in str(error).strip().splitlines() if x.strip()]
        return " ".join(lines) if len(lines) <= 3 else lines[0]
    cause = error.__cause__ or error.__context__
    if cause is not None and cause is not error:
        return user_message(cause)
    return None


class SweepCallback(Callback):
    """Keeps the folder of the sweep that runs, whatever the launcher: a job that fails with a
    user error prints its line and lets the others run, and the command exits with 2 at the
    end if any job left an error.json (`pipeline.__main__.cli`)."""

    folder: Path | None = None

    def on_multirun_start(self, config, **kwargs) -> None:
        SweepCallback.folder = Path(str(config.hydra.sweep.dir))
