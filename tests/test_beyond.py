"""Beyond the paper: the LWLSPI switches, the global LSPI baseline, the best_* experiments.

Identities, not stored numbers: damping=0 and the other defaults are Algorithm 1 bit for bit;
"converged" refers to the undamped update; global LSPI recovers the Riccati gain on a
linear-quadratic problem; every switch is validated; the best_* experiments compose.
"""

import warnings

import numpy as np
import polars as pl
import pytest
from helpers import make_model, pendulum_data
from scipy.linalg import solve_discrete_are

from baselines.global_lspi import GlobalLSPI, u_quadratic
from lwlspi import LWLSPI, NotFittedError
from lwlspi.model import _holdout_mask


def make(**kw):
    return make_model(**{"max_iter": 6, **kw})


@pytest.fixture(scope="module")
def data():
    return pendulum_data(np.random.default_rng(5))


def fit(data, **kw):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        return make(**kw).fit(*data)


# ---- defaults are the paper's algorithm ------------------------------------------------


def test_defaults_equal_literal_bit_for_bit(data):
    literal = fit(data)
    explicit = fit(data, damping=0.0, select_iterate="last", obs_scale=None, evaluation="local")
    np.testing.assert_array_equal(literal.theta_, explicit.theta_)
    for a, b in zip(literal.history_, explicit.history_, strict=True):
        np.testing.assert_array_equal(a["theta"], b["theta"])
        assert a["relative_change"] == b["relative_change"]
    y = data[0][:50]
    np.testing.assert_array_equal(literal.policy(y), explicit.policy(y))
    assert literal.selected_iteration_ == literal.n_iter_


# ---- damping ---------------------------------------------------------------------------


def test_damping_averages_and_convergence_uses_the_undamped_update(data):
    d = 0.6
    m = fit(data, damping=d, max_iter=5)
    lit = fit(data, max_iter=1)
    # iteration 1 evaluates pi_0 either way: no average yet
    np.testing.assert_array_equal(m.history_[0]["theta"], lit.history_[0]["theta"])
    # recompute the undamped LSTD solution of iteration 2 by fitting with an initial policy equal
    # to the greedy policy of bar theta_1: then bar theta_2 = (1-d) theta_2 + d bar theta_1
    pi1 = m.policy_at(1)
    step = fit(data, initial_policy=pi1, max_iter=1)
    theta2 = step.history_[0]["theta"]
    bar1 = m.history_[0]["theta"]
    np.testing.assert_allclose(m.history_[1]["theta"], (1 - d) * theta2 + d * bar1, rtol=1e-10, atol=1e-12)
    # relative_change is that of the undamped update against the policy's parameters
    rel = np.max(np.linalg.norm(theta2 - bar1, axis=1) / np.linalg.norm(bar1, axis=1))
    assert m.history_[1]["relative_change"] == pytest.approx(rel, rel=1e-8)


def test_damped_fit_converges_only_when_undamped_update_is_small(data):
    m = fit(data, damping=0.5, max_iter=40, tol=1e-3)
    rc = [h["relative_change"] for h in m.history_]
    assert m.converged_ == (rc[-1] < 1e-3)
    assert all(r >= 1e-3 for r in rc[:-1])


# ---- iterate selection -----------------------------------------------------------------


def test_select_train_keeps_the_iterate_with_the_smallest_residual(data):
    m = fit(data, select_iterate="train")
    res = [h["bellman_residual"] for h in m.history_]
    assert m.selected_iteration_ == int(np.argmin(res)) + 1
    np.testing.assert_array_equal(m.theta_, m.history_[m.selected_iteration_ - 1]["theta"])
    y = data[0][:20]
    np.testing.assert_array_equal(m.policy(y), m.policy_at(m.selected_iteration_)(y))
    # the iteration itself is unchanged: same iterates as the literal fit
    lit = fit(data)
    for a, b in zip(lit.history_, m.history_, strict=True):
        np.testing.assert_array_equal(a["theta"], b["theta"])


def test_select_heldout_equals_a_fit_without_the_heldout_rows(data):
    y, u, y_next, j = data
    m = fit(data, select_iterate="heldout", holdout_fraction=0.25)
    mask = _holdout_mask(len(j), 0.25)
    assert 0 < mask.sum() < len(j)
    sub = fit((y[~mask], u[~mask], y_next[~mask], j[~mask]))
    np.testing.assert_allclose(sub.history_[0]["theta"], m.history_[0]["theta"], rtol=1e-6, atol=1e-8)
    assert 1 <= m.selected_iteration_ <= m.n_iter_


def test_selection_survives_save_and_load(data, tmp_path):
    m = fit(data, select_iterate="train", obs_scale="std", sigma2=0.3)
    m.save(tmp_path / "m.npz")
    back = LWLSPI.load(tmp_path / "m.npz")
    assert back.selected_iteration_ == m.selected_iteration_
    y = data[0][:30]
    np.testing.assert_array_equal(back.policy(y), m.policy(y))


# ---- observation scaling ---------------------------------------------------------------


def test_obs_scale_std_is_a_per_dimension_width(data):
    """Standardising y with a scalar sigma2 equals the raw fit with sigma2_r = sigma2 * Var(y_r)."""
    y, u, y_next, j = data
    scaled = fit(data, obs_scale="std", sigma2=0.3, max_iter=1)
    mu, sd = y.mean(0), y.std(0)
    z = ((y - mu) / sd, u, (y_next - mu) / sd, j)
    by_hand = fit(z, sigma2=0.3, max_iter=1)
    np.testing.assert_allclose(scaled.theta_, by_hand.theta_, rtol=1e-9, atol=1e-9)
    np.testing.assert_allclose(scaled.policy(y[:40]), by_hand.policy(z[0][:40]), atol=1e-9)


# ---- blended evaluation ----------------------------------------------------------------


def test_blended_first_iteration_regresses_the_cost_and_fixed_point_holds(data):
    y, u, y_next, j = data
    m = fit(data, evaluation="blended", max_iter=400, tol=1e-8, sigma2=1.0, w_min=0.2)
    lit = fit(data, gamma=1e-12, max_iter=1, sigma2=1.0, w_min=0.2)  # gamma ~ 0: theta_1 fits j
    np.testing.assert_allclose(m.history_[0]["theta"], lit.history_[0]["theta"], rtol=1e-6, atol=1e-8)
    assert m.converged_
    # at the fixed point the local regressions reproduce themselves: one more sweep changes nothing
    again = fit(data, evaluation="blended", max_iter=m.n_iter_ + 1, tol=0.0, sigma2=1.0, w_min=0.2)
    np.testing.assert_allclose(again.history_[-1]["theta"], m.theta_, rtol=1e-5, atol=1e-6)


# ---- validation ------------------------------------------------------------------------


@pytest.mark.parametrize("kw, text", [
    ({"damping": 1.0}, "damping"), ({"damping": -0.1}, "damping"),
    ({"select_iterate": "best"}, "select_iterate"), ({"holdout_fraction": 0.0}, "holdout_fraction"),
    ({"holdout_fraction": 0.7}, "holdout_fraction"), ({"obs_scale": "minmax"}, "obs_scale"),
    ({"evaluation": "global"}, "evaluation"),
])
def test_switches_are_validated(data, kw, text):
    with pytest.raises(ValueError, match=text):
        make(**kw).fit(*data)


def test_global_lspi_is_validated_and_checks_fitted(data):
    with pytest.raises(ValueError, match="gamma"):
        GlobalLSPI(gamma=1.0).fit(*data)
    with pytest.raises(ValueError, match="poly_degree"):
        GlobalLSPI(poly_degree=3).fit(*data)
    with pytest.raises(NotFittedError):
        GlobalLSPI().policy(np.zeros((1, 2)))


# ---- global LSPI -----------------------------------------------------------------------


def test_global_lspi_recovers_the_riccati_gain():
    rng = np.random.default_rng(0)
    gamma, dt = 0.95, 0.05
    A = np.array([[1.0, dt], [0.0, 1.0]])
    B = np.array([[0.5 * dt**2], [dt]])
    Qc, Rc = dt * np.diag([1.0, 0.1]), np.array([[0.1 * dt]])
    x = rng.uniform(-1, 1, (600, 2))
    u = rng.uniform(-5, 5, (600, 1))
    xn = x @ A.T + u @ B.T
    j = np.einsum("ni,ij,nj->n", x, Qc, x) + np.einsum("ni,ij,nj->n", u, Rc, u)
    m = GlobalLSPI(gamma=gamma, u_min=-1e3, u_max=1e3, n_centres=0, poly_degree=2, max_iter=30, tol=1e-8)
    m.fit(x, u, xn, j)
    P = solve_discrete_are(np.sqrt(gamma) * A, np.sqrt(gamma) * B, Qc, Rc)
    K = gamma * np.linalg.solve(Rc + gamma * B.T @ P @ B, B.T @ P @ A)
    xs = rng.uniform(-0.5, 0.5, (50, 2))
    np.testing.assert_allclose(m.policy(xs), -xs @ K.T, rtol=1e-5, atol=1e-6)
    assert m.converged_


def test_global_lspi_policy_is_the_box_minimiser_of_its_q(data):
    m = GlobalLSPI(gamma=0.8, u_min=-5, u_max=5, n_centres=5, max_iter=3).fit(*data)
    y = data[0][:40]
    pi = m.policy(y)
    assert np.all((pi >= -5) & (pi <= 5))
    grid = np.linspace(-5, 5, 401)[:, None]
    for n in range(0, 40, 8):
        q = m.q_value(np.repeat(y[n : n + 1], 401, 0), grid)
        assert m.q_value(y[n : n + 1], pi[n : n + 1])[0] <= q.min() + 1e-9 * max(1.0, abs(q.min()))


def test_u_quadratic_layout():
    u = np.array([[2.0, 3.0]])
    np.testing.assert_array_equal(u_quadratic(u), [[1.0, 2.0, 3.0, 4.0, 6.0, 9.0]])


# ---- experiments compose ---------------------------------------------------------------


@pytest.mark.parametrize("name", ["best_pendulum", "best_doors"])
def test_best_experiments_compose_into_the_model_they_name(name):
    from pipeline import config
    from pipeline.params import SWITCHES, make_model, model_params, plain

    pairs = config.check(config.compose([f"+experiment={name}"]))
    for _, cfg in pairs:
        model = make_model(model_params(cfg, 0.025), (np.array([-1.0]), np.array([1.0])))
        got = model.get_params()
        for switch in SWITCHES:  # every typed config switch reaches LWLSPI as it is
            assert got[switch] == plain(cfg.model[switch]), switch
    if name == "best_pendulum":
        (label, cfg), = pairs
        assert label == "pendulum" and cfg.task.params.sensor == "cos_sin"
        assert model.evaluation == "blended" and model.obs_scale == "std" and model.sigma2 == [0.08, 0.08, 0.03]
    else:
        assert [p[0] for p in pairs] == ["door_pull", "door_push", "door_pull_closer", "door_push_obstacle",
                                         "door_swing", "door_swing_extra"]
        assert all(cfg.data.hold == 20 and cfg.model.max_iter == 1 for _, cfg in pairs)


@pytest.mark.parametrize(("name", "tiny"), [
    ("best_pendulum", ["data.n_episodes=3", "model.max_iter=5", "eval.duration=1.0"]),
    ("best_doors", ["data.n_steps=200", "data.n_episodes=2", "model.max_iter=3", "eval.duration=0.5"]),
])
def test_best_experiments_run_end_to_end(name, tiny, tmp_path):
    """A tiny budget of each best_* experiment through the pipeline: every task fits and is
    evaluated, and the fitted model carries the experiment's switches."""
    from pipeline import config
    from pipeline.experiment import run_experiment
    from pipeline.stages import POLICY

    cfg = config.compose([f"+experiment={name}", "trials=1", f"paths.out={tmp_path}", *tiny])
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        res = run_experiment(cfg, run_dir=None)
    labels = res.trials["label"].to_list()
    assert len(labels) == (1 if name == "best_pendulum" else 6)
    assert res.trials["cost"].is_finite().all()
    fitted = LWLSPI.load(res.tasks[0].file(0, "fit", POLICY))
    if name == "best_pendulum":  # the per-dimension sigma2 reaches the model: 3 observation dims
        assert fitted.sigma2 == [0.08, 0.08, 0.03] and fitted.centres_.shape[1] == 3
        assert fitted.evaluation == "blended" and fitted.obs_scale == "std"
    else:
        assert fitted.max_iter == 3 and fitted.n_iter_ <= 3


def test_gym_check_uses_the_best_pendulum_switches(tmp_path):
    from pipeline import config
    from pipeline.params import model_params
    from pipeline.report.beyond import plan_nodes
    from pipeline.report.reproduce import load_spec

    spec = load_spec("beyond_tiny")
    nodes = plan_nodes(spec, (f"paths.out={tmp_path}",))
    best = config.check(config.compose(["+experiment=best_pendulum"]))[0][1]
    for n in nodes["gym"]["best"]:
        assert n.params["model"] == model_params(best, float(spec.gym.dt))
        assert n.params["model"]["gamma_sample"] == best.model.gamma  # gamma per sample (no period)
    assert len(nodes["limits"]) == len(spec.limits) and len(nodes["global"]) == spec.trials


@pytest.fixture(scope="module")
def tiny_beyond(tmp_path_factory):
    from pipeline.report.beyond import beyond

    out = tmp_path_factory.mktemp("beyond")
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        return beyond(out, "beyond_tiny")


def _digests(folder):
    import hashlib

    return {p.relative_to(folder).as_posix(): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(folder.rglob("*")) if p.is_file() and p.name != "timing.json"}


def _timed_keys(doc) -> set[str]:
    """Keys anywhere in a JSON document that hold a measured time (wall, CPU, solve, rollout)."""
    import re

    if isinstance(doc, dict):
        return {k for k in doc if re.search(r"(_time_s|_seconds|^seconds)$", k)} | set().union(
            *(_timed_keys(v) for v in doc.values()))
    if isinstance(doc, list):
        return set().union(*(_timed_keys(v) for v in doc))
    return set()


def test_tiny_beyond_writes_every_row_and_the_summaries(tiny_beyond):
    import json

    md = (tiny_beyond / "beyond.md").read_text()
    rows = json.loads((tiny_beyond / "beyond_data" / "rows.json").read_text())
    for v in rows["variants"]["pendulum"]:
        assert f"| {v['name']} |" in md
    for v in rows["variants"]["doors"]:
        assert f"| door_pull | {v['name']} |" in md
    assert "| global LSPI |" in md and "Pendulum-v1" in md
    limits = json.loads((tiny_beyond / "limits.json").read_text())["tasks"]
    assert set(limits) == {"door_pull", "door_pull+success"}
    pend = json.loads((tiny_beyond / "best_pendulum_summary.json").read_text())
    doors = json.loads((tiny_beyond / "best_doors_summary.json").read_text())
    # measured times live in timing.json only (rollout_time_s leaked into limits.json and the summaries)
    for doc in (limits, pend, doors):
        assert not _timed_keys(doc), _timed_keys(doc)
    assert pend["experiment"] == "best_pendulum" and len(pend["tasks"]) == 1 and "paper" in pend["tasks"][0]
    assert pend["tasks"][0]["limit"] is None  # no pendulum limit in this budget: said, not invented
    by_label = {t["label"]: t for t in doors["tasks"]}
    assert len(by_label) == 6 and by_label["door_pull"]["limit"] == limits["door_pull"]
    for ext in ("png", "pdf"):
        assert (tiny_beyond / f"beyond.{ext}").stat().st_size > 1000


def test_tiny_beyond_renders_from_its_data_and_reruns_from_the_cache(tiny_beyond, tmp_path):
    import json
    import shutil

    from pipeline.report.beyond import beyond, render

    copy = tmp_path / "reports"
    shutil.copytree(tiny_beyond / "beyond_data", copy / "beyond_data")
    shutil.copy(tiny_beyond / "limits.json", copy / "limits.json")
    render(copy)
    before = _digests(tiny_beyond)
    assert {k: v for k, v in _digests(copy).items()} == {k: v for k, v in before.items() if k in _digests(copy)}
    again = beyond(tiny_beyond.parent, "beyond_tiny")
    assert _digests(again) == before
    timing = json.loads((again / "timing.json").read_text())["reproduce_beyond"]
    assert timing["stages_computed"] == 0 and timing["stages_cached"] > 0


def test_one_trial_has_no_sd_and_no_interval():
    from pipeline.report.beyond import _ci, _ms

    assert _ms([0.09]) == "0.09 ± –" and _ci([0.11], [0.09]) == "+0.02 [–, –]"
    assert _ms([1.0, 3.0]) == "2.00 ± 1.41" and "nan" not in _ci([1.0, 2.0], [0.0, 0.5])


def test_one_trial_renders_no_nan_in_the_targets_table(tiny_beyond, tmp_path):
    """The targets table's s.d. of t_up was std(ddof=1) of one value: "nan" and numpy warnings."""
    import shutil

    from pipeline.report.beyond import render

    copy = tmp_path / "reports"
    shutil.copytree(tiny_beyond / "beyond_data", copy / "beyond_data")
    shutil.copy(tiny_beyond / "limits.json", copy / "limits.json")
    for f in (copy / "beyond_data").glob("*.parquet"):
        frame = pl.read_parquet(f)
        if "trial" in frame.columns:
            frame.filter(pl.col("trial") == frame["trial"].min()).write_parquet(f)
    with warnings.catch_warnings():
        warnings.simplefilter("error", RuntimeWarning)
        render(copy)
    text = (copy / "beyond.md").read_text()
    targets = text[text.index("Targets for best"):text.index("## Doors")]
    assert "nan" not in targets and "| – |" in targets, targets
