"""Gradients of a closed-loop objective through the QP (implicit) and the lax.scan.

Oracle: central finite differences in float64 of the same jitted rollout. The hexagon
scenario with the shipped learned value functions, a short horizon (25 steps of 10 ms), and
the objective sum_i J_i(x(T)). Every parameter family is checked: kappa, l, the three goal
positions (directional derivative along a random direction) and the parameters of both
networks (directional derivative along a random direction in weight space).
"""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from prioqp_jax.objectives import ClosedLoopParams, final_task_loss, params_of, with_params
from prioqp_jax.paper.hexagon import HexagonSettings, hexagon_problem
from prioqp_jax.simulate import SimConfig

pytest.importorskip("flax")


@pytest.fixture(scope="module")
def problem():
    scenario, config = hexagon_problem(HexagonSettings(value_functions="learned"))
    assert scenario.x0.dtype == jnp.float64
    config = SimConfig(controller=config.controller, dt=0.01, num_steps=25, record_every=25)
    return scenario, config


def _directions(params, key):
    """A random unit-scale direction for each family (zero elsewhere)."""
    zeros = jax.tree_util.tree_map(jnp.zeros_like, params)
    leaves, tree = jax.tree_util.tree_flatten(params.nets)
    keys = jax.random.split(key, len(leaves) + 1)
    net_dir = tree.unflatten(
        [jax.random.normal(k, a.shape, a.dtype) * (0.01 + 0.01 * jnp.abs(a))
         for k, a in zip(keys[1:], leaves, strict=True)])
    goal_dir = tuple(None if g is None else jax.random.normal(k, g.shape, g.dtype)
                     for g, k in zip(params.goals, jax.random.split(keys[0], len(params.goals)),
                                     strict=True))
    one = jnp.ones((), params.kappa.dtype)
    return {
        "kappa": zeros._replace(kappa=one * params.kappa),  # relative step in kappa
        "l": zeros._replace(l=one * params.l),
        "goals": zeros._replace(goals=goal_dir),
        "nets": zeros._replace(nets=net_dir),
    }


@pytest.mark.slow
def test_gradients_match_finite_differences(problem):
    scenario, config = problem
    params = params_of(scenario)
    assert all(n is not None for n in params.nets)  # learned formation and goal networks

    def loss(p):
        return final_task_loss(p, scenario, config)

    dirs = _directions(params, jax.random.PRNGKey(3))
    h = 1e-5
    # one compiled program: the perturbed objectives are the values of the same
    # value_and_grad (a rollout compiles in ~30 s; running it again costs ~0.1 s)
    value_and_grad = jax.jit(jax.value_and_grad(loss))
    value, grad = value_and_grad(params)
    assert np.isfinite(float(value)) and float(value) > 0

    def moved(direction, s):
        return float(value_and_grad(jax.tree_util.tree_map(
            lambda p, d: p + s * h * d, params, direction))[0])

    for name, direction in dirs.items():
        fd = (moved(direction, 1.0) - moved(direction, -1.0)) / (2 * h)
        ad = sum(float(jnp.vdot(g, d)) for g, d in zip(
            jax.tree_util.tree_leaves(grad), jax.tree_util.tree_leaves(direction), strict=True))
        assert abs(fd) > 1e-6, f"{name}: the objective does not depend on it ({fd})"
        assert abs(ad - fd) <= 1e-4 * abs(fd), f"{name}: autodiff {ad} vs fd {fd}"


def test_with_params_roundtrip(problem):
    scenario, _ = problem
    p = params_of(scenario)
    moved = p._replace(kappa=p.kappa * 2, goals=tuple(None if g is None else g + 1.0
                                                      for g in p.goals))
    back = params_of(with_params(scenario, moved))
    assert float(back.kappa) == pytest.approx(2 * float(scenario.kappa))
    np.testing.assert_allclose(back.goals[1], np.asarray(scenario.tasks[1].params["goal"]) + 1)
    assert isinstance(back, ClosedLoopParams)
