"""The CLF-QP controller: rows against hand-derived gradients, QP against a reference."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import quadprog
from hand_reference import formation_energy_and_gradient, qp_rows_with_bounds

from prioqp_jax.controller import ControllerConfig, build_qp, prioritized_control, task_rows
from prioqp_jax.dynamics import double_integrator, single_integrator_team
from prioqp_jax.priority import priority_matrix
from prioqp_jax.tasks import Task, formation_task, go_to_goal_task, hexagon_weights

GOALS = np.array([[-2.0, -1.0], [0.5, 2.0], [2.5, -0.5]])


def hexagon_tasks():
    W = hexagon_weights()
    return (formation_task(W),) + tuple(go_to_goal_task(j, GOALS[j], 6) for j in range(3))


def hand_gradients(x):
    """dJ/dx of [E, ||x_1 - g_1||^2, ||x_2 - g_2||^2, ||x_3 - g_3||^2] written out by hand."""
    p = x.reshape(6, 2)
    E, gE = formation_energy_and_gradient(x, hexagon_weights())
    grads, values = [gE], [E]
    for j in range(3):
        g = np.zeros(12)
        g[2 * j : 2 * j + 2] = 2 * (p[j] - GOALS[j])
        grads.append(g)
        values.append(np.sum((p[j] - GOALS[j]) ** 2))
    return np.array(values), np.array(grads)


@pytest.mark.parametrize("normalize", [True, False])
def test_rows_match_hand_derived_gradients(normalize):
    x = np.random.default_rng(0).normal(size=12)
    config = ControllerConfig(single_integrator_team(6), normalize_rows=normalize)
    rows = task_rows(config, jnp.asarray(x), hexagon_tasks())
    values, grads = hand_gradients(x)
    # f0 = 0, f1 = I:  L_f0 J = 0, L_f1 J = grad J, sigma = sqrt(q) ||grad J||, q = J here.
    sigma = np.sqrt(values) * np.linalg.norm(grads, axis=1)
    lam = np.linalg.norm(grads, axis=1) if normalize else np.ones(4)
    np.testing.assert_allclose(rows.values, values, rtol=1e-12)
    np.testing.assert_allclose(rows.grads, grads, rtol=1e-10, atol=1e-12)
    np.testing.assert_allclose(rows.sigma, sigma, rtol=1e-10)
    np.testing.assert_allclose(rows.a, grads / lam[:, None], rtol=1e-10, atol=1e-12)
    np.testing.assert_allclose(rows.b, -sigma / lam, rtol=1e-10)


def test_rows_with_drift_double_integrator():
    # V = x'Px: L_f0 V = 2 x'P A x, L_f1 V = 2 x'P B, sigma = sqrt(L_f0^2 + q |L_f1|^2).
    P = np.array([[np.sqrt(3.0), 1.0], [1.0, np.sqrt(3.0)]])
    task = Task(value_fn=lambda p, x: x @ p @ x, state_cost_fn=lambda p, x: x @ x,
                params=jnp.asarray(P))
    x = np.array([0.7, -0.3])
    A = np.array([[0.0, 1.0], [0.0, 0.0]])
    B = np.array([[0.0], [1.0]])
    lf0 = 2 * x @ P @ A @ x
    lf1 = 2 * x @ P @ B
    sigma = np.sqrt(lf0**2 + (x @ x) * lf1 @ lf1)
    config = ControllerConfig(double_integrator(), normalize_rows=False)
    rows = task_rows(config, jnp.asarray(x), (task,))
    np.testing.assert_allclose(rows.a[0], lf1, rtol=1e-12)
    np.testing.assert_allclose(rows.b[0], -(lf0 + sigma), rtol=1e-12)


def quadprog_solve(P, G, h):
    """min 1/2 z'diag(P)z s.t. G z <= h with quadprog (C <= 0 form: C'z >= b)."""
    sol = quadprog.solve_qp(np.diag(P), np.zeros(len(P)), -G.T, -h, 0)
    return sol[0]


# (with a speed limit: the full suite; test_qp_honest checks limited controls in the edit loop)
@pytest.mark.parametrize("speed_limit", [None, pytest.param(0.5, marks=pytest.mark.slow)])
@pytest.mark.parametrize("levels", [[[1, 2, 3], [0]], [[0], [1, 2, 3]], [[0], [1], [2, 3]]])
def test_control_solves_the_qp(levels, speed_limit):
    rng = np.random.default_rng(3)
    config = ControllerConfig(single_integrator_team(6), speed_limit=speed_limit)
    tasks = hexagon_tasks()
    K = priority_matrix(levels, 4, 1e-2)
    for _ in range(5):
        x = jnp.asarray(rng.uniform(-2, 2, size=12))
        out = prioritized_control(config, x, tasks, K, 10.0)
        qp, _ = build_qp(config, x, tasks, K, 10.0)
        z = quadprog_solve(np.asarray(qp.P), *qp_rows_with_bounds(qp))
        assert int(out.status) == 0
        # the speed limit is a bound of the QP's variables, not rows
        assert qp.G.shape[0] == 4 + K.shape[0]
        assert (qp.lb is None) == (speed_limit is None)
        np.testing.assert_allclose(np.concatenate([out.u, out.delta]), z,
                                   atol=1e-7 * max(1.0, np.abs(z).max()))
        # the priorities hold at the solution
        assert np.all(np.asarray(K) @ np.asarray(out.delta) >= -1e-8 * np.abs(z).max())
        if speed_limit is not None:
            assert np.abs(np.asarray(out.u)).max() <= speed_limit * (1 + 1e-7)


def test_priority_picks_the_winner():
    """A conflict of two goal tasks for one robot: the higher one gets its rate."""
    g_a, g_b = np.array([1.0, 0.0]), np.array([-1.0, 0.0])
    tasks = (go_to_goal_task(0, g_a, 1), go_to_goal_task(0, g_b, 1))
    config = ControllerConfig(single_integrator_team(1))
    x = jnp.zeros(2)
    for top, goal in [(0, g_a), (1, g_b)]:
        K = priority_matrix([[top], [1 - top]], 2, 1e-3)
        out = prioritized_control(config, x, tasks, K, 10.0)
        # the winner's row n'u <= -|e| holds almost exactly: u points to its goal at rate 1
        assert np.dot(np.asarray(out.u), goal) > 0.99
        assert out.delta[top] <= 1e-3 * out.delta[1 - top] + 1e-9


def test_task_mask_removes_a_task():
    tasks = hexagon_tasks()
    config = ControllerConfig(single_integrator_team(6))
    x = jnp.asarray(np.random.default_rng(4).uniform(-2, 2, 12))
    K = jnp.zeros((1, 4))
    out = prioritized_control(config, x, tasks, K, 10.0, task_mask=jnp.array([0.0, 1, 1, 1]))
    # only the goal robots move: the formation row is gone
    np.testing.assert_allclose(out.u[6:], 0.0, atol=1e-9)
    assert np.linalg.norm(out.u[:6]) > 0.1


@pytest.mark.slow
def test_loop_vmap_and_jit_agree():
    rng = np.random.default_rng(5)
    config = ControllerConfig(single_integrator_team(6), speed_limit=0.5, rate_limit=0.5)
    tasks = hexagon_tasks()
    K = jnp.asarray(priority_matrix([[0], [1], [2, 3]], 4, 1e-3))
    xs = jnp.asarray(rng.uniform(-2, 2, size=(8, 12)))
    kappas = jnp.asarray(rng.uniform(1, 100, size=8))

    def f(x, kappa):
        out = prioritized_control(config, x, tasks, K, kappa)
        return jnp.where(out.status == 0, out.u, jnp.nan)  # an unsolved step fails below

    loop = np.stack([np.asarray(f(x, k)) for x, k in zip(xs, kappas, strict=True)])
    vm = np.asarray(jax.vmap(f)(xs, kappas))
    jt = np.asarray(jax.jit(jax.vmap(f))(xs, kappas))
    np.testing.assert_allclose(vm, loop, atol=1e-9)
    np.testing.assert_allclose(jt, loop, atol=1e-9)


@pytest.mark.parametrize(
    "kwargs, match",
    [(dict(dynamics="si"), "ControlAffine"), (dict(speed_limit=-1.0), "speed_limit")],
)
def test_bad_config_raises(kwargs, match):
    base = dict(dynamics=single_integrator_team(2))
    base.update(kwargs)
    with pytest.raises(ValueError, match=match):
        ControllerConfig(**base)


CONFIG6 = ControllerConfig(single_integrator_team(6), speed_limit=0.5)
X6 = np.random.default_rng(5).uniform(-2, 2, 12)
K4 = priority_matrix([[0], [1, 2, 3]], 4, 1e-3)


def _wrong_w_tasks():
    W5 = np.ones((5, 5)) - np.eye(5)  # a 5-robot formation in a 6-robot team
    return (formation_task(W5),) + hexagon_tasks()[1:]


def _robot_beyond_team():
    return hexagon_tasks()[:3] + (go_to_goal_task(6, [0.0, 0.0], 8),)  # robot 7 of 6


_BAD_ARGUMENTS = [
    ({"x": X6[:10]}, r"x must have shape \(n,\) = \(12,\)"),
    ({"x": X6[:, None]}, r"x must have shape"),
    ({"x": np.arange(12)}, "x must be a floating-point state.*int64"),
    ({"x": jnp.arange(12, dtype=jnp.int32)}, "x must be a floating-point state.*int32"),
    ({"tasks": ()}, "tasks must be a non-empty sequence"),
    ({"tasks": "formation"}, "tasks must be a non-empty sequence"),
    ({"task_mask": jnp.ones(3)}, r"task_mask must have shape \(M,\) = \(4,\)"),
    ({"tasks": "wrong W"}, r"tasks\[0\] \('formation'\) cannot be evaluated"),
    ({"tasks": "robot 6"}, r"tasks\[3\] \('goal7'\) cannot be evaluated"),
    ({"K": jnp.ones((3, 5))}, r"K must have shape \(R, M\) with M = 4"),
    ({"K": jnp.ones(4)}, r"K must have shape \(R, M\)"),
    ({"kappa": jnp.ones(2)}, "kappa must be a scalar"),
]


@pytest.mark.parametrize("fn, change, match", [
    (fn, change, match) for fn in ("prioritized_control", "build_qp", "task_rows")
    for change, match in _BAD_ARGUMENTS
    if not (fn == "task_rows" and ("K" in change or "kappa" in change))  # it takes neither
])
def test_bad_arguments_raise_value_errors_naming_them(fn, change, match):
    """Before: TypeErrors from deep inside (concatenate, broadcasting, grad of an int)."""
    args = {"config": CONFIG6, "x": jnp.asarray(X6), "tasks": hexagon_tasks(), "K": K4,
            "kappa": 10.0, "task_mask": None}
    named = {"wrong W": _wrong_w_tasks, "robot 6": _robot_beyond_team}
    if isinstance(change.get("tasks"), str) and change["tasks"] in named:
        change = {**change, "tasks": named[change["tasks"]]()}
    args.update(change)
    if fn == "task_rows":
        del args["K"], args["kappa"]
    f = {"prioritized_control": prioritized_control, "build_qp": build_qp,
         "task_rows": task_rows}[fn]
    with pytest.raises(ValueError, match=match):
        f(**args)


def test_shape_checks_also_hold_under_jit():
    f = jax.jit(lambda x: prioritized_control(CONFIG6, x, hexagon_tasks(), K4, 10.0).u)
    with pytest.raises(ValueError, match="x must have shape"):
        f(jnp.zeros(10))
    assert np.all(np.isfinite(f(jnp.asarray(X6))))
