"""Peak memory and time of task=from_dataset on 10^7 transitions given as Parquet shards.

    python benchmarks/bench_shards.py [--quick]

Writes 20 shards of 5 x 10^5 pendulum babbling transitions (sims.babble: 2500 episodes of 200
samples per shard, the true state left out) into a temporary folder, then runs

    python -m pipeline task=from_dataset data.path=FOLDER model.sigma2=1.5 model.w_min=0.1
        model.gamma=0.85 model.max_iter=2 eval.holdout_fraction=0.1

in a subprocess with one BLAS thread, and reads its peak resident memory
(resource.getrusage(RUSAGE_CHILDREN).ru_maxrss: the only child this script waits for) and its
wall time; the cache's profile gives each stage's wall time. Issue 11's target: peak RSS
<= 4 GiB. --quick: 4 shards of 2.5 x 10^4 (a check of the script, not the measurement;
written to the temporary folder, not reports/).

Writes reports/bench/shards.json.
"""

import os

os.environ.setdefault("OMP_NUM_THREADS", "1")
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
os.environ.setdefault("MKL_NUM_THREADS", "1")

import json  # noqa: E402
import resource  # noqa: E402
import shutil  # noqa: E402
import signal  # noqa: E402
import subprocess  # noqa: E402
import sys  # noqa: E402
import tempfile  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

# isort: off
import pipeline  # noqa: E402, F401  (before numpy: it pins the numerical kernels, as make does)
import numpy as np  # noqa: E402
# isort: on

ROOT = Path(__file__).resolve().parent.parent
OUT = ROOT / "reports" / "bench" / "shards.json"
QUICK = "--quick" in sys.argv
N_SHARDS, EPISODES, STEPS = (4, 125, 200) if QUICK else (20, 2500, 200)
MODEL = {"sigma2": 1.5, "w_min": 0.1, "gamma": 0.85, "max_iter": 2}
HOLDOUT = 0.1
TARGET_GIB = 4.0


# ---- data: the shards -------------------------------------------------------------------


def write_shards(folder: Path) -> float:
    """Shard i: sims.babble on the pendulum, seed i, episode numbers continuing; seconds taken."""
    import sims
    from pipeline.data.dataset import write_dataset

    env = sims.make_system("pendulum")
    meta = {"system": {"name": "pendulum", "params": {}}, "sample_period": env.dt,
            "action_bounds": {"low": env.u_min.tolist(), "high": env.u_max.tolist()}}
    started = time.perf_counter()
    for i in range(N_SHARDS):
        tr = sims.babble(env, np.random.default_rng(i), EPISODES, STEPS)
        n = len(tr)
        tr = tr.replace(episode=tr.episode + i * EPISODES, state=np.empty((n, 0)),
                        next_state=np.empty((n, 0)))
        write_dataset(folder / f"part-{i:05d}.parquet", tr, meta)
    return time.perf_counter() - started


# ---- the run ----------------------------------------------------------------------------


def main() -> int:
    if {"-h", "--help"} & set(sys.argv[1:]):  # the usage, not a benchmark run
        print(__doc__)
        return 0
    from pipeline.cache import profile
    from pipeline.io import atomic_write

    signal.signal(signal.SIGTERM, lambda *_: sys.exit(143))  # a kill still removes the shards below
    tmp = Path(tempfile.mkdtemp(prefix="bench-shards-"))
    try:
        data, out = tmp / "logs", tmp / "out"
        data.mkdir()
        write_s = write_shards(data)
        n_rows = N_SHARDS * EPISODES * STEPS
        size = sum(p.stat().st_size for p in data.iterdir())
        print(f"wrote {N_SHARDS} shards, {n_rows:.3g} rows, {size / 2**20:.0f} MiB in {write_s:.0f} s",
              flush=True)
        cmd = [sys.executable, "-m", "pipeline", "task=from_dataset", f"data.path={data}",
               *(f"model.{k}={v}" for k, v in MODEL.items()), f"eval.holdout_fraction={HOLDOUT}",
               f"paths.out={out}"]
        load = os.getloadavg()
        started = time.perf_counter()
        proc = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True)
        wall = time.perf_counter() - started
        peak = resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss * 1024  # KiB on Linux
        if proc.returncode != 0:
            print(proc.stdout[-3000:], proc.stderr[-3000:], sep="\n", file=sys.stderr)
            return proc.returncode
        summary = json.loads(Path(proc.stdout.strip().splitlines()[-1].removeprefix("summary: ")).read_text())
        (task,) = summary["tasks"]
        stages = {s: round(v["wall_s"], 1) for s, v in profile(out / ".cache").items()}
        doc = {
            "command": " ".join(["python", "-m", "pipeline", *cmd[3:-1]]).replace(str(data), "FOLDER"),
            "quick": QUICK, "n_rows": n_rows, "n_shards": N_SHARDS, "shard_rows": EPISODES * STEPS,
            "n_episodes": N_SHARDS * EPISODES, "shards_bytes": size, "n_models": task["n_models"],
            "n_iter": task["n_iter"], "n_samples_fit": task["n_samples"],
            "td_rmse_heldout": task["td_rmse_heldout"], "peak_rss_bytes": peak,
            "peak_rss_gib": round(peak / 2**30, 3), "target_gib": TARGET_GIB,
            "within_target": peak <= TARGET_GIB * 2**30, "wall_s": round(wall, 1),
            "stage_wall_s": stages, "write_shards_s": round(write_s, 1),
            "load_avg_start": [round(x, 1) for x in load], "load_avg_end": [round(x, 1) for x in os.getloadavg()],
            "cpu_count": os.cpu_count(),
        }
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    target = Path(tempfile.gettempdir()) / "bench_shards_quick.json" if QUICK else OUT
    atomic_write(target, lambda f: f.write(json.dumps(doc, indent=1, sort_keys=True).encode()))
    print(f"peak RSS {doc['peak_rss_gib']:.2f} GiB (target <= {TARGET_GIB} GiB), wall {wall:.0f} s, "
          f"K = {doc['n_models']}; per stage {stages}; wrote {target}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
