import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hand_reference import formation_energy_and_gradient

from prioqp_jax.tasks import (
    formation_energy,
    formation_task,
    go_to_goal_task,
    hexagon_weights,
    worst_edge_error,
)


def hexagon_positions(side=1.0, center=(0.0, 0.0), angle=0.0):
    a = angle + np.arange(6) * np.pi / 3
    return np.stack([np.cos(a), np.sin(a)], 1) * side + np.asarray(center)


def test_hexagon_weights_match_a_regular_hexagon():
    W = hexagon_weights()
    assert np.allclose(W, W.T)
    assert int((W > 0).sum()) // 2 == 10  # 6 sides, 3 long diagonals, 1 short diagonal
    p = hexagon_positions(center=(2.0, -1.0), angle=0.4)
    assert worst_edge_error(p, W) < 1e-12
    assert formation_energy(jnp.asarray(p.reshape(-1)), W) < 1e-20


def test_formation_energy_gradient_matches_hand_derivation():
    rng = np.random.default_rng(0)
    W = hexagon_weights()
    x = rng.normal(size=12)
    E, grad = formation_energy_and_gradient(x, W)
    task = formation_task(W)
    np.testing.assert_allclose(task.value(jnp.asarray(x)), E, rtol=1e-12)
    np.testing.assert_allclose(jax.grad(task.value)(jnp.asarray(x)), grad.reshape(-1), rtol=1e-10)
    np.testing.assert_allclose(task.state_cost(jnp.asarray(x)), E, rtol=1e-12)


def test_go_to_goal_is_lifted_to_the_team_state():
    x = jnp.asarray(np.random.default_rng(1).normal(size=12))
    goal = jnp.array([0.5, -0.25])
    task = go_to_goal_task(2, goal, num_robots=6)
    e = np.asarray(x[4:6] - goal)
    np.testing.assert_allclose(task.value(x), e @ e, rtol=1e-12)
    grad = np.zeros(12)
    grad[4:6] = 2 * e
    np.testing.assert_allclose(jax.grad(task.value)(x), grad, rtol=1e-12)


def test_moving_a_goal_does_not_recompile():
    f = jax.jit(lambda task, x: task.value(x))
    x = jnp.zeros(12)
    a = f(go_to_goal_task(0, [1.0, 0.0], 6), x)
    b = f(go_to_goal_task(0, [0.0, 2.0], 6), x)
    assert (float(a), float(b)) == (1.0, 4.0)
    assert f._cache_size() == 1


@pytest.mark.parametrize(
    "make, match",
    [
        (lambda: go_to_goal_task(6, [0.0, 0.0], 6), "robot must be"),
        (lambda: go_to_goal_task(0, [0.0, 0.0, 1.0], 6), "goal must have shape"),
        (lambda: formation_task(np.ones((2, 3))), "square"),
        (lambda: formation_task(np.array([[0, 1.0], [2.0, 0]])), "symmetric"),
        # before: silently truncated, or TypeErrors / ValueErrors from int() or jnp.asarray
        (lambda: go_to_goal_task(1.5, [0.0, 0.0], 6), "robot must be an integer"),
        (lambda: go_to_goal_task(None, [0.0, 0.0], 6), "robot must be an integer"),
        (lambda: go_to_goal_task("a", [0.0, 0.0], 6), "robot must be an integer"),
        (lambda: go_to_goal_task(-1, [0.0, 0.0], 6), r"robot must be in \[0, 6\)"),
        (lambda: go_to_goal_task(0, [0.0, 0.0], "x"), "num_robots must be an integer"),
        (lambda: go_to_goal_task(0, "ab", 6), "goal must be a numeric"),
        (lambda: go_to_goal_task(0, [np.nan, 0.0], 6), "goal must be finite"),
        (lambda: go_to_goal_task(0, [0.0, 0.0], 6, robot_dim=0), "robot_dim must be >= 1"),
        (lambda: formation_task("abc"), "W must be a numeric"),
        (lambda: formation_task(np.ones(6)), "square"),
        (lambda: formation_task(hexagon_weights(), robot_dim=0), "robot_dim must be >= 1"),
        (lambda: formation_task(hexagon_weights(), state_cost_weight=-1.0),
         "state_cost_weight"),
    ],
)
def test_bad_task_arguments_raise(make, match):
    with pytest.raises(ValueError, match=match):
        make()
