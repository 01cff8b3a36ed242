"""Every config group option and experiment composes; invalid values stop the run before any work."""

import re
from pathlib import Path

import numpy as np
import pytest
from conftest import run_pipeline
from omegaconf import OmegaConf

from pipeline import config
from pipeline.params import data_params, model_params
from pipeline.paths import CONF_DIR, PROJECT_ROOT


def _options(group: str) -> list[str]:
    return sorted(p.stem for p in (CONF_DIR / group).glob("*.yaml"))


GROUP_OPTIONS = [(g, o) for g in ("task", "data", "noise", "model", "eval", "paths", "launcher")
                 for o in _options(g)]


@pytest.mark.parametrize(("group", "option"), GROUP_OPTIONS)
def test_every_group_option_composes(group, option):
    overrides = [f"{group}={option}"]
    if option == "from_dataset":
        overrides += ["model.sigma2=1", "model.w_min=0.1", "model.gamma=0.5"]
    cfg = config.compose(overrides)
    resolved = OmegaConf.to_container(cfg, resolve=True)
    assert resolved["paths"]["out"] == str(PROJECT_ROOT)
    assert resolved["trials"] == 20


@pytest.mark.parametrize("experiment", _options("experiment"))
def test_every_experiment_composes_and_expands(experiment):
    cfg = config.compose([f"+experiment={experiment}"])
    assert cfg.experiment == experiment
    for _, one in config.expand_tasks(cfg):
        config.validate(one)
        OmegaConf.to_container(one, resolve=True)


def test_n_samples_sets_the_size_times_the_factor_and_n_episodes_keys_nothing():
    """data.n_samples: n_episodes is not used, so it is not in the generate key (three runs that
    differed only by it wrote three identical data sets); episodes_factor multiplies the samples
    (table1's swing door keeps its 7-fold data in a small run)."""
    def size(*overrides):
        (_, one), = config.check(config.compose(["data.n_samples=400", *overrides]))
        return data_params(one)

    assert size() == size("data.n_episodes=5") == size("data.n_episodes=7") == \
        {"n_episodes": None, "n_steps": 400, "hold": 1, "n_samples": 400}
    assert size("data.episodes_factor=7")["n_samples"] == 2800
    pairs = dict(config.check(config.compose(["+experiment=table1", "data.n_samples=300"])))
    assert data_params(pairs["door_swing_extra"])["n_samples"] == 7 * data_params(pairs["door_swing"])["n_samples"]


def test_default_is_the_paper_pendulum():
    cfg = config.compose([])
    (label, one), = config.check(cfg)
    assert label == "pendulum" and cfg.trials == 20
    assert data_params(one) == {"n_episodes": 20, "n_steps": 400, "hold": 1, "n_samples": None}
    m = model_params(one, dt=1 / 40)
    sw = m["switches"]
    assert (sw["sigma2"], sw["w_min"], m["gamma"], m["gamma_sample"], sw["max_iter"]) == (0.125, 0.03, 0.85, 0.85, 20)
    assert cfg.noise.level == 0.0


def test_table1_has_six_door_rows_with_the_documented_reading():
    pairs = config.check(config.compose(["+experiment=table1", "model.sigma2=2.0"]))
    labels = [label for label, _ in pairs]
    assert labels == ["door_pull", "door_push", "door_pull_closer", "door_push_obstacle",
                      "door_swing", "door_swing_extra"]
    for _, one in pairs:
        assert one.model.sigma2 == 2.0  # a command-line value applies to every row
        assert one.data.hold == 10 and one.model.gamma_period == 0.05
        assert model_params(one, dt=0.005)["gamma_sample"] == pytest.approx(0.9 ** 0.1)
    assert data_params(pairs[-1][1])["n_episodes"] == 7 * data_params(pairs[-2][1])["n_episodes"] == 35
    literal = config.check(config.compose(["+experiment=table1", "data.hold=1", "model.gamma_period=null"]))
    assert all(one.data.hold == 1 and model_params(one, 0.005)["gamma_sample"] == 0.9 for _, one in literal)


def test_sweep_experiments_declare_their_sweep():
    for name, key in (("fig4_data", "data.n_episodes"), ("fig4_noise", "noise.level")):
        text = (CONF_DIR / "experiment" / f"{name}.yaml").read_text()
        assert key in OmegaConf.create(text).hydra.sweeper.params


INVALID = [
    ("model.gamma=1.0", "model.gamma must be in [0, 1)"),
    ("model.gamma=-0.1", "model.gamma must be in [0, 1)"),
    ("model.sigma2=-1", "model.sigma2 must be > 0"),
    ("model.w_min=-0.5", "model.w_min must be in (0, 1)"),
    ("data.n_episodes=-3", "data.n_episodes must be an integer >= 1"),
    ("data.n_steps=0", "data.n_steps must be an integer >= 1"),
    ("noise.level=-0.1", "noise.level must be >= 0"),
    ("trials=0", "trials must be an integer >= 1"),
    ("task=nope", "task must be one of"),
    ("model.gamma_period=-1", "model.gamma_period must be null"),
    ("model.w_min=1", "model.w_min must be in (0, 1)"),
    ("model.sigma2=[0.1,-0.2]", "model.sigma2 must be > 0"),
    ("model.sigma2=[]", "model.sigma2 must be a scalar or have shape (2,)"),
    ("model.sigma2=[1,2,3]", "model.sigma2 must be a scalar or have shape (2,), got shape (3,)"),
    ("model.u_min=[1,2]", "model.u_min must be a scalar or have shape (1,), got shape (2,)"),
    ("model.u_min=6", "model.u_min must be < u_max"),  # the pendulum's u_max is 5
    ("model.u_min=nan", "model.u_min must be finite"),
    ("model.policy_improvement=bogus", "model.policy_improvement: Invalid value 'bogus', expected one of [box, clip]"),
    ("model.max_iter=abc", "model.max_iter: Value 'abc' of type 'str' could not be converted to Integer"),
    ("+model.extra.damping=0.5", "model.extra is not a switch of LWLSPI"),
    ("model.damping=1.5", "model.damping must be in [0, 1)"),
    ("model.evaluation=global", "model.evaluation: Invalid value 'global'"),
    ("model.sigma2=abc", "model.sigma2 must be a number or a list of numbers (one per dimension), got 'abc'"),
    ("model.sigma2=[a,1]", "model.sigma2 must be a number or a list of numbers"),
    ("model.u_min=[abc]", "model.u_min must be null, a number or a list of numbers"),
    ("eval.duration=0.001", "eval.duration must be at least one sample period of the pendulum (0.025 s)"),
    ("paths.out=/proc/lwlspi-test", "paths.out cannot be created in /proc"),
]


def test_sigma2_may_be_one_value_per_observation_dimension():
    from pipeline.params import model_params

    [(_, one)] = config.check(config.compose(["model.sigma2=[0.1,0.2]"]))
    assert model_params(one, 0.025)["switches"]["sigma2"] == [0.1, 0.2]
    with pytest.raises(config.ConfigError, match=r"model.sigma2 must be a scalar or have shape \(2,\)"):
        config.check(config.compose(["model.sigma2=[0.1,0.2,0.3]"]))  # the pendulum observes 2 values


@pytest.mark.parametrize(("override", "message"), INVALID)
def test_invalid_value_is_rejected_in_validate(override, message):
    if override.startswith("task="):  # Hydra cannot compose an unknown group option; the CLI
        override = "task.name=nope"    # rejects it before composing (test below)
    with pytest.raises(config.ConfigError, match=re.escape(message)):
        config.check(config.compose([override]))


@pytest.mark.parametrize(("override", "message"), [INVALID[0], INVALID[2], INVALID[4], INVALID[6],
                                                    INVALID[7], INVALID[8], INVALID[-5], INVALID[-3]])
def test_invalid_value_stops_the_cli_with_one_line(pipeline_out, override, message):
    proc = run_pipeline(pipeline_out, override, check=False)
    assert proc.returncode == 2
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and message in lines[0] and "Traceback" not in proc.stderr
    assert not any(pipeline_out.iterdir())  # no work, no output


def test_from_dataset_needs_a_path_and_the_widths(tmp_path):
    with pytest.raises(config.ConfigError, match="data.path is required"):
        config.check(config.compose(["task=from_dataset"]))
    f = tmp_path / "x.parquet"
    f.write_bytes(b"")
    with pytest.raises(config.ConfigError, match="model.sigma2 is required"):
        config.check(config.compose(["task=from_dataset", f"data.path={f}"]))
    # with the settings complete, the file itself is read before any stage: an empty one is refused
    with pytest.raises(config.ConfigError, match=str(f)):
        config.check(config.compose(["task=from_dataset", f"data.path={f}", "model.sigma2=1",
                                     "model.w_min=0.1", "model.gamma=0.9"]))


def test_one_blas_thread_is_set_before_numpy_is_imported():
    import os
    import subprocess
    import sys

    env = {k: v for k, v in os.environ.items()
           if k not in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS")}
    code = ("import sys, os, pipeline; assert 'numpy' not in sys.modules; "
            "print(os.environ['OMP_NUM_THREADS'], os.environ['OPENBLAS_NUM_THREADS'], os.environ['MKL_NUM_THREADS'])")
    out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, check=True)
    assert out.stdout.split() == ["1", "1", "1"]
    env["OMP_NUM_THREADS"] = "3"  # a user's own setting is kept
    out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, check=True)
    assert out.stdout.split()[0] == "3"


def _plain_log(path, n_episodes=4, n_steps=30, action=None):
    """A plain Parquet log (polars, no metadata) of a damped point mass."""
    import polars as pl

    rng = np.random.default_rng(0)
    n = n_episodes * n_steps
    y = rng.uniform(-1, 1, (n, 2))
    u = rng.uniform(-1, 1, (n, 1)) if action is None else np.full((n, 1), action)
    pl.DataFrame({"episode": np.repeat(np.arange(n_episodes), n_steps),
                  "step": np.tile(np.arange(n_steps), n_episodes),
                  "time": np.tile(np.arange(n_steps) * 0.05, n_episodes),
                  "observation": y.tolist(), "action": u.tolist(), "cost": (y**2).sum(1),
                  "next_observation": (0.9 * y).tolist()}).write_parquet(path)
    return path


DATASET_SETTINGS = ["task=from_dataset", "model.sigma2=0.5", "model.w_min=0.1", "model.gamma=0.9"]


def test_data_that_cannot_be_fitted_is_refused_before_any_stage(tmp_path):
    import warnings

    from pipeline.data.dataset import DatasetWarning, dataset_from_arrays, write_dataset

    empty = write_dataset(tmp_path / "empty.parquet", dataset_from_arrays(
        np.zeros((0, 2)), np.zeros((0, 1)), np.zeros((0, 2)), np.zeros(0)),
        {"sample_period": 0.025, "action_bounds": {"low": [-1.0], "high": [1.0]}})
    with pytest.raises(config.ConfigError, match="holds no transitions"):
        config.check(config.compose(DATASET_SETTINGS + [f"data.path={empty}"]))
    constant = _plain_log(tmp_path / "constant.parquet", action=1.0)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", DatasetWarning)
        with pytest.raises(config.ConfigError, match=r"action bounds are empty in dimension 0 .*"
                                                     r"set model.u_min and model.u_max"):
            config.check(config.compose(DATASET_SETTINGS + [f"data.path={constant}"]))
        # the user's bounds make it usable
        config.check(config.compose(DATASET_SETTINGS + [f"data.path={constant}", "model.u_min=[-2]",
                                                        "model.u_max=[2]"]))


def test_a_misspelt_mcap_argument_is_refused_before_any_stage(tmp_path):
    sample = Path(__file__).resolve().parent.parent / "datasets" / "samples" / "pendulum_rollout.mcap"
    with pytest.raises(config.ConfigError, match=r"data.mcap.observation_topc is not an argument of "
                                                 r"the MCAP import; the arguments are observation, "):
        config.check(config.compose(DATASET_SETTINGS + [f"data.path={sample}",
                                                        "+data.mcap.observation_topc=/observation"]))


def test_a_plain_parquet_file_warns_once_per_run(pipeline_out, tmp_path):
    log = _plain_log(tmp_path / "log.parquet")
    proc = run_pipeline(pipeline_out, *DATASET_SETTINGS, f"data.path={log}", "eval.holdout_fraction=0")
    assert proc.stderr.count("DatasetWarning") == 1, proc.stderr
    assert "n/a (eval.holdout_fraction=0: none held out)" in proc.stdout


@pytest.mark.parametrize("override, needle", [
    ("eval.duration=3", "eval.duration has no effect on task=from_dataset"),
    ("data.n_episodes=3", "data.n_episodes has no effect on task=from_dataset"),
    ("data.n_steps=100", "data.n_steps has no effect on task=from_dataset"),
    ("data.hold=4", "data.hold has no effect on task=from_dataset"),
    ("+data.mcap.sample_period=0.1", "data.mcap.sample_period has no effect on data.path="),
    ("+task.params.dt=0.001", "task.params has no effect on task=from_dataset (it is read by the "
                              "simulated tasks), got {'dt': 0.001}: remove it"),
    ("eval.save_rollouts=false", "eval.save_rollouts has no effect on task=from_dataset (it is read by "
                                 "the simulated tasks), got False"),
    ("data.export=false", "data.export has no effect on task=from_dataset"),
])
def test_simulator_and_mcap_keys_on_a_parquet_file_are_refused(tmp_path, override, needle):
    """Keys a task on a user's .parquet never reads would be ignored silently: refused by name."""
    import warnings

    log = _plain_log(tmp_path / "log.parquet")
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        config.check(config.compose(DATASET_SETTINGS + [f"data.path={log}"]))  # without it: fine
        with pytest.raises(config.ConfigError, match=re.escape(needle)):
            config.check(config.compose(DATASET_SETTINGS + [f"data.path={log}", override]))


def test_values_lwlspi_cannot_fit_are_refused_before_any_stage(tmp_path):
    """The file format takes values up to 1e150, LWLSPI up to 1e50: the gap is said up front."""
    import warnings

    import polars as pl

    log = _plain_log(tmp_path / "log.parquet")
    frame = pl.read_parquet(log)
    big = tmp_path / "big.parquet"
    frame.with_columns(pl.col("cost") * 1e60).write_parquet(big)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        with pytest.raises(config.ConfigError, match=r"column 'cost' holds values beyond \+-1e\+50"):
            config.check(config.compose(DATASET_SETTINGS + [f"data.path={big}"]))


def test_the_command_line_wins_over_an_experiment_entry_s_own_override():
    """docs/pipeline.md: a value given on the command line always wins, for every task of a
    multi-task run, also over a task entry's own override of that key."""
    for overrides, want in ((["+experiment=sens_doors_iter1"], [1] * 5),
                            (["+experiment=sens_doors_iter1", "model.max_iter=5"], [5] * 5)):
        pairs = config.expand_tasks(config.compose(overrides))
        assert [one.model.max_iter for _, one in pairs] == want
    pairs = config.expand_tasks(config.compose(["+experiment=best_doors", "data.n_episodes=2"]))
    assert {label: one.data.n_episodes for label, one in pairs}["door_swing_extra"] == 2
    pairs = config.expand_tasks(config.compose(["+experiment=best_doors"]))
    assert {label: one.data.n_episodes for label, one in pairs}["door_swing_extra"] == 35


def test_task_keys_of_the_command_line_reach_every_entry_s_own_task():
    """Each entry loads its own task, so a task.* value of the command line is set on that task
    (it was lost with the default task), winning over the entry's own override; ~ removes."""
    pairs = config.expand_tasks(config.compose(["+experiment=table1", "++task.params.restitution=0.0"]))
    assert [one.task.params.restitution for _, one in pairs] == [0.0] * 6
    assert [one.task.name for _, one in pairs][:2] == ["door_pull", "door_push"]
    (_, own), = config.expand_tasks(config.compose(["+experiment=sens_doors_chord"]))
    (_, cli), = config.expand_tasks(config.compose(["+experiment=sens_doors_chord", "++task.params.gap=sin"]))
    assert (own.task.params.gap, cli.task.params.gap) == ("chord", "sin")
    one = OmegaConf.create({"task": {"params": {"gap": "chord", "hold": 2}}})
    config._set_or_delete(one, "task.params.gap", config._ABSENT)  # a ~task.params.gap
    config._set_or_delete(one, "task.params.new", 1.5)
    assert OmegaConf.to_container(one) == {"task": {"params": {"hold": 2, "new": 1.5}}}


def test_a_task_choice_beside_a_tasks_list_is_refused():
    """task=... cannot choose the task of a run whose experiment lists its tasks: one line, with
    the way to run that task alone (tasks=null), which works."""
    with pytest.raises(config.ConfigError, match=r"task=door_push has no effect.*tasks=null"):
        config.expand_tasks(config.compose(["+experiment=table1", "task=door_push"]))
    (label, one), = config.expand_tasks(config.compose(["+experiment=table1", "task=door_push", "tasks=null"]))
    assert one.task.name == "door_push"


def test_the_command_line_wins_in_a_real_run_too(tmp_path):
    """The same under the Hydra app (the keys are Hydra's task overrides): the fits ran with
    the command line's max_iter, as the run records say."""
    import polars as pl
    from conftest import run_pipeline

    out = tmp_path / "out"
    proc = run_pipeline(out, "+experiment=sens_doors_iter1", "model.max_iter=2", "trials=1",
                        "data.n_episodes=2", "data.n_steps=60", "eval.duration=0.1")
    summary = Path(proc.stdout.strip().splitlines()[-1].removeprefix("summary: "))
    assert pl.read_parquet(summary.parent / "metrics.parquet")["n_iter"].to_list() == [2] * 5


# Each was accepted (and run on the defaults, or silently ignored), or passed here and then
# crashed a stage with a traceback.
REFUSED = [
    (["noise.on=null"], "noise.on must be a non-empty list of y and j (what gets the noise), got None"),
    (["noise.on=1"], "noise.on must be a non-empty list of y and j (what gets the noise), got 1"),
    (["noise.on=[x]"], "noise.on must be a non-empty list of y and j (what gets the noise), got ['x']"),
    (["+data.n_episode=5"], "data.n_episode is not a key of data; the keys are episodes_factor, export, hold, "
                            "mcap, n_episodes, n_samples, n_steps, path (conf/data/)"),
    (["+noise.lvl=0.1"], "noise.lvl is not a key of noise; the keys are level, on (conf/noise/)"),
    (["+eval.per_iteraton=true"], "eval.per_iteraton is not a key of eval; the keys are control_every, "),
    (["+trails=2"], "trails is not a key of the config; the keys are data, description, eval, experiment, "),
    (["+task.model.gama=0.5"], "task.model.gama is not a key of task.model; the keys are gamma, gamma_period, "
                               "sigma2, w_min (conf/task/pendulum.yaml)"),
    (["+paths.outt=/tmp"], "paths.outt is not a key of paths"),
    (["data.mcap=1"], "data.mcap has no effect on task=pendulum (it is read by task=from_dataset), got 1"),
    (["+data.mcap.observation_topic=/y"], "data.mcap has no effect on task=pendulum (it is read by "
                                          "task=from_dataset), got {'observation_topic': '/y'}: remove it"),
    (["model.gamma_period=1e15"], "model.gamma_period must be short enough for a discount per sample below 1, "
                                  "got 1e+15 s: gamma ** (dt / gamma_period) = 0.85 ** (0.025 s / 1e+15 s) "
                                  "rounds to 1.0"),
    (["model.gamma_period=1e16"], "model.gamma_period must be short enough"),
    (["task=door_pull", "model.gamma_period=1e13"], "0.9 ** (0.005 s / 1e+13 s) rounds to 1.0"),
    (["+task.params.dt=1e-9"], "eval.duration / the pendulum's sample period (10 s / 1e-09 s) asks for 10 x "
                               "10,000,000,001 rollout samples, above the limit of 10,000,000 (memory)"),
    (["seed=9223372036854775808"], "seed must be an integer >= 0 (below 2^63), got 9223372036854775808"),
    (["+experiment=best_pendulum", "model.mirror=[1]"], "model.mirror must be null or [S_y, S_u]"),
    (["+experiment=best_pendulum", "model.mirror=abc"], "model.mirror must be null or [S_y, S_u]"),
    (["+experiment=best_pendulum", "model.mirror=[[1,-1],[-1]]"],
     "model.mirror must give one sign per observation (3) and per command (1) dimension"),
]


@pytest.mark.parametrize(("overrides", "message"), REFUSED)
def test_misspelt_keys_wrong_types_and_sizes_are_refused_before_any_stage(overrides, message):
    with pytest.raises(config.ConfigError, match=re.escape(message)) as e:
        config.check(config.compose(overrides))
    assert "model.gamma must" not in str(e.value)  # (gamma_period=1e16 blamed the gamma the user never set)


@pytest.mark.parametrize("overrides", [
    ["seed=9223372036854775807"],  # 2^63 - 1: float() made it 2^63
    ["model.gamma_period=1e12"],  # 0.85 ** (0.025 / 1e12) is still below 1
    ["+task.params.dt=1e-4"],  # 10 starts x 1e5 steps: within the limit
    # the documented `+` keys: the system's parameters, an experiment (README, docs/, conf/experiment/)
    ["+task.params.sensor=wrapped"], ["+task.params.sensor=cos_sin"], ["++task.params.sensor=cos_sin"],
    ["+task.params.test_starts=even"], ["+task.params.t_up_angle=raw"],
    ["task=door_pull", "+task.params.gap=chord"], ["task=door_pull", "+task.params.handle_radius=0.7"],
    ["+experiment=best_pendulum", "model.mirror=[[1,-1,-1],[-1]]"],
    ["launcher=submitit_slurm", "+hydra.launcher.additional_parameters.constraint=avx2"],
])
def test_valid_and_documented_added_keys_are_accepted(overrides):
    config.check(config.compose(overrides))


def test_documented_mcap_keys_are_accepted_for_an_mcap_log():
    sample = Path(__file__).resolve().parent.parent / "datasets" / "samples" / "pendulum_rollout.mcap"
    config.check(config.compose(DATASET_SETTINGS + [f"data.path={sample}", "+data.mcap.observation_topic=/observation",
                                                    "+data.mcap.sample_period=0.025",
                                                    '+data.mcap.action={topic: /command, field: values}']))


def test_integer_mirror_signs_are_the_float_form_s_key():
    """docs/beyond.md writes model.mirror: [[1, -1, -1], [-1]]; the committed best_pendulum entries
    are keyed by the float form of conf/experiment/best_pendulum.yaml."""
    def fit_params(*extra):
        [(_, one)] = config.check(config.compose(["+experiment=best_pendulum", *extra]))
        return model_params(one, 0.025)

    base = fit_params()
    assert base["switches"]["mirror"] == [[1.0, -1.0, -1.0], [-1.0]]
    assert fit_params("model.mirror=[[1,-1,-1],[-1]]") == base
    assert all(isinstance(s, float) for part in fit_params("model.mirror=[[1,-1,-1],[-1]]")["switches"]["mirror"]
               for s in part)


@pytest.mark.parametrize("value", ["1", "abc"])
def test_a_scalar_data_mcap_is_refused_for_a_user_s_file(tmp_path, value):
    """config.py read data.mcap's keys: AttributeError 'int' object has no attribute 'keys'."""
    import warnings

    sample = Path(__file__).resolve().parent.parent / "datasets" / "samples" / "pendulum_rollout.mcap"
    for path in (_plain_log(tmp_path / "log.parquet"), sample):
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            with pytest.raises(config.ConfigError, match=re.escape(f"data.mcap must be a mapping of MCAP import "
                                                                   f"arguments, got {value if value == '1' else repr(value)}")):
                config.check(config.compose(DATASET_SETTINGS + [f"data.path={path}", f"data.mcap={value}"]))


def test_gamma_period_is_checked_at_the_file_s_sample_period(tmp_path):
    import warnings

    log = _plain_log(tmp_path / "log.parquet")  # time steps of 0.05 s
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        config.check(config.compose(DATASET_SETTINGS + [f"data.path={log}", "model.gamma_period=1e12"]))
        with pytest.raises(config.ConfigError, match=re.escape("0.9 ** (0.05 s / 1e+16 s) rounds to 1.0")):
            config.check(config.compose(DATASET_SETTINGS + [f"data.path={log}", "model.gamma_period=1e16"]))


def test_a_box_wider_than_the_data_s_commands_is_warned_of():
    """model.u_max beyond the system's (or the file's) bounds was taken silently: the policy
    then commands what the data never tried, and the system clips it."""
    import warnings

    from pipeline.data.dataset import DatasetWarning

    config._WARNED.clear()
    with pytest.warns(DatasetWarning, match=r"model.u_max=10.0 is beyond the data's command bound 5 in dimension 0"):
        config.check(config.compose(["model.u_min=-5", "model.u_max=10"]))
    with warnings.catch_warnings():
        warnings.simplefilter("error", DatasetWarning)
        config.check(config.compose(["model.u_min=-4", "model.u_max=4.5"]))
        config.check(config.compose([]))


def test_a_cycle_of_policy_iteration_is_printed_with_its_switches():
    from pipeline.summary import _cycle

    assert _cycle(None) == ""
    line = _cycle({"repeats_iteration": 10, "period": 2, "detected_at": 12})
    assert "period 2 from iteration 12" in line and "model.stop_on_cycle=true" in line and "select_iterate" in line
