"""End-to-end runs on a tiny budget: outputs, cache hits and invalidation, byte-identical re-runs,
task=from_dataset, the run table."""

import json
from pathlib import Path

import numpy as np
import polars as pl
import pytest
from conftest import PIPELINE_TINY, PROJECT_ROOT, run_pipeline
from helpers import cache_digests

from pipeline import config, run_experiment
from pipeline.params import seed_for
from pipeline.runs import main as runs_main
from pipeline.runs import read_runs, select


def _cfg(out, *extra):
    return config.compose([f"paths.out={out}", *PIPELINE_TINY, *extra])


def test_tiny_end_to_end_cli(pipeline_out):
    proc = run_pipeline(pipeline_out, *PIPELINE_TINY)
    last = proc.stdout.strip().splitlines()[-1]
    assert last.startswith("summary: ")
    summary_path = Path(last.removeprefix("summary: "))
    assert summary_path.is_file() and summary_path.parent.parent.parent.parent == pipeline_out
    summary = json.loads(summary_path.read_text())
    (entry,) = summary["tasks"]
    for key in ("trials", "cost_mean", "cost_sd", "converged", "t_up_mean", "t_up_sd"):
        assert key in entry
    assert entry["trials"] == 2 and entry["paper"]["cost"] == [-1.79, 1.43]
    assert "paper -1.79 ± 1.43" in proc.stdout and "paper 3.06 ± 1.11 s" in proc.stdout
    run_dir = summary_path.parent
    metrics = pl.read_parquet(run_dir / "metrics.parquet")
    assert metrics["trial"].to_list() == [0, 1]
    prov = json.loads((run_dir / "provenance.json").read_text())
    in_git = (PROJECT_ROOT / ".git").exists()  # (a tarball or sdist has no revision to record)
    assert bool(prov["git"]["revision"]) == in_git and prov["versions"]["numpy"] == np.__version__
    assert len(prov["tasks"]["pendulum"]["cache_keys"]) == 2
    assert (run_dir / "config.yaml").is_file()
    # paths.out holds every output
    assert len(list((pipeline_out / "datasets" / "pendulum").glob("*.parquet"))) == 2
    assert (pipeline_out / "reports" / "latest" / "pendulum" / "summary.json").is_file()
    runs = read_runs(pipeline_out)
    assert runs["run_id"].to_list() == [prov["run_id"]]


def test_cache_hit_miss_and_noise_invalidation(pipeline_out):
    first = run_experiment(_cfg(pipeline_out)).tasks[0]
    assert first.by_stage == {**{s: {"computed": 2, "cached": 0} for s in ("generate", "noise", "fit", "evaluate")},
                              "trials": {"computed": 1, "cached": 0}}
    again = run_experiment(_cfg(pipeline_out)).tasks[0]
    assert again.computed == 0 and again.cached == 9
    assert again.trials.equals(first.trials) and again.table.key == first.table.key
    noisy = run_experiment(_cfg(pipeline_out, "noise.level=0.05")).tasks[0]
    assert noisy.by_stage["generate"] == {"computed": 0, "cached": 2}
    for stage in ("noise", "fit", "evaluate"):
        assert noisy.by_stage[stage] == {"computed": 2, "cached": 0}
    model = run_experiment(_cfg(pipeline_out, "model.gamma=0.8")).tasks[0]
    assert model.by_stage["generate"]["cached"] == model.by_stage["noise"]["cached"] == 2
    assert model.by_stage["fit"]["computed"] == model.by_stage["evaluate"]["computed"] == 2
    # one more trial only computes the new trial: trial i's seed does not depend on `trials`
    more = run_experiment(_cfg(pipeline_out, "trials=3")).tasks[0]
    assert more.by_stage["trials"] == {"computed": 1, "cached": 0}
    assert more.computed == 4 + 1 and more.cached == 8


def test_byte_identical_reruns_and_trial_seeds(tmp_path):
    a, b = tmp_path / "a", tmp_path / "b"
    ra = run_experiment(_cfg(a, "eval.per_iteration=true"))
    rb = run_experiment(_cfg(b, "eval.per_iteration=true"))
    fa, fb = cache_digests(a), cache_digests(b)
    assert fa == fb and any(k.endswith("policy.npz") for k in fa)
    assert any(k.endswith("dataset.parquet") for k in fa) and any(k.endswith("starts.parquet") for k in fa)
    per_it = ra.per_iteration
    assert per_it is not None and per_it["iteration"].min() == 0 and per_it.equals(rb.per_iteration)
    ss = seed_for(0, 1, "generate")
    assert ss.spawn_key == (1, 0) and ss.entropy == 0


def test_multi_task_run_and_run_table(pipeline_out):
    tiny_doors = ["trials=1", "data.n_episodes=1", "data.n_steps=200", "eval.duration=1.0",
                  "model.max_iter=3", "+experiment=table1"]
    proc = run_pipeline(pipeline_out, *tiny_doors)
    summary = json.loads(Path(proc.stdout.strip().splitlines()[-1].removeprefix("summary: ")).read_text())
    labels = [e["label"] for e in summary["tasks"]]
    assert labels[-1] == "door_swing_extra" and len(labels) == 6
    for e in summary["tasks"]:
        assert {"success_rate", "open_time_mean", "open_time_sd", "cost_mean"} <= set(e)
    assert summary["tasks"][-1]["n_samples"] == 7 * summary["tasks"][-2]["n_samples"]
    runs = read_runs(pipeline_out)
    assert len(runs) == 6 and runs["run_id"].n_unique() == 1
    assert select(runs, task="door_swing_extra")["label"].to_list() == ["door_swing_extra"]
    assert len(select(runs, where="trials = 1 AND label LIKE 'door_push%'")) == 2
    assert runs_main(["--out", str(pipeline_out), "--task", "door_push"]) == 0


def test_from_dataset_on_a_generated_file(pipeline_out, capsys):
    run_experiment(_cfg(pipeline_out, "trials=1", "data.n_episodes=5"))
    (data_file,) = (pipeline_out / "datasets" / "pendulum").glob("*.parquet")
    proc = run_pipeline(pipeline_out, "task=from_dataset", f"data.path={data_file}",
                        "model.sigma2=0.125", "model.w_min=0.03", "model.gamma=0.85",
                        "model.max_iter=5")
    summary = json.loads(Path(proc.stdout.strip().splitlines()[-1].removeprefix("summary: ")).read_text())
    (e,) = summary["tasks"]
    assert e["task"] == "from_dataset" and e["n_samples"] == 1000 and e["n_episodes"] == 5
    assert e["td_rmse_heldout"] > 0 and len(e["heldout_episodes"]) == 1
    assert e["n_models"] > 0 and 0 < e["support_min"] <= e["support_median"]
    assert 0 <= e["on_bounds_fraction"] <= 1 and e["converged"] in (0, 1)
    assert Path(e["policy_path"]).is_file() and "held-out TD error" in proc.stdout
    assert f"sample period 0.025 s, discount per sample {e['gamma_sample']:.6g}" in proc.stdout


def test_a_long_list_of_held_out_episodes_is_cut_in_the_printed_summary():
    from pipeline.summary import format_summary

    s = {"task": "from_dataset", "label": "x", "n_samples": 9000, "n_episodes": 3000, "data_path": "f",
         "sample_period": 0.05, "gamma_sample": 0.9, "n_models": 3, "support_min": 1.0,
         "support_median": 2.0, "td_rmse_heldout": 0.1, "td_rmse_train": 0.2,
         "heldout_episodes": list(range(600)), "on_bounds_fraction": 0.1, "converged": 1, "n_iter": 3,
         "policy_path": "p"}
    lines = format_summary(s)
    assert "episodes [0, 1, 2, 3, 4, 5, 6, 7, 8, 9, ... (600 episodes)]" in lines[3]
    assert max(len(line) for line in lines) < 200


def test_from_dataset_rows_carry_k_and_a_hash_of_the_data(pipeline_out):
    """The same command on a file whose content changed gives another config_hash (equal
    hashes, equal results), the unchanged file the same one; n_models_mean is the fit's K."""
    from pipeline.data.dataset import read_dataset, write_dataset

    run_experiment(_cfg(pipeline_out, "trials=1", "data.n_episodes=5"))
    (generated,) = (pipeline_out / "datasets" / "pendulum").glob("*.parquet")
    mine = pipeline_out / "mine.parquet"
    ds = read_dataset(generated)
    write_dataset(mine, ds.transitions(), ds.metadata)
    fit = ["task=from_dataset", f"data.path={mine}", "model.sigma2=0.125", "model.w_min=0.03",
           "model.gamma=0.85", "model.max_iter=2"]
    run_pipeline(pipeline_out, *fit)
    run_pipeline(pipeline_out, *fit)
    tr = ds.transitions()
    write_dataset(mine, type(tr)(**{f: getattr(tr, f)[:800] for f in tr.__dataclass_fields__}), ds.metadata)
    run_pipeline(pipeline_out, *fit)
    rows = select(read_runs(pipeline_out), task="from_dataset")
    first, again, changed = rows["config_hash"].to_list()
    assert first == again and changed != first
    summaries = [json.loads((Path(d) / "summary.json").read_text())["tasks"][0] for d in rows["run_dir"]]
    assert rows["n_models_mean"].to_list() == [s["n_models"] for s in summaries]
    assert all(k > 0 for k in rows["n_models_mean"].to_list())


def test_from_dataset_reads_an_mcap_log(pipeline_out):
    from pipeline.paths import PROJECT_ROOT

    sample = PROJECT_ROOT / "datasets" / "samples" / "pendulum_rollout.mcap"
    assert sample.is_file(), "the committed sample log datasets/samples/pendulum_rollout.mcap is missing"
    cfg = config.compose([f"paths.out={pipeline_out}", "task=from_dataset", f"data.path={sample}",
                          "model.sigma2=0.125", "model.w_min=0.03", "model.gamma=0.85", "model.max_iter=3"])
    (res,) = run_experiment(cfg).tasks
    assert res.summary["n_samples"] > 0 and res.summary["n_models"] > 0
    assert Path(res.summary["policy_path"]).is_file()


def test_progress_is_logged_when_not_on_a_terminal(pipeline_out):
    """Under nohup, Slurm or a pipe there is no tqdm bar: the log gets a line per tenth of the
    stages, with counts and the elapsed time, on stdout and in the run folder's pipeline.log."""
    import subprocess
    import sys

    from conftest import PIPELINE_TINY, PROJECT_ROOT, pipeline_env

    proc = subprocess.run([sys.executable, "-m", "pipeline", *PIPELINE_TINY, f"paths.out={pipeline_out}"],
                          cwd=PROJECT_ROOT, env=pipeline_env(), capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr
    lines = [x for x in proc.stdout.splitlines() if "stages computed" in x]
    assert lines and lines[-1].startswith("9/9 stages computed (")  # 2 trials x 4 stages + the table
    logfile = next((pipeline_out / "outputs").rglob("pipeline.log"))
    assert sum("stages computed" in x for x in logfile.read_text().splitlines()) == len(lines)


def test_a_run_with_config_dir_validates_inside_the_app_too(pipeline_out, tmp_path):
    """-cd FOLDER (an experiment of one's own), given between overrides (Hydra's parser refused
    that: 'unrecognized arguments'): checked before Hydra starts and again in the job, against
    the same configs."""
    mine = tmp_path / "mine" / "experiment"
    mine.mkdir(parents=True)
    (mine / "mine.yaml").write_text("# @package _global_\nexperiment: mine\nmodel:\n  max_iter: 2\n")
    proc = run_pipeline(pipeline_out, *PIPELINE_TINY, "-cd", str(tmp_path / "mine"), "+experiment=mine")
    summary = Path(proc.stdout.strip().splitlines()[-1].removeprefix("summary: "))
    assert pl.read_parquet(summary.parent / "metrics.parquet")["n_iter"].to_list() == [2, 2]
    assert read_runs(pipeline_out)["experiment"].to_list() == ["mine"]


def test_the_data_support_is_summed_in_blocks_with_the_same_bytes():
    """fit.json's support: the (N, K) weights were made whole (3 GB at 3e5 rows, 1319 models,
    past max_memory); in blocks of rows the peak is a block's, and the bytes are the same."""
    import tracemalloc

    from lwlspi import LWLSPI
    from pipeline.stages import data_support

    rng = np.random.default_rng(3)
    y = rng.uniform(-2, 2, (20000, 2))
    u = rng.uniform(-1, 1, (20000, 1))
    m = LWLSPI(sigma2=0.05, w_min=0.3, gamma=0.5, u_min=-1, u_max=1, max_iter=1)
    m.fit(y, u, y + 0.01, y[:, 0] ** 2)
    K = m.centres_.shape[0]
    assert K > 20
    full = m.weights(y).sum(axis=0)
    for elements in (1, 1000, 4096 * K, 10**9):
        assert data_support(m, y, elements).tobytes() == full.tobytes()
    tracemalloc.start()
    data_support(m, y, 1000 * K)
    peak = tracemalloc.get_traced_memory()[1]
    tracemalloc.stop()
    assert peak < 8 * y.shape[0] * K / 4


@pytest.mark.parametrize("system", ["pendulum", "door_pull"])
def test_the_policies_of_every_iteration_rolled_out_side_by_side_give_the_bytes_of_one_each(system):
    """evaluate with per_iteration: one rollout of every policy_at(i) side by side (the same
    starts, stacked) gives each policy's metrics bit for bit as its own rollout does."""
    import warnings

    import sims
    from lwlspi import LWLSPI
    from pipeline.stages import make_system, per_iteration_metrics, run_metrics

    env = make_system({"system": system, "params": {}})
    d = sims.babble(env, np.random.default_rng(2), n_episodes=3, n_steps=150)
    model = LWLSPI(sigma2=0.5, w_min=0.3, gamma=0.8, max_iter=3, u_min=env.u_min, u_max=env.u_max)
    ev = {"duration": 40 * env.dt, "control_every": 1}
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        model.fit(d.observation, d.action, d.next_observation, d.cost, terminal=d.terminated)
        side_by_side = per_iteration_metrics(env, model, ev)
        alone = [run_metrics(env, model.policy_at(i), ev)[1] for i in range(model.n_iter_ + 1)]
    assert len(side_by_side) == model.n_iter_ + 1 >= 2
    for a, b in zip(side_by_side, alone, strict=True):
        assert sorted(a) == sorted(b) and all(np.asarray(a[k]).tobytes() == np.asarray(b[k]).tobytes() for k in a)
