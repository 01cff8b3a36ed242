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


def test_problems_solved_together_get_the_bytes_of_their_own_solve():
    from baselines.dp import solve_together

    door = sims.make_system("door_push_obstacle")
    alone = [coarse_dp(door), coarse_dp(door, door_success_terminal_cost(door))]
    b = door.bounds
    axes = [Axis.linear(b.q_min, b.q_max, 31), Axis.linear(-5.0, 5.0, 31), Axis.discrete([0.0, 1.0])]
    together = solve_together([FiniteHorizonDP(door, 600, axes, box_actions(door.u_min, door.u_max, 5), hold=4,
                                               terminal_cost=t) for t in (None, door_success_terminal_cost(door))])
    for one, other in zip(alone, together, strict=True):
        np.testing.assert_array_equal(one.V_, other.V_)
        np.testing.assert_array_equal(one.policy_index_, other.policy_index_)
    assert not np.array_equal(together[0].V_, together[1].V_)  # two problems, not one twice
    with pytest.raises(ValueError, match="differ only in terminal_cost"):
        solve_together([FiniteHorizonDP(door, 600, axes, box_actions(door.u_min, door.u_max, 5), hold=h)
                        for h in (4, 2)])


def test_limits_together_are_the_limits_one_by_one():
    from baselines.dp import limits_together

    times = ("wall_time_s", "solve_time_s", "rollout_time_s")

    def untimed(doc):
        if isinstance(doc, dict):
            return {k: untimed(v) for k, v in doc.items() if k not in times}
        return [untimed(v) for v in doc] if isinstance(doc, list) else doc

    both = limits_together("door_pull", [True, False], refine=False)
    for r, got in zip((True, False), both, strict=True):
        assert untimed(got) == untimed(limit_metrics("door_pull", refine=False, require_success=r))
    assert both[0]["require_success"] and not both[1]["require_success"]


def test_the_limit_stage_batch_writes_the_bytes_of_the_stage(tmp_path):
    from pipeline.report import baseline_stages as B

    params = [{"task": "door_push", "arguments": {"refine": False, "require_success": r}} for r in (False, True)]
    assert B._limit_batch_key(params[0]) == B._limit_batch_key(params[1])
    assert B._limit_batch_key(params[0]) != B._limit_batch_key({"task": "door_push", "arguments": {"refine": True}})
    for i, (p, write) in enumerate(zip(params, B.dp_limit_batch(params, [{}, {}]), strict=True)):
        (tmp_path / f"b{i}").mkdir()
        (tmp_path / f"s{i}").mkdir()
        write(tmp_path / f"b{i}")
        B.dp_limit(p, {}, tmp_path / f"s{i}")
        assert (tmp_path / f"b{i}" / B.RESULT).read_bytes() == (tmp_path / f"s{i}" / B.RESULT).read_bytes()
