"""`process_map`: ``[fn(x) for x in items]`` spread over this machine's cores, for the pure-Python
work a report does around the graph (composing and checking the configs of its runs, drawing its
figures).

In a cached ``make reproduce-beyond`` that work is most of the time, and one core sat idle. The
stages never come here: they run through `pipeline.graph.run` and its launchers.

Helper processes take items from the front of the list while this process takes them from the
back, so it works while they start, and all finish about at once. A helper is a fresh
``python -m pipeline.parallel`` that talks to this process over pipes; it is not forked (polars'
and pyarrow's thread pools do not survive a fork: a forked child that touches them hangs) and,
unlike a multiprocessing child, it does not run the main script again. It starts with this
process's environment (the pinned kernels), import path and config source (``--config-name``,
``--config-path``, ``--config-dir``: `pipeline.config.SOURCE`). `fn` must be a module-level
function (or a `functools.partial` of one; a function of a ``python -m`` main module is found by
the module's name), and the items and results picklable.

Results come back in the order of `items`. Every item is computed, and if any raised, the first
failing item's exception is raised, as the serial loop would. An item a helper took and did not
return (it died) is computed here, a helper that cannot start (no memory, the process limit)
leaves its share to this process, and a helper that holds no item when this process is done is
ended, not waited for. It is the serial loop where one process would be all (one CPU,
``LWLSPI_PLAN_WORKERS=1``, fewer than three items), where `fn` cannot be found by name, off
POSIX, under a running Hydra app or ``initialize`` context (whose configs a fresh process would
not see), and in a helper (an item that maps again).

    LWLSPI_PLAN_WORKERS=1 make reproduce-beyond    # one process (e.g. to profile it)
"""

from __future__ import annotations

import contextlib
import functools
import os
import pickle
import subprocess
import sys
import threading
from collections.abc import Callable, Iterable
from pathlib import Path
from typing import Any, TypeVar

T = TypeVar("T")
WORKERS = "LWLSPI_PLAN_WORKERS"
_ROOT = str(Path(__file__).resolve().parents[1])  # (the folder that holds the package pipeline)


def workers(environ=None) -> int:
    """How many processes `process_map` uses, this one included: ``LWLSPI_PLAN_WORKERS``, else
    one per CPU this process may run on."""
    from pipeline.config import ConfigError

    value = (os.environ if environ is None else environ).get(WORKERS, "").strip()
    if value:
        if not value.isdigit() or int(value) < 1:
            raise ConfigError(f"{WORKERS}={value!r}: use a whole number >= 1 (1 = this process only), "
                             "or unset it (one per CPU)")
        return int(value)
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:  # (an OS without affinity)
        return os.cpu_count() or 1


def _by_name(fn) -> bytes | None:
    """`fn` pickled so that a fresh interpreter finds it (None: it cannot)."""
    func = fn.func if isinstance(fn, functools.partial) else fn
    if getattr(func, "__module__", None) == "__main__":  # (python -m M: found as M, not run as main)
        name = getattr(getattr(sys.modules["__main__"], "__spec__", None), "name", None)
        if name is None or isinstance(fn, functools.partial):
            return None
        return pickle.dumps(("name", name, func.__qualname__))
    try:
        return pickle.dumps(("pickle", fn))
    except Exception:
        return None


def _resolve(ref):
    if ref[0] == "name":
        import importlib

        obj = importlib.import_module(ref[1])
        for part in ref[2].split("."):
            obj = getattr(obj, part)
        return obj
    return ref[1]


def _serial() -> bool:
    from hydra.core.global_hydra import GlobalHydra

    return os.name != "posix" or GlobalHydra.instance().is_initialized()  # (pipes passed as on POSIX)


def _picklable(error: BaseException) -> BaseException:
    try:
        pickle.dumps(error)
        return error
    except Exception:
        return RuntimeError(f"{type(error).__name__}: {error}")


class _Helper:
    """One helper process, and the thread here that hands it items from the front."""

    def __init__(self, fn_ref: bytes, items: list, claim: Callable[[bool], int | None], results: dict):
        from pipeline import config

        self.items, self.claim, self.results = items, claim, results
        self.lock, self.holding = threading.Lock(), None  # the index it computes now, if any
        read, write = os.pipe()
        env = {**os.environ, "PYTHONPATH": os.pathsep.join([_ROOT, *filter(None, [os.environ.get("PYTHONPATH")])])}
        try:
            self.proc = subprocess.Popen([sys.executable, "-m", "pipeline.parallel", str(write)],
                                         stdin=subprocess.PIPE, pass_fds=(write,), env=env)
        except OSError:  # (no process could start: no memory, the process limit)
            os.close(read)
            os.close(write)
            raise
        os.close(write)
        self.answers = os.fdopen(read, "rb")
        try:
            self.proc.stdin.write(pickle.dumps((fn_ref, list(sys.path), config.SOURCE)))
            self.proc.stdin.flush()
        except OSError:  # (it died at once)
            self.proc.kill()
            self.proc.wait()
            with contextlib.suppress(OSError):
                self.proc.stdin.close()
            self.answers.close()
            raise
        self.thread = threading.Thread(target=self._feed, daemon=True)
        self.thread.start()

    def _feed(self) -> None:
        try:
            while True:
                message = pickle.load(self.answers)  # "ready", then (i, ok, value) per item
                with self.lock:
                    if message != "ready":
                        i, ok, value = message
                        self.results[i] = (ok, value)
                    self.holding = i = self.claim(True)
                self.proc.stdin.write(pickle.dumps(None if i is None else (i, self.items[i])))
                self.proc.stdin.flush()
                if i is None:
                    return
        except (EOFError, OSError, pickle.UnpicklingError):  # (it died: its item is done here)
            return

    def close(self) -> None:
        with self.lock:  # holding nothing (still starting, or done): nothing to wait for
            if self.holding is None and self.proc.poll() is None:
                self.proc.kill()
        self.thread.join()
        if self.proc.poll() is None:
            try:
                self.proc.stdin.close()
                self.proc.wait(timeout=10)
            except (OSError, subprocess.TimeoutExpired):
                self.proc.kill()
                self.proc.wait()
        self.answers.close()


def process_map(fn: Callable[[Any], T], items: Iterable[Any]) -> list[T]:
    """``[fn(x) for x in items]``, with helper processes where they help."""
    items = list(items)
    n = min(workers(), len(items) - 1)
    fn_ref = _by_name(fn) if n >= 2 and not _serial() else None
    if fn_ref is None:
        return [fn(x) for x in items]
    lock, bounds = threading.Lock(), [0, len(items)]  # the next from the front, one past the back

    def claim(front: bool) -> int | None:
        with lock:
            if bounds[0] >= bounds[1]:
                return None
            if front:
                bounds[0] += 1
                return bounds[0] - 1
            bounds[1] -= 1
            return bounds[1]

    results: dict[int, tuple[bool, Any]] = {}
    helpers: list[_Helper] = []
    try:
        for _ in range(n - 1):
            try:
                helpers.append(_Helper(fn_ref, items, claim, results))
            except OSError:  # a helper that cannot start: this process takes its share
                break
        while (i := claim(False)) is not None:
            try:
                results[i] = (True, fn(items[i]))
            except Exception as e:  # (raised below, in the order of the items)
                results[i] = (False, e)
    except BaseException:  # (Ctrl-C, or an error of this process's own): no helper outlives it
        for h in helpers:
            h.proc.kill()
        raise
    finally:
        for h in helpers:
            h.close()
    for i in range(len(items)):
        if i not in results:
            try:
                results[i] = (True, fn(items[i]))
            except Exception as e:
                results[i] = (False, e)
        ok, value = results[i]
        if not ok:
            raise value
    return [results[i][1] for i in range(len(items))]


def _serve(answer_fd: int) -> None:
    """A helper: items from stdin, answers on `answer_fd`, until it is sent None."""
    import signal

    from pipeline import config

    signal.signal(signal.SIGINT, signal.SIG_IGN)  # (Ctrl-C reaches the caller, which ends this)
    os.environ[WORKERS] = "1"  # (an item that maps again does so here: no helpers of helpers)
    ask, answer = sys.stdin.buffer, os.fdopen(answer_fd, "wb")
    fn_ref, path, config.SOURCE = pickle.load(ask)
    sys.path[:] = [p for p in path if p not in sys.path] + sys.path
    fn = _resolve(pickle.loads(fn_ref))
    message = pickle.dumps("ready")
    while True:
        answer.write(message)
        answer.flush()
        job = pickle.load(ask)
        if job is None:
            return
        i, item = job
        try:
            message = pickle.dumps((i, True, fn(item)))
        except Exception as e:
            message = pickle.dumps((i, False, _picklable(e)))


if __name__ == "__main__":
    _serve(int(sys.argv[1]))
