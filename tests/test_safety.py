"""Hard CBF rows: hand-derived rows, exact QP solutions, and zero violations in closed loop."""

import jax.numpy as jnp
import numpy as np
import pytest
import quadprog
from hand_reference import qp_rows_with_bounds

from prioqp_jax.controller import ControllerConfig, build_qp, prioritized_control
from prioqp_jax.dynamics import single_integrator_team, unicycle_team
from prioqp_jax.paper.hexagon import (
    HexagonSettings,
    hexagon_tasks,
    random_hexagon_teams,
    run_hexagon,
)
from prioqp_jax.priority import make_schedule, priority_matrix
from prioqp_jax.safety import (
    ArenaCBF,
    HardConstraints,
    InputBox,
    PairwiseCBF,
    min_pair_distance,
    safety_constraints,
)
from prioqp_jax.simulate import Scenario, SimConfig, simulate, simulate_batch
from prioqp_jax.tasks import go_to_goal_task


def test_pairwise_rows_match_the_hand_formula():
    # h_ij = |p_i - p_j|^2 - r^2, dh/dt = 2 (p_i - p_j)'(u_i - u_j): row -dh/du u <= gamma h
    rng = np.random.default_rng(0)
    p = rng.normal(size=(4, 2))
    cbf = PairwiseCBF(4, radius=0.3, gamma=2.0)
    rows = cbf.rows(single_integrator_team(4), jnp.asarray(p.reshape(-1)))
    k = 0
    for i in range(4):
        for j in range(i + 1, 4):
            d = p[i] - p[j]
            a = np.zeros(8)
            a[2 * i : 2 * i + 2] = -2 * d
            a[2 * j : 2 * j + 2] = 2 * d
            np.testing.assert_allclose(rows.a[k], a, atol=1e-12)
            np.testing.assert_allclose(rows.b[k], 2.0 * (d @ d - 0.09), rtol=1e-12)
            k += 1
    assert k == rows.a.shape[0] == 6


def test_arena_and_unicycle_rows_match_the_hand_formula():
    # unicycle virtual point p_i' = v_i e(theta_i) + ell w_i e_perp(theta_i)
    N, ell = 2, 0.1
    dyn = unicycle_team(N, ell, scaled_turn_rate=False)  # physical inputs [v, w]
    x = jnp.asarray([0.2, -0.4, 1.0, 0.5, 0.3, -1.2])
    th = np.asarray(x[4:])
    p = np.asarray(x[:4]).reshape(2, 2)
    e = np.stack([np.cos(th), np.sin(th)], 1)
    ep = np.stack([-np.sin(th), np.cos(th)], 1)
    rows = PairwiseCBF(N, 0.5, gamma=3.0).rows(dyn, x)
    d = p[0] - p[1]
    # dh/dt = 2 d'(p_0' - p_1') in u = [v_0, v_1, w_0, w_1]
    a = -2 * np.array([d @ e[0], -d @ e[1], ell * d @ ep[0], -ell * d @ ep[1]])
    np.testing.assert_allclose(rows.a[0], a, atol=1e-12)
    np.testing.assert_allclose(rows.b[0], 3.0 * (d @ d - 0.25), rtol=1e-12)
    box = ArenaCBF(N, (-1.0, -1.0), (2.0, 1.0), gamma=1.0).rows(single_integrator_team(N),
                                                                x[:4])
    # h = p - lo (rows -u <= h) then hi - p (rows u <= h)
    np.testing.assert_allclose(box.a, np.concatenate([-np.eye(4), np.eye(4)]), atol=1e-12)
    lo, hi = np.array([-1.0, -1.0] * 2), np.array([2.0, 1.0] * 2)
    np.testing.assert_allclose(box.b, np.concatenate([x[:4] - lo, hi - x[:4]]), rtol=1e-12)


@pytest.mark.slow
def test_controller_with_hard_rows_solves_the_qp_and_keeps_them():
    safety = safety_constraints(6, radius=0.8, arena=((-2.5, -2.5), (2.5, 2.5)), gamma=1.0)
    config = ControllerConfig(single_integrator_team(6), speed_limit=0.5, rate_limit=0.5,
                              safety=safety)
    tasks = hexagon_tasks()
    K = priority_matrix([[1, 2, 3], [0]], 4, 1e-3)
    rng = np.random.default_rng(1)
    active, tried = 0, 0
    while tried < 6:
        x = rng.uniform(-2, 2, 12)
        if min_pair_distance(x.reshape(6, 2)) <= 0.8:
            continue  # the CBF rows are for safe states (h >= 0): there u = 0 is feasible
        tried += 1
        x = jnp.asarray(x)
        out = prioritized_control(config, x, tasks, K, 10.0)
        qp, _ = build_qp(config, x, tasks, K, 10.0)
        G, h = qp_rows_with_bounds(qp)
        z = quadprog.solve_qp(np.diag(np.asarray(qp.P)), np.zeros(G.shape[1]), -G.T, -h, 0)[0]
        np.testing.assert_allclose(np.concatenate([out.u, out.delta]), z, atol=1e-7)
        hard = safety.rows(config.dynamics, x)
        slack = np.asarray(hard.b) - np.asarray(hard.a) @ np.asarray(out.u)
        assert slack.min() >= -1e-9  # no task slack can relax a hard row
        active += int(np.sum(slack < 1e-7))
    assert active > 0  # the rows did bind somewhere, so the check above means something


def test_bad_safety_arguments_raise():
    with pytest.raises(ValueError, match="radius"):
        PairwiseCBF(3, radius=-1.0)
    with pytest.raises(ValueError, match="lower < upper"):
        ArenaCBF(2, (0.0, 0.0), (0.0, 1.0))
    with pytest.raises(ValueError, match="bounds"):
        InputBox((1.0, 0.0))
    with pytest.raises(ValueError, match="rows"):
        HardConstraints((object(),))
    with pytest.raises(ValueError, match="safety"):
        ControllerConfig(single_integrator_team(2), safety="yes")
    with pytest.raises(ValueError, match="safety_radius"):
        HexagonSettings(safety_radius=2.0)


def _swap_scenario(radius):
    """Two robots swapping places head-on (goals on the line through them)."""
    tasks = (go_to_goal_task(0, jnp.asarray([1.0, 0.0]), 2),
             go_to_goal_task(1, jnp.asarray([-1.0, 0.0]), 2))
    safety = None if radius is None else safety_constraints(2, radius=radius, gamma=5.0)
    cfg = SimConfig(ControllerConfig(single_integrator_team(2), speed_limit=0.5,
                                     rate_limit=0.5, safety=safety),
                    dt=0.02, num_steps=300, record_every=1)
    sc = Scenario(x0=jnp.asarray([-1.0, 0.0, 1.0, 0.001]), tasks=tasks,
                  schedule=make_schedule([(0.0, [[0, 1]])], 2, 1e-3, dtype=jnp.float64),
                  kappa=jnp.asarray(10.0))
    return sc, cfg


@pytest.mark.slow
def test_head_on_swap_never_violates_the_radius():
    r = 0.4
    sc, cfg = _swap_scenario(None)
    free = simulate(sc, cfg)
    assert min_pair_distance(np.asarray(free.x).reshape(-1, 2, 2)).min() < r  # would collide
    sc, cfg = _swap_scenario(r)
    safe = simulate(sc, cfg)
    d = min_pair_distance(np.asarray(safe.x).reshape(-1, 2, 2))
    assert d.min() >= r - 1e-9, d.min()
    assert int(safe.failed_steps) == 0


def monte_carlo_config(radius, num_steps):
    safety = safety_constraints(6, radius=radius, arena=((-2.5, -2.5), (2.5, 2.5)), gamma=5.0)
    return SimConfig(ControllerConfig(single_integrator_team(6), speed_limit=0.5,
                                      rate_limit=0.5, safety=safety),
                     dt=0.01, num_steps=num_steps, record_every=1)


@pytest.mark.slow
def test_monte_carlo_batch_has_zero_violations():
    r = 0.3
    traj = simulate_batch(random_hexagon_teams(48, seed=0, min_separation=1.5 * r),
                          monte_carlo_config(r, 120))
    pos = np.asarray(traj.x).reshape(48, -1, 6, 2)
    d = min_pair_distance(pos)  # (teams, steps + 1): every step checked
    assert d.min() >= r - 1e-9, d.min()
    assert np.abs(pos).max() <= 2.5 + 1e-9  # arena
    assert (d.min(axis=1) < 1.1 * r).sum() >= 1  # some teams were pushed onto the boundary
    assert int(np.sum(traj.failed_steps)) == 0


@pytest.mark.slow
def test_hexagon_with_safety_radius_keeps_phases_and_distance():
    from test_paper_hexagon import check_phases

    r = 0.3
    res = run_hexagon(HexagonSettings(value_functions="analytic", safety_radius=r))
    assert res["steps_checked"] == 45001  # every step of the 45 s run
    assert res["min_pair_distance"] >= r - 1e-9
    check_phases(res)
