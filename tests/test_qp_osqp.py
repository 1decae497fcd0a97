"""method="osqp" (jaxopt OSQP) behind the same interface; solve_qp_batch vs vmap(solve_qp)."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from prioqp_jax import QPSolution, QPStatus, solve_qp
from prioqp_jax.qp import OSQP_DEFAULT_TOL, solve_qp_batch
from prioqp_jax.qp.problems import controller_family, dense_family, reference_solve


@pytest.mark.parametrize("tol", [1e-8, 1e-6, None])
def test_osqp_method_same_result_type_close_and_solved_means_tol(tol):
    """``SOLVED`` promises ``kkt_residual <= tol`` with ``method="osqp"`` too (its ADMM
    stopping test once let 1.6e-6 pass at ``tol = 1e-6``, and 1e-4 at the default)."""
    rng = np.random.default_rng(0)
    batch = dense_family(rng, 16, 5, 7, diagonal=True)
    f = jax.jit(jax.vmap(lambda P, q, G, h: solve_qp(P, q, G, h, method="osqp", tol=tol)))
    sol = f(*map(jnp.asarray, batch[:4]))
    assert isinstance(sol, QPSolution)
    assert sol.z.shape == (16, 5) and sol.y_ineq.shape == (16, 7)
    st = np.asarray(sol.status)
    promised = OSQP_DEFAULT_TOL[8] if tol is None else tol
    assert np.all(np.asarray(sol.kkt_residual)[st == QPStatus.SOLVED] <= promised)
    for k in range(16):
        x, ok = reference_solve(batch.P[k], batch.q[k], batch.G[k], batch.h[k])
        assert ok and st[k] == QPStatus.SOLVED
        np.testing.assert_allclose(sol.z[k], x, atol=max(1e-4, 100 * promised)
                                   * max(1, np.abs(x).max()))


def test_osqp_method_nonfinite_and_equalities():
    sol = jax.jit(lambda q: solve_qp(jnp.ones(2), q, jnp.eye(2), jnp.ones(2), method="osqp"))(
        jnp.array([jnp.nan, 1.0]))
    assert int(sol.status) == QPStatus.NONFINITE_INPUT and np.all(np.isfinite(sol.z))
    # min |z|^2/2 s.t. z1 + z2 = 1  ->  z = (0.5, 0.5)
    sol = solve_qp(jnp.ones(2), jnp.zeros(2), jnp.zeros((1, 2)), jnp.ones(1),
                   jnp.ones((1, 2)), jnp.ones(1), method="osqp", tol=1e-8)
    np.testing.assert_allclose(sol.z, [0.5, 0.5], atol=1e-5)


@pytest.mark.slow
def test_solve_qp_batch_matches_vmap():
    rng = np.random.default_rng(2)
    batch = controller_family(rng, 700, 3, 2, repeat=1)
    d = list(map(jnp.asarray, batch[:4]))
    fast = solve_qp_batch(*d, chunk=128)  # 700 = 5 chunks + padding
    slow = jax.jit(jax.vmap(solve_qp))(*d)
    np.testing.assert_array_equal(fast.status, slow.status)
    ok = np.asarray(slow.status) == 0
    np.testing.assert_allclose(np.asarray(fast.z)[ok], np.asarray(slow.z)[ok], rtol=1e-9,
                               atol=1e-9)
    # non-finite lane and warm start
    h_bad = d[3].at[3, 0].set(jnp.nan)
    s2 = solve_qp_batch(d[0], d[1], d[2], h_bad, init=fast, chunk=128)
    assert int(s2.status[3]) == QPStatus.NONFINITE_INPUT
    assert np.all(np.isfinite(np.asarray(s2.z)))
    assert np.asarray(s2.iterations)[ok].max() <= 1
