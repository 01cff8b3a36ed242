"""The targets that docs/beyond.md says best_pendulum and best_doors meet, checked on the full
budget (20 trials, the paper's data). Slow (about a minute cold each): run on purpose with

    .venv/bin/python -m pytest -m slow

These fits converge (best_pendulum) or stop after one iteration (best_doors), so their numbers
do not depend on the CPU's floating-point kernels (docs/reports.md)."""

import warnings

import pytest

pytestmark = pytest.mark.slow


def _run(tmp_path, *overrides):
    from pipeline import config
    from pipeline.experiment import run_experiment

    cfg = config.compose([*overrides, f"paths.out={tmp_path}"])
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        return run_experiment(cfg, run_dir=None).trials


@pytest.mark.parametrize("seed", [0, 1])
def test_best_pendulum_meets_the_t_up_and_convergence_targets(tmp_path, seed):
    t = _run(tmp_path, "+experiment=best_pendulum", f"seed={seed}")
    assert t.height == 20
    assert t["t_up"].mean() >= 8.0
    assert t["converged"].sum() >= 19
    assert t["cost"].median() <= -7.5  # the median trial meets the cost target; the mean does not


def test_best_doors_opens_the_swing_door_with_7x_data_every_time(tmp_path):
    t = _run(tmp_path, "+experiment=best_doors")
    rates = {lab: t.filter(t["label"] == lab)["success"].mean() for lab in t["label"].unique()}
    assert rates["door_swing_extra"] == 1.0
    assert min(rates.values()) >= 0.5
