"""pipeline.summary on per-trial frames a pipeline run does not write: non-finite values, a
success without a value, no trials."""

import math

import polars as pl
import pytest

from pipeline.report.stats import t_interval
from pipeline.summary import format_summary, mean_sd, summarise

BASE = {"label": ["door_pull"] * 3, "trial": [0, 1, 2], "n_models": [2, 2, 3], "n_iter": [20] * 3,
        "converged": [False] * 3}


@pytest.mark.parametrize("bad", [float("nan"), float("inf")])
def test_a_non_finite_value_is_not_left_out_of_the_mean(bad):
    """A NaN or infinite trial was dropped silently: "3 trials, cost -2.00 ± 1.41" over two."""
    mean, sd = mean_sd([-1.0, bad, -3.0])
    assert math.isnan(mean) and math.isnan(sd)
    assert all(math.isnan(v) for v in t_interval([-1.0, bad, -3.0]))
    frame = pl.DataFrame({**BASE, "cost": [-1.0, bad, -3.0], "success": [1.0, 0.0, 1.0],
                          "open_time": [0.8, float("nan"), 1.0]})
    s = summarise("door_pull", "door_pull", frame)
    assert math.isnan(s["cost_mean"]) and s["open_time_mean"] == pytest.approx(0.9)  # of the successes


def test_none_means_not_applicable_and_one_value_has_no_spread():
    assert mean_sd([None, 2.0, None, 4.0]) == (3.0, pytest.approx(math.sqrt(2)))
    assert mean_sd([5.0]) == (5.0, 0.0) and mean_sd([None]) == (None, None)


@pytest.mark.parametrize("success", [[True, None, True], [1.0, None, 1.0], [1.0, float("nan"), 1.0]])
def test_a_trial_without_a_success_value_is_an_error_not_a_failure(success):
    frame = pl.DataFrame({**BASE, "cost": [-1.0, -2.0, -3.0], "success": success, "open_time": [0.8, 0.9, 1.0]},
                         strict=False)
    with pytest.raises(ValueError, match=r"trials \[1\] have no success value"):
        summarise("door_pull", "door_pull", frame)


def test_boolean_success_and_no_trials():
    frame = pl.DataFrame({**BASE, "cost": [-1.0, -2.0, -3.0], "success": [True, False, True],
                          "open_time": [0.8, float("nan"), 1.0]})
    assert summarise("door_pull", "door_pull", frame)["success_rate"] == pytest.approx(2 / 3)
    empty = frame.clear()
    s = summarise("door_pull", "door_pull", empty)
    assert s["trials"] == 0 and s["success_rate"] is None and s["cost_mean"] is None
    assert any("success   n/a %" in line for line in format_summary({**s, "n_samples": 3000}))
