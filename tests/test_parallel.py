"""pipeline.parallel.process_map: the serial loop's results and errors, over helper processes."""

import os
import time
from pathlib import Path

import pytest

from pipeline import config, parallel


def slow_pid(x):
    """(x squared, the pid that computed it), a little slowly, so that a helper takes some."""
    time.sleep(0.1)
    return x * x, os.getpid()


def fails_at(job):
    x, bad = job
    time.sleep(0.05)
    if x in bad:
        raise ValueError(f"item {x} is bad")
    return x


def dies_in_a_helper(job):
    x, parent = job
    if os.getpid() != parent:
        os._exit(3)  # (a helper killed mid-item: what it took is computed in the parent)
    return x + 1


def workers_here(_):
    time.sleep(0.2)
    return parallel.workers(), os.getpid()


def the_source(_):
    time.sleep(0.3)
    return config.SOURCE, os.getpid()


@pytest.fixture(autouse=True)
def two_workers(monkeypatch):
    monkeypatch.setenv(parallel.WORKERS, "2")


def test_results_in_order_and_a_helper_computes_some():
    out = parallel.process_map(slow_pid, range(40))
    assert [v for v, _ in out] == [x * x for x in range(40)]
    pids = [p for _, p in out]
    assert os.getpid() in pids and len(set(pids)) == 2
    first = pids.index(next(p for p in pids if p != os.getpid()))
    assert first == 0  # the helper takes the front, this process the back


def test_one_worker_is_the_serial_loop(monkeypatch):
    monkeypatch.setenv(parallel.WORKERS, "1")
    assert {p for _, p in parallel.process_map(slow_pid, range(6))} == {os.getpid()}
    monkeypatch.setenv(parallel.WORKERS, "two")
    with pytest.raises(config.ConfigError, match="LWLSPI_PLAN_WORKERS='two'"):
        parallel.process_map(slow_pid, range(6))


def test_the_first_failing_item_is_raised_wherever_it_ran():
    bad = {2, 37}  # 2 near the front (a helper's), 37 near the back (this process's)
    with pytest.raises(ValueError, match="item 2 is bad"):
        parallel.process_map(fails_at, [(x, bad) for x in range(40)])
    with pytest.raises(ValueError, match="item 37 is bad"):
        parallel.process_map(fails_at, [(x, {37}) for x in range(40)])


def test_what_a_dead_helper_took_is_computed_here():
    parent = os.getpid()
    assert parallel.process_map(dies_in_a_helper, [(x, parent) for x in range(10)]) == list(range(1, 11))


def test_helpers_compose_from_this_process_config_source(monkeypatch, tmp_path: Path):
    mine = config.Source(name="config", extra=tmp_path)
    monkeypatch.setattr(config, "SOURCE", mine)
    out = parallel.process_map(the_source, range(16))
    assert len({p for _, p in out}) == 2 and all(s == mine for s, _ in out)


def test_a_function_a_fresh_process_cannot_find_runs_here():
    local = lambda x: (x, os.getpid())  # noqa: E731  (not importable by name)
    assert {p for _, p in parallel.process_map(local, range(6))} == {os.getpid()}


def test_a_helper_maps_again_in_its_own_process():
    """An item that calls process_map in a helper gets the serial loop there (one worker), not
    helpers of its own; here it keeps this process's two."""
    out = parallel.process_map(workers_here, range(16))
    assert {n for n, pid in out if pid != os.getpid()} == {1}
    assert {n for n, pid in out if pid == os.getpid()} == {2}


def test_a_helper_that_cannot_start_leaves_its_share_here(monkeypatch):
    """The process limit or no memory (Popen's OSError): every item computed here, no error."""
    def no_process(*args, **kwargs):
        raise BlockingIOError(11, "Resource temporarily unavailable")

    before = len(os.listdir("/proc/self/fd")) if os.path.isdir("/proc/self/fd") else None
    monkeypatch.setattr(parallel.subprocess, "Popen", no_process)
    out = parallel.process_map(slow_pid, range(5))
    assert out == [(x * x, os.getpid()) for x in range(5)]
    if before is not None:  # the pipe made for it is closed again
        assert len(os.listdir("/proc/self/fd")) == before
