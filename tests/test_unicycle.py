"""Unicycles through virtual points: kinematics by hand, task rows, and the hexagon phases."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from prioqp_jax.controller import ControllerConfig, task_rows
from prioqp_jax.dynamics import UnicycleTeam, unicycle_team
from prioqp_jax.paper.hexagon import HexagonSettings, run_hexagon
from prioqp_jax.priority import make_schedule
from prioqp_jax.safety import safety_constraints
from prioqp_jax.simulate import Scenario, SimConfig, simulate
from prioqp_jax.tasks import formation_task, go_to_goal_task, hexagon_weights, on_positions


def test_virtual_point_velocity_is_the_unicycle_kinematics():
    # p = c + ell e(theta) with c' = v e(theta), theta' = w: differentiate the map by jvp
    N, ell = 3, 0.1
    dyn = unicycle_team(N, ell)
    rng = np.random.default_rng(0)
    c, th = rng.normal(size=(N, 2)), rng.uniform(-np.pi, np.pi, N)
    v, w = rng.normal(size=N), rng.normal(size=N)
    cdot = v[:, None] * np.stack([np.cos(th), np.sin(th)], 1)

    def to_state(c, th):
        return dyn.state_from_centers(c, th)

    x, xdot = jax.jvp(to_state, (jnp.asarray(c), jnp.asarray(th)),
                      (jnp.asarray(cdot), jnp.asarray(w)))
    for scaled, u in [(True, np.concatenate([v, ell * w])), (False, np.concatenate([v, w]))]:
        d = unicycle_team(N, ell, scaled_turn_rate=scaled)
        u = jnp.asarray(u)
        np.testing.assert_allclose(d.velocity(x, u), xdot, atol=1e-12)
        np.testing.assert_allclose(d.input_matrix(x) @ u, xdot, atol=1e-12)
        np.testing.assert_allclose(d.wheel_commands(u)[1], w, atol=1e-12)
    np.testing.assert_allclose(dyn.centers(x), c, atol=1e-12)
    assert dyn.input_matrix(x).shape == (3 * N, 2 * N) and dyn.driftless


# (the full suite; the unicycle controller in the edit loop:
# test_single_unicycle_reaches_its_goal_within_bounds)
@pytest.mark.slow
def test_unicycle_qp_is_the_single_integrator_qp_rotated():
    # u = [v, ell w]: p_i' = R(theta_i) u_i, so (no speed box) the points move exactly as the
    # single integrators' controller commands
    from prioqp_jax.controller import prioritized_control
    from prioqp_jax.dynamics import single_integrator_team
    from prioqp_jax.paper.hexagon import hexagon_tasks
    from prioqp_jax.priority import priority_matrix

    rng = np.random.default_rng(1)
    p, th = rng.uniform(-2, 2, 12), rng.uniform(-np.pi, np.pi, 6)
    K = priority_matrix([[0], [1], [2, 3]], 4, 1e-3)
    control = jax.jit(prioritized_control, static_argnums=0)
    si = control(ControllerConfig(single_integrator_team(6), rate_limit=0.5),
                 jnp.asarray(p), hexagon_tasks(), K, 10.0)
    dyn = unicycle_team(6, 0.1)
    x = jnp.asarray(np.concatenate([p, th]))
    tasks = tuple(on_positions(t, 12) for t in hexagon_tasks())
    uni = control(ControllerConfig(dyn, rate_limit=0.5), x, tasks, K, 10.0)
    np.testing.assert_allclose(dyn.velocity(x, uni.u)[:12], si.u, atol=1e-8)
    np.testing.assert_allclose(uni.delta, si.delta, atol=1e-8)


def test_task_rows_on_virtual_points_match_the_hand_gradient():
    N, ell = 2, 0.2
    dyn = unicycle_team(N, ell)
    goal = np.array([1.0, -0.5])
    task = on_positions(go_to_goal_task(1, jnp.asarray(goal), N), 2 * N)
    x = jnp.asarray([0.0, 0.0, 0.3, 0.4, 0.1, 2.0])
    rows = task_rows(ControllerConfig(dyn, normalize_rows=False), x, (task,))
    e = np.asarray(x[2:4]) - goal
    th = float(x[5])
    # J = |p_1 - g|^2: dJ/du = 2 e' [e(th) | e_perp(th)] in robot 1's (v_1, ell w_1)
    lf1 = np.zeros(4)
    lf1[1] = 2 * e @ [np.cos(th), np.sin(th)]
    lf1[3] = 2 * e @ [-np.sin(th), np.cos(th)]
    np.testing.assert_allclose(rows.a[0], lf1, atol=1e-12)
    np.testing.assert_allclose(rows.b[0], -np.sqrt(e @ e) * np.linalg.norm(lf1), rtol=1e-10)
    np.testing.assert_allclose(rows.grads[0][4:], 0.0)  # headings do not enter the task


def test_single_unicycle_reaches_its_goal_within_bounds():
    dyn = unicycle_team(1, 0.1)
    goal = jnp.asarray([1.0, 1.0])
    task = on_positions(go_to_goal_task(0, goal, 1), 2)
    v_max, w_max = 0.5, 5.0  # input block 2 is ell omega: bound ell w_max = 0.5
    bounds = safety_constraints(1, input_bounds=(v_max, 0.1 * w_max))
    cfg = SimConfig(ControllerConfig(dyn, rate_limit=0.5, safety=bounds),
                    dt=0.01, num_steps=1000, record_every=10)
    # facing away from the goal: it must turn around
    sc = Scenario(x0=jnp.asarray([0.0, 0.0, -2.5]), tasks=(task,),
                  schedule=make_schedule([(0.0, [[0]])], 1, 1e-3, dtype=jnp.float64),
                  kappa=jnp.asarray(10.0))
    traj = simulate(sc, cfg)
    v, w = dyn.wheel_commands(np.asarray(traj.u))
    assert np.linalg.norm(np.asarray(traj.x[-1, :2]) - np.asarray(goal)) <= 0.05
    assert np.abs(v).max() <= v_max + 1e-9 and np.abs(w).max() <= w_max + 1e-9
    assert abs(float(traj.x[-1, 2]) - float(traj.x[0, 2])) > 1.0  # it did turn
    assert int(traj.failed_steps) == 0


def test_bad_unicycle_arguments_raise():
    with pytest.raises(ValueError, match="ell"):
        UnicycleTeam(3, ell=0.0)
    with pytest.raises(ValueError, match="robot"):
        HexagonSettings(robot="quadrotor")


def test_formation_task_on_positions_ignores_headings():
    W = hexagon_weights()
    t = on_positions(formation_task(W), 12)
    x = jnp.asarray(np.random.default_rng(2).normal(size=18))
    assert float(t.value(x)) == pytest.approx(float(formation_task(W).value(x[:12])))


@pytest.mark.slow
def test_hexagon_unicycle_phase_outcomes():
    from test_paper_hexagon import check_phases

    res = run_hexagon(HexagonSettings(value_functions="analytic", robot="unicycle"))
    check_phases(res)  # measured on the virtual points, the tasks' outputs
    assert np.asarray(res["centers"]).shape == np.asarray(res["positions"]).shape
