"""A sweep and a tiny reproduction on a real one-node Slurm cluster (`make test-cluster`).

`scripts/slurm-local.sh start` brings the cluster up (it is idempotent, so the Makefile and the
fixture may both call it). Checked against the basic launcher, on the same budget:

- every job of a two-job sweep writes the same bytes (cache entries and metrics);
- a job cancelled with `scancel` mid-stage: re-running the same command finishes the sweep,
  recomputing only the stages the cancelled job had not finished, to the same bytes;
- an sbatch refusal (a wrong partition; in a sweep and in the reproduction) and a missing
  sbatch give one line naming the fix;
- submitit's "Bypassing sacct error" warnings do not appear (the cluster keeps accounting);
- a tiny reproduction through the stage graph writes the same reports/ (timing aside).

Marked `cluster`: `make test` leaves them out.
"""

from __future__ import annotations

import hashlib
import re
import subprocess
import sys
import time
from pathlib import Path

import polars as pl
import pytest
import yaml
from conftest import PROJECT_ROOT, pipeline_env

from pipeline.cache import MANIFEST

pytestmark = pytest.mark.cluster

SCRIPT = PROJECT_ROOT / "scripts" / "slurm-local.sh"
SLURM = ["launcher=submitit_slurm", "hydra.launcher.partition=debug"]
BUDGET = ["trials=2", "data.n_samples=2000"]
SWEEP = [*BUDGET, "noise.level=0,0.05"]
LEVELS = (0.0, 0.05)
PRESET = PROJECT_ROOT / "conf" / "launcher" / "submitit_slurm.yaml"
SACCT_WARNING = "Bypassing sacct error"


# ---------------------------------------------------------------------------------------------
# The cluster and the runs
# ---------------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def slurm_env() -> dict:
    """The environment of a client of the local cluster (started here if it is not running)."""
    proc = subprocess.run([str(SCRIPT), "start"], capture_output=True, text=True, timeout=900)
    if proc.returncode != 0:
        pytest.fail(f"{SCRIPT.name} start failed: {proc.stderr.strip() or proc.stdout.strip()}")
    conf = subprocess.run([str(SCRIPT), "env"], capture_output=True, text=True, check=True).stdout
    return pipeline_env(SLURM_CONF=conf.strip().removeprefix("export SLURM_CONF="))


def _pipeline(out: Path, *args: str, env: dict, timeout: float = 300) -> subprocess.CompletedProcess:
    cmd = [sys.executable, "-m", "pipeline", "-m", f"paths.out={out}", *args]
    return subprocess.run(cmd, cwd=PROJECT_ROOT, capture_output=True, text=True, env=env,
                          timeout=timeout)


def _ok(proc: subprocess.CompletedProcess) -> subprocess.CompletedProcess:
    assert proc.returncode == 0, f"{' '.join(proc.args)} failed ({proc.returncode}):\n{proc.stdout}\n{proc.stderr}"
    return proc


@pytest.fixture(scope="module")
def basic(tmp_path_factory) -> Path:
    """paths.out of the sweep on the basic launcher (the reference bytes)."""
    out = tmp_path_factory.mktemp("basic")
    _ok(_pipeline(out, *SWEEP, env=pipeline_env()))
    return out


@pytest.fixture(scope="module")
def slurm_sweep(tmp_path_factory, slurm_env) -> tuple[Path, subprocess.CompletedProcess]:
    """(paths.out, the process) of the same sweep as a Slurm job array."""
    out = tmp_path_factory.mktemp("slurm")
    return out, _ok(_pipeline(out, *SLURM, *SWEEP, env=slurm_env))


# ---------------------------------------------------------------------------------------------
# What a run wrote
# ---------------------------------------------------------------------------------------------


def _sweeps(out: Path) -> list[Path]:
    return sorted(out.glob("multirun/*/*"))


def _jobs(sweep: Path) -> dict[float, Path]:
    """{noise.level: job folder} of one sweep, from Hydra's record of each job's overrides."""
    jobs = {}
    for path in sweep.glob("*/.hydra/overrides.yaml"):
        levels = [o.partition("=")[2] for o in yaml.safe_load(path.read_text())
                  if o.startswith("noise.level=")]
        jobs[float(levels[0])] = path.parent.parent
    return jobs


def _metrics(job: Path, out: Path) -> pl.DataFrame:
    """A job's metrics.parquet without its path columns (files under paths.out: the run folder
    differs by run; the files' bytes are compared as cache entries)."""
    frame = pl.read_parquet(job / "metrics.parquet")
    paths = [c for c in frame.select(pl.col(pl.String)).columns
             if frame[c].str.starts_with(str(out)).any()]
    return frame.drop(paths)


def _cache(out: Path) -> dict[str, str]:
    """{file: sha256} of every file of every cache entry (not locks, temporary folders, markers)."""
    root = out / ".cache"
    return {p.relative_to(root).as_posix(): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(root.rglob("*"))
            if p.is_file() and not any(part.startswith(".") for part in p.relative_to(root).parts)}


def _entries(out: Path) -> int:
    """The number of whole cache entries (a manifest is written last, just before the rename)."""
    root = out / ".cache"
    return sum(1 for m in root.rglob(MANIFEST)
               if not any(part.startswith(".") for part in m.relative_to(root).parts))


def _computed(job: Path) -> int:
    """Stages the job computed (not found in the cache), from its pipeline.log."""
    log = (job / "pipeline.log").read_text()
    counts = [int(n) for n in re.findall(r"(\d+) stage\(s\) computed", log)]
    assert counts, f"no 'N stage(s) computed' line in {job / 'pipeline.log'}:\n{log}"
    return sum(counts)


def _same_as_basic(out: Path, basic: Path) -> None:
    sweep, reference = _sweeps(out)[-1], _sweeps(basic)[-1]
    jobs, ref_jobs = _jobs(sweep), _jobs(reference)
    assert sorted(jobs) == sorted(ref_jobs) == list(LEVELS)
    for level in LEVELS:
        got, want = _metrics(jobs[level], out), _metrics(ref_jobs[level], basic)
        assert got.equals(want), f"noise.level={level}: metrics differ:\n{got}\n{want}"
    cache, ref_cache = _cache(out), _cache(basic)
    assert cache.keys() == ref_cache.keys()
    assert [k for k in cache if cache[k] != ref_cache[k]] == []


# ---------------------------------------------------------------------------------------------
# Tests
# ---------------------------------------------------------------------------------------------


def test_the_script_is_idempotent(slurm_env):
    again = subprocess.run([str(SCRIPT), "start"], capture_output=True, text=True, timeout=120)
    assert again.returncode == 0 and "running" in again.stdout, again.stderr
    status = subprocess.run([str(SCRIPT), "status"], capture_output=True, text=True, timeout=60)
    assert status.returncode == 0 and "idle" in status.stdout, status.stdout + status.stderr


def test_every_job_of_a_slurm_sweep_has_the_basic_launchers_bytes(slurm_sweep, basic):
    out, proc = slurm_sweep
    assert "Submitit 'slurm'" in proc.stdout + proc.stderr  # it did go through Slurm
    (sweep,) = _sweeps(out)
    assert list(sweep.glob(".submitit/*_1/*_log.out")), "no Slurm job logs in the submitit folder"
    _same_as_basic(out, basic)
    assert (sweep / "aggregate.parquet").is_file()


def test_sacct_warnings_do_not_appear(slurm_sweep, slurm_env):
    out, proc = slurm_sweep
    assert SACCT_WARNING not in proc.stdout + proc.stderr
    job_id = next(_sweeps(out)[-1].glob(".submitit/*_0")).name.split("_")[0]
    sacct = subprocess.run(["sacct", "-n", "-X", "-P", "-o", "JobID,State", "-j", job_id],
                           capture_output=True, text=True, env=slurm_env, timeout=60)
    assert sacct.returncode == 0 and "COMPLETED" in sacct.stdout, sacct.stdout + sacct.stderr


def test_a_cancelled_job_is_finished_by_the_same_command(tmp_path, slurm_env, basic):
    """Job 1 pauses inside its first fit (files written, no manifest yet: the cache's test hook),
    is cancelled there, and the same command is run again."""
    out, gate = tmp_path / "out", tmp_path / "gate"
    out.mkdir()
    gate.mkdir()
    (gate / "1").touch()  # array task 1 pauses while this file exists
    pause = f"if [ -e {gate}/$SLURM_ARRAY_TASK_ID ]; then export LWLSPI_CACHE_PAUSE_STAGE=fit; fi"
    setup = [*yaml.safe_load(PRESET.read_text())["hydra"]["launcher"]["setup"], pause]
    assert not any("'" in line for line in setup)  # quoted below as Hydra strings
    cmd = [*SLURM, "hydra.launcher.setup=[" + ",".join(f"'{line}'" for line in setup) + "]", *SWEEP]
    first = subprocess.Popen([sys.executable, "-m", "pipeline", "-m", f"paths.out={out}", *cmd],
                             cwd=PROJECT_ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                             text=True, env=slurm_env)
    try:
        deadline = time.time() + 180
        while not ((out / ".cache" / ".paused-fit").exists()
                   and list(out.glob("multirun/*/*/0/summary.json"))):
            assert first.poll() is None, f"the sweep ended before job 1 paused:\n{first.communicate()}"
            assert time.time() < deadline, "job 1 did not pause in its fit (or job 0 did not finish)"
            time.sleep(0.2)
        (task,) = _sweeps(out)[-1].glob(".submitit/*_1")
        subprocess.run(["scancel", task.name], env=slurm_env, check=True, timeout=60)
        stdout, stderr = first.communicate(timeout=180)
    finally:
        if first.poll() is None:
            first.kill()
    assert first.returncode == 1, stdout + stderr
    lines = [ln for ln in stderr.splitlines() if ln.strip()]
    assert len(lines) == 1 and "CANCELLED" in lines[0] and "re-run the same command" in lines[0], stderr
    before = _entries(out)

    (gate / "1").unlink()
    _ok(subprocess.run([sys.executable, "-m", "pipeline", "-m", f"paths.out={out}", *cmd],
                       cwd=PROJECT_ROOT, capture_output=True, text=True, env=slurm_env, timeout=300))
    jobs = _jobs(_sweeps(out)[-1])
    assert _computed(jobs[0.0]) == 0  # the finished job: everything from the cache
    recomputed = _computed(jobs[0.05])
    assert recomputed > 0 and recomputed == _entries(out) - before  # only the missing stages
    _same_as_basic(out, basic)


def test_an_sbatch_refusal_is_one_line_naming_the_fix(tmp_path, slurm_env):
    proc = _pipeline(tmp_path, "launcher=submitit_slurm", "hydra.launcher.partition=nosuchpartition",
                     *SWEEP, env=slurm_env)
    lines = [ln for ln in proc.stderr.splitlines() if ln.strip()]
    assert proc.returncode == 2 and len(lines) == 1, proc.stderr
    assert lines[0].startswith("error: ") and "nosuchpartition" in lines[0]
    assert "hydra.launcher.partition=" in lines[0] and "debug" in lines[0]  # the key and a choice
    assert "Traceback" not in proc.stdout and not list(tmp_path.glob("multirun/*/*/0"))


def test_a_job_that_can_never_start_is_one_line_and_cancelled(tmp_path, slurm_env):
    """More CPUs per task than the node has: sbatch takes the job, which then waits in PD
    (PartitionConfig) for ever, and the command waited without a word. Now the watcher sees the
    reason, cancels the sweep's jobs and the line names the job, the reason and the keys."""
    env = dict(slurm_env, LWLSPI_SLURM_POLL="1")
    proc = _pipeline(tmp_path, *SLURM, "hydra.launcher.cpus_per_task=64", *SWEEP, env=env, timeout=120)
    lines = [ln for ln in proc.stderr.splitlines() if ln.strip()]
    assert proc.returncode == 2 and len(lines) == 1, proc.stderr
    assert "can never start" in lines[0] and "PartitionConfig" in lines[0], lines[0]
    assert "hydra.launcher.cpus_per_task" in lines[0] and "cancelled" in lines[0]
    (sweep,) = _sweeps(tmp_path)
    ids = sorted(p.name.split("_")[0] for p in (sweep / ".submitit").iterdir() if p.name[0].isdigit())
    assert ids
    left = subprocess.run(["squeue", "-h", "-j", ",".join(sorted(set(ids))), "-o", "%i %T"],
                          capture_output=True, text=True, env=slurm_env, timeout=30).stdout
    assert "PENDING" not in left and "RUNNING" not in left, left


def test_no_sbatch_is_one_line(tmp_path):
    env = pipeline_env(PATH=str(Path(sys.executable).parent))  # no Slurm commands on PATH
    proc = _pipeline(tmp_path, *SLURM, *SWEEP, env=env)
    lines = [ln for ln in proc.stderr.splitlines() if ln.strip()]
    assert proc.returncode == 2 and len(lines) == 1 and "sbatch/srun not found" in lines[0], proc.stderr


def _reports(out: Path) -> dict[str, bytes]:
    """reports/ of a reproduction: every file but timing.json; README.md without its timing line."""
    root = out / "reports"
    files = {}
    for p in sorted(root.rglob("*")):
        rel = p.relative_to(root).as_posix()
        if p.is_file() and p.name != "timing.json":
            data = p.read_bytes()
            if rel == "README.md":
                data = b"\n".join(ln for ln in data.split(b"\n") if b"timing.json" not in ln)
            files[rel] = data
    return files


def _reproduce(out: Path, *overrides: str, env: dict) -> subprocess.CompletedProcess:
    cmd = [sys.executable, "-m", "pipeline.report.reproduce", "--tiny", "--out", str(out), *overrides]
    return subprocess.run(cmd, cwd=PROJECT_ROOT, capture_output=True, text=True, env=env, timeout=900)


def test_an_sbatch_refusal_in_the_reproduction_is_one_line(tmp_path, slurm_env):
    proc = _reproduce(tmp_path, "launcher=submitit_slurm", "hydra.launcher.partition=nosuchpartition",
                      env=slurm_env)
    lines = [ln for ln in proc.stderr.splitlines() if ln.strip()]
    assert proc.returncode != 0 and len(lines) == 1, proc.stderr
    assert "nosuchpartition" in lines[0] and "hydra.launcher.partition=" in lines[0], proc.stderr


def test_a_tiny_reproduction_through_slurm_writes_the_basic_reports(tmp_path, slurm_env):
    def jobs_since(start: str) -> list[str]:
        sacct = subprocess.run(["sacct", "-n", "-X", "-P", "-o", "JobID", "-S", start],
                               capture_output=True, text=True, env=slurm_env, timeout=60, check=True)
        return sacct.stdout.split()

    start = time.strftime("%Y-%m-%dT%H:%M:%S")
    time.sleep(1)
    on_slurm = _reproduce(tmp_path / "slurm", *SLURM, env=slurm_env)
    _ok(on_slurm)
    assert jobs_since(start), "the reproduction submitted no Slurm job"
    _ok(_reproduce(tmp_path / "basic", env=pipeline_env()))
    got, want = _reports(tmp_path / "slurm"), _reports(tmp_path / "basic")
    assert got.keys() == want.keys()
    assert [name for name in got if got[name] != want[name]] == []
