"""Time per iteration and peak memory of LWLSPI.fit from 10^4 to 10^7 transitions.

    python benchmarks/bench_scale.py [--quick]

Each case (N, path, workers) runs in a fresh subprocess with one BLAS thread, so its peak
resident memory (resource.getrusage ru_maxrss, the input arrays included) is its own. The data
are synthetic pendulum-like transitions (uniform random angle, velocity and torque, one Euler
step of q'' = u + 9.81 sin q); the K centres are fixed (the allocator's on the first 10^4
samples) so that every N fits the same K models. An iteration's time is fit's own record,
history_[i]["seconds"]: the per-sample work of the iteration (the statistics of A_k, b_k,
the TD error and the improved policy at the successors) plus the K solves; the one-off setup
is left out, and so is the last iteration (it stops before the improvement). The first
iteration is reported on its own ("first_iteration_seconds"), not in the median: it makes two
passes over the data (the first statistics have no improvement pass to ride on), and it fills
the weight cache and the spill file. The median of the steady iterations after it is
reported: 7 of them up to 10^6, 3 at 10^7. Cases below 10^7 run three times, interleaved, in
fresh processes, and the run of median time is kept (all three in "runs_median_seconds"). The
default 1-worker case at 10^7 is run between two runs of the default 1-worker cases from 10^5
up ("neighbours_ns"), which the ns ratio is also quoted against.
Each repeat also runs the 1-worker case at 10^6 twice at once, in two processes ("side_by_side"
rows): the speed-up the machine gives two independent jobs, the ceiling for 2 workers. max_memory "2GB" is
the defaults (spill_dir="auto": at 10^7 the weights that the memory cache does not hold are read
back from an unnamed file in the temp folder, where it is on a disk with room); "2GB+recompute" is
the same budget with spill_dir=None (they are recomputed at every pass: the default before stop 27).

Writes reports/bench/scale.json, scale.md, scale.png and scale.pdf.
"""

import os

# ---- BLAS threading is set once, before numpy is imported -----------------------------
os.environ.setdefault("OMP_NUM_THREADS", "1")
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
os.environ.setdefault("MKL_NUM_THREADS", "1")

import json  # noqa: E402
import resource  # noqa: E402
import subprocess  # noqa: E402
import sys  # noqa: E402
import tempfile  # noqa: E402
import time  # noqa: E402
import warnings  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402

ROOT = Path(__file__).resolve().parent.parent
OUT = ROOT / "reports" / "bench"
SIGMA2, W_MIN, GAMMA, U_MAX, DT = 0.25, 0.03, 0.85, 5.0, 0.025
QUICK = "--quick" in sys.argv
SIZES = [10**4, 10**5, 10**6] if QUICK else [10**4, 10**5, 10**6, 10**7]
IN_MEMORY_LIMIT = 12 * 2**30  # run max_memory=None only where its working set is below this


# ---- data and centres ------------------------------------------------------------------
def transitions(n, seed=0):
    """Pendulum-like random transitions (y = (q, qdot)), built in place to keep the peak low."""
    rng = np.random.default_rng(seed)
    y = np.empty((n, 2))
    y[:, 0] = rng.uniform(-np.pi, np.pi, n)
    y[:, 1] = rng.uniform(-8.0, 8.0, n)
    u = rng.uniform(-U_MAX, U_MAX, (n, 1))
    y_next = np.empty_like(y)
    y_next[:, 0] = y[:, 0] + DT * y[:, 1]
    y_next[:, 1] = y[:, 1] + DT * (u[:, 0] + 9.81 * np.sin(y[:, 0]))
    j = -np.exp(-((np.cos(y[:, 0]) - 1.0) ** 2)) + 0.01 * u[:, 0] ** 2
    return y, u, y_next, j


def centres():
    from lwlspi import allocate_centres

    return allocate_centres(transitions(10**4, seed=1)[0], np.full(2, 1 / SIGMA2), W_MIN)


# ---- one case, in this process -----------------------------------------------------------
def run_case(n, path, n_jobs, n_iter):
    from lwlspi import LWLSPI
    from lwlspi.chunked import auto_spill_folder, in_memory_bytes, parse_bytes
    from lwlspi.features import n_features

    c = centres()
    data = transitions(n)
    budget, recompute = path.removesuffix("+recompute"), path.endswith("+recompute")
    model = LWLSPI(sigma2=SIGMA2, w_min=W_MIN, gamma=GAMMA, u_min=-U_MAX, u_max=U_MAX,
                   max_iter=n_iter + 2, tol=0.0, centres=c, n_jobs=n_jobs,
                   max_memory=None if budget == "None" else budget,
                   spill_dir=None if recompute else "auto")
    load0 = os.getloadavg()[0]
    t0, cpu0 = time.perf_counter(), time.process_time()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        model.fit(*data)
    wall, cpu = time.perf_counter() - t0, time.process_time() - cpu0
    seconds = [h["seconds"] for h in model.history_[1:-1]]  # the steady iterations
    K, M = c.shape[0], n_features(2, 1)
    chunked = budget != "None" and in_memory_bytes(n, K, M) > parse_bytes(budget)
    rss = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024  # Linux: kB
    med = float(np.median(seconds))
    # where "auto" puts the file when the memory cache (half the budget) cannot hold the weights
    spill = (None if not chunked or recompute or 16 * n * K <= parse_bytes(budget) // 2
             else auto_spill_folder(16 * n * K))
    return {"N": n, "K": K, "M": M, "max_memory": path, "n_jobs": n_jobs,
            "pass": "chunked" if chunked else "in-memory", "spill_folder": spill,
            "iteration_seconds": seconds,
            "first_iteration_seconds": model.history_[0]["seconds"], "median_seconds": med,
            "ns_per_sample_model_iteration": 1e9 * med / (n * K),
            "setup_seconds": wall - sum(h["seconds"] for h in model.history_),
            "peak_rss_bytes": rss, "bytes_per_sample": rss / n,
            "input_bytes": int(sum(a.nbytes for a in data)),
            "fit_cpu_seconds": cpu, "fit_wall_seconds": wall,
            "fit_cpu_over_wall": cpu / wall,  # how much of the cores the fit got (shared machine)
            "load_average_1min": [load0, os.getloadavg()[0]]}


# ---- the sweep: one subprocess per case ------------------------------------------------------
def cases():
    from lwlspi.chunked import in_memory_bytes

    K = centres().shape[0]
    for n in SIZES:
        n_iter = 3 if n >= 10**7 else 7
        for n_jobs in (1, 2):
            yield n, "2GB", n_jobs, n_iter
        if 16 * n * K > 2 * 10**9 // 2:  # the memory cache (half the budget) cannot hold the weights
            for n_jobs in (1, 2):
                yield n, "2GB+recompute", n_jobs, n_iter
        if n <= 10**5:  # a small budget: the chunked pass where the default keeps the data in memory
            yield n, "100MB", 1, n_iter
        if in_memory_bytes(n, K, 10) <= IN_MEMORY_LIMIT:
            yield n, "None", 1, n_iter


REPEATS = 3  # fresh processes per case below 10^7, interleaved; the run of median time is kept
PAIR_N = 10**6  # the machine's own two-core speed-up is measured at this N (see ``sweep``)


def _command(n, path, n_jobs, n_iter):
    return [sys.executable, __file__, "--case", str(n), path, str(n_jobs), str(n_iter)]


def _row(stdout, n, path, n_jobs, t0, tag=""):
    row = json.loads(stdout.strip().splitlines()[-1])
    print(f"N={n:>9} max_memory={path:>9} n_jobs={n_jobs} {row['pass']:>9}{tag}: "
          f"{row['median_seconds']:8.3f} s/iter, {row['ns_per_sample_model_iteration']:6.2f} ns, "
          f"peak RSS {row['peak_rss_bytes'] / 2**30:6.2f} GiB ({time.time() - t0:.0f} s)", flush=True)
    return row


def run_subprocess(n, path, n_jobs, n_iter):
    t0 = time.time()
    out = subprocess.run(_command(n, path, n_jobs, n_iter), capture_output=True, text=True,
                         check=True, cwd=ROOT)
    return _row(out.stdout, n, path, n_jobs, t0)


def run_pair(n, path, n_iter):
    """Two 1-worker cases at once, in two processes that share nothing: what the machine gives two
    independent jobs (shared caches, memory bandwidth, and the host's scheduling of the two
    virtual cores). 2 x (alone) / (side by side) is the speed-up that two perfect workers could
    reach here, the ceiling for the threads of ``n_jobs=2``."""
    t0 = time.time()
    procs = [subprocess.Popen(_command(n, path, 1, n_iter), stdout=subprocess.PIPE, text=True, cwd=ROOT)
             for _ in range(2)]
    outs = [proc.communicate()[0] for proc in procs]
    for proc in procs:
        if proc.returncode:
            raise subprocess.CalledProcessError(proc.returncode, proc.args)
    return [_row(out, n, path, 1, t0, " (pair)") for out in outs]


def sweep():
    """Every case in a fresh process. On this shared machine one process can be 15-50 % slower than
    the next (memory compaction, other jobs), so the cases below 10^7 (seconds each) run REPEATS
    times, interleaved, and the run of median time is kept; a case at 10^7 runs once (minutes)."""
    plan = list(cases())
    small = [c for c in plan if c[0] < 10**7]
    pair = next(((n, path, n_iter) for n, path, n_jobs, n_iter in small
                 if n == PAIR_N and path == "2GB" and n_jobs == 2), None)
    runs = {c: [] for c in plan}
    pairs = []
    for _ in range(REPEATS):  # interleaved: each repeat runs every small case, then the pair
        for case in small:
            runs[case].append(run_subprocess(*case))
        if pair is not None:
            pairs.append(run_pair(*pair))
    neighbours = {}
    for case in plan:
        if case[0] >= 10**7:
            # the default 1-worker case is also compared with the smaller N's default case run
            # just before and just after it: the machine's speed drifts by tens of % in minutes
            near = [c for c in small if c[1:3] == ("2GB", 1) and c[0] >= 10**5] if case[1:3] == ("2GB", 1) else []
            before = [run_subprocess(*c) for c in near]
            runs[case].append(run_subprocess(*case))
            after = [run_subprocess(*c) for c in near]
            neighbours[case] = {str(c[0]): [b["ns_per_sample_model_iteration"], a["ns_per_sample_model_iteration"]]
                                for c, b, a in zip(near, before, after, strict=True)}
    rows = []
    for case in plan:
        by_time = sorted(runs[case], key=lambda r: r["median_seconds"])
        row = dict(by_time[(len(by_time) - 1) // 2])
        row["runs_median_seconds"] = [r["median_seconds"] for r in runs[case]]
        if case in neighbours:
            row["neighbours_ns"] = neighbours[case]
        rows.append(row)
    if pairs:  # the repeat whose pair took its median time (the mean of its two processes)
        by_time = sorted(pairs, key=lambda p: sum(r["median_seconds"] for r in p))
        for r in by_time[(len(by_time) - 1) // 2]:
            rows.append(dict(r, side_by_side=True,
                             runs_median_seconds=[[x["median_seconds"] for x in p] for p in pairs]))
    return rows


def summary(rows):
    """The issue's targets, from the measured rows."""
    pair = [r for r in rows if r.get("side_by_side")]
    rows = [r for r in rows if not r.get("side_by_side")]
    by = {(r["N"], r["max_memory"], r["n_jobs"]): r for r in rows}
    out = {}
    big = max(r["N"] for r in rows)
    out["largest_N_peak_rss_GiB"] = by[(big, "2GB", 1)]["peak_rss_bytes"] / 2**30
    ns = [by[(n, "2GB", 1)]["ns_per_sample_model_iteration"] for n in SIZES if n >= 10**5]
    out["ns_ratio_max_over_min_1e5_up"] = max(ns) / min(ns)
    chunked = [r["ns_per_sample_model_iteration"] for r in rows
               if r["pass"] == "chunked" and r["max_memory"] == "2GB" and r["n_jobs"] == 1 and r["N"] >= 10**5]
    out["ns_ratio_chunked_pass_1e5_up"] = max(chunked) / min(chunked)
    out["speedup_2_workers"] = {str(n): by[(n, "2GB", 1)]["median_seconds"] / by[(n, "2GB", 2)]["median_seconds"]
                                for n in SIZES}
    # per repeat: the 1- and 2-worker runs of one repeat ran minutes apart at most
    out["speedup_2_workers_per_repeat"] = {
        str(n): [a / b for a, b in zip(by[(n, "2GB", 1)]["runs_median_seconds"],
                                       by[(n, "2GB", 2)]["runs_median_seconds"], strict=True)]
        for n in SIZES if len(by[(n, "2GB", 1)]["runs_median_seconds"]) > 1}
    near = by[(big, "2GB", 1)].get("neighbours_ns")
    if near:  # the largest N against the smaller N's runs just before and after it
        ns = [by[(big, "2GB", 1)]["ns_per_sample_model_iteration"]] + [sum(v) / 2 for v in near.values()]
        out["ns_ratio_adjacent_runs"] = max(ns) / min(ns)
    # with spill_dir=None where the memory cache cannot hold the weights (recomputed every pass)
    recomputed = {n: "2GB+recompute" if (n, "2GB+recompute", 1) in by else "2GB" for n in SIZES}
    ns = [by[(n, recomputed[n], 1)]["ns_per_sample_model_iteration"] for n in SIZES if n >= 10**5]
    out["ns_ratio_max_over_min_1e5_up_recompute"] = max(ns) / min(ns)
    out["speedup_2_workers_recompute"] = {
        str(n): by[(n, recomputed[n], 1)]["median_seconds"] / by[(n, recomputed[n], 2)]["median_seconds"]
        for n in SIZES if recomputed[n] != "2GB"}
    out["spilled_by_default"] = {str(r["N"]): r.get("spill_folder") for r in rows
                                 if r["max_memory"] == "2GB" and r["n_jobs"] == 1}
    if pair:  # the machine's speed-up for two independent processes, and the threads' share of it
        n = pair[0]["N"]
        alone = by[(n, "2GB", 1)]["median_seconds"]
        ceiling = 2 * alone / (sum(r["median_seconds"] for r in pair) / len(pair))
        out["two_processes"] = {"N": n, "speedup": ceiling,
                                "threads_over_two_processes": out["speedup_2_workers"][str(n)] / ceiling}
    # CPU-seconds of the whole fit, 2 workers over 1: near 1 means the threads add no work, so on
    # two idle cores 2 workers would take about half the time (not measurable under contention)
    out["cpu_seconds_2_over_1_workers"] = {
        str(n): by[(n, "2GB", 2)]["fit_cpu_seconds"] / by[(n, "2GB", 1)]["fit_cpu_seconds"] for n in SIZES}
    out["fit_cpu_over_wall_range"] = [min(r["fit_cpu_over_wall"] for r in rows),
                                      max(r["fit_cpu_over_wall"] for r in rows)]
    return out


def atomic_write(path: Path, data: bytes):
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.")
    with os.fdopen(fd, "wb") as f:
        f.write(data)
    os.chmod(tmp, 0o644)
    os.replace(tmp, path)


def report(rows, summ):
    measured = [r for r in rows if not r.get("side_by_side")]  # the table and the plot; json: all
    lines = ["# LWLSPI.fit: time per iteration and peak memory against N",
             "", "`python benchmarks/bench_scale.py` (one BLAS thread per worker; a shared, noisy "
             f"2-core machine). K = {rows[0]['K']} fixed centres, M = {rows[0]['M']}; synthetic "
             "pendulum-like data. ns = median steady iteration time / (N K) (the first iteration, two "
             "passes that also fill the weight cache and the spill file, is its own column). Cases below "
             "1e7: the run of median time of three fresh processes, interleaved. Peak RSS "
             "includes the input arrays.",
             "", "fit CPU / wall is the CPU time the fitting process got per wall second (2.0 = both "
             "cores); the load average shows how many other processes wanted the two cores.",
             "", "| N | max_memory | n_jobs | pass | s / iteration | ns / (sample x model x iter) | first iteration s | setup s | peak RSS GiB | bytes / sample | fit CPU / wall | load avg (start, end) |",
             "|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for r in measured:
        lines.append(f"| {r['N']:.0e} | {r['max_memory']} | {r['n_jobs']} | {r['pass']} | {r['median_seconds']:.3f} | "
                     f"{r['ns_per_sample_model_iteration']:.2f} | {r.get('first_iteration_seconds', float('nan')):.2f} | "
                     f"{r['setup_seconds']:.1f} | "
                     f"{r['peak_rss_bytes'] / 2**30:.2f} | {r['bytes_per_sample']:.0f} | "
                     f"{r['fit_cpu_over_wall']:.2f} | {r['load_average_1min'][0]:.1f}, {r['load_average_1min'][1]:.1f} |")
    sp = ", ".join(f"N={float(k):.0e}: {v:.2f}x" for k, v in summ["speedup_2_workers"].items())
    cpu2 = ", ".join(f"N={float(k):.0e}: {v:.2f}" for k, v in summ["cpu_seconds_2_over_1_workers"].items())
    lines += ["", "Targets (issue 11), measured:",
              f"- peak RSS at the largest N, 1 worker: {summ['largest_N_peak_rss_GiB']:.2f} GiB (target <= 4 GiB)",
              f"- ns per (sample x model x iteration), default budget, 1 worker, max/min over N >= 1e5: "
              f"{summ['ns_ratio_max_over_min_1e5_up']:.2f}x (target <= 1.3x); its chunked pass alone "
              f"(1 worker, N >= 1e5): {summ['ns_ratio_chunked_pass_1e5_up']:.2f}x; with spill_dir=None (the "
              f"weights the memory cache cannot hold recomputed at every pass): "
              f"{summ['ns_ratio_max_over_min_1e5_up_recompute']:.2f}x",
              "- the default spill_dir=\"auto\" put the weights the memory cache could not hold in: "
              + (", ".join(f"N={float(k):.0e}: {v}" for k, v in summ["spilled_by_default"].items() if v)
                 or "no case (every N's weights fit the memory cache)"),
              *([] if "ns_ratio_adjacent_runs" not in summ else [
                  f"- the same, against the smaller N's default runs just before and after the largest "
                  f"(the mean of the two): {summ['ns_ratio_adjacent_runs']:.2f}x"]),
              f"- 2 workers vs 1 (per iteration): {sp} (target >= 1.7x at N >= 1e6); per repeat (the "
              f"1- and 2-worker runs of one repeat): "
              + "; ".join(f"N={float(k):.0e}: " + ", ".join(f"{x:.2f}x" for x in v)
                          for k, v in summ["speedup_2_workers_per_repeat"].items())
              + "; with spill_dir=None: "
              + (", ".join(f"N={float(k):.0e}: {v:.2f}x" for k, v in summ["speedup_2_workers_recompute"].items())
                 or "no case"),
              *([] if "two_processes" not in summ else [
                  f"- the machine itself, at N={summ['two_processes']['N']:.0e}: two 1-worker fits run side by "
                  f"side in separate processes (sharing nothing but the hardware) are "
                  f"{summ['two_processes']['speedup']:.2f}x as fast together as one alone "
                  f"(2 x alone / side by side; 2.00x would be two full cores); 2 workers reach "
                  f"{summ['two_processes']['threads_over_two_processes']:.2f} of that"]),
              f"- CPU-seconds of the whole fit, 2 workers / 1: {cpu2}; the fits got "
              f"{summ['fit_cpu_over_wall_range'][0]:.2f}-{summ['fit_cpu_over_wall_range'][1]:.2f} "
              "CPU-seconds per wall second (2.0 would be both cores)", ""]
    atomic_write(OUT / "scale.md", "\n".join(lines).encode())
    atomic_write(OUT / "scale.json", json.dumps({"rows": rows, "summary": summ}, indent=1).encode())

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(10, 4))
    for (path, n_jobs), style in {("2GB", 1): "o-", ("2GB", 2): "s--", ("None", 1): "^:",
                                  ("100MB", 1): "x-.", ("2GB+recompute", 1): "D-", ("2GB+recompute", 2): "d--"}.items():
        sel = [r for r in measured if r["max_memory"] == path and r["n_jobs"] == n_jobs]
        if not sel:
            continue
        label = f"max_memory={path}, n_jobs={n_jobs}"
        axes[0].plot([r["N"] for r in sel], [r["ns_per_sample_model_iteration"] for r in sel], style, label=label)
        axes[1].plot([r["N"] for r in sel], [r["bytes_per_sample"] for r in sel], style, label=label)
    axes[0].set_ylabel("ns per (sample x model x iteration)")
    axes[1].set_ylabel("peak RSS / N (bytes per sample)")
    for ax in axes:
        ax.set_xscale("log")
        ax.set_xlabel("N (transitions)")
        ax.grid(True, alpha=0.3)
    axes[1].set_yscale("log")
    axes[1].legend(fontsize=8, loc="lower left")
    fig.tight_layout()
    for ext in ("png", "pdf"):
        with tempfile.NamedTemporaryFile(dir=OUT, suffix=f".{ext}", delete=False) as f:
            fig.savefig(f, format=ext, metadata={"CreationDate": None} if ext == "pdf" else None)
        os.chmod(f.name, 0o644)
        os.replace(f.name, OUT / f"scale.{ext}")


def main():
    if {"-h", "--help"} & set(sys.argv[1:]):  # the usage, not a benchmark run
        print(__doc__)
        return
    if "--replot" in sys.argv:  # the report and plot again from reports/bench/scale.json
        saved = json.loads((OUT / "scale.json").read_text())
        report(saved["rows"], summary(saved["rows"]))
        return
    if "--case" in sys.argv:
        i = sys.argv.index("--case")
        n, path, n_jobs, n_iter = sys.argv[i + 1 : i + 5]
        print(json.dumps(run_case(int(n), path, int(n_jobs), int(n_iter))))
        return
    rows = sweep()
    summ = summary(rows)
    report(rows, summ)
    print(json.dumps(summ, indent=1))


if __name__ == "__main__":
    main()
