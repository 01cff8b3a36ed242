"""The command line's front end (pipeline.__main__.precheck and pipeline.config): what it refuses
before any stage, in one line with the fix, and what of Hydra's it accepts."""

from pathlib import Path

import pytest
from conftest import cli

from pipeline import config

TINY = ["trials=1", "data.n_samples=400", "eval.duration=1.0", "model.max_iter=2"]


@pytest.fixture(autouse=True)
def _source(monkeypatch):
    """The command line sets config.SOURCE (-cd, -cn): restored after each test."""
    monkeypatch.setattr(config, "SOURCE", config.SOURCE)


def refused(monkeypatch, capsys, out: Path, *args, needles=()) -> str:
    """Exit 2, one line on stderr holding every needle, no traceback, nothing written."""
    code, _, err = cli(monkeypatch, capsys, f"paths.out={out}", *args)
    lines = err.strip().splitlines()
    assert code == 2, err
    assert len(lines) == 1 and lines[0].startswith("error: ") and "Traceback" not in err, err
    for needle in needles:
        assert needle in lines[0], (needle, lines[0])
    assert not out.exists() or not any(out.iterdir()), sorted(out.rglob("*"))
    return lines[0]


def dry_run(monkeypatch, capsys, out: Path, *args) -> str:
    code, stdout, err = cli(monkeypatch, capsys, "--dry-run", f"paths.out={out}", *args)
    assert code == 0, err
    return stdout


def write(folder: Path, name: str, text: str) -> Path:
    path = folder / name
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(text)
    return path


# =============================================================================================
# 1. A tasks entry's overrides: a bad key or value is one line naming the entry
# =============================================================================================


@pytest.mark.parametrize("override, needles", [
    ("model.gama=0.5", ["tasks[0] (label p)", "model.gama is not a key of model", "gamma, gamma_period"]),
    ("+model.gama=0.5", ["tasks[0] (label p)", "model.gama is not a key of model", "gamma, gamma_period"]),
    ("model.policy_improvement=bogus", ["tasks[0] (label p)", "model.policy_improvement=bogus",
                                        "expected one of [box, clip]"]),
    ("data.n_episode=5", ["tasks[0] (label p)", "data.n_episode is not a key of data", "n_episodes"]),
])
def test_a_bad_key_or_value_in_a_tasks_entry_is_one_line_naming_the_entry(monkeypatch, capsys, tmp_path,
                                                                        override, needles):
    refused(monkeypatch, capsys, tmp_path / "out", *TINY, "+experiment=table1",
            f"tasks=[{{task: pendulum, label: p, overrides: ['{override}']}}]", needles=needles)


def test_a_tasks_entry_takes_plus_keys_and_new_system_parameters():
    """'+key=value' in an entry is the key (as on the command line); task.params, empty in the
    task file, takes the system's parameters (the system checks them)."""
    cfg = config.compose(["+experiment=table1", "tasks=[{task: pendulum, label: p, overrides: "
                          "['+model.gamma=0.5', 'task.params.m=2']}]"])
    ((label, one),) = config.expand_tasks(cfg)
    assert (label, one.model.gamma, one.task.params.m) == ("p", 0.5, 2)


# =============================================================================================
# 2. A task file of one's own that inherits from a project task (Hydra's defaults list)
# =============================================================================================


@pytest.fixture
def my_pend(tmp_path) -> Path:
    mine = tmp_path / "mine"
    write(mine, "task/my_pend.yaml", "defaults:\n  - pendulum\n  - _self_\nname: my_pend\n"
                                     "params:\n  mu: 0.05\nmodel:\n  gamma: 0.8\n")
    write(mine, "experiment/my_tasks.yaml", "# @package _global_\nexperiment: my_tasks\n"
                                            "tasks:\n  - {task: my_pend}\n  - {task: pendulum}\n")
    return mine


def test_a_task_file_with_a_defaults_list_is_composed_as_hydra_does(monkeypatch, capsys, tmp_path, my_pend):
    out = tmp_path / "out"
    stdout = dry_run(monkeypatch, capsys, out, "-cd", my_pend, "task=my_pend", *TINY)
    assert "nothing was run" in stdout
    stdout = dry_run(monkeypatch, capsys, out, "-cd", my_pend, "+experiment=my_tasks", *TINY)
    assert "nothing was run" in stdout
    monkeypatch.setattr(config, "SOURCE", config.Source(extra=my_pend))
    task = config.load_task("my_pend")
    assert (task.name, task.source, task.system, task.params.mu, task.model.gamma, task.model.sigma2) == \
        ("my_pend", "simulator", "pendulum", 0.05, 0.8, 0.125)
    (_, one), (_, two) = config.expand_tasks(config.compose(["+experiment=my_tasks"]))
    assert (one.task.name, one.model.gamma, two.task.name, two.model.gamma) == ("my_pend", 0.8, "pendulum", 0.85)


# =============================================================================================
# 6. The boolean model switches take true or false, as eval.* do
# =============================================================================================


@pytest.mark.parametrize("override, got", [("model.normalise_weights=no", "'no'"),
                                           ("model.normalise_weights=yes", "'yes'"),
                                           ("model.stop_on_cycle=1", "got 1"), ("+model.stop_on_cycle=off", "'off'")])
def test_a_boolean_model_switch_given_as_text_or_a_number_is_refused(monkeypatch, capsys, tmp_path, override, got):
    key = override.lstrip("+").split("=")[0]
    refused(monkeypatch, capsys, tmp_path / "out", *TINY, override, needles=[f"{key} must be true or false", got])


def test_a_boolean_model_switch_in_a_sweep_or_a_tasks_entry_is_refused(monkeypatch, capsys, tmp_path):
    refused(monkeypatch, capsys, tmp_path / "out", *TINY, "-m", "model.stop_on_cycle=false,0",
            needles=["model.stop_on_cycle must be true or false, got 0"])
    refused(monkeypatch, capsys, tmp_path / "out", *TINY, "+experiment=table1",
            "tasks=[{task: pendulum, label: p, overrides: ['model.normalise_weights=1']}]",
            needles=["tasks[0] (label p)", "model.normalise_weights must be true or false, got 1"])


def test_a_boolean_model_switch_takes_true_false_and_an_interpolation(monkeypatch, capsys, tmp_path):
    for override in ("model.normalise_weights=false", "model.stop_on_cycle=True",
                     "model.stop_on_cycle=${model.normalise_weights}"):
        assert "nothing was run" in dry_run(monkeypatch, capsys, tmp_path / "out", *TINY, override)


# =============================================================================================
# 7. An experiment's own sweep (hydra.sweeper.params) runs with -m, and not inside a sweep of experiments
# =============================================================================================


def test_an_experiment_with_a_sweep_of_its_own_needs_minus_m(monkeypatch, capsys, tmp_path):
    refused(monkeypatch, capsys, tmp_path / "out", *TINY, "+experiment=fig4_noise",
            needles=["+experiment=fig4_noise sweeps noise.level", "6 jobs", "add -m"])
    assert "(1 job(s)" in dry_run(monkeypatch, capsys, tmp_path / "out", *TINY, "+experiment=fig4_noise",
                                  "noise.level=0.1")
    assert "(6 job(s)" in dry_run(monkeypatch, capsys, tmp_path / "out", *TINY, "-m", "+experiment=fig4_noise")


def test_a_sweep_over_experiments_that_would_drop_an_experiments_own_sweep_is_refused(monkeypatch, capsys, tmp_path):
    """Hydra's sweeper reads hydra.sweeper.params once, without the command line's sweeps: the
    fig4_noise job of -m +experiment=fig4_noise,fig3 would run noise.level at its default."""
    refused(monkeypatch, capsys, tmp_path / "out", *TINY, "-m", "+experiment=fig4_noise,fig3",
            needles=["+experiment=fig4_noise has a sweep of its own (noise.level", "-m +experiment=fig4_noise"])
    # the grid's key swept on the command line: nothing is dropped (2 experiments x 2 levels)
    assert "(4 job(s)" in dry_run(monkeypatch, capsys, tmp_path / "out", *TINY, "-m", "+experiment=fig4_noise,fig3",
                                  "noise.level=0,0.1")
    assert "(2 job(s)" in dry_run(monkeypatch, capsys, tmp_path / "out", *TINY, "-m", "task=pendulum,door_push")


# =============================================================================================
# 8. hydra.sweep.subdir: a folder of its own per job, inside the sweep's folder
# =============================================================================================


@pytest.mark.parametrize("subdir, needle", [
    ("same", "must differ from job to job"),
    ("j_${trials}", "must differ from job to job"),
    ("../../../escaped/${hydra.job.num}", "must be a relative folder inside hydra.sweep.dir"),
    ("/tmp/elsewhere/${hydra.job.num}", "must be a relative folder inside hydra.sweep.dir"),
])
def test_a_sweep_subdir_shared_by_the_jobs_or_outside_the_sweep_is_refused(monkeypatch, capsys, tmp_path,
                                                                          subdir, needle):
    refused(monkeypatch, capsys, tmp_path / "out", *TINY, "-m", "seed=0,1", f"hydra.sweep.subdir={subdir}",
            needles=[needle, "hydra.sweep.subdir=job_${hydra.job.num}"])


@pytest.mark.parametrize("subdir", ["job_${hydra.job.num}", "${hydra.job.override_dirname}", "s${seed}",
                                    "${hydra:job.num}"])
def test_a_sweep_subdir_of_its_own_per_job_passes(monkeypatch, capsys, tmp_path, subdir):
    assert "(2 job(s)" in dry_run(monkeypatch, capsys, tmp_path / "out", *TINY, "-m", "seed=0,1",
                                  f"hydra.sweep.subdir={subdir}")


# =============================================================================================
# 11. ${hydra:...} in an override is Hydra's: resolved as the job will, not refused
# =============================================================================================


def test_a_hydra_interpolation_in_an_override_passes_the_precheck_as_the_job_resolves_it(monkeypatch, capsys,
                                                                                        tmp_path):
    from hydra.core.hydra_config import HydraConfig

    before = HydraConfig.instance().cfg
    out = tmp_path / "out"
    assert "(2 job(s)" in dry_run(monkeypatch, capsys, out, *TINY, "-m", "seed=0,1", "name=run${hydra:job.num}")
    assert "(2 job(s)" in dry_run(monkeypatch, capsys, out, *TINY, "-m", "trials=1,2", "seed=${hydra:job.num}")
    assert "(1 job(s)" in dry_run(monkeypatch, capsys, out, *TINY, "name=run_${hydra:job.name}")
    assert HydraConfig.instance().cfg is before  # (set for the checks only)
    # what it resolves to is checked as any value: job 0's name
    refused(monkeypatch, capsys, out, *TINY, "-m", "seed=0,1", "name=..${hydra:job.num}",
            needles=["name '..0' cannot be a file name"])


# =============================================================================================
# 12. The submitit launcher's whole-number settings, checked as hydra.launcher.n_jobs is
# =============================================================================================


@pytest.mark.parametrize("setting, needle", [
    ("timeout_min=-1", "hydra.launcher.timeout_min must be a whole number >= 1 (minutes), got -1"),
    ("cpus_per_task=0", "hydra.launcher.cpus_per_task must be null or a whole number >= 1"),
    ("nodes=0", "hydra.launcher.nodes must be a whole number >= 1"),
    ("tasks_per_node=-2", "hydra.launcher.tasks_per_node must be a whole number >= 1"),
    ("mem_gb=-1", "hydra.launcher.mem_gb must be null or a whole number >= 0"),
])
def test_a_submitit_setting_out_of_range_is_one_line_before_any_folder(monkeypatch, capsys, tmp_path, setting, needle):
    refused(monkeypatch, capsys, tmp_path / "out", *TINY, "-m", "seed=0,1", "launcher=submitit_local",
            f"hydra.launcher.{setting}", needles=[needle])


def test_submitit_settings_in_range_pass(monkeypatch, capsys, tmp_path):
    assert "(2 job(s)" in dry_run(monkeypatch, capsys, tmp_path / "out", *TINY, "-m", "seed=0,1", "launcher=submitit_local",
                                  "hydra.launcher.timeout_min=5", "hydra.launcher.mem_gb=null")
    refused(monkeypatch, capsys, tmp_path / "out", *TINY, "-m", "seed=0,1", "launcher=submitit_slurm",
            "hydra.launcher.array_parallelism=0", needles=["hydra.launcher.array_parallelism must be a whole number >= 1"])


# =============================================================================================
# 10. An override of a key or group the config does not have: the line gives the fix
# =============================================================================================


@pytest.mark.parametrize("override, needles", [
    ("model.gama=0.5", ["model.gama is not a key of model; the keys are", "gamma, gamma_period"]),
    ("data.n_episode=3", ["data.n_episode is not a key of data; the keys are", "n_episodes"]),
    ("task.params.m=2", ["task.params takes new keys with +: write +task.params.m=2"]),
    ("+task.params.mass=2", ["task.params.mass is not a parameter of the pendulum system", "l, m, mu"]),
    ("experiment=fig3", ["write +experiment=fig3", "fig4_noise"]),
])
def test_an_override_the_config_does_not_have_says_the_keys_or_the_plus(monkeypatch, capsys, tmp_path,
                                                                       override, needles):
    refused(monkeypatch, capsys, tmp_path / "out", *TINY, override, needles=needles)


def test_a_bad_value_of_one_tasks_entry_names_the_entry(monkeypatch, capsys, tmp_path):
    refused(monkeypatch, capsys, tmp_path / "out", *TINY, "+experiment=table1",
            "tasks=[{task: pendulum, label: p}, {task: pendulum, label: q, overrides: ['model.gamma=1.5']}]",
            needles=["tasks entry q: model.gamma must be in [0, 1), got 1.5"])
