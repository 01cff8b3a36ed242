"""Shared fixtures. The pipeline ones run `python -m pipeline` on a tiny budget into tmp folders."""

# The pipeline first, before anything imports numpy: it pins the numerical kernels (pipeline.kernels)
# for this process as for the processes it starts, so in-process and launcher results agree.
import pipeline  # noqa: F401, I001

import os
import subprocess
import sys
from pathlib import Path

import pytest

PROJECT_ROOT = Path(__file__).resolve().parent.parent

# A tiny pendulum run: 2 trials of 2 x 200 babbling samples, 2 s test runs.
PIPELINE_TINY = ["trials=2", "data.n_episodes=2", "data.n_steps=200", "eval.duration=2.0"]


def cli(monkeypatch, capsys, *args) -> tuple[int, str, str]:
    """`python -m pipeline ARGS` in this process: (exit status, stdout, stderr)."""
    import pipeline.__main__ as entry

    monkeypatch.setattr(sys, "argv", ["pipeline", *map(str, args)])
    monkeypatch.setenv("HYDRA_FULL_ERROR", os.environ.get("LWLSPI_TEST_FULL_ERROR", "0"))
    code = 0
    try:
        entry.cli()
    except SystemExit as e:
        code = e.code if isinstance(e.code, int) else (0 if e.code is None else 1)
    captured = capsys.readouterr()
    return code, captured.out, captured.err


def pipeline_env(**extra) -> dict:
    env = dict(os.environ)
    env.update(OMP_NUM_THREADS="1", OPENBLAS_NUM_THREADS="1", MKL_NUM_THREADS="1",
               HYDRA_FULL_ERROR="0")
    env.update(extra)
    return env


def run_pipeline(out: Path, *overrides: str, multirun: bool = False, check: bool = True,
                 env: dict | None = None, timeout: float = 240) -> subprocess.CompletedProcess:
    """`python -m pipeline [-m] paths.out=OUT overrides...` in a subprocess."""
    cmd = [sys.executable, "-m", "pipeline", *(["-m"] if multirun else []), f"paths.out={out}", *overrides]
    proc = subprocess.run(cmd, cwd=PROJECT_ROOT, capture_output=True, text=True, timeout=timeout,
                          env=env or pipeline_env())
    if check and proc.returncode != 0:
        raise AssertionError(f"{' '.join(cmd)} failed ({proc.returncode}):\n{proc.stdout}\n{proc.stderr}")
    return proc


@pytest.fixture
def pipeline_out(tmp_path) -> Path:
    """An empty paths.out for one test."""
    out = tmp_path / "out"
    out.mkdir()
    return out


@pytest.fixture(scope="session")
def tiny_reproduction(tmp_path_factory) -> Path:
    """`make reproduce` on the tiny budget (conf/reproduce/tiny.yaml) into a tmp folder, once for
    the session: its reports/ folder. Tests read it; test_reproduce's second run rewrites it with
    the same bytes (timing.json aside)."""
    from pipeline.report import reproduce

    return reproduce.reproduce(tmp_path_factory.mktemp("reproduce"), "tiny")
