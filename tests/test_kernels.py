"""Pinned kernels (pipeline/kernels.py): in effect inside the stage processes of every local
launcher, off with LWLSPI_PIN_KERNELS=0, and never over a value the user set.

The Slurm launcher is checked by the tests marked `cluster`. Every check runs in a fresh
Python process: the pinning must happen before numpy loads, and this pytest process has
loaded numpy already.
"""

import json
import platform
import subprocess
import sys

import pytest
from conftest import PROJECT_ROOT, pipeline_env

from pipeline import kernels

X86 = platform.machine().lower() in ("x86_64", "amd64")
FLAGS = kernels._cpu_flags() or set()
AVX2 = X86 and {"avx2", "fma"} <= FLAGS
AVX512 = X86 and "avx512f" in FLAGS
PIN_VARS = ("LWLSPI_PIN_KERNELS", "NPY_DISABLE_CPU_FEATURES", "NPY_ENABLE_CPU_FEATURES",
            "OPENBLAS_CORETYPE")
SWEEP = ["trials=1", "data.n_samples=400", "eval.duration=1.0", "model.max_iter=2",
         "noise.level=0,0.01"]

needs_avx2 = pytest.mark.skipif(not AVX2, reason="the pinned path needs an x86-64 CPU with AVX2 "
                                "and FMA; this one is not (pipeline.kernels pins nothing here)")


def clean_env(**extra) -> dict:
    """The test environment without any pinning variable the caller's shell may have set."""
    env = {k: v for k, v in pipeline_env().items() if k not in PIN_VARS}
    env.update(extra)
    return env


def fresh_info(env: dict, before: str = "", *flags: str) -> tuple[dict, str]:
    """`pipeline.kernels.info()` and os.environ's pinning variables in a fresh process."""
    code = (f"{before}\nimport json, os, pipeline\nfrom pipeline import kernels\n"
            f"print(json.dumps({{'info': kernels.info(), 'environ': "
            f"{{v: os.environ.get(v) for v in {PIN_VARS!r}}}}}))")
    proc = subprocess.run([sys.executable, *flags, "-c", code], cwd=PROJECT_ROOT, env=env,
                          capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr
    return json.loads(proc.stdout.splitlines()[-1]), proc.stderr


def assert_pinned(info: dict) -> None:
    assert info["requested"] is True and info["late"] is False
    assert info["env"]["NPY_DISABLE_CPU_FEATURES"] == kernels.PINNED["NPY_DISABLE_CPU_FEATURES"]
    assert info["env"]["OPENBLAS_CORETYPE"] == "Haswell"
    assert not set(info["numpy"]["enabled"]) & set(kernels.NUMPY_ABOVE_AVX2), info["numpy"]
    assert "X86_V3" in info["numpy"]["enabled"], info["numpy"]  # the AVX2 loops, not baseline
    openblas = [b for b in info["blas"] if b["internal_api"] == "openblas"]
    assert openblas and all(b["architecture"] == "Haswell" for b in openblas), info["blas"]
    assert all(b["num_threads"] == 1 for b in info["blas"]), info["blas"]
    assert info["avx2_path"] is True


# ---- in the stage processes of every launcher ----------------------------------------------
@needs_avx2
@pytest.mark.parametrize("launcher", ["basic", "joblib", "submitit_local"])
def test_pinned_inside_every_job(tmp_path, launcher):
    cmd = [sys.executable, "-m", "pipeline", "-m", *SWEEP, f"paths.out={tmp_path}",
           f"launcher={launcher}"]
    proc = subprocess.Popen(cmd, cwd=PROJECT_ROOT, env=clean_env(), stdout=subprocess.PIPE,
                            stderr=subprocess.STDOUT, text=True)
    log, _ = proc.communicate(timeout=300)
    assert proc.returncode == 0, f"{' '.join(cmd)}:\n{log}"
    records = sorted(tmp_path.rglob("provenance.json"))
    assert len(records) == 2, (records, log)
    infos = [json.loads(r.read_text())["kernels"] for r in records]
    for info in infos:
        assert_pinned(info)
    pids = {info["pid"] for info in infos}
    if launcher == "basic":  # the jobs run in the launching process itself
        assert pids == {proc.pid}
    else:  # worker processes: what was checked is theirs, not the launcher's
        assert proc.pid not in pids


SPAWN = """
import json, multiprocessing, os
from concurrent.futures import ProcessPoolExecutor
import pipeline.kernels
with ProcessPoolExecutor(1, mp_context=multiprocessing.get_context("spawn")) as pool:
    worker = pool.submit(pipeline.kernels.info).result()
print(json.dumps({"parent": os.getpid(), "worker": worker}))
"""


@needs_avx2
def test_pinned_inside_spawned_workers():
    """pipeline.report.reproduce's pool: `spawn` workers of a process that imported pipeline."""
    proc = subprocess.run([sys.executable, "-c", SPAWN], cwd=PROJECT_ROOT, env=clean_env(),
                          capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr
    out = json.loads(proc.stdout.splitlines()[-1])
    assert out["worker"]["pid"] != out["parent"]
    assert_pinned(out["worker"])


# ---- the switch, and the user's own values ---------------------------------------------------
def test_switch_off_leaves_the_environment_alone():
    out, _ = fresh_info(clean_env(LWLSPI_PIN_KERNELS="0"))
    assert out["environ"] == dict.fromkeys(PIN_VARS) | {"LWLSPI_PIN_KERNELS": "0"}
    info = out["info"]
    assert info["requested"] is False and info["set"] == {}
    if AVX512:  # numpy and OpenBLAS then take the AVX-512 kernels of this CPU
        assert "X86_V4" in info["numpy"]["enabled"]
        assert any(b["architecture"] != "Haswell" for b in info["blas"]), info["blas"]


@needs_avx2
def test_default_pins_a_fresh_process():
    out, stderr = fresh_info(clean_env(), "", "-W", "always::ImportWarning")
    assert_pinned(out["info"])
    assert out["info"]["set"] == kernels.PINNED and out["info"]["kept"] == {}
    # numpy knows every name as a dispatch target (else: "You cannot disable CPU features")
    assert "NPY_DISABLE_CPU_FEATURES" not in stderr, stderr


@needs_avx2
def test_user_values_win():
    # Sandybridge: an OpenBLAS core that runs on every AVX2 CPU, and not the pinned one.
    env = clean_env(OPENBLAS_CORETYPE="Sandybridge", NPY_ENABLE_CPU_FEATURES="X86_V3")
    out, _ = fresh_info(env)
    info = out["info"]
    assert info["kept"] == {"OPENBLAS_CORETYPE": "Sandybridge", "NPY_ENABLE_CPU_FEATURES": "X86_V3"}
    # numpy refuses NPY_DISABLE and NPY_ENABLE together: pinning must not add the other one
    assert out["environ"]["NPY_DISABLE_CPU_FEATURES"] is None
    assert info["numpy"]["enabled"] == ["X86_V3"]
    assert {b["architecture"] for b in info["blas"]} == {"Sandybridge"}
    assert info["avx2_path"] is False

    out, _ = fresh_info(clean_env(NPY_DISABLE_CPU_FEATURES="AVX512_SPR"))
    assert out["environ"]["NPY_DISABLE_CPU_FEATURES"] == "AVX512_SPR"
    assert out["environ"]["OPENBLAS_CORETYPE"] == "Haswell"  # the other variable is still pinned
    if AVX512:
        assert "X86_V4" in out["info"]["numpy"]["enabled"]


@needs_avx2
def test_numpy_imported_first_is_warned_and_recorded():
    out, stderr = fresh_info(clean_env(), before="import numpy")
    assert out["info"]["late"] is True
    assert "KernelWarning" in stderr and "numpy was imported before pipeline" in stderr
    if AVX512:  # and this process really kept the AVX-512 kernels
        assert out["info"]["avx2_path"] is False
    out, stderr = fresh_info(clean_env(LWLSPI_PIN_KERNELS="0"), before="import numpy")
    assert out["info"]["late"] is False and "KernelWarning" not in stderr


# ---- what pin would do on other machines ----------------------------------------------------
def test_plan_on_other_cpus():
    avx2 = {"avx", "avx2", "fma"}
    assert kernels.plan({}, "x86_64", avx2) == {"set": kernels.PINNED, "kept": {}, "skipped": {}}
    arm = kernels.plan({}, "aarch64", {"asimd"})
    assert arm["set"] == {} and set(arm["skipped"]) == set(kernels.PINNED)
    old = kernels.plan({}, "x86_64", {"avx", "sse4_2"})  # Sandy/Ivy Bridge: no AVX2, no FMA
    assert old["set"] == {"NPY_DISABLE_CPU_FEATURES": kernels.PINNED["NPY_DISABLE_CPU_FEATURES"]}
    assert "AVX2" in old["skipped"]["OPENBLAS_CORETYPE"]
    unknown = kernels.plan({}, "AMD64", None)  # Windows: no /proc/cpuinfo
    assert "OPENBLAS_CORETYPE" in unknown["skipped"]


def test_pin_on_a_mapping_and_the_switch_values():
    env = {"LWLSPI_PIN_KERNELS": "0"}
    assert kernels.pin(env)["set"] == {} and env == {"LWLSPI_PIN_KERNELS": "0"}
    for value in ("off", "false", "maybe"):
        with pytest.raises(ValueError, match=f"LWLSPI_PIN_KERNELS='{value}'.*use 1"):
            kernels.requested({"LWLSPI_PIN_KERNELS": value})
    assert kernels.requested({}) and kernels.requested({"LWLSPI_PIN_KERNELS": "1"})


@needs_avx2
def test_path_id_tells_pinned_from_unpinned():
    code = "import pipeline.kernels as k; print(k.path_id())"
    ids = {}
    for switch in ("1", "0"):
        proc = subprocess.run([sys.executable, "-c", code], cwd=PROJECT_ROOT,
                              env=clean_env(LWLSPI_PIN_KERNELS=switch), capture_output=True,
                              text=True, timeout=120)
        assert proc.returncode == 0, proc.stderr
        ids[switch] = proc.stdout.strip()
    assert ids["1"] == f"{platform.machine()} numpy:X86_V3 blas:Haswell"
    if AVX512:
        assert ids["0"] != ids["1"]
