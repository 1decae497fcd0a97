"""What the statuses promise, tested where it is hard to keep: loose and tiny rows, extreme
magnitudes, infeasible and unbounded problems, singular and indefinite Hessians, loose
tolerances, and the derivatives of unsolved problems."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from prioqp_jax import QPStatus, solve_qp
from prioqp_jax.qp import default_tol, solve_qp_batch
from prioqp_jax.qp.problems import dense_family, reference_solve

F32, F64 = jnp.float32, jnp.float64
#: Both dtypes, float32 marked slow: the edit-test loop (``-m "not slow"``) checks these
#: properties in float64, the dtype of the paper's experiments; the full suite in both.
DTYPES = [pytest.param(F32, marks=pytest.mark.slow, id="float32"), pytest.param(F64, id="float64")]
_one = jax.jit(solve_qp)
_vm = jax.jit(jax.vmap(solve_qp))


def _box_problem(dtype, loose):
    """min 1/2 |z|^2 - 1'z s.t. z1 <= 0.5, z2 <= loose: z = (0.5, 1) unless loose < 1."""
    P = jnp.ones(2, dtype)
    q = -jnp.ones(2, dtype)
    G = jnp.eye(2, dtype=dtype)
    h = jnp.array([0.5, loose], dtype)
    return P, q, G, h


def _all_ways(P, q, G, h, **kw):
    """solve_qp, vmap(solve_qp) and solve_qp_batch on one problem (batched as 3 copies)."""
    one = solve_qp(P, q, G, h, **kw)
    rep = [jnp.broadcast_to(x, (3,) + x.shape) for x in (P, q, G, h)]
    vm = jax.vmap(lambda P, q, G, h: solve_qp(P, q, G, h, **kw))(*rep)
    ba = solve_qp_batch(*rep, **kw)
    return [one] + [jax.tree_util.tree_map(lambda a: a[1], s) for s in (vm, ba)]


def _max_for(dtype):
    return 1e38 if dtype == F32 else 1e300


@pytest.mark.parametrize("dtype", [F32, F64])
@pytest.mark.slow
def test_loose_rows_and_bounds_do_not_change_the_answer(dtype):
    atol = 1e-5 if dtype == F32 else 1e-12
    for loose in [1e3, 1e6, 1e13, 1e30, _max_for(dtype), np.inf]:
        for sol in _all_ways(*_box_problem(dtype, loose)):
            assert int(sol.status) == QPStatus.SOLVED, (loose, sol)
            np.testing.assert_allclose(sol.z, [0.5, 1.0], atol=atol)
            assert float(sol.kkt_residual) <= default_tol(dtype)
        # the same as bounds: ub = (0.5, loose), lb = -loose
        P, q, _, _ = _box_problem(dtype, loose)
        sol = _one(P, q, lb=-jnp.array([loose, loose], dtype),
                   ub=jnp.array([0.5, loose], dtype))
        assert int(sol.status) == QPStatus.SOLVED
        np.testing.assert_allclose(sol.z, [0.5, 1.0], atol=atol)
        np.testing.assert_allclose(sol.y_ub, [0.5, 0.0], atol=atol)


@pytest.mark.parametrize("dtype", DTYPES)
def test_tiny_norm_rows_are_constraints_not_padding(dtype):
    atol = 1e-5 if dtype == F32 else 1e-12
    P, q, G, h = _box_problem(dtype, 10.0)
    for tiny in ([1e-20, 1e-30] if dtype == F32 else [1e-20, 1e-160, 1e-300]):
        Gt, ht = G.at[0].multiply(tiny), h.at[0].multiply(tiny)
        for sol in _all_ways(P, q, Gt, ht):
            assert int(sol.status) == QPStatus.SOLVED, (tiny, sol)
            np.testing.assert_allclose(sol.z, [0.5, 1.0], atol=atol)
    # exactly zero rows: padding when h >= 0, infeasible (certified by that row) when h < 0
    # (eager calls: the program of _all_ways' first solve)
    Gz = G.at[0].set(0.0)
    sol = solve_qp(P, q, Gz, h.at[0].set(0.0))
    assert int(sol.status) == QPStatus.SOLVED
    np.testing.assert_allclose(sol.z, [1.0, 1.0], atol=atol)
    sol = solve_qp(P, q, Gz, h.at[0].set(-1e-30))
    assert int(sol.status) == QPStatus.PRIMAL_INFEASIBLE
    np.testing.assert_allclose(sol.y_ineq, [1.0, 0.0])


def _violation(G, h, z):
    G, h, z = (np.asarray(x, np.float64) for x in (G, h, z))
    scale = np.maximum(np.abs(h), np.abs(G).max(axis=1) * np.abs(z).max())
    return np.max(np.maximum(G @ z - h, 0.0) / np.where(scale > 0, scale, 1.0), initial=0.0)


def test_extreme_magnitudes_give_an_honest_status():
    # P = q = 1e308: z = -1 (no constraint active)
    sol = _one(jnp.full(2, 1e308), jnp.full(2, 1e308), jnp.eye(2), jnp.full(2, 1e308))
    st = int(sol.status)
    assert st != QPStatus.SOLVED or np.allclose(sol.z, -1.0, atol=1e-12), sol
    assert np.isfinite(float(sol.kkt_residual)) or st != QPStatus.SOLVED
    # the same random problems with the objective scaled by s and the rows by t (the
    # solution does not change; the multipliers scale by s / t, so where that overflows or
    # underflows an honest solver cannot say SOLVED)
    rng = np.random.default_rng(5)
    batch = dense_family(rng, 40, 5, 8, diagonal=True)
    for s, t, representable in [(1e160, 1e80, True), (1e-160, 1e-80, True),
                                (1e150, 1e150, True), (1e-150, 1e-150, True), (1.0, 1e-200, True),
                                (1e160, 1e-160, False), (1e-160, 1e160, False)]:
        out = _vm(*(jnp.asarray(x) for x in (batch.P * s, batch.q * s, batch.G * t,
                                              batch.h * t)))
        solved = 0
        for k in range(40):
            x, ok = reference_solve(batch.P[k], batch.q[k], batch.G[k], batch.h[k])
            if int(out.status[k]) == QPStatus.SOLVED:
                solved += 1
                assert np.isfinite(float(out.kkt_residual[k]))
                # SOLVED: the caller-unit point is right
                assert _violation(batch.G[k] * t, batch.h[k] * t, out.z[k]) <= 1e-8
                np.testing.assert_allclose(out.z[k], x, rtol=1e-6,
                                           atol=1e-6 * max(1.0, np.abs(x).max()))
        assert solved == (40 if representable else 0), (s, t, solved)


def _check_farkas(G, h, y, A=None, b=None, y_eq=None, lb=None, ub=None, y_lb=None, y_ub=None,
                  tol=1e-5):
    """A Farkas certificate, checked in plain NumPy: y >= 0, G'y + A'y_eq + y_ub - y_lb ~ 0,
    h'y + b'y_eq + ub'y_ub - lb'y_lb < 0."""
    G, h, y = (np.asarray(x, np.float64) for x in (G, h, y))
    n = G.shape[1]
    r = G.T @ y
    gap = h @ y
    terms = np.abs(G).T @ np.abs(y)
    assert np.all(y >= 0)
    for M, c, w in ((A, b, y_eq),):
        if M is not None:
            M, c, w = (np.asarray(x, np.float64) for x in (M, c, w))
            r, gap, terms = r + M.T @ w, gap + c @ w, terms + np.abs(M).T @ np.abs(w)
    for bound, w, sign in ((ub, y_ub, 1.0), (lb, y_lb, -1.0)):
        if bound is not None:
            w = np.asarray(w, np.float64)
            assert np.all(w >= 0)
            bound = np.asarray(bound, np.float64)
            fin = np.isfinite(bound)
            assert np.all(w[~fin] == 0)
            r, gap = r + sign * w, gap + sign * np.where(fin, bound, 0.0) @ w
            terms = terms + w
    assert np.max(np.abs(r)) <= tol * max(np.max(terms), 1e-300) * max(n, 1), (r, terms)
    assert gap < 0, gap


@pytest.mark.parametrize("dtype", [F32, F64])
@pytest.mark.slow
def test_infeasible_problems_are_primal_infeasible_with_a_certificate(dtype):
    # z1 <= 1 and -z1 <= -1.01 (z2 free: the shapes of _box_problem, whose programs the
    # other tests of this file compile)
    G = jnp.array([[1.0, 0.0], [-1.0, 0.0]], dtype)
    h = jnp.array([1.0, -1.01], dtype)
    for sol in _all_ways(jnp.ones(2, dtype), jnp.zeros(2, dtype), G, h):
        assert int(sol.status) == QPStatus.PRIMAL_INFEASIBLE, sol
        _check_farkas(G, h, sol.y_ineq)
    # bounds that cross, and rows against bounds
    sol = _one(jnp.ones(2, dtype), jnp.zeros(2, dtype), lb=jnp.array([0.0, 2.0], dtype),
               ub=jnp.array([1.0, 1.0], dtype))
    assert int(sol.status) == QPStatus.PRIMAL_INFEASIBLE
    G2 = jnp.array([[1.0, 1.0]], dtype)
    h2 = jnp.array([-3.0], dtype)
    lb = jnp.array([-1.0, -1.0], dtype)
    sol = _one(jnp.ones(2, dtype), jnp.zeros(2, dtype), G2, h2, lb=lb)
    assert int(sol.status) == QPStatus.PRIMAL_INFEASIBLE, sol
    _check_farkas(G2, h2, sol.y_ineq, lb=lb, ub=np.full(2, np.inf), y_lb=sol.y_lb,
                  y_ub=sol.y_ub)
    # random infeasible problems, against DAQP: every one PRIMAL_INFEASIBLE (float32: every
    # one infeasible by a margin of at least 1e-2, the others never SOLVED)
    rng = np.random.default_rng(11)
    batch = dense_family(rng, 200, 6, 10, diagonal=True, feasible=False)
    out = _vm(*(jnp.asarray(x, dtype) for x in batch[:4]))
    st = np.asarray(out.status)
    n_inf = n_det = 0
    for k in range(200):
        _, ok = reference_solve(batch.P[k], batch.q[k], batch.G[k], batch.h[k])
        if ok:
            assert st[k] != QPStatus.PRIMAL_INFEASIBLE, k
            continue
        n_inf += 1
        assert st[k] != QPStatus.SOLVED, k
        if st[k] == QPStatus.PRIMAL_INFEASIBLE:
            n_det += 1
            _check_farkas(batch.G[k], batch.h[k], out.y_ineq[k])
        else:
            margin = _infeasibility_margin(batch.G[k], batch.h[k])
            assert dtype == F32 and margin < 1e-2, (k, st[k], margin)
    assert n_inf >= 30 and n_det >= n_inf - 2, (n_inf, n_det)


def _slab_family(rng, B, width):
    """``B`` problems (n = 5, m = 6) whose rows hold the slab ``c <= a'z <= c + width``
    (``|a| = 1``, ``c ~ N(0, 1)``; empty for ``width < 0``) and four loose random rows, each
    problem's rows scaled by one factor in 1e-3..1e3."""
    n, m = 5, 6
    a = rng.normal(size=(B, n))
    a /= np.linalg.norm(a, axis=1, keepdims=True)
    scale = 10.0 ** rng.uniform(-3, 3, (B, 1))
    c = rng.normal(size=B)
    G = np.concatenate([a[:, None], -a[:, None], rng.normal(size=(B, m - 2, n))], 1)
    h = np.concatenate([(c + width)[:, None], -c[:, None], rng.uniform(5, 10, (B, m - 2))], 1)
    return rng.uniform(0.5, 2.0, (B, n)), rng.normal(size=(B, n)), G * scale[:, :, None], \
        h * scale


@pytest.mark.parametrize("dtype", DTYPES)
def test_a_thin_or_barely_empty_slab_gets_an_honest_status(dtype):
    """A slab of width 1e-12 is feasible: SOLVED. One empty by a wide margin (float64 1e-7,
    float32 1e-2) is PRIMAL_INFEASIBLE. One empty by less (float64 1e-9, float32 1e-4) may
    come back MAX_ITER or INACCURATE (a Farkas ray for such a gap needs a residual below
    sqrt(ulp) of it) or SOLVED when its rows hold to tol (checked here in NumPy float64),
    but never PRIMAL_INFEASIBLE for a feasible slab or SOLVED with a row off by more."""
    rng = np.random.default_rng(23)
    tol = default_tol(dtype)
    wide, narrow = (1e-7, 1e-9) if dtype == F64 else (1e-2, 1e-4)
    for width, allowed in ((1e-12, {QPStatus.SOLVED}), (-wide, {QPStatus.PRIMAL_INFEASIBLE}),
                           (-narrow, {QPStatus.SOLVED, QPStatus.PRIMAL_INFEASIBLE,
                                      QPStatus.MAX_ITER, QPStatus.INACCURATE})):
        P, q, G, h = _slab_family(rng, 100, width)
        sol = solve_qp_batch(*(jnp.asarray(x, dtype) for x in (P, q, G, h)))
        st = np.asarray(sol.status)
        assert set(st.tolist()) <= set(allowed), (width, np.unique(st, return_counts=True))
        # (the rows as the solver saw them, in dtype)
        Gd, hd = jnp.asarray(G, dtype), jnp.asarray(h, dtype)
        for k in np.flatnonzero(st == QPStatus.SOLVED):
            assert _violation(Gd[k], hd[k], sol.z[k]) <= tol, (width, k)


def _infeasibility_margin(G, h):
    """``min_z max_i (G_i z - h_i) / |G_i|`` (a linear program): how far from feasible the
    rows are, relative to each row's norm."""
    from scipy.optimize import linprog

    G, h = np.asarray(G, np.float64), np.asarray(h, np.float64)
    norms = np.linalg.norm(G, axis=1)
    m, n = G.shape
    res = linprog(np.r_[np.zeros(n), 1.0], A_ub=np.c_[G / norms[:, None], -np.ones(m)],
                  b_ub=h / norms, bounds=[(None, None)] * n + [(-1.0, None)])
    assert res.status == 0, res.message
    return float(res.fun)


def test_a_loose_tol_cannot_make_an_infeasible_point_solved():
    G = jnp.array([[1.0], [-1.0]])
    h = jnp.array([1.0, -1.03])
    for tol in (1e-2, 0.1):
        sol = solve_qp(jnp.ones(1), jnp.zeros(1), G, h, tol=tol)
        assert int(sol.status) == QPStatus.PRIMAL_INFEASIBLE, (tol, sol)


@pytest.mark.parametrize("tol", [0.0, -1e-3, 0.5, float("nan"), float("inf"), "x", 1e-20])
def test_tol_is_validated(tol):
    with pytest.raises(ValueError, match="tol"):
        solve_qp(jnp.ones(2), jnp.zeros(2), jnp.eye(2), jnp.ones(2), tol=tol)
    with pytest.raises(ValueError, match="tol"):
        solve_qp_batch(jnp.ones((1, 2)), jnp.zeros((1, 2)), jnp.eye(2)[None], jnp.ones((1, 2)),
                       tol=tol)


def test_gradients_of_problems_that_are_not_solved_are_zero():
    """solve_qp's docstring: a problem whose status is not SOLVED has zero cotangents, and
    the batch's other problems keep theirs."""
    P = jnp.ones((3, 2))
    q = jnp.array([[1.0, -1.0], [0.5, 0.5], [1.0, 1.0]])
    G = jnp.array([[[1.0, 1.0], [0.0, 0.0]], [[1.0, 0.0], [-1.0, 0.0]], [[1.0, 1.0], [1.0, -1.0]]])
    h = jnp.array([[0.5, 1.0], [-1.0, -1.0], [0.2, 0.3]])  # lane 1 infeasible

    def loss(q, h):
        sol = jax.vmap(solve_qp)(P, q, G, h)
        return jnp.sum(sol.z ** 2), sol.status

    (gq, gh), status = jax.grad(loss, argnums=(0, 1), has_aux=True)(q, h)
    assert list(np.asarray(status)) == [0, QPStatus.PRIMAL_INFEASIBLE, 0]
    assert np.all(np.asarray(gq[1]) == 0) and np.all(np.asarray(gh[1]) == 0)
    def one(q, h, k):
        return jnp.sum(solve_qp(P[k], q, G[k], h).z ** 2)

    for k in (0, 2):
        g1 = jax.grad(one, argnums=(0, 1))(q[k], h[k], k)
        np.testing.assert_allclose(gq[k], g1[0], atol=1e-12)
        np.testing.assert_allclose(gh[k], g1[1], atol=1e-12)
    assert np.any(np.asarray(gq[0]) != 0)


def test_positive_semidefinite_hessians_both_methods():
    # min 1/2 z1^2 + z2 s.t. z2 >= -1, z1 + z2 >= 0.5: on z2 = 0.5 - z1 the cost is
    # 1/2 z1^2 - z1 + 0.5, so z = (1, -0.5)
    P = jnp.array([1.0, 0.0])
    q = jnp.array([0.0, 1.0])
    G = jnp.array([[0.0, -1.0], [-1.0, -1.0]])
    h = jnp.array([1.0, -0.5])
    for method, atol in (("active_set", 1e-9), ("osqp", 1e-3)):
        sol = solve_qp(P, q, G, h, method=method)
        assert int(sol.status) == QPStatus.SOLVED, (method, sol)
        np.testing.assert_allclose(sol.z, [1.0, -0.5], atol=atol)
        sol = solve_qp(jnp.diag(P), q, G, h, method=method)  # dense and singular
        assert int(sol.status) == QPStatus.SOLVED, (method, sol)
        np.testing.assert_allclose(sol.z, [1.0, -0.5], atol=atol)
    # random rank-deficient dense Hessians, against DAQP on P + 1e-9 I
    rng = np.random.default_rng(8)
    for _ in range(10):
        X = rng.normal(size=(6, 3))
        Pd = X @ X.T
        qd = rng.normal(size=6)
        Gd = np.vstack([np.eye(6), -np.eye(6)])
        hd = np.ones(12)
        sol = _one(jnp.asarray(Pd), jnp.asarray(qd), jnp.asarray(Gd), jnp.asarray(hd))
        x, ok = reference_solve(Pd + 1e-9 * np.eye(6), qd, Gd, hd)
        assert ok and int(sol.status) == QPStatus.SOLVED, sol
        f_ours = 0.5 * sol.z @ Pd @ sol.z + qd @ sol.z
        f_ref = 0.5 * x @ Pd @ x + qd @ x
        assert f_ours <= f_ref + 1e-7 * max(1.0, abs(f_ref))
        assert _violation(Gd, hd, sol.z) <= 1e-9


def test_indefinite_hessian_is_not_convex():
    with pytest.raises(ValueError, match="positive semidefinite"):
        solve_qp(jnp.array([1.0, -1.0]), jnp.zeros(2), jnp.eye(2), jnp.ones(2))
    sol = _one(jnp.array([1.0, -1.0]), jnp.zeros(2), jnp.eye(2), jnp.ones(2))
    assert int(sol.status) == QPStatus.NOT_CONVEX
    sol = _one(jnp.array([[1.0, 2.0], [2.0, 1.0]]), jnp.zeros(2), jnp.eye(2), jnp.ones(2))
    assert int(sol.status) == QPStatus.NOT_CONVEX


def test_an_objective_unbounded_below_is_dual_infeasible():
    cases = [
        # z2 free with cost -z2
        (jnp.array([1.0, 0.0]), jnp.array([0.0, -1.0]), jnp.array([[1.0, 0.0]]),
         jnp.array([1.0]), None, None),
        # a linear program whose row leaves a ray open: z1 + z2 <= 1, cost -z1 + z2 ... along
        # (1, -1) the cost drops by 2 per unit
        (jnp.zeros(2), jnp.array([-1.0, 1.0]), jnp.array([[1.0, 1.0]]), jnp.array([1.0]),
         None, None),
        # bounded below by bounds on z1 only
        (jnp.array([0.0, 1.0]), jnp.array([-1.0, 0.0]), None, None, jnp.array([0.0, -1.0]),
         None),
    ]
    for P, q, G, h, lb, ub in cases:
        sol = _one(P, q, G, h, lb=lb, ub=ub)
        assert int(sol.status) == QPStatus.DUAL_INFEASIBLE, sol
        d = np.asarray(sol.z)
        assert np.max(np.abs(d)) == pytest.approx(1.0)
        assert np.max(np.abs(np.asarray(P) * d)) <= 1e-8
        assert float(q @ d) < -1e-3
        if G is not None:
            assert np.all(np.asarray(G) @ d <= 1e-8)
        if lb is not None:
            assert np.all(d[np.isfinite(np.asarray(lb))] >= -1e-8)


@pytest.mark.parametrize("dtype", DTYPES)
def test_a_small_curvature_or_a_far_row_is_bounded_not_dual_infeasible(dtype):
    """Two bounded problems whose proximal steps move along ``e_2`` by about one unit each,
    and which were once returned as unbounded along it:

    * ``P = diag(1e6, 1e-6)`` (positive definite; at the eigenvalue ratio where the solver
      takes proximal steps), ``q = -e_2``, ``z_1 <= 1``: least at ``z = (0, 1e6)``; ``|P e_2|
      = 1e-6`` is small against ``|P| = 1e6``, but the objective along ``e_2`` is least at
      ``t = 1e6``, below ``1 / ulp`` in both dtypes; at every scale of the objective;
    * ``P = diag(1, 0)``, ``q = -e_2``, ``z_1 + 1e-9 z_2 <= 1``, ``z_1 >= -1`` (float64):
      least at ``z = (-1, 2e9)``; ``G e_2 = 1e-9`` is small against ``|G| = 1``, but the
      row stops ``e_2`` at ``z_2 ~ 1e9``.

    ``P = diag(1, 0)`` with ``q = -e_2`` and no such row is unbounded along ``e_2``."""
    from prioqp_jax.qp.certificate import unbounded_certificate

    G, h = jnp.array([[1.0, 0.0]], dtype), jnp.array([1.0], dtype)
    none = jnp.zeros((0, 2), dtype), jnp.zeros((0,), dtype)
    free = jnp.full((2,), -jnp.inf, dtype), jnp.full((2,), jnp.inf, dtype)
    e2, z = jnp.array([0.0, 1.0], dtype), jnp.array([0.0, 1e3], dtype)
    for scale in (1e-30, 1.0, 1e30):
        P = jnp.array([1e6, 1e-6], dtype) * scale
        q = jnp.array([0.0, -1.0], dtype) * scale
        assert not bool(unbounded_certificate(P, q, G, h, *none, *free, e2, z))
        assert bool(unbounded_certificate(P.at[1].set(0.0), q, G, h, *none, *free, e2, z))
        sol = _one(P, q, G, h)
        assert int(sol.status) != QPStatus.DUAL_INFEASIBLE, (scale, sol)
        if int(sol.status) == QPStatus.SOLVED:
            np.testing.assert_allclose(sol.z, [0.0, 1e6], rtol=1e-3)
    if dtype == F64:
        P, q = jnp.array([1.0, 0.0]), jnp.array([0.0, -1.0])
        G, h = jnp.array([[1.0, 1e-9]]), jnp.array([1.0])
        lb = jnp.array([-1.0, -jnp.inf])
        assert not bool(unbounded_certificate(P, q, G, h, *none, lb, free[1], e2, z))
        sol = _one(P, q, G, h, lb=lb)
        assert int(sol.status) != QPStatus.DUAL_INFEASIBLE, sol
        if int(sol.status) == QPStatus.SOLVED:
            np.testing.assert_allclose(sol.z, [-1.0, 2e9], rtol=1e-6)


def test_a_variable_with_small_terms_must_be_stationary_to_be_solved():
    """``P = diag(1, s)``, ``q = (1, s)``, ``z_1 <= 10``: ``z = (-1, -1)`` whatever ``s``. At
    ``z = (-1, 0)`` stationarity is off by ``s`` -- within ``tol`` of the largest terms (1)
    for ``s = 1e-12``, but all of ``z_2``'s own; such a point was once SOLVED (the proximal
    steps for ``s = 1e-12`` reach ``z_2 = -2e-6``). ``kkt_residual`` measures each
    component against its own terms (down to rounding of the largest), so ``SOLVED`` means
    ``z_2 = -1``; at every scale of the objective."""
    from prioqp_jax.qp.certificate import kkt_residual

    G, h = jnp.array([[1.0, 0.0]]), jnp.array([10.0])
    none, no_bound = (jnp.zeros((0, 2)), jnp.zeros((0,))), jnp.full((2,), jnp.inf)
    for scale in (1e-100, 1.0, 1e100):
        for small in (1e-12, 1e-10):
            P, q = jnp.array([1.0, small]) * scale, jnp.array([1.0, small]) * scale
            zero = jnp.zeros(2)
            res = kkt_residual(P, q, G, h, *none, -no_bound, no_bound, jnp.array([-1.0, 0.0]),
                               jnp.zeros(1), jnp.zeros(0), zero, zero)
            assert float(res) >= 0.5, (scale, small, res)
            sol = _one(P, q, G, h)
            if int(sol.status) == QPStatus.SOLVED:
                np.testing.assert_allclose(sol.z, [-1.0, -1.0], rtol=1e-6)
            assert small == 1e-12 or int(sol.status) == QPStatus.SOLVED, (scale, small, sol)


# (the full suite; test_an_objective_unbounded_below_is_dual_infeasible in the edit loop)
@pytest.mark.slow
def test_a_random_unbounded_family_is_dual_infeasible():
    """The converse of the test above: objectives that are unbounded below (rank-deficient
    dense or singular diagonal ``P``, ``q'd < 0`` along a null direction ``d``, rows that
    leave ``d`` open -- some exactly parallel to it -- and variables scaled by 1e-3..1e3)
    are all ``DUAL_INFEASIBLE``, with a direction that keeps the certificate's promises:
    its checks are strict, not so strict that a direction computed in floating point
    fails them (a dense ``P``'s null direction has ``d'Pd`` at the rounding of its terms)."""
    rng = np.random.default_rng(11)
    B, n, m = 64, 6, 8
    Ps, qs, Gs = [], [], []
    for i in range(B):
        X = rng.normal(size=(n, 3))
        P = X @ X.T if i % 2 else np.diag(np.r_[rng.uniform(0.5, 2.0, 3), np.zeros(3)])
        null = np.linalg.eigh(P)[1][:, :3] if i % 2 else np.eye(n)[:, 3:]
        d = null @ rng.normal(size=3)
        d /= np.max(np.abs(d))
        q = rng.normal(size=n)
        q -= (q @ d + 1.0) * d / (d @ d)  # q'd = -1
        G = rng.normal(size=(m, n))
        G -= np.maximum(G @ d, 0.0)[:, None] * 2 * d / (d @ d)  # G d <= 0
        G[:2] -= np.outer(G[:2] @ d, d) / (d @ d)  # G d = 0
        scale = 10.0 ** rng.uniform(-3, 3) if i % 4 >= 2 else 1.0
        Ps.append(P / scale**2)
        qs.append(q / scale)
        Gs.append(G / scale)
    P, q, G = (jnp.asarray(np.array(a)) for a in (Ps, qs, Gs))
    h = jnp.asarray(rng.uniform(0.5, 2.0, (B, m)))
    sol = solve_qp_batch(P, q, G, h)
    assert np.all(np.asarray(sol.status) == QPStatus.DUAL_INFEASIBLE), np.asarray(sol.status)
    d = np.asarray(sol.z)
    np.testing.assert_allclose(np.max(np.abs(d), axis=1), 1.0)
    assert np.all(np.einsum("bi,bi->b", np.asarray(q), d) < 0)
    assert np.all(np.einsum("bij,bj->bi", np.asarray(G), d)
                  <= 1e-8 * np.max(np.abs(np.asarray(G)), axis=2))
    Pd = np.einsum("bij,bj->bi", np.asarray(P), d)
    P_norm = np.max(np.sum(np.abs(np.asarray(P)), axis=2), axis=1)
    assert np.all(np.max(np.abs(Pd), axis=1) <= np.sqrt(np.finfo(np.float64).eps) * P_norm)


# --------------------------------------------------------------------------- the controller


def _hexagon_f(dtype):
    """The hexagon's four analytic tasks, a state and K, in ``dtype``."""
    from prioqp_jax.paper.hexagon import HEXAGON_GOALS, hexagon_tasks

    tasks = jax.tree_util.tree_map(lambda a: jnp.asarray(a, dtype),
                                   hexagon_tasks(np.asarray(HEXAGON_GOALS)))
    x = jnp.asarray(np.random.default_rng(3).uniform(-2, 2, 12), dtype)
    return tasks, x


@pytest.mark.parametrize("dtype", DTYPES)
def test_an_inactive_speed_limit_leaves_the_control_unchanged(dtype):
    """A speed limit far above the demanded speeds is inactive: u is the unlimited u,
    SOLVED, at every magnitude up to the dtype's largest (once read as scale, it gave u = 0
    with SOLVED)."""
    from prioqp_jax.controller import ControllerConfig, prioritized_control
    from prioqp_jax.dynamics import single_integrator_team
    from prioqp_jax.priority import priority_matrix

    tasks, x = _hexagon_f(dtype)
    K = jnp.asarray(priority_matrix([[1, 2, 3], [0]], 4, 1e-3), dtype)
    kappa = jnp.asarray(10.0, dtype)
    free = prioritized_control(ControllerConfig(single_integrator_team(6)), x, tasks, K, kappa)
    assert int(free.status) == QPStatus.SOLVED
    speed = float(jnp.max(jnp.abs(free.u)))
    assert 0.1 < speed < 1e2  # the robots do move, well below every limit below
    rtol = 1e-4 if dtype == F32 else 1e-9
    for limit in [1e3, 1e6, 1e13, 1e16, 0.5 * _max_for(dtype)]:
        out = prioritized_control(ControllerConfig(single_integrator_team(6), speed_limit=limit),
                                  x, tasks, K, kappa)
        assert int(out.status) == QPStatus.SOLVED, limit
        np.testing.assert_allclose(out.u, free.u, rtol=rtol, atol=rtol * speed, err_msg=str(limit))


@pytest.mark.parametrize("dtype", [F32, pytest.param(F64, marks=pytest.mark.slow)])
def test_a_solved_speed_limit_holds_at_its_own_scale(dtype):
    """Controller QPs whose speed limits are bounds: every SOLVED input is within its limit
    to tol relative to the limit itself, however large the slacks of the same point (once
    measured against |z|_inf, a float32 point with a slack of 1.6e4 was SOLVED with an input
    of -1.22 under a limit of 0.089)."""
    from prioqp_jax.qp.problems import controller_family

    N, M, B = 6, 4, 2000
    P, q, G, h, _, _ = controller_family(np.random.default_rng(0), B, N, M, speed_limits=True)
    nu, n = 2 * N, P.shape[1]
    rows = G.shape[1] - 2 * nu  # the speed-limit rows become bounds on the inputs
    vmax = np.broadcast_to(h[:, -1:], (B, nu))
    lb = np.concatenate([-vmax, np.full((B, n - nu), -np.inf)], axis=1)
    ub = np.concatenate([vmax, np.full((B, n - nu), np.inf)], axis=1)
    args = [jnp.asarray(x, dtype) for x in (P, q, G[:, :rows], h[:, :rows], lb, ub)]
    sol = solve_qp_batch(*args[:4], lb=args[4], ub=args[5])
    solved = np.asarray(sol.status) == QPStatus.SOLVED
    assert solved.mean() > 0.8
    z = np.asarray(sol.z, np.float64)[solved, :nu]
    limit = np.asarray(args[5], np.float64)[solved, :nu]  # the limit as the solver saw it
    over = np.maximum(np.abs(z) - limit, 0.0) / np.maximum(limit, np.abs(z))
    assert over.max() <= default_tol(dtype), (over.max(), np.unravel_index(over.argmax(),
                                                                           over.shape))


def _rows_beside_a_large_slack(rng, B, dtype):
    """z = (u (4,), s (2,)): min |u|^2 + 0.01 |s|^2 with three rows on u alone (a u <= b,
    b < 0: safety-like rows, active), two task-like rows a u - s_i <= -c_i that force each
    slack above c_i ~ 10^U(2, 8), and |u| <= 0.5 as bounds."""
    n = 6
    P = np.concatenate([np.ones((B, 4)), np.full((B, 2), 1e-2)], axis=1)
    G = np.zeros((B, 5, n))
    G[:, :3, :4] = rng.normal(size=(B, 3, 4))
    G[:, 3:, :4] = rng.normal(size=(B, 2, 4))
    G[:, 3, 4] = G[:, 4, 5] = -1.0
    big = 10.0 ** rng.uniform(2, 8, (B, 1))
    h = np.concatenate([-0.5 * np.abs(rng.normal(size=(B, 3))), -big * rng.uniform(0.5, 2, (B, 2))],
                       axis=1)
    lb = np.concatenate([np.full((B, 4), -0.5), np.full((B, 2), -np.inf)], axis=1)
    ub = -lb
    ub[:, 4:] = np.inf
    return [jnp.asarray(x, dtype) for x in (P, np.zeros((B, n)), G, h, lb, ub)]


@pytest.mark.parametrize("dtype", DTYPES)
def test_a_solved_row_holds_at_its_own_scale_beside_a_large_slack(dtype):
    """Every row of a SOLVED point holds to tol relative to its own scale, its right-hand
    side and largest term (at least |G_i|_inf |z|_inf / 64), or within 64 ulp of |G_i|_inf
    |z|_inf (certificate._row_violation): measured against |G_i|_inf |z|_inf alone, a
    float32 point whose slacks were ~1e4 was SOLVED with a row on the inputs violated by
    146 % of its own terms, a float64 point with slacks ~1e8 by 64 %."""
    P, q, G, h, lb, ub = _rows_beside_a_large_slack(np.random.default_rng(5), 512, dtype)
    sol = solve_qp_batch(P, q, G, h, lb=lb, ub=ub)
    status = np.asarray(sol.status)
    solved = status == QPStatus.SOLVED
    assert solved.sum() >= 150, np.bincount(status)
    G64, h64 = np.asarray(G, np.float64)[solved], np.asarray(h, np.float64)[solved]
    z = np.asarray(sol.z, np.float64)[solved]
    excess = np.maximum(np.einsum("bij,bj->bi", G64, z) - h64, 0.0)
    own = np.maximum(np.abs(h64), np.max(np.abs(G64) * np.abs(z)[:, None, :], axis=2))
    largest = np.max(np.abs(G64), axis=2) * np.max(np.abs(z), axis=1)[:, None]
    allowed = np.maximum(default_tol(dtype) * np.maximum(own, largest / 64),
                         64 * np.finfo(dtype).eps * largest)
    assert np.all(excess <= allowed), np.max(excess / allowed)
    # the family is the hard case: the safety-like rows' own terms are far below the slacks
    assert np.mean(largest[:, :3].min(axis=1) > 1e3 * own[:, :3].max(axis=1)) > 0.5


def test_the_rounding_allowance_of_a_variable_is_its_face_rows_largest_term():
    """`face_row_scale` against a loop: for each variable, the largest ``max_k |M_ik z_k| /
    |M_ij|`` over the active rows that contain it; rows that do not contain it or are not
    active do not count, and a variable in no active row gets 0."""
    from prioqp_jax.qp.stages import face_row_scale

    rng = np.random.default_rng(3)
    r, n = 7, 9
    M = rng.normal(size=(r, n)) * 10.0 ** rng.uniform(-6, 6, size=(r, n))
    M[rng.random((r, n)) < 0.4] = 0.0
    M[:, -1] = 0.0  # the last variable sits in no row
    z = rng.normal(size=n) * 10.0 ** rng.uniform(-3, 3, size=n)
    active = rng.random(r) < 0.6
    expected = np.zeros(n)
    for j in range(n):
        for i in range(r):
            if active[i] and M[i, j] != 0:
                expected[j] = max(expected[j], np.max(np.abs(M[i] * z)) / abs(M[i, j]))
    got = np.asarray(face_row_scale(jnp.asarray(M), jnp.asarray(z), jnp.asarray(active)))
    np.testing.assert_allclose(got, expected, rtol=1e-15)
    assert got[-1] == 0.0 and np.all(got[:-1] >= 0.0)


@pytest.mark.parametrize("dtype", DTYPES)
def test_an_arena_smaller_than_the_team_is_primal_infeasible(dtype):
    """Hard arena rows no admissible input can satisfy (robots 2 units outside a 0.2-wide
    arena, speed limit 0.5): PRIMAL_INFEASIBLE with a Farkas certificate, never SOLVED or
    INACCURATE."""
    from prioqp_jax.controller import ControllerConfig, build_qp, prioritized_control
    from prioqp_jax.dynamics import single_integrator_team
    from prioqp_jax.priority import priority_matrix
    from prioqp_jax.qp.certificate import farkas_certificate
    from prioqp_jax.safety import safety_constraints

    tasks, x = _hexagon_f(dtype)
    x = x.at[0].set(2.0)  # robot 1 is outside the arena by at least 1.9
    safety = safety_constraints(6, arena=((-0.1, -0.1), (0.1, 0.1)), gamma=1.0)
    config = ControllerConfig(single_integrator_team(6), speed_limit=0.5, safety=safety)
    K = jnp.asarray(priority_matrix([[1, 2, 3], [0]], 4, 1e-3), dtype)
    out = prioritized_control(config, x, tasks, K, jnp.asarray(10.0, dtype))
    assert int(out.status) == QPStatus.PRIMAL_INFEASIBLE, QPStatus.message(int(out.status))
    qp, _ = build_qp(config, x, tasks, K, jnp.asarray(10.0, dtype))
    s = out.qp
    assert bool(farkas_certificate(qp.G, qp.h, jnp.zeros((0, qp.G.shape[1]), dtype),
                                   jnp.zeros((0,), dtype), qp.lb, qp.ub, s.y_ineq, s.y_eq,
                                   s.y_lb, s.y_ub))
    # the certificate by hand: y >= 0 with G'y + y_ub - y_lb = 0 and h'y + ub'y_ub - lb'y_lb < 0
    y, yu, yl = (np.asarray(a, np.float64) for a in (s.y_ineq, s.y_ub, s.y_lb))
    G, h = np.asarray(qp.G, np.float64), np.asarray(qp.h, np.float64)
    lb, ub = np.asarray(qp.lb, np.float64), np.asarray(qp.ub, np.float64)
    assert min(y.min(), yu.min(), yl.min()) >= 0
    gap = h @ y + np.where(yu > 0, ub, 0) @ yu - np.where(yl > 0, lb, 0) @ yl
    assert gap < 0
    assert np.max(np.abs(G.T @ y + yu - yl)) <= 1e-3 * abs(gap)


def _slack_heavy_controller_qp(dtype):
    """A float32 Monte-Carlo step's QP (``prioqp montecarlo --dtype float32``, seed 0, team
    337, step 614): 12 inputs in [-0.5, 0.5], 4 free slacks, 4 task rows, 3 priority rows
    with l = 0.0138 and the all-pairs stack's zero padding row. Feasible (every controller
    QP is: the slacks are free), its solution has slacks up to ~400."""
    l = 0.013824413530528545
    G = np.zeros((8, 16))
    G[0, :12] = [-0.6554736495018005, -0.2974162995815277, -0.005097778979688883,
                 0.0057708085514605045, 0.008877813816070557, 0.47693949937820435,
                 -0.006980127189308405, -0.005688372068107128, 0.38733193278312683,
                 -0.1747317612171173, 0.27134183049201965, -0.004873910453170538]
    G[1, :2] = [0.9117650389671326, 0.4107121527194977]
    G[2, 2:4] = [0.7401225566864014, 0.6724720597267151]
    G[3, 4:6] = [0.0845353752374649, -0.9964205026626587]
    G[np.arange(4), 12 + np.arange(4)] = -1.0
    G[4, [12, 13]] = [-l, 1.0]
    G[5, [12, 14]] = [1.0, -l]
    G[6, [14, 15]] = [1.0, -l]
    h = np.array([-0.4160594642162323, -0.46583205461502075, -0.3276592493057251,
                  -0.29289183020591736, 0.0, 0.0, 0.0, 0.0])
    P = np.r_[np.full(12, 2.0), np.full(4, 142.77392578125)]
    lb = np.r_[np.full(12, -0.5), np.full(4, -np.inf)]
    return tuple(jnp.asarray(a, dtype) for a in (P, np.zeros(16), G, h, lb, -lb))


def test_a_feasible_problem_whose_slacks_are_large_is_never_primal_infeasible():
    """The multipliers below (float32's, at XLA's default optimization) are no Farkas
    certificate: their residual ``G'y + y_ub - y_lb`` on the last slack's column is 1.9e-4,
    the whole of that column's terms (the largest column's are 2.0), and a slack of ~400
    closes their gap of -0.076: the certificate must rule out every ``|z|_inf < 1 /
    sqrt(ulp)``, so the status is never PRIMAL_INFEASIBLE; float64 solves the problem."""
    from prioqp_jax.qp.certificate import farkas_certificate

    y = [0.9900879263877869, 0.7169734835624695, 0.0, 0.0, 0.7169763445854187, 1.0,
         0.013913825154304504, 0.0]
    y_lb = [0.004733245819807053, 0.0, 0.0, 0.005716265179216862, 0.008790559135377407,
            0.47221457958221436, 0.0, 0.0, 0.3834907114505768, 0.0, 0.26865243911743164, 0.0,
            0.0, 0.0, 0.0, 0.0]
    y_ub = [0.0, 0.0, 0.00504376320168376, 0.0, 0.0, 0.0, 0.006915445439517498,
            0.005632202140986919, 0.0, 0.17299936711788177, 0.0, 0.004824170842766762, 0.0,
            0.0, 0.0, 0.0]
    P, q, G, h, lb, ub = _slack_heavy_controller_qp(F32)
    A, b = jnp.zeros((0, 16), F32), jnp.zeros((0,), F32)  # no equality rows
    assert not bool(farkas_certificate(G, h, A, b, lb, ub, jnp.asarray(y, F32), b,
                                       jnp.asarray(y_lb, F32), jnp.asarray(y_ub, F32)))
    sol = solve_qp(P, q, G, h, lb=lb, ub=ub)
    assert int(sol.status) != QPStatus.PRIMAL_INFEASIBLE, sol
    P, q, G, h, lb, ub = _slack_heavy_controller_qp(F64)
    sol = solve_qp(P, q, G, h, lb=lb, ub=ub)
    assert int(sol.status) == QPStatus.SOLVED
    assert float(jnp.max(sol.z[12:])) > 100  # the large slacks that make it feasible
    assert _violation(G, h, sol.z) <= 1e-12
