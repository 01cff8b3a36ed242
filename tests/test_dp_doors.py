"""The DP limit on the doors of Sec. IV-B (coarse grids; properties, not stored numbers)."""

from __future__ import annotations

import numpy as np
import pytest

from baselines.dp import (
    TASKS,
    Axis,
    FiniteHorizonDP,
    box_actions,
    door_success_terminal_cost,
    limit_metrics,
)

sims = pytest.importorskip("sims")


def coarse_dp(system, terminal_cost=None, discount=1.0):
    b = system.bounds
    axes = [Axis.linear(b.q_min, b.q_max, 31), Axis.linear(-5.0, 5.0, 31)]
    if system.n_state == 3:
        axes.append(Axis.discrete([0.0, 1.0]))
    return FiniteHorizonDP(system, 600, axes, box_actions(system.u_min, system.u_max, 5),
                           hold=4, discount=discount, terminal_cost=terminal_cost).solve()


@pytest.mark.parametrize("name", ["door_pull", "door_push_obstacle"])
def test_success_terminal_cost_opens_and_stops_the_door(name):
    door = sims.make_system(name)
    free = coarse_dp(door)
    constrained = coarse_dp(door, door_success_terminal_cost(door))
    # V_T >= 0 and a monotone backup: asking for more can only cost more, node by node.
    assert np.all(constrained.V_[0] >= free.V_[0] - 1e-12)
    m = sims.metrics(door, constrained.rollout(door.test_starts()))
    assert m["success"].all()
    assert m["cost"][0] < -2.0  # far below the closed door's 0
    if door.n_state == 3:  # the obstacle door goes through the jam
        assert constrained.rollout(door.test_starts()).state[0, -1, 2] == 1.0


def test_limit_metrics_reports_history_and_door_metrics():
    r = limit_metrics("door_push", refine=False, require_success=True)
    assert r["success_rate"] == 1.0 and r["open_time_mean"] > 0
    assert r["grid"] == [51, 51] and r["n_actions"] == 121
    assert len(r["history"]) == 1 and not r["converged"]
    # the grid covers the run: no speed reached the clamped edge of the grid
    assert r["max_abs_state"][1] < 0.9 * r["axes"][1]["hi"]


def test_every_door_level_builds_a_grid_over_its_hinge_range():
    for name, task in TASKS.items():
        if not name.startswith("door"):
            continue
        door = sims.make_system(name)
        axes, actions, hold = task.levels(door, 0)
        assert len(axes) == door.n_state
        assert axes[0].lo == door.bounds.q_min and axes[0].hi == door.bounds.q_max
        assert 600 % hold == 0
        # the box corners are in the action set
        for corner in [(-25, -25), (-25, 25), (25, -25), (25, 25)]:
            assert np.any(np.all(actions == corner, axis=1))
