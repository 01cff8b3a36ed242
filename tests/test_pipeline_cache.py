"""The stage cache: atomic entries, a killed stage, concurrent jobs, corrupt entries."""

import hashlib
import json
import os
import shutil
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest
from conftest import PIPELINE_TINY, PROJECT_ROOT, pipeline_env, run_pipeline
from helpers import cache_entries

from pipeline.cache import MANIFEST, Cache, digest, file_lock, prune, verify


def _write(names_and_bytes):
    def compute(d: Path):
        for name, data in names_and_bytes.items():
            (d / name).write_bytes(data)
        return list(names_and_bytes)
    return compute


def test_keys_are_canonical():
    assert digest({"a": 1, "b": [0.1, None]}) == digest({"b": [0.1, None], "a": 1})
    assert digest({"level": 0.0}) != digest({"level": 0.05})
    assert digest({"x": 0.1}) != digest({"x": 0.1 + 1e-16 * 0 + 2e-17 * 10})


def test_hit_miss_and_flipped_byte(tmp_path):
    cache = Cache(tmp_path)
    calls = []

    def compute(d):
        calls.append(1)
        (d / "a.bin").write_bytes(b"hello" * 100)
        return ["a.bin"]

    e1 = cache.get_or_compute("s", "k1", compute)
    e2 = cache.get_or_compute("s", "k1", compute)
    assert e1.computed and not e2.computed and len(calls) == 1
    manifest = json.loads((e1.path / MANIFEST).read_text())
    assert manifest["files"]["a.bin"]["sha256"] == hashlib.sha256(b"hello" * 100).hexdigest()
    # a flipped byte is detected by its recorded hash and recomputed
    data = bytearray((e1.path / "a.bin").read_bytes())
    data[7] ^= 0x01
    (e1.path / "a.bin").write_bytes(bytes(data))
    assert not verify(e1.path, "k1")
    e3 = cache.get_or_compute("s", "k1", compute)
    assert e3.computed and len(calls) == 2 and (e3.path / "a.bin").read_bytes() == b"hello" * 100
    # a truncated file and a missing manifest are not trusted either
    (e3.path / "a.bin").write_bytes(b"hel")
    assert cache.lookup("s", "k1") is None
    cache.get_or_compute("s", "k1", compute)
    (e3.path / MANIFEST).unlink()
    assert cache.lookup("s", "k1") is None


def test_a_failing_stage_leaves_nothing(tmp_path):
    cache = Cache(tmp_path)

    def broken(d):
        (d / "half.bin").write_bytes(b"x")
        raise RuntimeError("boom")

    with pytest.raises(RuntimeError):
        cache.get_or_compute("s", "k", broken)
    assert cache.lookup("s", "k") is None and not (tmp_path / "s" / "k").exists()
    assert not list((tmp_path / "s" / ".tmp").iterdir())


def test_concurrent_threads_compute_once(tmp_path):
    cache = Cache(tmp_path)
    calls, results = [], []

    def slow(d):
        calls.append(1)
        time.sleep(0.3)
        (d / "a").write_bytes(b"same")
        return ["a"]

    threads = [threading.Thread(target=lambda: results.append(cache.get_or_compute("s", "k", slow)))
               for _ in range(3)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert len(calls) == 1 and sum(e.computed for e in results) == 1
    assert {(e.path / "a").read_bytes() for e in results} == {b"same"}


def _paused_at_fit(out: Path) -> subprocess.Popen:
    """A tiny run on paths.out `out`, started in a subprocess and waiting inside its first fit
    writer (LWLSPI_CACHE_PAUSE_STAGE): its files written, not its manifest. The caller kills it."""
    proc = subprocess.Popen([sys.executable, "-m", "pipeline", f"paths.out={out}", *PIPELINE_TINY],
                            cwd=PROJECT_ROOT, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                            env=pipeline_env(LWLSPI_CACHE_PAUSE_STAGE="fit"))
    marker = out / ".cache" / ".paused-fit"
    deadline = time.time() + 120
    while not marker.exists():
        if proc.poll() is not None or time.time() >= deadline:
            proc.kill()
            raise AssertionError("the run never reached the fit stage")
        time.sleep(0.05)
    return proc


def test_stage_killed_midway_then_rerun_to_the_same_bytes(tmp_path):
    killed, clean = tmp_path / "killed", tmp_path / "clean"
    proc = _paused_at_fit(killed)
    try:
        os.kill(proc.pid, signal.SIGKILL)  # the fit stage has written its files, not its manifest
        proc.wait(timeout=30)
    finally:
        if proc.poll() is None:
            proc.kill()
    fit_dir = killed / ".cache" / "fit"
    assert list((fit_dir / ".tmp").iterdir())  # the half-written entry is there ...
    assert not [p for p in fit_dir.iterdir() if not p.name.startswith(".")]  # ... and not trusted
    run_pipeline(killed, *PIPELINE_TINY)
    assert not list((fit_dir / ".tmp").iterdir())  # the next writer removed it
    run_pipeline(clean, *PIPELINE_TINY)
    assert cache_entries(killed) == cache_entries(clean)


def test_two_concurrent_runs_on_one_cache(tmp_path):
    out = tmp_path / "shared"
    cmd = [sys.executable, "-m", "pipeline", f"paths.out={out}", *PIPELINE_TINY]
    procs = [subprocess.Popen(cmd, cwd=PROJECT_ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                              text=True, env=pipeline_env()) for _ in range(2)]
    outs = [p.communicate(timeout=240) for p in procs]
    assert [p.returncode for p in procs] == [0, 0], outs
    summaries = [json.loads(Path(o.strip().splitlines()[-1].removeprefix("summary: ")).read_text())
                 for o, _ in outs]
    assert summaries[0]["run_id"] != summaries[1]["run_id"]
    assert summaries[0]["tasks"] == summaries[1]["tasks"]
    entries = [p for p in (out / ".cache" / "fit").iterdir() if not p.name.startswith(".")]
    assert len(entries) == 2 and all(verify(p) for p in entries)
    assert len(list((out / "runs").glob("runs.parquet"))) == 1


def test_flipped_byte_in_a_real_cached_dataset(tmp_path):
    from pipeline import config, run_experiment

    cfg = config.compose([f"paths.out={tmp_path}", *PIPELINE_TINY, "trials=1"])
    run_experiment(cfg)
    (entry,) = [p for p in (tmp_path / ".cache" / "generate").iterdir() if not p.name.startswith(".")]
    good = (entry / "dataset.parquet").read_bytes()
    bad = bytearray(good)
    bad[len(bad) // 2] ^= 0x10
    os.chmod(entry / "dataset.parquet", 0o644)
    (entry / "dataset.parquet").unlink()  # the export in datasets/ is a hard link: keep it intact
    (entry / "dataset.parquet").write_bytes(bytes(bad))
    again = run_experiment(cfg).tasks[0]
    assert again.by_stage["generate"] == {"computed": 1, "cached": 0}
    assert again.by_stage["fit"] == {"computed": 0, "cached": 1}  # same key downstream: still trusted
    assert (entry / "dataset.parquet").read_bytes() == good


def _dry_run(out, *overrides) -> dict[str, tuple[str, str]]:
    """`--dry-run`'s table: stage -> (cached, to run) as printed."""
    proc = run_pipeline(out, *overrides, "--dry-run")
    rows = {}
    for line in proc.stdout.splitlines()[1:]:
        name, *cols = line.split()
        rows[name] = (cols[0], cols[1]) if cols[:1] != ["after"] else ("", "after load")
    return rows


def test_dry_run_counts_what_would_run_then_what_is_cached(tmp_path):
    """`--dry-run` on a simulated task and on a task on a user's file: every stage listed, nothing
    written; after the run, every stage cached. The file's fit and diagnose are keyed by the
    data's dimensions, so before the load they are listed as "after load"."""
    out = tmp_path / "out"
    sim = [*PIPELINE_TINY, "model.max_iter=2"]
    assert _dry_run(out, *sim) == {"evaluate": ("0", "2"), "fit": ("0", "2"), "generate": ("0", "2"),
                                   "noise": ("0", "2"), "trials": ("0", "1"), "total": ("0", "9")}
    assert not (out / ".cache").exists() or not any((out / ".cache").iterdir())
    run_pipeline(out, *sim)
    assert _dry_run(out, *sim)["total"] == ("9", "0")

    data = sorted((out / "datasets").rglob("*.parquet"))[0]  # trial 0 or 1: two episodes each
    own = ["task=from_dataset", f"data.path={data}", "model.sigma2=0.5", "model.w_min=0.1", "model.gamma=0.9",
           "model.max_iter=2", "eval.holdout_fraction=0.5"]
    before = _dry_run(out, *own)
    assert before == {"load": ("0", "1"), "noise": ("0", "1"), "diagnose": ("", "after load"),
                      "fit": ("", "after load"), "total": ("0", "2")}, before
    run_pipeline(out, *own)
    after = _dry_run(out, *own)  # two episodes: one held out, so fit (all) and fit (training)
    assert after == {"diagnose": ("1", "0"), "fit": ("2", "0"), "load": ("1", "0"), "noise": ("1", "0"),
                     "total": ("5", "0")}, after


def _cache_cli(*args):
    return subprocess.run([sys.executable, "-m", "pipeline.cache", *args], capture_output=True,
                          text=True, cwd=PROJECT_ROOT, env=pipeline_env(), timeout=60)


def test_cache_cli_prunes_by_age_and_size_and_refuses_what_would_wipe_it(tmp_path):
    root = tmp_path / "cache"
    c = Cache(root)
    for i in range(3):
        c.get_or_compute("stage", f"{i:064x}", _write({"f": b"x" * 1000}))
    old = root / "stage" / f"{0:064x}"
    os.utime(old, (time.time() - 10 * 86400,) * 2)
    for bad, needle in ((["--older-than", "-3"], "--older-than must be a number of days >= 0"),
                        (["--older-than", "nan"], "--older-than must be a number of days >= 0"),
                        (["--max-size", "-1"], "--max-size must be a size > 0"),
                        (["--max-size", "inf"], "--max-size must be a size > 0"),
                        (["--max-size", "2XB"], "--max-size must be a size > 0 such as 500MB")):
        proc = _cache_cli("prune", "--cache", str(root), *bad)
        assert proc.returncode == 2 and needle in proc.stderr and "Traceback" not in proc.stderr
    assert len(list((root / "stage").glob("0*"))) == 3  # nothing removed by a refused call
    for where, needle in ((tmp_path / "missing", "does not exist"), (old / MANIFEST, "is a file")):
        proc = _cache_cli("du", "--cache", str(where))
        assert proc.returncode == 2 and needle in proc.stderr
    proc = _cache_cli("prune", "--cache", str(root), "--older-than", "5")
    # this process holds its entries (a live Cache): kept, as for a running job
    assert proc.returncode == 0 and "removed 0 folder(s)" in proc.stdout and "kept 1 entry in use" in proc.stdout
    del c
    proc = _cache_cli("prune", "--cache", str(root), "--older-than", "5")
    assert proc.returncode == 0 and "removed 1 folder(s)" in proc.stdout
    assert not old.exists() and len(list((root / "stage").glob("0*"))) == 2


def _entries_of(root, count, stage="stage"):
    """`count` entries of one stage, written by a Cache that is gone (so nothing holds them)."""
    keys = [f"{i:064x}" for i in range(count)]
    c = Cache(root)
    for k in keys:
        c.get_or_compute(stage, k, _write({"f": b"x" * 100}))
    del c
    return keys


def test_prune_keeps_what_a_writer_holds_and_removes_what_a_dead_writer_left(tmp_path):
    """prune --older-than 0 beside a running job removed the live writer's .tmp folder
    (FileNotFoundError on its policy.npz) and entries being verified; and a SIGKILLed writer's
    .tmp folder stayed for a day (or forever, under --max-size alone)."""
    root = tmp_path / "cache"
    busy, other = _entries_of(root, 2)
    stage = root / "stage"
    live_key, dead_key = "a" * 64, "b" * 64
    live_tmp = stage / ".tmp" / f"{live_key}.{os.getpid()}.0123abcd"  # a writer at work ...
    live_tmp.mkdir()
    (live_tmp / "policy.npz").write_bytes(b"half")
    dead_tmp = stage / ".tmp" / f"{dead_key}.999999.deadbeef"  # ... and one SIGKILLed: lock free
    dead_tmp.mkdir()
    with file_lock(stage / ".locks" / f"{live_key}.lock"), file_lock(stage / ".locks" / f"{busy}.lock"):
        assert prune(root, max_bytes=1 << 30) == [dead_tmp]  # whatever its age
        assert live_tmp.is_dir()
        assert prune(root, older_than_days=0) == [stage / other]
        assert live_tmp.is_dir() and (live_tmp / "policy.npz").read_bytes() == b"half"
        assert verify(stage / busy, busy) and not (stage / other).exists()
        assert sorted((stage / ".tmp").iterdir()) == [live_tmp]  # nothing set aside left behind
        kept: list[Path] = []
        assert prune(root, older_than_days=0, in_use=kept) == [] and kept == [stage / busy]
    # the locks released: the writer's folder is a leftover now, and the entry goes
    assert sorted(prune(root, older_than_days=0)) == sorted([stage / busy, live_tmp])
    # a launcher's plan folder may belong to a run still waiting on its wave: kept for a week
    plans = {}
    for days in (2, 8):
        plans[days] = root / ".graph" / f"run-{days}d" / "wave0"
        plans[days].mkdir(parents=True)
        (plans[days] / "plan.json").write_text("{}")
        for q in (plans[days] / "plan.json", plans[days], plans[days].parent):
            os.utime(q, (time.time() - days * 86400,) * 2)
    assert prune(root, older_than_days=0) == [plans[8].parent] and (plans[2] / "plan.json").is_file()


_READER = """import sys
from pipeline.cache import Cache
def compute(d):
    (d / "f").write_bytes(b"r")
entry = Cache(sys.argv[1]).get_or_compute("stage", "d" * 64, compute)
print("ready", flush=True)
sys.stdin.readline()
"""


def test_prune_keeps_the_entries_a_live_process_uses(tmp_path):
    """A running job's entries (looked up or computed; held through its Cache or an Entry) are
    not removed under it; once it is gone they are, and a later lookup finds them missing and
    recomputes them."""
    root = tmp_path / "cache"
    looked, unused = _entries_of(root, 2)
    stage = root / "stage"
    job = Cache(root)
    entry = job.lookup("stage", looked)
    new = job.get_or_compute("stage", "c" * 64, _write({"f": b"new"}))
    assert prune(root, older_than_days=0) == [stage / unused]
    assert entry.file("f").read_bytes() == b"x" * 100 and new.file("f").read_bytes() == b"new"
    kept: list[Path] = []
    del job, new
    assert prune(root, older_than_days=0, in_use=kept) == []  # the Entry still holds the registration
    assert sorted(kept) == [stage / looked, stage / ("c" * 64)]
    del entry
    assert sorted(prune(root, older_than_days=0)) == [stage / looked, stage / ("c" * 64)]
    again = Cache(root).get_or_compute("stage", looked, _write({"f": b"x" * 100}))
    assert again.computed and again.file("f").read_bytes() == b"x" * 100
    del again
    # another process: a live one's registration is honoured, a dead one's is not
    reader = subprocess.Popen([sys.executable, "-c", _READER, str(root)], cwd=PROJECT_ROOT, env=pipeline_env(),
                              stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True)
    try:
        assert reader.stdout.readline().strip() == "ready"
        assert prune(root, older_than_days=0) == [stage / looked]
        assert verify(stage / ("d" * 64), "d" * 64)
    finally:
        reader.communicate("\n", timeout=60)
    (dead, young) = (root / ".readers" / "host.1.dead", root / ".readers" / "host.2.young")
    for f in (dead, young):
        f.write_text(f"stage/{'d' * 64}\n")  # unlocked: their processes are gone
    os.utime(dead, (time.time() - 3600,) * 2)
    assert prune(root, older_than_days=0) == [stage / ("d" * 64)]
    assert not dead.exists() and young.exists()  # the young one may be being created: kept


def test_prune_beside_a_running_pipeline_keeps_its_entries_and_writer(tmp_path):
    """The probe's case, made deterministic: a run paused inside its first fit writer (its data
    entries in use, its .tmp folder live) while `prune --older-than 0` runs on the same paths.out."""
    out = tmp_path / "out"
    proc = _paused_at_fit(out)
    try:
        before = cache_entries(out)
        (writer,) = (out / ".cache" / "fit" / ".tmp").iterdir()
        pruned = _cache_cli("prune", "--out", str(out), "--older-than", "0")
        assert pruned.returncode == 0 and "removed 0 folder(s)" in pruned.stdout, pruned.stdout + pruned.stderr
        assert "in use by a running job" in pruned.stdout
        assert cache_entries(out) == before and sorted(writer.iterdir())  # nothing taken from the run
    finally:
        proc.kill()
        proc.wait(timeout=30)
    pruned = _cache_cli("prune", "--out", str(out), "--older-than", "0")
    assert pruned.returncode == 0 and "kept" not in pruned.stdout
    assert not writer.exists() and cache_entries(out) == {}  # the killed run's leftovers go


def _read_only(monkeypatch, cache_root: Path):
    """Every change under `cache_root` fails as on a read-only mount (root ignores chmod)."""
    import errno

    def refuse(path):
        raise OSError(errno.EROFS, os.strerror(errno.EROFS), str(path))

    def inside(path):
        return str(os.path.abspath(path)).startswith(str(cache_root)) if isinstance(path, (str, Path)) else True

    real_open, real = os.open, {n: getattr(os, n) for n in ("unlink", "rmdir", "mkdir", "rename", "utime")}
    for name, fn in real.items():
        def fake(path, *a, _fn=fn, **kw):
            if "dir_fd" in kw or inside(path):
                refuse(path)
            return _fn(path, *a, **kw)
        monkeypatch.setattr(os, name, fake)

    def fake_open(path, flags, *a, **kw):
        if flags & (os.O_WRONLY | os.O_RDWR | os.O_CREAT) and inside(path):
            refuse(path)
        return real_open(path, flags, *a, **kw)
    monkeypatch.setattr(os, "open", fake_open)


def test_prune_on_a_read_only_cache_is_one_line_and_removes_nothing(tmp_path, monkeypatch, capsys):
    """On a read-only paths.out, prune --older-than 0 gave an OSError traceback (its unlink of
    .profile/<key>.json), exit 1."""
    from pipeline.cache import main

    root = tmp_path / "cache"
    keys = _entries_of(root, 2)
    (root / "stage" / ".profile" / f"{keys[0]}.json").write_text('{"cpu_s": 1.0, "wall_s": 1.0}')
    before = sorted(p.relative_to(root) for p in root.rglob("*"))
    _read_only(monkeypatch, root)
    with pytest.raises(SystemExit) as stop:
        main(["prune", "--cache", str(root), "--older-than", "0"])
    err = capsys.readouterr().err
    assert stop.value.code == 2 and len(err.strip().splitlines()) == 1 and "Traceback" not in err, err
    assert "(EROFS)" in err and str(root / "stage") in err and "remount it read-write" in err, err
    assert "nothing was removed" in err
    monkeypatch.undo()
    assert sorted(p.relative_to(root) for p in root.rglob("*")) == before
    assert all(verify(root / "stage" / k, k) for k in keys)
    main(["prune", "--cache", str(root), "--older-than", "0", "--dry-run"])  # a dry run reads only


@pytest.mark.parametrize("record", ["[1, 2]", '{"cpu_s": "x"}', '{"cpu_s": null, "wall_s": 1}', '"text"',
                                    '{"cpu_s": true}', '{"cpu_s": -1}', "{not json"])
def test_profile_reads_a_record_of_the_wrong_shape_as_missing(tmp_path, record):
    """cache profile crashed (AttributeError, ValueError) on a .profile record that is JSON but
    not {"cpu_s": s, "wall_s": s}; invalid JSON was already read as "no record"."""
    root = tmp_path / "cache"
    good, bad = _entries_of(root, 2, stage="fit")
    (root / "fit" / ".profile" / f"{good}.json").write_text('{"cpu_s": 2.5, "wall_s": 3.0}')
    (root / "fit" / ".profile" / f"{bad}.json").write_text(record)
    proc = _cache_cli("profile", "--cache", str(root))
    assert proc.returncode == 0 and "Traceback" not in proc.stderr, proc.stderr
    (row,) = [line.split() for line in proc.stdout.splitlines() if line.startswith("fit ")]
    assert row[1:4] == ["2", "2.5", "100.0%"] and row[-1] == "3.0", proc.stdout


def test_execution_settings_reach_the_fit_but_not_its_key(tmp_path):
    """model.n_jobs and model.spill_dir change how fast a fit runs, never what it gives: the same
    stage keys, and the values in the fit's context (what make_model passes to LWLSPI)."""
    from pipeline.config import compose
    from pipeline.experiment import plan

    base = plan(compose(["trials=2"]))[0]
    fast = plan(compose(["trials=2", "model.n_jobs=2", f"model.spill_dir={tmp_path}"]))[0]
    assert [n.key for n in base.targets] == [n.key for n in fast.targets]
    fits = [t["fit"] for t in fast.trials]
    assert [n.key for n in fits] == [t["fit"].key for t in base.trials]
    assert all(n.context["execution"] == {"n_jobs": 2, "spill_dir": str(tmp_path)} for n in fits)
    assert base.trials[0]["fit"].context["execution"] == {"n_jobs": 1, "spill_dir": "auto"}


def _main(capsys, *args) -> tuple[int, str, str]:
    """`python -m pipeline.cache *args` in this process: (exit status, stdout, stderr)."""
    from pipeline.cache import main

    try:
        code = main(list(args))
    except SystemExit as stop:
        code = stop.code
    out, err = capsys.readouterr()
    return code, out, err


def _tree(root: Path) -> dict[str, bytes | None]:
    """Every file (its bytes) and folder (None) under `root`, by relative path."""
    return {p.relative_to(root).as_posix(): (p.read_bytes() if p.is_file() else None) for p in root.rglob("*")}


def test_a_folder_that_is_not_a_cache_is_refused_and_left_whole(tmp_path, capsys):
    """`prune --cache <an outputs tree> --max-size 1KB` removed its run, data set and report
    folders ("removed 3 folder(s)", exit 0), and du and profile listed them as stages."""
    out = tmp_path / "project"
    tree = out / ".cache"  # a paths.out whose .cache/ someone filled with other things
    for rel, data in (("outputs/2026-12-17/run1/file", b"run"), ("datasets/pendulum/x.parquet", b"x" * 2000),
                      ("reports/latest/a", b"report"), ("reports/.tmp/draft.1/b", b"draft"),
                      (".graph/old/plan.json", b"{}")):
        (tree / rel).parent.mkdir(parents=True, exist_ok=True)
        (tree / rel).write_bytes(data)
    for p in tree.rglob("*"):
        os.utime(p, (time.time() - 30 * 86400,) * 2)
    before = _tree(tree)
    proc = _cache_cli("prune", "--cache", str(tree), "--max-size", "1KB")  # the tester's call, for real
    assert proc.returncode == 2 and proc.stdout == "", proc.stdout + proc.stderr
    (line,) = proc.stderr.strip().splitlines()
    assert f"error: --cache {tree} is not a stage cache (" in line and "datasets, outputs, reports" in line, line
    assert "fix the path" in line and "nothing was touched" in line, line
    for args in (("prune", "--cache", str(tree), "--older-than", "0"),
                 ("prune", "--cache", str(tree), "--older-than", "0", "--dry-run"),
                 ("prune", "--out", str(out), "--older-than", "0"),
                 ("du", "--cache", str(tree)), ("profile", "--cache", str(tree)), ("du", "--out", str(out))):
        code, stdout, err = _main(capsys, *args)
        assert code == 2 and stdout == "" and len(err.strip().splitlines()) == 1, (args, stdout, err)
        assert f"{tree} is not a stage cache" in err, (args, err)
    from pipeline.cache import NotACacheError

    with pytest.raises(NotACacheError, match="is not a stage cache"):
        prune(tree, older_than_days=0)
    assert _tree(tree) == before  # every file and folder in place, not a lock file added


def test_only_entries_of_the_cache_are_counted_and_pruned(tmp_path, capsys):
    """Inside a real cache, a folder under a stage that is not one of its entries (no manifest,
    a damaged one, one naming another key or stage) is neither counted by du nor removed."""
    root = tmp_path / "cache"
    (key,) = _entries_of(root, 1, stage="fit")
    fit = root / "fit"
    (fit / "notes").mkdir()
    (fit / "notes" / "todo.txt").write_text("not an entry")
    (fit / "broken").mkdir()
    (fit / "broken" / MANIFEST).write_text("{not json")
    shutil.copytree(fit / key, fit / ("e" * 64))  # a manifest of another key
    shutil.copytree(fit / key, root / "noise" / key)  # ... and of another stage
    foreign = {name: _tree(root / name) for name in ("fit/notes", "fit/broken", f"fit/{'e' * 64}", f"noise/{key}")}
    code, stdout, _ = _main(capsys, "du", "--cache", str(root))
    assert code == 0
    rows = {line.split()[0]: line.split()[1] for line in stdout.splitlines()[1:]}
    assert rows == {"fit": "1", "total": "1"}, stdout
    assert prune(root, older_than_days=0) == [fit / key]
    assert {name: _tree(root / name) for name in foreign} == foreign  # every file kept, bytes unchanged
    assert all((root / name).is_dir() for name in foreign)


def test_a_cache_is_known_by_its_marker_or_its_entries_and_an_empty_one_is_a_cache(tmp_path, capsys):
    """The first writer leaves the marker, so a cache whose only writer was killed (a .tmp
    leftover, no entry) is still pruned; a cache written before the marker is known by its
    entries, or by its writers' lock files once its entries are pruned; an empty one reports 0."""
    from pipeline.cache import MARKER

    root = tmp_path / "cache"
    dead = root / "fit" / ".tmp" / f"{'b' * 64}.999999.deadbeef"

    def killed(d):  # the folder a SIGKILLed writer of another key left behind
        (d / "half.npz").write_bytes(b"half")
        shutil.copytree(d, dead)
        raise RuntimeError("killed")

    c = Cache(root)
    with pytest.raises(RuntimeError):
        c.get_or_compute("fit", "a" * 64, killed)
    del c
    assert (root / MARKER).is_file() and dead.is_dir()
    shutil.rmtree(root / "fit" / ".locks")  # known by its marker alone
    code, stdout, err = _main(capsys, "prune", "--cache", str(root), "--max-size", "1GB")
    assert code == 0 and "removed 1 folder(s)" in stdout and not dead.exists(), stdout + err

    legacy = tmp_path / "legacy"
    keys = _entries_of(legacy, 2)
    (legacy / MARKER).unlink()  # a cache written before there was a marker
    code, stdout, err = _main(capsys, "prune", "--cache", str(legacy), "--older-than", "0")
    assert code == 0 and "removed 2 folder(s)" in stdout, stdout + err
    assert not any((legacy / "stage" / k).exists() for k in keys)
    code, stdout, err = _main(capsys, "du", "--cache", str(legacy))  # only its lock files left
    assert code == 0 and stdout.splitlines()[-1].split()[:2] == ["total", "0"], stdout + err

    empty = tmp_path / "empty"
    empty.mkdir()
    for verb in (("du",), ("profile",), ("prune", "--older-than", "0")):
        code, stdout, err = _main(capsys, *verb, "--cache", str(empty))
        assert code == 0 and err == "", (verb, err)
    assert not any(empty.iterdir())


def test_out_must_be_a_folder_like_cache(tmp_path, capsys):
    """--out that does not exist, or is a file, reported "0 entries" / "removed 0 folder(s)" and
    exit 0, where the same --cache is exit 2."""
    missing, a_file = tmp_path / "missing", tmp_path / "file"
    a_file.write_text("x")
    for verb in (("du",), ("profile",), ("prune", "--older-than", "0")):
        for where, needle in ((missing, "does not exist"), (a_file, "is a file, not a folder")):
            code, stdout, err = _main(capsys, *verb, "--out", str(where))
            assert code == 2 and stdout == "" and f"--out {where} {needle}" in err, (verb, where, stdout, err)
    assert not missing.exists() and a_file.read_text() == "x"
    out = tmp_path / "out"  # a paths.out a run has not written into yet: an empty cache, as by default
    out.mkdir()
    code, stdout, _ = _main(capsys, "du", "--out", str(out))
    assert code == 0 and stdout.splitlines()[-1].split()[:2] == ["total", "0"]


def test_a_reader_that_closes_the_pipe_early_ends_the_cli_quietly(tmp_path):
    """`python -m pipeline.cache du | true` gave a BrokenPipeError traceback and exit 1; as
    pipeline.runs, it now ends with 0 and nothing on stderr."""
    from pipeline.cache import Cache

    Cache(tmp_path / ".cache")  # an empty cache, marked as one
    (tmp_path / ".cache").mkdir(exist_ok=True)
    for verb in (["du"], ["profile"], ["prune", "--older-than", "0", "--dry-run"]):
        proc = subprocess.Popen([sys.executable, "-m", "pipeline.cache", *verb, "--out", str(tmp_path)],
                                cwd=PROJECT_ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE)
        proc.stdout.close()  # the reader is gone before the first line
        err = proc.stderr.read().decode()
        assert proc.wait() == 0 and "Traceback" not in err, (verb, err)
