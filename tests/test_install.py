"""A non-editable install (a wheel in a fresh venv) runs from another folder: the console scripts
work, conf/ ships with the package, and outputs land in the current folder, not in site-packages."""

import os
import subprocess
import sys
import sysconfig
from pathlib import Path

import pytest
from conftest import PROJECT_ROOT, pipeline_env


@pytest.fixture(scope="module")
def installed(tmp_path_factory):
    root = tmp_path_factory.mktemp("install")
    wheels = root / "wheels"
    subprocess.run([sys.executable, "-m", "pip", "wheel", "-q", "--no-deps", "-w", str(wheels), str(PROJECT_ROOT)],
                   check=True, capture_output=True, timeout=300)
    venv = root / "venv"
    subprocess.run([sys.executable, "-m", "venv", str(venv)], check=True, timeout=120)
    site = Path(subprocess.run([str(venv / "bin" / "python"), "-c", "import sysconfig; print(sysconfig.get_paths()['purelib'])"],
                               check=True, capture_output=True, text=True).stdout.strip())
    # the dependencies from this environment (its site-packages as a plain path: its own .pth files,
    # such as the editable install of this checkout, are not processed there)
    (site / "deps.pth").write_text(sysconfig.get_paths()["purelib"] + "\n")
    wheel = next(wheels.glob("lwlspi-*.whl"))
    clean = {k: v for k, v in os.environ.items() if k != "PYTHONPATH"}  # else pip may see a checkout's
    subprocess.run([str(venv / "bin" / "python"), "-m", "pip", "install", "-q", "--no-deps", str(wheel)],
                   check=True, capture_output=True, timeout=300, env=clean)  # egg-info as installed
    work = root / "work"
    work.mkdir()
    return venv, site, work


def _run(venv, work, *args):
    env = pipeline_env()
    env.pop("PYTHONPATH", None)
    return subprocess.run([str(venv / "bin" / args[0]), *args[1:]], cwd=work, env=env, capture_output=True,
                          text=True, timeout=300)


def test_the_installed_package_is_not_the_checkout(installed):
    venv, site, work = installed
    proc = _run(venv, work, "python", "-c", "import pipeline, lwlspi; from pipeline.paths import CONF_DIR; "
                "print(pipeline.__file__); print(lwlspi.__file__); print(CONF_DIR)")
    assert proc.returncode == 0, proc.stderr
    pipe, lw, conf = proc.stdout.split()
    assert Path(pipe).is_relative_to(site) and Path(lw).is_relative_to(site)
    assert Path(conf).is_relative_to(venv) and (Path(conf) / "config.yaml").is_file()
    assert (Path(conf) / "experiment" / "table1.yaml").is_file() and (Path(conf) / "reproduce" / "paper.yaml").is_file()


def test_console_scripts_run_and_write_into_the_current_folder(installed):
    venv, site, work = installed
    proc = _run(venv, work, "lwlspi-pipeline", "trials=1", "data.n_samples=400", "eval.duration=1.0", "model.max_iter=2")
    assert proc.returncode == 0, proc.stderr
    summary = Path(proc.stdout.strip().splitlines()[-1].removeprefix("summary: "))
    assert summary.is_file() and summary.is_relative_to(work)
    assert (work / ".cache").is_dir() and (work / "runs" / "runs.parquet").is_file()
    assert not any(p.name in ("outputs", ".cache", "runs") for p in site.iterdir())  # never into site-packages
    runs = _run(venv, work, "lwlspi-runs", "--format", "csv")
    assert runs.returncode == 0 and "pendulum" in runs.stdout, runs.stderr
    mcap = _run(venv, work, "lwlspi-mcap", "--help")
    assert mcap.returncode == 0 and "mcap" in mcap.stdout.lower()
    bad = _run(venv, work, "lwlspi-pipeline", "model.policy_improvement=bogus")
    assert bad.returncode == 2 and bad.stderr.startswith("error: model.policy_improvement")


def test_tab_completion_answers_for_the_console_script(installed):
    venv, site, work = installed
    env = pipeline_env(COMP_LINE="lwlspi-pipeline task=door_pu")
    proc = subprocess.run([str(venv / "bin" / "lwlspi-pipeline"), "-sc", "query=bash"], cwd=work, env=env,
                          capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr
    assert set(proc.stdout.split()) >= {"task=door_pull", "task=door_push"}
    install = subprocess.run([str(venv / "bin" / "lwlspi-pipeline"), "-sc", "install=bash"], cwd=work,
                             env=pipeline_env(), capture_output=True, text=True, timeout=120)
    assert install.returncode == 0 and "complete" in install.stdout and os.fspath("lwlspi-pipeline") in install.stdout
