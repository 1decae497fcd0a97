"""10,000 random problems of the controller's QP family against DAQP, plus named degenerate
cases and float32. One jitted vmapped batch per shape; references in plain Python loops."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from prioqp_jax import QPStatus, solve_qp
from prioqp_jax.qp.problems import (
    QPBatch,
    compare_to_reference,
    controller_family,
    float32_sensitivity,
    reference_solve,
)

_solve = jax.jit(jax.vmap(solve_qp))

# (N robots, M tasks, count): n = 2N + M from 6 to 56; 10,000 problems in all
_SHAPES = [(2, 2, 2000), (6, 4, 2500), (12, 3, 1500), (4, 6, 1500), (24, 8, 1000), (9, 5, 1500)]


@pytest.mark.slow
def test_controller_family_10k_vs_daqp():
    totals = dict(n=0, agree=0, certified=0, disagree=0, ref_failed=0, flagged=0)
    worst = 0.0
    for N, M, count in _SHAPES:
        rng = np.random.default_rng(1000 * N + M)
        batch = controller_family(rng, count, N, M)
        sol = _solve(*map(jnp.asarray, batch))
        assert np.all(np.isfinite(np.asarray(sol.z)))
        r = compare_to_reference(batch, sol.z, np.asarray(sol.status), tol=1e-8)
        for k in totals:
            totals[k] += r[k]
        worst = max(worst, r["max_err"])
        print((N, M), {k: r[k] for k in totals}, f"max rel err {r['max_err']:.2e}")
    print("controller family:", totals, "max rel err", worst)
    # a handful of nearly degenerate problems (tiny l, dependent rows) differ by ~1e-7
    assert totals["disagree"] <= 5e-4 * totals["n"], totals
    assert totals["n"] == 10_000
    # agreement to 1e-8, or (ill-conditioned, l ~ 1e-6) certified at least as optimal and
    # feasible as the reference in extended precision
    assert totals["agree"] + totals["certified"] >= 0.99 * totals["n"], totals
    assert totals["certified"] <= 0.01 * totals["n"], totals
    assert totals["flagged"] <= 0.01 * totals["n"], totals


def _one(P, q, G, h):
    return solve_qp(jnp.asarray(P), jnp.asarray(q), jnp.asarray(G), jnp.asarray(h))


def _ref(P, q, G, h):
    x, ok = reference_solve(np.asarray(P), np.asarray(q), np.asarray(G), np.asarray(h))
    assert ok
    return x


def _base(seed=0, n=6, m=5):
    rng = np.random.default_rng(seed)
    P = np.exp(rng.uniform(-1, 1, n))
    q = rng.normal(size=n)
    G = rng.normal(size=(m, n))
    h = rng.normal(size=m) + 0.5
    return P, q, G, h


def test_zero_rows_are_harmless():
    P, q, G, h = _base()
    # (10 rows: the shape of test_duplicate_rows, whose program it shares)
    Gp = np.vstack([G, np.zeros((5, 6))])
    hp = np.concatenate([h, [0.0, 0.0, 1.0, 3.0, 0.5]])
    a, b = _one(P, q, G, h), _one(P, q, Gp, hp)
    assert int(b.status) == QPStatus.SOLVED
    np.testing.assert_allclose(b.z, a.z, atol=1e-12)
    np.testing.assert_array_equal(np.asarray(b.y_ineq)[5:], 0.0)


def test_duplicate_rows():
    P, q, G, h = _base(1)
    Gd = np.vstack([G, G[:3], 2.0 * G[:2]])
    hd = np.concatenate([h, h[:3], 2.0 * h[:2]])
    sol = _one(P, q, Gd, hd)
    assert int(sol.status) == QPStatus.SOLVED
    np.testing.assert_allclose(sol.z, _ref(P, q, G, h), atol=1e-10)
    # duplicates with different right-hand sides: only the tighter one can bind
    hd2 = np.concatenate([h, h[:3] + 0.1, 2.0 * h[:2] - 0.1])
    sol2 = _one(P, q, Gd, hd2)
    np.testing.assert_allclose(sol2.z, _ref(P, q, Gd, hd2), atol=1e-10)


def test_nothing_active():
    P, q, G, _ = _base(2)
    z0 = -q / P
    h = G @ z0 + 1.0
    sol = _one(P, q, G, h)
    np.testing.assert_allclose(sol.z, z0, atol=1e-14)
    np.testing.assert_array_equal(sol.y_ineq, 0.0)
    assert int(sol.iterations) == 0


def test_weakly_active():
    # the unconstrained minimizer lies exactly on two constraints: active, zero multipliers
    P, q, G, _ = _base(3)
    z0 = -q / P
    h = G @ z0 + np.array([0.0, 0.0, 1.0, 2.0, 0.5])
    sol = _one(P, q, G, h)
    assert int(sol.status) == QPStatus.SOLVED
    np.testing.assert_allclose(sol.z, z0, atol=1e-12)
    assert np.all(np.asarray(sol.y_ineq) <= 1e-10)


@pytest.mark.parametrize("scale_exp", [-6, -3, 3, 6])
def test_row_norms_1em6_to_1e6(scale_exp):
    P, q, G, h = _base(4)
    rng = np.random.default_rng(scale_exp + 10)
    s = 10.0 ** rng.uniform(min(0, scale_exp), max(0, scale_exp), size=5)
    s[0] = 10.0 ** scale_exp
    sol = _one(P, q, G * s[:, None], h * s)
    x = _ref(P, q, G, h)
    assert int(sol.status) == QPStatus.SOLVED
    np.testing.assert_allclose(sol.z, x, atol=1e-9 * max(1, np.abs(x).max()))


def test_dependent_priority_rows_all_pairs():
    # {T1} > {T2} > {T3, T4}, all pairs, plus chains repeating the same pairs: G P^-1 G'
    # is singular; every priority row is active (deltas driven to the 0 corner).
    N, M, l, kappa = 3, 4, 1e-3, 10.0
    nu = 2 * N
    rng = np.random.default_rng(7)
    a = rng.normal(size=(M, nu))
    pairs = [(0, 1), (0, 2), (0, 3), (1, 2), (1, 3), (0, 1), (1, 2), (1, 3)]
    G = np.zeros((M + len(pairs) + 3, nu + M))
    G[:M, :nu] = a
    G[:M, nu:] = -np.eye(M)
    for r, (i, j) in enumerate(pairs):
        G[M + r, nu + i] = 1.0
        G[M + r, nu + j] = -l
    h = np.zeros(G.shape[0])
    h[:M] = -np.abs(rng.normal(size=M)) - 5.0
    P = np.concatenate([2 * np.ones(nu), 2 * kappa * np.ones(M)])
    q = np.zeros(nu + M)
    Hd = (G / P) @ G.T
    assert np.linalg.matrix_rank(Hd) < G.shape[0] - 3
    sol = _one(P, q, G, h)
    assert int(sol.status) == QPStatus.SOLVED
    x = _ref(P, q, G, h)
    np.testing.assert_allclose(sol.z, x, atol=1e-9 * max(1, np.abs(x).max()))


def test_float32_family_within_1em4():
    rng = np.random.default_rng(32)
    # float32 cannot resolve slacks that scale like 1/l^levels: test l >= 1e-3 at 1e-4 and
    # report the full range in the benchmark
    batch = controller_family(rng, 1000, 6, 4, l_range=(1e-3, 0.5))
    sol = _solve(*[jnp.asarray(x, jnp.float32) for x in batch])
    assert sol.z.dtype == jnp.float32
    st = np.asarray(sol.status)
    assert np.all(np.isfinite(np.asarray(sol.z)))
    r = compare_to_reference(batch, np.asarray(sol.z, np.float64), st, tol=1e-4)
    print("float32:", {k: v for k, v in r.items() if k not in ("errs", "bad")})
    assert r["agree"] + r["certified"] >= 0.995 * r["n"], r


# (this and the next: the full suite; float32 in the edit loop: the test above)
@pytest.mark.slow
def test_float32_full_l_range_within_1em4():
    # the controller family, l down to 1e-6: faces with nearly dependent priority rows are
    # re-solved by QR in float32 (the Gram-based point was off by up to 4e-3: 98.6 % within
    # 1e-4 before, 99.7 % after, on the benchmark's sample; here 1973 -> 2000 of 2000)
    rng = np.random.default_rng(33)
    batch = controller_family(rng, 2000, 6, 4, repeat=0)
    sol = _solve(*[jnp.asarray(x, jnp.float32) for x in batch])
    st = np.asarray(sol.status)
    assert np.all(np.isfinite(np.asarray(sol.z)))
    r = compare_to_reference(batch, np.asarray(sol.z, np.float64), st, tol=1e-4)
    print("float32, l in [1e-6, 0.5]:", {k: v for k, v in r.items() if k not in ("errs", "bad")})
    assert r["agree"] >= 0.995 * r["n"], r
    assert r["max_err"] <= 1e-3, r


@pytest.mark.slow
def test_float32_misses_are_within_the_problems_float32_sensitivity():
    # The few float32 errors above 1e-4 must be no larger than what the point's own backward
    # error allows: the exact solution's change under a data perturbation at float32's unit
    # roundoff u (float32_sensitivity s: rows ~ l apart with slacks ~ l |delta| move by
    # ~u/l), times the point's certified relative KKT violation in units of u (at least 1).
    # The benchmark's 1,000-problem sample (3 such misses, err/s 0.45-1.00, residuals 3-6 u;
    # under the tests' compiler flags (conftest) one other, err/s 2.4 at a residual of 5 u)
    # and problems 4,000-4,999 of seed 1, where two points violated rows with coefficients
    # ~l by ~1e-5 (err/s 145 and 836, residuals at most 34 u) under the former float32
    # tolerance 2e-6.
    a = controller_family(np.random.default_rng(0), 1000, 6, 4, repeat=0)
    b = controller_family(np.random.default_rng(1), 5000, 6, 4, repeat=0)
    batch = QPBatch(*[np.concatenate([x, y[4000:]]) for x, y in zip(a, b, strict=True)])
    sol = _solve(*[jnp.asarray(x, jnp.float32) for x in batch])
    r = compare_to_reference(batch, np.asarray(sol.z, np.float64), np.asarray(sol.status),
                             tol=1e-4)
    assert r["flagged"] == 0 and r["ref_failed"] == 0, r
    assert r["agree"] >= 0.995 * r["n"], r
    u = 2.0 ** -24
    for k in np.flatnonzero(r["errs"] > 1e-4):
        s = float32_sensitivity(batch.P[k], batch.q[k], batch.G[k], batch.h[k])
        backward = max(1.0, float(sol.kkt_residual[k]) / u)
        print(f"problem {k}: error {r['errs'][k]:.2e}, float32 sensitivity {s:.2e}, "
              f"residual {backward:.1f} u")
        assert r["errs"][k] <= 2 * s * backward, (k, r["errs"][k], s, backward)
