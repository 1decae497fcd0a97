"""The paper's hexagon experiment (Section 4): the phase outcomes the paper describes."""

import numpy as np
import pytest

from prioqp_jax.paper.hexagon import HEXAGON_GOALS, HexagonSettings, run_hexagon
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


@pytest.mark.slow
def test_hexagon_phase_outcomes_analytic(analytic_run):
    check_phases(analytic_run)


@pytest.mark.slow
def test_the_scenario_file_reproduces_the_published_phase_outcomes(analytic_run):
    """`prioqp hexagon` runs prioqp_jax/paper/hexagon.toml; its outcomes are the README's
    table (the paper's experiment as it ran before it became a file), to three decimals."""
    published = [(2.903, [0.002, 0.001, 0.001]), (0.016, [1.973, 1.378, 1.269]),
                 (0.017, [0.013, 2.894, 2.787])]
    for phase, (edge, goals) in zip(analytic_run["phases"], published, strict=True):
        assert abs(phase["worst_edge_error"] - edge) <= 5e-4, phase
        np.testing.assert_allclose(phase["goal_distance"], goals, atol=5e-4)


@pytest.mark.slow
def test_hexagon_result_has_the_documented_keys(analytic_run):
    r = analytic_run
    T = len(r["t"])
    assert np.asarray(r["positions"]).shape == (T, 6, 2)
    assert np.asarray(r["J"]).shape == (T, 4)
    assert np.asarray(r["goals"]).shape == (3, 2)
    assert np.asarray(r["W"]).shape == (6, 6)
    assert r["switch_times"] == [15.0, 30.0]
    assert r["t"][0] == 0.0 and abs(r["t"][-1] - 45.0) < 1e-9


# --------------------------------------------------------------------------- phase ends


@pytest.fixture(scope="module")
def coarse_runs():
    """The analytic experiment at dt = 0.1 (switches at steps 150 and 300), four ways (two
    compiled rollouts: frames every 3 and every 150 steps)."""
    return {every: run_hexagon(HexagonSettings(value_functions="analytic", dt=0.1,
                                               record_every=every))
            for every in (3, 9, 150, 450)}


@pytest.mark.parametrize("every, divisor", [(9, 3), (450, 150)])
@pytest.mark.slow
def test_phase_outcomes_are_the_states_at_the_switch_steps(coarse_runs, every, divisor):
    # record_every = 9 or 450 does not divide the switch steps 150 and 300; the outcomes
    # must still be those at steps 150, 300, 450, i.e. those of a run whose recorded
    # frames include those steps (record_every = 3 or 150)
    exact, r = coarse_runs[divisor]["phases"], coarse_runs[every]["phases"]
    assert [p["t"] for p in r] == [15.0, 30.0, 45.0]
    for p, q in zip(r, exact, strict=True):
        np.testing.assert_allclose(p["goal_distance"], q["goal_distance"], rtol=1e-12)
        np.testing.assert_allclose(p["worst_edge_error"], q["worst_edge_error"], rtol=1e-12)
    # the goal robots are near their goals at the end of phase 1 (0.120, 0.098, 0.114)
    assert max(exact[0]["goal_distance"]) < 0.13
    # the recorded frames are still one every record_every steps
    t = np.asarray(coarse_runs[every]["t"])
    assert len(t) == 450 // every + 1
    np.testing.assert_allclose(np.diff(t), 0.1 * every, rtol=1e-9)


def test_a_record_every_that_divides_the_switches_is_used_as_it_is():
    assert HexagonSettings(dt=1e-3, record_every=50).switch_record_every == 50
    assert HexagonSettings(dt=0.1, record_every=50).switch_record_every == 50
    assert HexagonSettings(dt=0.1, record_every=9).switch_record_every == 3
    assert HexagonSettings(dt=0.1, record_every=450).switch_record_every == 150


@pytest.mark.parametrize("dt", [0.09, 0.045, 0.0225])
def test_dt_must_put_the_switch_times_on_steps(dt):
    # each divides 45 s into whole steps but not 15 s: the switch would fall between steps
    assert abs(round(45 / dt) * dt - 45) < 1e-9
    with pytest.raises(ValueError, match="dt=.*switch times"):
        HexagonSettings(dt=dt)
