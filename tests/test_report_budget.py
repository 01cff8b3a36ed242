"""The report commands' budgets are checked when loaded (pipeline.report.budget): a duplicated
name, a base naming no run, a misspelt key, another command's budget or a bad value is one line,
exit 2, before anything runs; a budget may be a path; --render refuses what it cannot use."""

from __future__ import annotations

import shutil
from pathlib import Path

import pytest

from pipeline import config as _config
from pipeline.report import beyond as B
from pipeline.report import peers as P
from pipeline.report import reproduce as R
from pipeline.report.budget import budget_file, budget_names, load_budget

REPO = Path(__file__).resolve().parents[1]


def _file(tmp_path, text: str) -> str:
    path = tmp_path / "mine.yaml"
    path.write_text(text)
    return str(path)


def _refused(tmp_path, command: str, text: str, *words: str) -> str:
    with pytest.raises(_config.ConfigError) as e:
        load_budget(_file(tmp_path, text), command)
    msg = str(e.value)
    assert "\n" not in msg and "mine.yaml" in msg, msg
    for w in words:
        assert w in msg, msg
    return msg


RUNS = """defaults: tiny
runs:
  - {name: fig3, experiment: fig3, kind: pendulum}
  - {name: table1, experiment: table1, kind: doors}
"""


@pytest.mark.parametrize("name", ["paper", "tiny", "beyond", "beyond_round1", "beyond_tiny", "peers", "peers_tiny"])
def test_every_committed_budget_loads(name):
    command = {"paper": "reproduce", "tiny": "reproduce", "peers": "peers", "peers_tiny": "peers"}.get(name, "beyond")
    assert load_budget(name, command).budget == name


def test_a_path_budget_loads_with_its_defaults(tmp_path):
    spec = load_budget(_file(tmp_path, "defaults: tiny\ntrials: 1\n"), "reproduce")
    assert spec.trials == 1 and spec.runs[0].name == "fig3"


# --- 1. duplicated names
def test_duplicated_run_name(tmp_path):
    _refused(tmp_path, "reproduce", RUNS + "  - {name: fig3, experiment: fig3, kind: pendulum, overrides: [a=1]}\n",
             "'fig3' is given twice")


def test_duplicated_variant_name(tmp_path):
    _refused(tmp_path, "beyond", "defaults: beyond_tiny\npendulum:\n- {name: literal, overrides: [], what: a, base: ''}\n"
             "- {name: literal, overrides: [], what: b}\n", "'literal' is given twice")


# --- 3. a base naming nothing
def test_sensitivity_base_names_no_run(tmp_path):
    _refused(tmp_path, "reproduce", "defaults: tiny\nsensitivity:\n"
             "  - {experiment: sens_pendulum_wrapped, kind: pendulum, base: fig33}\n", "'fig33' names no run")


def test_variant_base_names_no_variant(tmp_path):
    _refused(tmp_path, "beyond", "defaults: beyond_tiny\npendulum:\n- {name: literal, overrides: [], what: a, base: ''}\n"
             "- {name: w, overrides: [], what: w, base: litteral}\n", "'litteral' names no pendulum variant")


# --- 4. misspelt keys
@pytest.mark.parametrize("command,text,key", [
    ("reproduce", "defaults: tiny\ntrails: 1\n", "'trails'"),
    ("beyond", "defaults: beyond_tiny\ngym: {test_episods: 1}\n", "'gym.test_episods'"),
    ("peers", "defaults: peers_tiny\nfqi: {n_estimator: 3}\n", "'fqi.n_estimator'"),
    ("reproduce", "defaults: tiny\ngrids: {fig4_dat: [1]}\n", "fig4_dat"),
    ("reproduce", "defaults: tiny\ngrids: {fig4_data: []}\n", "grids.fig4_data is empty"),
])
def test_unknown_key(tmp_path, command, text, key):
    _refused(tmp_path, command, text, key)


# --- 6. another command's budget
def test_each_command_lists_and_takes_its_own_budgets():
    assert budget_names("reproduce") == ["paper", "tiny"]
    assert budget_names("beyond") == ["beyond", "beyond_round1", "beyond_tiny"]
    assert budget_names("peers") == ["peers", "peers_tiny"]
    with pytest.raises(_config.ConfigError, match="beyond_tiny.yaml is a beyond budget, not one of reproduce"):
        load_budget("beyond_tiny", "reproduce")
    with pytest.raises(_config.ConfigError, match="is a reproduce budget, not one of peers"):
        load_budget("tiny", "peers")


# --- 5. bad values
@pytest.mark.parametrize("text,words", [
    ("defaults: tiny\nruns:\n  - {name: fig3, experiment: fig3, kind: pendlum}\n", "'pendlum'"),
    ("defaults: tiny\ntrials: two\n", "trials must be an integer"),
    ("defaults: tiny\nreadings: {cost: [integal]}\n", "'integal'"),
    ("defaults: tiny\nruns:\n  - {name: fig3, experiment: fig3, kind: pendulum}\n", "'table1'"),
])
def test_bad_value(tmp_path, text, words):
    _refused(tmp_path, "reproduce", text, words)


@pytest.mark.parametrize("limit,words", [
    ("{name: p, task: pendulum, require_success: true}", ("limit p", "doors only", "fix: drop it")),
    ("{name: d, task: door_pul}", ("limit d", "unknown task 'door_pul'", "door_pull")),
    ("{name: d, task: door_pull, discount: 1.5}", ("limit d", "discount must be in (0, 1], got 1.5")),
    ("{name: d, task: door_pull, levle: 1}", ("limit d", "unknown setting 'levle'", "level")),
    ("{name: d, task: door_pull, tol: 0}", ("limit d", "tol must be in (0, 1), got 0")),
    ("{name: d, task: door_pull, level: 7}", ("limit d", "level must be a whole number in [0, 2]")),
])
def test_a_limit_that_cannot_run_is_refused_when_loaded(tmp_path, limit, words):
    # baselines.dp.check_limit, the check limit_metrics makes, told before any stage runs
    _refused(tmp_path, "beyond", f"defaults: beyond_tiny\nlimits:\n  - {limit}\n", *words)


def test_refused_before_anything_runs(tmp_path, capsys):
    budget = _file(tmp_path, RUNS + "  - {name: fig3, experiment: fig3, kind: pendulum}\n")
    assert R.main(["--budget", budget, "--out", str(tmp_path / "o")]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("error: ") and "\n" not in err and "fig3" in err
    assert not (tmp_path / "o").exists()


# --- 7. a path, and the messages about it
def test_missing_budget_path(capsys):
    with pytest.raises(_config.ConfigError) as e:
        load_budget("/nonexist/b.yaml", "reproduce")
    assert "/nonexist/b.yaml" in str(e.value) and "paper, tiny" in str(e.value)
    assert budget_file("/tmp/x.yaml") == "/tmp/x.yaml" and budget_file("peers") == "conf/reproduce/peers.yaml"


# --- 2. --render needs the readings study the budget made
def test_render_refuses_without_readings(tmp_path, capsys):
    data = tmp_path / "reports" / "data"
    shutil.copytree(REPO / "reports" / "data", data)
    (data / "readings.parquet").unlink()
    assert R.main(["--render", "--out", str(tmp_path)]) == 2
    err = capsys.readouterr().err
    assert "readings.parquet is missing" in err
    assert not (tmp_path / "reports" / "README.md").exists()


# --- 9. peers --plan
def test_peers_plan_needs_available_and_a_file(tmp_path, capsys):
    out = str(tmp_path / "o")
    assert P.main(["--budget", "peers_tiny", "--out", out, "--plan", "any"]) == 2
    assert "--plan is read only with --available" in capsys.readouterr().err
    assert P.main(["--budget", "peers_tiny", "--out", out, "--available", "--plan", str(tmp_path / "no.json")]) == 2
    assert "no such file" in capsys.readouterr().err
    assert not (tmp_path / "o").exists()


# --- 11. --help and --render --budget
def test_help_says_the_real_defaults(capsys):
    with pytest.raises(SystemExit):
        R.main(["--help"])
    text = " ".join(capsys.readouterr().out.split())
    assert "(default paper; tiny with --tiny)" in text
    with pytest.raises(SystemExit):
        B.main(["--help"])
    text = " ".join(capsys.readouterr().out.split())
    assert "the Gymnasium check and the DP limits, side by side" in text  # the whole first paragraph


def test_render_refuses_an_unknown_budget(tmp_path, capsys):
    assert B.main(["--render", "--budget", "nosuch", "--out", str(tmp_path)]) == 2
    assert "no budget file conf/reproduce/nosuch.yaml" in capsys.readouterr().err


@pytest.mark.parametrize(("env", "words"), [
    ("CartPole-v1", ("gym[0].env", "Discrete(2) action space", "Box action space")),
    ("NoSuch-v0", ("gym[0].env", "'NoSuch-v0'", "registered environment")),
])
def test_a_gym_task_that_cannot_be_run_is_refused_when_loaded(tmp_path, env, words):
    """A Discrete-action or unknown Gymnasium id in a peers budget was a traceback from inside the
    gym_data stage, after planning."""
    _refused(tmp_path, "peers", f"defaults: peers_tiny\ngym:\n- {{env: {env}, n_transitions: 200, "
             "test_episodes: 2, trials: 1, peer_trials: 0}\n", *words)
