"""Monte-Carlo study: stack enumeration, team sampling, K J by hand, CLI output."""

import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from prioqp_jax import cli
from prioqp_jax.paper.hexagon import hexagon_tasks
from prioqp_jax.paper.montecarlo import (
    MonteCarloSettings,
    build_scenarios,
    draw_teams,
    ordered_partitions,
    stack_tables,
)
from prioqp_jax.priority import priority_matrix


def test_ordered_partitions_count_and_uniqueness():
    stacks = ordered_partitions()
    # Fubini number a(4) = 75 ordered set partitions, minus the single level.
    assert len(stacks) == 74 and len(set(stacks)) == 74
    for st in stacks:
        assert sorted(i for lv in st for i in lv) == [0, 1, 2, 3] and len(st) >= 2
    assert len(ordered_partitions(3)) == 12  # a(3) = 13 minus one


def test_stack_tables_match_priority_matrix():
    stacks = ordered_partitions()
    upper, lower = stack_tables(stacks)
    for k in (0, 17, 73):
        K = 0.05 * lower[k] - upper[k]
        want = priority_matrix(stacks[k], 4, 0.05)
        np.testing.assert_allclose(K[: want.shape[0]], want)
        assert not np.any(K[want.shape[0]:])


def test_realizable_goals_sit_on_a_hexagon():
    s = MonteCarloSettings(teams=50, value_functions="analytic")
    g = draw_teams(s, jax.random.PRNGKey(0))["goals"]
    d = lambda i, j: np.linalg.norm(g[:, i] - g[:, j], axis=-1)  # noqa: E731
    np.testing.assert_allclose(d(0, 1), 1.0, atol=1e-12)
    np.testing.assert_allclose(d(1, 2), 1.0, atol=1e-12)
    np.testing.assert_allclose(d(0, 2), np.sqrt(3.0), atol=1e-12)
    u = draw_teams(MonteCarloSettings(teams=50, mode="unrealizable"), jax.random.PRNGKey(0))
    assert np.abs(np.linalg.norm(u["goals"][:, 0] - u["goals"][:, 1], axis=-1) - 1).min() > 0


@pytest.mark.slow
def test_cli_writes_study_and_kj_matches_hand(tmp_path):
    rc = cli.main(["montecarlo", "--teams", "6", "--dt", "0.1", "--steps", "30", "--chunk", "4",
                   "--out", str(tmp_path), "--no-progress", "--seed", "2"])
    assert rc == 0
    r = json.loads((tmp_path / "montecarlo.json").read_text())
    assert (tmp_path / "montecarlo_hist.png").stat().st_size > 1000
    for key in ("initial_KJ_norm", "final_KJ_norm", "converged_fraction", "tolerance",
                "failed_steps", "wall_s", "compile_s"):
        assert key in r
    assert r["failed_steps"] == 0
    assert len(r["final_KJ_norm"]) == 6
    # Oracle: ||K J(x0)|| from the tasks' value functions and priority_matrix directly.
    # Why teams did not converge: every non-converged team in exactly one class
    nc = r["not_converged"]
    assert sum(nc.values()) == sum(not c for c in r["converged"])
    moving = [v > 1e-3 for v in r["final_speed"]]
    active = [not v for v in r["task_row_inactive_at_T"]]
    assert r["teams_with_all_task_rows_active"] == sum(active)
    assert nc["still moving at T"] == sum(
        m and a and not c for m, a, c in zip(moving, active, r["converged"], strict=True))
    s = MonteCarloSettings(teams=6, dt=0.1, num_steps=30, seed=2)
    draw = draw_teams(s, jax.random.PRNGKey(2))
    stacks = ordered_partitions()
    for n in (0, 5):
        tasks = hexagon_tasks(draw["goals"][n], "learned")
        J = np.array([float(t.value(jnp.asarray(draw["x0"][n]))) for t in tasks])
        K = priority_matrix(stacks[draw["stack"][n]], 4, float(draw["l"][n]))
        assert r["initial_KJ_norm"][n] == pytest.approx(np.linalg.norm(K @ J), rel=1e-9)
    # The closed loop reduced ||K J|| for every team (Proposition 1's direction).
    assert all(b < a for a, b in zip(r["initial_KJ_norm"], r["final_KJ_norm"], strict=True))
    # Teams beyond the batch were padded and dropped: 6 teams from chunks of 4.
    assert len(r["stack"]) == 6 and r["stack"][0] == [list(v) for v in stacks[draw["stack"][0]]]


def test_build_scenarios_batches_team_data():
    s = MonteCarloSettings(teams=3, value_functions="analytic")
    draw = draw_teams(s, jax.random.PRNGKey(0))
    scen = build_scenarios(draw, s, np.array([2, 0]))
    np.testing.assert_array_equal(np.asarray(scen.x0[0]), draw["x0"][2])
    np.testing.assert_array_equal(np.asarray(scen.tasks[3].params["goal"][1]),
                                  draw["goals"][0][2])
    assert scen.schedule.upper.shape == (2, 1, 4, 4)


def test_qp_tolerance_setting():
    assert MonteCarloSettings().solver_tol is None  # the solver's default
    assert MonteCarloSettings(qp_tol=1e-9).solver_tol == 1e-9
    opts = dict(MonteCarloSettings(qp_tol=1e-8).sim_config().controller.solver_options)
    assert opts == {"tol": 1e-8}
    for bad in (2.0, 0.5, 1e-7):  # (1e-7: below 10 float32 ulps)
        with pytest.raises(ValueError, match="qp_tol"):
            MonteCarloSettings(qp_tol=bad, dtype="float32")


@pytest.mark.parametrize("argv", [["--teams", "0"], ["--tolerance", "2"], ["--mode", "x"],
                                  ["--qp-tol", "0"]])
def test_cli_bad_args_exit_2(argv, tmp_path, capsys):
    with pytest.raises(SystemExit) as e:
        cli.main(["montecarlo", "--out", str(tmp_path), *argv])
    assert e.value.code == 2
    assert capsys.readouterr().err.count("\n") == 1


def test_teams_that_do_not_converge_are_classified():
    from prioqp_jax.paper.montecarlo import classify_teams

    converged = np.array([1, 0, 0, 0, 1, 0], bool)
    moving = np.array([0, 1, 0, 1, 1, 0], bool)
    inactive = np.array([0, 0, 1, 1, 0, 0], bool)
    c = classify_teams(converged, moving, inactive)
    assert c["not_converged"] == {"a task constraint inactive at T": 2,
                                  "still moving at T": 1, "at rest away from N(K)": 1}
    assert c["teams_with_all_task_rows_active"] == 4
    assert c["converged_fraction_with_all_task_rows_active"] == 0.5  # teams 0 and 4 of 0,1,4,5
