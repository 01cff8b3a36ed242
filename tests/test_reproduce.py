"""A tiny-budget reproduction (conf/reproduce/tiny.yaml: 2 trials, small data) into a tmp folder.

Checks the contents, not stored numbers: six rows in table1.csv equal to the aggregate of the
per-trial Parquet files, every figure written as PNG and PDF, README.md with the paper's
numbers, a second (cached) run that rewrites the same bytes, the joblib launcher writing
the same reports, and a render from reports/data/ alone.
"""

from __future__ import annotations

import hashlib
import json
import math

import numpy as np
import polars as pl
import pytest

from pipeline import graph
from pipeline.report import reproduce as R
from pipeline.summary import paper

TINY = R.load_spec("tiny")
PAPER = paper()

FIGURES = ("fig3b", "fig3c", "fig4a", "fig4b", "fig5")


@pytest.fixture
def reports(tiny_reproduction):
    return tiny_reproduction


def _digests(folder):
    return {p.relative_to(folder).as_posix(): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(folder.rglob("*")) if p.is_file() and p.name != "timing.json"
            and not any(part.startswith(".") for part in p.relative_to(folder).parts)}


def _close(a, b):
    if a is None or (isinstance(a, float) and math.isnan(a)):
        return b is None or (isinstance(b, float) and math.isnan(b))
    return b is not None and math.isclose(a, b, rel_tol=1e-12, abs_tol=1e-12)


def test_table1_has_six_rows_equal_to_the_aggregated_per_trial_metrics(reports):
    t1 = pl.read_csv(reports / "table1.csv")
    assert t1["label"].to_list() == list(R.TABLE1_ROWS)
    trials = pl.read_parquet(reports / "data" / "table1.parquet")
    for row in t1.iter_rows(named=True):
        sub = trials.filter(pl.col("label") == row["label"])
        assert len(sub) == row["trials"] == TINY.trials
        ok = sub["success"].to_numpy() >= 0.5
        assert _close(row["success_pct"], 100.0 * ok.mean())
        cost = sub["cost"].to_numpy()
        assert _close(row["cost_mean"], float(cost.mean()))
        assert _close(row["cost_sd"], float(cost.std(ddof=1)))
        opened = sub["open_time"].to_numpy()[ok]
        assert _close(row["open_time_mean"], float(opened.mean()) if ok.any() else None)
        if ok.sum() >= 2:
            assert _close(row["open_time_sd"], float(opened.std(ddof=1)))
        paper = PAPER[row["label"]]
        assert row["paper_success_pct"] == paper["success"]
        assert [row["paper_cost_mean"], row["paper_cost_sd"]] == paper["cost"]


def test_every_figure_is_written_as_png_and_pdf(reports):
    for name in FIGURES:
        png, pdf = reports / f"{name}.png", reports / f"{name}.pdf"
        assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n", name
        assert pdf.read_bytes()[:5] == b"%PDF-", name
        assert b"CreationDate" not in pdf.read_bytes()


def test_readme_and_table_show_the_papers_numbers(reports):
    text = (reports / "README.md").read_text()
    for number in ("-1.79 ± 1.43", "3.06 ± 1.11", "-2.13 ± 0.08", "1.39 ± 0.29", "-0.79 ± 0.92"):
        assert number in text
    for name in FIGURES:
        assert f"({name}.png)" in text
    md = (reports / "table1.md").read_text()
    assert md.count("\n| ") == 7  # header + six doors
    assert "Swing door (extra data)" in md


def test_fig3c_and_fig4_data_come_from_the_runs(reports):
    per_it = pl.read_parquet(reports / "data" / "fig3_per_iteration.parquet")
    assert sorted(per_it["trial"].unique().to_list()) == list(range(TINY.trials))
    fig3 = pl.read_parquet(reports / "data" / "fig3.parquet")
    # the final iteration's evaluation is the evaluation of the fitted policy
    last = per_it.filter(pl.col("iteration") == per_it["iteration"].max()).sort("trial")
    assert np.allclose(last["cost"].to_numpy(), fig3.sort("trial")["cost"].to_numpy())
    sens = pl.read_csv(reports / "sensitivity.csv")
    assert set(sens["run"].to_list()) == {str(s.experiment) for s in TINY.sensitivity}
    # the Fig. 4 grids are the tiny spec's, which replaces the experiment files' grids
    runs = json.loads((reports / "data" / "runs.json").read_text())["runs"]
    assert [r["x"] for r in runs if r["group"] == "fig4_noise"] == [float(v) for v in TINY.grids.fig4_noise]


def test_a_second_run_rewrites_the_same_bytes(reports):
    before = _digests(reports)
    again = R.reproduce(reports.parent, "tiny")
    assert again == reports
    assert _digests(reports) == before
    timing = json.loads((reports / "timing.json").read_text())
    assert timing["reproduce"]["stages_computed"] == 0
    assert timing["reproduce_cold"]["cold_start"] and not timing["reproduce"]["cold_start"]


def test_render_from_the_data_alone_writes_the_same_bytes(reports, tmp_path):
    import shutil

    copy = tmp_path / "reports"
    shutil.copytree(reports / "data", copy / "data")
    R.render(copy)
    assert _digests(copy) == _digests(reports)


def test_joblib_launcher_writes_the_same_reports(reports, tmp_path):
    other = R.reproduce(tmp_path, "tiny", graph.Launcher("joblib", parts=4))
    assert _digests(other) == _digests(reports)
    timing = json.loads((other / "timing.json").read_text())
    assert timing["reproduce"]["launcher"] == "joblib" and timing["reproduce"]["stages_computed"] > 0


def test_reproduce_refuses_a_bad_launcher_in_one_line(capsys):
    assert R.main(["--tiny", "launcher=nope"]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("error: launcher must be one of") and "\n" not in err


@pytest.mark.parametrize(("module", "folder", "drop"), [
    ("reproduce", None, None), ("reproduce", "data", "fig5.parquet"),
    ("beyond", None, None), ("beyond", "beyond_data", "gym.parquet"),
    ("peers", None, None), ("peers", "peers_data", "curves.parquet")])
def test_render_with_an_input_missing_writes_nothing_and_names_it(module, folder, drop, tmp_path, capsys):
    """--render with no data (or one file of it gone) is one line naming the file and the fix,
    exit 2, before any figure or text is rewritten (it crashed with a traceback, fig5.parquet
    after fig3b-fig4b were rewritten)."""
    import importlib
    import shutil

    from pipeline.paths import PROJECT_ROOT

    reports = tmp_path / "reports"
    reports.mkdir()
    if folder:
        shutil.copytree(PROJECT_ROOT / "reports" / folder, reports / folder)
        (reports / folder / drop).unlink()
        if module == "beyond":
            shutil.copy(PROJECT_ROOT / "reports" / "limits.json", reports / "limits.json")
    before = {p: p.stat().st_mtime_ns for p in reports.rglob("*")}
    main = importlib.import_module(f"pipeline.report.{module}").main
    assert main(["--render", "--out", str(tmp_path)]) == 2
    err = capsys.readouterr().err.strip()
    missing = drop or ("rows.json" if module != "reproduce" else "runs.json")
    assert err.startswith("error: cannot render: ") and "\n" not in err and f"{missing} is missing" in err
    assert "fix: " in err and f"python -m pipeline.report.{module} --out {tmp_path}" in err
    assert {p: p.stat().st_mtime_ns for p in reports.rglob("*")} == before  # nothing written


# ---------------------------------------------------------------------------------------------
# The readings study, the paired statistics, Fig. 4(b)'s noise.on curves
# ---------------------------------------------------------------------------------------------


def test_the_readings_study_contains_our_own_reading(reports):
    """The cell (integral with the torque term, wrapped t_up, our starts, the eval horizon) is
    the fig3 run's own evaluation, trial by trial, though computed by another stage."""
    rd = pl.read_parquet(reports / "data" / "readings.parquet")
    fig3 = pl.read_parquet(reports / "data" / "fig3.parquet").sort("trial")
    duration = float(TINY.overrides.pendulum[-1].split("=")[1])
    ours = rd.filter((pl.col("starts") == "paper") & (pl.col("horizon") == duration)
                     & (pl.col("cost_reading") == "integral") & pl.col("action_term")
                     & (pl.col("t_up_angle") == "wrapped")).sort("trial")
    assert ours["trial"].to_list() == fig3["trial"].to_list()
    assert np.allclose(ours["cost"].to_numpy(), fig3["cost"].to_numpy(), rtol=0, atol=1e-12)
    assert np.allclose(ours["t_up"].to_numpy(), fig3["t_up"].to_numpy(), rtol=0, atol=1e-12)
    # every cell of the spec's grid, for every trial
    spec = TINY.readings
    n_cells = (len(spec.starts) * len(spec.horizons) * len(spec.cost) * len(spec.action_term)
               * len(spec.t_up_angle))
    assert len(rd) == n_cells * TINY.trials
    table = pl.read_csv(reports / "readings.csv")
    assert len(table) == n_cells
    # the raw t_up never exceeds the wrapped one (raw upright is a subset of wrapped upright)
    wide = rd.pivot(on="t_up_angle", index=["trial", "starts", "horizon", "cost_reading", "action_term"],
                    values="t_up")
    assert (wide["raw"] <= wide["wrapped"] + 1e-12).all()


def test_evaluation_only_sensitivity_runs_share_the_policies(reports):
    """t_up on the raw angle: the same fits (same data), so the cost is the same in every trial."""
    base = pl.read_parquet(reports / "data" / "fig3.parquet").sort("trial")
    raw = pl.read_parquet(reports / "data" / "sens_pendulum_t_up_raw.parquet").sort("trial")
    assert np.array_equal(base["cost"].to_numpy(), raw["cost"].to_numpy())
    assert np.array_equal(base["n_models"].to_numpy(), raw["n_models"].to_numpy())
    assert (raw["t_up"].to_numpy() <= base["t_up"].to_numpy() + 1e-12).all()


def test_sensitivity_paired_differences_are_those_of_the_trials(reports):
    sens = pl.read_csv(reports / "sensitivity.csv")
    for r in sens.iter_rows(named=True):
        base = pl.read_parquet(reports / "data" / f"{'fig3' if r['task'] == 'pendulum' else 'table1'}.parquet")
        if r["task"] != "pendulum":
            base = base.filter(pl.col("label") == r["label"])
        var = pl.read_parquet(reports / "data" / f"{r['run']}.parquet").filter(pl.col("label") == r["label"])
        j = base.select("trial", "cost", "success" if r["task"] != "pendulum" else "t_up").join(
            var.select("trial", "cost", "success" if r["task"] != "pendulum" else "t_up"), on="trial", suffix="_v")
        assert r["pairs"] == len(j) == TINY.trials
        assert _close(r["d_cost_mean"], float((j["cost_v"] - j["cost"]).mean()))
        assert r["d_cost_lo"] <= r["d_cost_mean"] <= r["d_cost_hi"]
        if r["task"] != "pendulum":
            b, v = j["success"].to_numpy() >= 0.5, j["success_v"].to_numpy() >= 0.5
            assert r["discordant_base_only"] == int((b & ~v).sum())
            assert r["discordant_variant_only"] == int((~b & v).sum())
            assert _close(r["d_success_pct"], 100.0 * (v.mean() - b.mean()))


def test_fig4b_has_a_curve_per_noise_target(reports):
    runs = json.loads((reports / "data" / "runs.json").read_text())["runs"]
    swept = [r for r in runs if r["sweep_key"] == "noise.level"]
    assert {R.noise_on(r) for r in swept} == {"y+j", "y", "j"}
    for r in swept:  # every curve on the same (tiny) grid
        assert sorted(x["x"] for x in swept if R.noise_on(x) == R.noise_on(r)) == sorted(
            float(v) for v in TINY.grids.fig4_noise)


def test_noise_on_one_target_is_that_part_of_the_noise_on_both():
    import sims
    from pipeline.data.noise import add_noise

    tr = sims.babble(sims.make_system("pendulum"), np.random.default_rng(0), 2, 50)
    both = add_noise(tr, 0.1, np.random.default_rng(1))
    y = add_noise(tr, 0.1, np.random.default_rng(1), ["y"])
    j = add_noise(tr, 0.1, np.random.default_rng(1), ["j"])
    assert np.array_equal(y.observation, both.observation) and np.array_equal(y.cost, tr.cost)
    assert np.array_equal(j.cost, both.cost) and np.array_equal(j.observation, tr.observation)
    assert not np.array_equal(both.cost, tr.cost)
    with pytest.raises(ValueError, match="noise on must be"):
        add_noise(tr, 0.1, np.random.default_rng(1), ["u"])


def test_a_budget_keeps_what_the_experiment_itself_changes():
    """The tiny budget's doors override model.max_iter=2 beat sens_doors_iter1's own
    model.max_iter=1 (the command line wins), so both arms ran 2 iterations; now the budget
    leaves alone the keys an experiment changes, and keeps the others."""
    from pipeline import config

    runs = {r.name: r for r in R.plan_runs(TINY, ())}
    budget = [str(o) for o in TINY.overrides.doors]
    assert "model.max_iter=2" in budget
    for name, max_iter in (("sens_doors_iter1", 1), ("table1", 2)):
        pairs = config.expand_tasks(config.compose(list(runs[name].overrides)))
        assert {int(c.model.max_iter) for _, c in pairs} == {max_iter}, name
        n_steps = next(int(o.split("=")[1]) for o in budget if o.startswith("data.n_steps="))
        assert {int(c.data.n_steps) for _, c in pairs} == {n_steps}, name  # the budget's other overrides stay
