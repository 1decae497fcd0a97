"""Fitted value iteration: Bellman targets against exact value functions (Riccati, eikonal),
the closed-form greedy input, termination, and a small training run."""

import dataclasses
from dataclasses import dataclass

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from prioqp_jax.learning.fvi import FVIConfig, bellman_target, greedy_input, train
from prioqp_jax.paper.learning_problems import (
    double_integrator_setup,
    go_to_goal_exact_value,
    go_to_goal_setup,
)
from prioqp_jax.paper.lqr import double_integrator_lqr


@dataclass(frozen=True)
class QuadValue:
    """Stands in for a ValueNetwork: (params, x) -> x'Px."""

    def __call__(self, P, x):
        return x @ P @ x


@dataclass(frozen=True)
class EikonalValue:
    """Exact go-to-goal value J*(e) for c + a||e||^2 + ||u||^2 (smoothed by 1e-12 at 0)."""

    c: float
    a: float

    def __call__(self, params, e):
        r = jnp.sqrt(jnp.sum(e * e) + 1e-24)
        c, a = self.c, self.a
        return r * jnp.sqrt(c + a * r**2) + c / np.sqrt(a) * jnp.arcsinh(np.sqrt(a / c) * r)


def test_greedy_input_is_lqr():
    su = double_integrator_setup()
    sol = double_integrator_lqr()
    x = jnp.array([0.4, -1.1])
    u = greedy_input(QuadValue(), jnp.asarray(sol.P), su.problem, x)
    np.testing.assert_allclose(u, -sol.K @ np.asarray(x), rtol=1e-12)


def test_bellman_target_of_riccati_value_is_a_fixed_point():
    # T J* = J*: the H-step greedy target of x'Px equals x'Px (up to integration error);
    # RK4 is far more accurate than Euler at the same step (the O(dt) bias of one-step FVI).
    su = double_integrator_setup()
    P = jnp.asarray(double_integrator_lqr().P)
    xs = jax.random.uniform(jax.random.PRNGKey(0), (64, 2), minval=-2, maxval=2)
    exact = jax.vmap(lambda x: x @ P @ x)(xs)
    errs = {}
    for integ in ("rk4", "euler"):
        cfg = dataclasses.replace(su.fvi, integrator=integ, dt=0.05, horizon=20)
        y = jax.vmap(lambda x, c=cfg: bellman_target(QuadValue(), P, su.problem, c, x).target)(xs)
        errs[integ] = float(np.max(np.abs(y - exact) / exact))
    assert errs["rk4"] < 1e-5
    assert errs["euler"] > 100 * errs["rk4"]


def test_shortest_path_target_with_termination():
    su = go_to_goal_setup()
    c, a = su.problem.constant_cost, su.problem.state_cost.weight
    V = EikonalValue(c, a)
    cfg = dataclasses.replace(su.fvi, dt=0.01, horizon=400)  # 4 s: every start below arrives
    es = jnp.array([[0.3, 0.0], [0.0, -1.0], [2.0, 2.0]])
    info = jax.vmap(lambda e: bellman_target(V, None, su.problem, cfg, e))(es)
    assert np.all(np.asarray(info.terminated))
    exact = go_to_goal_exact_value(np.asarray(es), c, a)
    # reaching the goal ball ||e|| <= 0.01 stops the constant c from accruing; the bootstrap
    # J*(x_T) ~ 2 sqrt(c) * 0.01 closes the gap
    np.testing.assert_allclose(np.asarray(info.target), exact, rtol=2e-3)
    # without termination the rollout chatters around the goal and keeps paying c
    no_goal = dataclasses.replace(su.problem, goal_tol=0.0)
    y = jax.vmap(lambda e: bellman_target(V, None, no_goal, cfg, e).target)(es)
    assert np.all(np.asarray(y) > exact + 0.1 * c)


def test_config_validation():
    with pytest.raises(ValueError, match="integrator"):
        FVIConfig(integrator="rk45")
    with pytest.raises(ValueError, match="iterations"):
        FVIConfig(iterations=0)
    with pytest.raises(ValueError, match="dt"):
        FVIConfig(dt=0.0)


@pytest.mark.slow
def test_small_training_run_converges_towards_riccati():
    su = double_integrator_setup()
    cfg = dataclasses.replace(su.fvi, iterations=12, batch_size=256, fit_steps=40)
    res = train(
        su.net, su.problem, cfg, key=jax.random.PRNGKey(0), progress=False, snapshot_at=(0, 12)
    )
    assert len(res.history["loss"]) == 12 and set(res.snapshots) == {0, 12}
    P = double_integrator_lqr().P
    xs = np.asarray(jax.random.uniform(jax.random.PRNGKey(9), (400, 2), minval=-2, maxval=2))
    xs = xs[np.linalg.norm(xs, axis=1) > 0.2]

    def med_err(params):
        J = np.asarray(jax.vmap(lambda x: su.net(params, x))(jnp.asarray(xs, jnp.float32)))
        Jt = np.einsum("bi,ij,bj->b", xs, P, xs)
        return np.median(np.abs(J - Jt) / Jt)

    assert med_err(res.params) < 0.05
    assert med_err(res.params) < 0.2 * med_err(res.snapshots[0])
    assert res.history["residual"][-1] < res.history["residual"][0]
    assert res.final_residual["median"] < 0.05
