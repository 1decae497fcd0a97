"""Learned tasks as CLFs: zero at the goal, positive elsewhere, gradients (finite
differences, directions, invariances), oracle values, the Must-show double-integrator bar,
and no recompilation when a goal moves."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from prioqp_jax.learning.learned_tasks import (
    learned_double_integrator_task,
    learned_formation_task,
    learned_go_to_goal_task,
    load_pretrained,
)
from prioqp_jax.paper.learning_problems import go_to_goal_exact_value
from prioqp_jax.paper.training import evaluate_double_integrator
from prioqp_jax.tasks import Task, hexagon_positions, hexagon_weights


def test_double_integrator_meets_the_bar():
    # Must show: median relative error <= 2 %, gradient cosine >= 0.995 on the training box
    # outside a small ball, against the Riccati x'Px.
    task = learned_double_integrator_task()
    ev = evaluate_double_integrator(task.value_fn, task.params, box=2.0, ball=0.1)
    assert ev["median_rel_error"] <= 0.02
    assert ev["min_grad_cosine"] >= 0.995
    assert float(task.state_cost(jnp.array([1.0, 2.0]))) == 5.0


def test_go_to_goal_task():
    goal = jnp.array([0.5, 2.0])
    task = learned_go_to_goal_task(1, goal, 6)
    assert isinstance(task, Task) and task.name == "goal2"
    x = jax.random.uniform(jax.random.PRNGKey(0), (12,), minval=-4, maxval=4)
    assert float(task.value(x.at[2:4].set(goal))) == 0.0
    assert float(task.value(x)) > 0
    g = np.asarray(jax.grad(task.value)(x))
    # Appendix B's remark: zero outside robot 2's block, and pointing away from the goal
    assert np.all(g[:2] == 0) and np.all(g[4:] == 0)
    e = np.asarray(x[2:4] - goal)
    assert g[2:4] @ e / np.linalg.norm(g[2:4]) / np.linalg.norm(e) > 0.9999
    # finite differences
    h = 1e-6
    fd = [(task.value(x.at[i].add(h)) - task.value(x.at[i].add(-h))) / (2 * h) for i in (2, 3)]
    np.testing.assert_allclose(g[2:4], fd, rtol=1e-5)
    # oracle: the eikonal value of c + a||e||^2 + ||u||^2
    cost = load_pretrained("go-to-goal").cost
    r = np.linspace(0.5, 8.0, 50)
    es = np.stack([r, np.zeros_like(r)], -1)
    J = np.array([float(task.value(x.at[2:4].set(goal + jnp.asarray(ei)))) for ei in es])
    Jt = go_to_goal_exact_value(es, cost["c"], cost["state_weight"])
    assert np.max(np.abs(J - Jt) / Jt) < 0.03
    assert float(task.state_cost(x)) == pytest.approx(float(e @ e), rel=1e-12)


def test_moving_the_goal_does_not_recompile():
    f = jax.jit(lambda t, x: jax.grad(t.value)(x))
    x = jnp.ones(12)
    f(learned_go_to_goal_task(0, jnp.array([1.0, 2.0]), 6), x)
    f(learned_go_to_goal_task(0, jnp.array([-3.0, 0.5]), 6), x)
    assert f._cache_size() == 1


def test_formation_task_is_a_clf_candidate():
    task = learned_formation_task(hexagon_weights())
    H = hexagon_positions()
    for th, flip, shift in [(0.0, 1, (0, 0)), (1.1, -1, (2.5, -3.0))]:
        R = np.array([[np.cos(th), -np.sin(th)], [np.sin(th), np.cos(th)]])
        X = jnp.asarray(((H * np.array([1, flip])) @ R.T + np.array(shift)).reshape(-1))
        assert abs(float(task.value(X))) < 1e-6
        assert float(task.state_cost(X)) < 1e-9
    xs = jax.random.uniform(jax.random.PRNGKey(1), (200, 12), minval=-4, maxval=4)
    J = np.asarray(jax.vmap(task.value)(xs))
    assert np.all(J > 0)
    x = xs[0]
    g = np.asarray(jax.grad(task.value)(x))
    assert np.linalg.norm(g) > 0
    # invariance: grad J is orthogonal to translations and to the rotation field
    P = np.asarray(x).reshape(6, 2)
    assert abs(g.reshape(6, 2).sum(0)).max() < 1e-6 * np.linalg.norm(g)
    rot = np.stack([-P[:, 1], P[:, 0]], -1).reshape(-1)
    assert abs(g @ rot) < 1e-6 * np.linalg.norm(g) * np.linalg.norm(rot)
    # finite differences
    h = 1e-6
    value = jax.jit(task.value)
    fd = np.array([(value(x + h * e) - value(x - h * e)) / (2 * h) for e in np.eye(12)])
    np.testing.assert_allclose(g, fd, rtol=1e-5, atol=1e-6 * np.abs(g).max())


def test_bad_arguments():
    with pytest.raises(ValueError, match="trained for another graph"):
        learned_formation_task(2 * hexagon_weights())
    with pytest.raises(ValueError, match="do not match|shape"):
        learned_go_to_goal_task(0, jnp.zeros(2), 6, params={"wrong": jnp.zeros(3)})
    with pytest.raises(ValueError, match="robot"):
        learned_go_to_goal_task(7, jnp.zeros(2), 6)
    with pytest.raises(ValueError, match="expected 'formation'"):
        learned_formation_task(params=load_pretrained("go-to-goal"))


# (the paper's experiment, in the full suite like its analytic twin in test_paper_hexagon;
# the learned tasks themselves in the edit loop: the tests above)
@pytest.mark.slow
def test_hexagon_phase_outcomes_with_learned_tasks():
    # Must show: the paper's three phases on the shipped learned value functions (dt = 5 ms
    # instead of the reference 1 ms to keep the test short; same outcomes).
    from prioqp_jax.paper.hexagon import HexagonSettings, run_hexagon

    r = run_hexagon(HexagonSettings(value_functions="learned", dt=0.005, record_every=10))
    assert r["failed_steps"] == 0
    p1, p2, p3 = r["phases"]
    # goals above the formation: the three goals are reached, the formation is not made
    assert max(p1["goal_distance"]) < 0.05 and p1["worst_edge_error"] > 1.0
    # formation above the goals: formation made, goals abandoned
    assert p2["worst_edge_error"] < 0.05 and min(p2["goal_distance"]) > 1.0
    # formation > goal 1 > goals 2, 3: the formation translates to goal 1
    assert p3["worst_edge_error"] < 0.05 and p3["goal_distance"][0] < 0.05
    assert min(p3["goal_distance"][1:]) > 1.0
