"""Riccati reference: closed form for the double integrator, ARE residual, shapes."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from prioqp_jax.paper.lqr import double_integrator_lqr, lqr_policy, quadratic_value, solve_lqr


def test_double_integrator_closed_form():
    sol = double_integrator_lqr()
    s3 = np.sqrt(3.0)
    np.testing.assert_allclose(sol.P, [[s3, 1.0], [1.0, s3]], atol=1e-10)
    np.testing.assert_allclose(sol.K, [[1.0, s3]], atol=1e-10)


def test_riccati_residual_random_system():
    rng = np.random.default_rng(0)
    A = rng.normal(size=(4, 4))
    B = rng.normal(size=(4, 2))
    Q = np.eye(4) + 0.1 * np.ones((4, 4))
    R = np.diag([1.0, 2.0])
    P, K = solve_lqr(A, B, Q, R)
    res = A.T @ P + P @ A - P @ B @ np.linalg.solve(R, B.T) @ P + Q
    assert np.max(np.abs(res)) < 1e-8
    assert np.all(np.linalg.eigvalsh(P) > 0)
    assert np.all(np.linalg.eigvals(A - B @ K).real < 0)  # stabilizing


def test_value_and_policy_jit_and_gradient():
    sol = double_integrator_lqr()
    x = jnp.array([0.3, -1.2])
    v = jax.jit(lambda x: quadratic_value(sol.P, x))(x)
    assert np.isclose(float(v), float(x @ sol.P @ x))
    # u* = -1/2 R^-1 B' grad J (paper eq. (optimal policy)) equals -Kx
    g = jax.grad(lambda y: quadratic_value(sol.P, y))(x)
    np.testing.assert_allclose(-0.5 * np.array([0.0, 1.0]) @ g, lqr_policy(sol.K, x)[0], rtol=1e-12)


def test_bad_shapes():
    with pytest.raises(ValueError, match="A must be"):
        solve_lqr(np.eye(3), np.ones((2, 1)), np.eye(2), 1.0)
    with pytest.raises(ValueError, match="R must be"):
        solve_lqr(np.eye(2), np.ones((2, 1)), np.eye(2), np.eye(2))
