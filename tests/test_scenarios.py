"""The paper's hexagon experiment (Section 4): the phase outcomes the paper describes."""

import numpy as np
import pytest

from prioqp_jax.scenarios import HEXAGON_GOALS, HexagonSettings, run_hexagon
from prioqp_jax.tasks import hexagon_weights


def conflicts_with_two_goals():
    """No two goals sit at the distance the hexagon prescribes between their robots."""
    W = hexagon_weights()
    return all(
        abs(np.linalg.norm(HEXAGON_GOALS[i] - HEXAGON_GOALS[j]) - W[i, j]) > 0.5
        for i in range(3) for j in range(i + 1, 3)
    )


@pytest.fixture(scope="module")
def analytic_run():
    return run_hexagon(HexagonSettings(value_functions="analytic"))


def check_phases(result):
    p1, p2, p3 = result["phases"]
    # Phase 1 (T2, T3, T4 above T1): goal robots at their goals, formation broken.
    assert max(p1["goal_distance"]) <= 0.05, p1
    assert p1["worst_edge_error"] >= 0.3, p1
    # Phase 2 (T1 above the goals): formed, and some goal robot kept away from its goal.
    assert p2["worst_edge_error"] <= 0.05, p2
    assert max(p2["goal_distance"]) >= 0.3, p2
    # Phase 3 (T1 above T2 above T3, T4): formed with robot 1 at goal 1.
    assert p3["worst_edge_error"] <= 0.05, p3
    assert p3["goal_distance"][0] <= 0.05, p3
    assert max(p3["goal_distance"][1:]) >= 0.3, p3
    assert result["failed_steps"] == 0


def test_goals_conflict_as_the_paper_requires():
    assert conflicts_with_two_goals()


def test_hexagon_phase_outcomes_analytic(analytic_run):
    check_phases(analytic_run)


def test_hexagon_result_has_the_documented_keys(analytic_run):
    r = analytic_run
    T = len(r["t"])
    assert np.asarray(r["positions"]).shape == (T, 6, 2)
    assert np.asarray(r["J"]).shape == (T, 4)
    assert np.asarray(r["goals"]).shape == (3, 2)
    assert np.asarray(r["W"]).shape == (6, 6)
    assert r["switch_times"] == [15.0, 30.0]
    assert r["t"][0] == 0.0 and abs(r["t"][-1] - 45.0) < 1e-9
