"""The principal-pivoting fast path (prioqp_jax.qp.pivot) and how the solvers use it."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from prioqp_jax import QPStatus, solve_qp
from prioqp_jax.qp import solve_qp_batch
from prioqp_jax.qp.pivot import principal_pivoting
from prioqp_jax.qp.problems import compare_to_reference, controller_family, dense_family
from prioqp_jax.qp.scaling import scale
from prioqp_jax.qp.stages import LaneData, Settings, Stage, empty_result, fast_stage, qr_stage

EPS = 1e-12
# jitted once (one problem shape per test): eager calls would re-trace the while loop
_pivot = jax.jit(principal_pivoting, static_argnames=("eps", "tol", "max_pivots"))


def _dual(batch, k):
    """Scaled dual (H, c) of problem k of a diagonal-P batch, as the solver builds it."""
    P, q, G, h = (jnp.asarray(x[k]) for x in batch[:4])
    m = G.shape[0]
    inf = jnp.full(q.shape, jnp.inf)
    sq = scale(jnp.sqrt(P), q, G, h, jnp.zeros((m,), bool), -inf, inf, True)
    return np.asarray(sq.H), np.asarray(sq.c)


def _stage(fn, batch, prev=None, max_iter=None):
    """A stage of the solver on every problem of a diagonal-P batch (float64 settings)."""
    P, q, G, h = (jnp.asarray(x) for x in batch[:4])
    B, n = q.shape
    m = G.shape[1]
    inf = jnp.full((B, n), jnp.inf)
    data = LaneData(P, q, G, h, jnp.zeros((B, 0, n)), jnp.zeros((B, 0)), -inf, inf)
    cfg = Settings(tol=1e-13, eps=EPS, max_iter=max_iter or 3 * m + 20, box=False,
                   bound_rows=False)
    if prev is None:
        prev = jax.vmap(lambda _: empty_result(n, m, jnp.float64, Stage.FAST))(jnp.arange(B))
    return jax.jit(jax.vmap(lambda d, p: fn(d, jnp.zeros(n), p, cfg)))(data, prev)


def test_basis_solves_the_regularized_lcp_and_tableau_is_the_face_inverse():
    rng = np.random.default_rng(0)
    batch = controller_family(rng, 40, 3, 3, repeat=1)
    well = 0
    for k in range(40):
        H, c = _dual(batch, k)
        m = H.shape[0]
        pr = _pivot(jnp.asarray(H), jnp.asarray(c), jnp.zeros(m, bool), jnp.zeros(m, bool),
                    eps=EPS, tol=1e-13, max_pivots=50)
        assert bool(pr.done)
        a = np.asarray(pr.basis)
        w = np.asarray(pr.w)
        M = H + EPS * np.eye(m)
        s = M @ w + c
        # complementarity of the regularized LCP, checked in plain NumPy
        assert np.all(w >= 0) and np.all(w[~a] == 0)
        np.testing.assert_allclose(s[a], 0.0, atol=1e-9 * max(1.0, np.abs(w).max()))
        assert np.all(s[~a] >= -1e-9)
        Maa = M[np.ix_(a, a)]
        # the face inverse, where NumPy's own inverse is trustworthy (dependent rows make
        # M_aa's condition number ~1/eps)
        if a.any() and np.linalg.cond(Maa) < 1e6:
            well += 1
            Minv = np.linalg.inv(Maa)
            T = np.asarray(pr.T)[np.ix_(a, a)]
            np.testing.assert_allclose(T, Minv, rtol=1e-8, atol=1e-10 * np.abs(Minv).max())
    assert well >= 20


def test_warm_start_from_the_optimal_face_needs_no_rule_pivot():
    rng = np.random.default_rng(1)
    batch = controller_family(rng, 20, 4, 3, repeat=0)
    for k in range(20):
        H, c = _dual(batch, k)
        m = H.shape[0]
        args = (jnp.asarray(H), jnp.asarray(c), jnp.zeros(m, bool))
        cold = _pivot(*args, jnp.zeros(m, bool), eps=EPS, tol=1e-13, max_pivots=50)
        warm = _pivot(*args, cold.basis, eps=EPS, tol=1e-13, max_pivots=50)
        assert bool(warm.done) and int(warm.iterations) == 0
        np.testing.assert_allclose(warm.w, cold.w, atol=1e-10)


# (the full suite; a tiny budget's hand-over in the edit loop: the test below)
@pytest.mark.slow
def test_pivot_cap_hands_over_to_the_safeguarded_path():
    rng = np.random.default_rng(2)
    batch = dense_family(rng, 30, 6, 12, diagonal=True)
    # a budget of 2 (one rule pivot) leaves most problems to the later stages ...
    fast = _stage(fast_stage, batch, max_iter=2)
    assert np.sum(np.asarray(fast.stage) != Stage.DONE) >= 10
    # ... which solve them; the full budget matches the reference everywhere
    sol = jax.vmap(lambda *a: solve_qp(*a, max_iter=50))(*(jnp.asarray(x) for x in batch[:4]))
    assert np.all(np.asarray(sol.status) == QPStatus.SOLVED)
    r = compare_to_reference(batch, sol.z, sol.status, solver="quadprog")
    assert r["disagree"] == 0 and r["agree"] >= 29, r


def test_vmap_gathers_fallback_lanes_and_matches_single_solves():
    """Under vmap, lanes the fast path cannot certify (non-finite data, infeasible, tiny
    iteration budget) are re-solved apart; every lane equals its single-problem solve."""
    rng = np.random.default_rng(3)
    batch = controller_family(rng, 48, 3, 3, repeat=1)
    P, q, G, h = (jnp.asarray(x) for x in batch[:4])
    h = h.at[5, 0].set(jnp.nan)  # NONFINITE_INPUT
    G = G.at[7].set(0.0).at[7, 0, 0].set(1.0)
    h = h.at[7, 0].set(-1.0)  # row 0 of problem 7: z_0 <= -1 ...
    G = G.at[7, 1, 0].set(-1.0)
    h = h.at[7, 1].set(-1.0)  # ... and -z_0 <= -1: infeasible
    vm = jax.jit(jax.vmap(solve_qp))(P, q, G, h)
    st = np.asarray(vm.status)
    assert st[5] == QPStatus.NONFINITE_INPUT and st[7] == QPStatus.PRIMAL_INFEASIBLE
    assert np.all(np.isfinite(np.asarray(vm.z)))
    for k in range(48):
        one = solve_qp(P[k], q[k], G[k], h[k])
        assert int(one.status) == st[k], k
        np.testing.assert_allclose(vm.z[k], one.z, rtol=1e-9, atol=1e-9)


# (the full suite; dense Hessians in the edit loop: see test_qp.test_dense_vs_quadprog)
@pytest.mark.slow
def test_solve_qp_batch_dense_hessian_and_equalities_match_vmap():
    rng = np.random.default_rng(4)
    batch = dense_family(rng, 70, 7, 9, p=2, diagonal=False)
    d = [jnp.asarray(x) for x in batch]
    fast = solve_qp_batch(*d, chunk=16)  # 70 = 4 chunks + 2 padded
    slow = jax.jit(jax.vmap(solve_qp))(*d)
    np.testing.assert_array_equal(fast.status, slow.status)
    np.testing.assert_allclose(fast.z, slow.z, rtol=1e-9, atol=1e-9)
    # (multipliers are not unique: 11 rows in 7 dimensions are dependent when active)
    r = compare_to_reference(batch, fast.z, fast.status, solver="quadprog")
    assert r["disagree"] == 0 and r["agree"] + r["certified"] == r["n"], r


@pytest.mark.slow
def test_solve_qp_batch_gradient_matches_vmap_gradient():
    rng = np.random.default_rng(5)
    batch = controller_family(rng, 24, 2, 3, repeat=0)
    P, q, G, h = (jnp.asarray(x) for x in batch[:4])
    w = jnp.asarray(rng.standard_normal(q.shape))

    def loss_batch(q, h):
        return jnp.sum(w * solve_qp_batch(P, q, G, h, chunk=8).z)

    def loss_vmap(q, h):
        return jnp.sum(w * jax.vmap(solve_qp)(P, q, G, h).z)

    gb = jax.grad(loss_batch, argnums=(0, 1))(q, h)
    gv = jax.grad(loss_vmap, argnums=(0, 1))(q, h)
    for a, b in zip(gb, gv, strict=True):
        np.testing.assert_allclose(a, b, rtol=1e-8, atol=1e-10)


@pytest.mark.slow
def test_nested_vmap_and_unbatched_arguments():
    rng = np.random.default_rng(6)
    b = controller_family(rng, 12, 2, 3, repeat=0)
    P, q, G, h = (jnp.asarray(x) for x in b[:4])
    flat = jax.vmap(solve_qp)(P, q, G, h)
    nested = jax.jit(jax.vmap(jax.vmap(solve_qp)))(
        *(x.reshape((3, 4) + x.shape[1:]) for x in (P, q, G, h)))
    np.testing.assert_allclose(np.asarray(nested.z).reshape(flat.z.shape), flat.z, atol=1e-12)
    shared = jax.vmap(solve_qp, in_axes=(None, 0, 0, 0))(P[0], q[:4], G[:4], h[:4])
    for i in range(4):
        one = solve_qp(P[0], q[i], G[i], h[i])
        np.testing.assert_allclose(shared.z[i], one.z, atol=1e-12)


def test_float64_faces_the_fast_path_cannot_certify_are_settled_by_the_qr_stage():
    """float64: the fast path flags what its tableau polish cannot certify (dependent active
    rows: the regularized face inverse has entries ~1/eps) for the QR face solve, which
    settles them from the fast path's own face; solve_qp_batch then matches DAQP there."""
    rng = np.random.default_rng(0)
    B = 2048
    batch = controller_family(rng, B, 6, 4, repeat=0)
    fast = _stage(fast_stage, batch)
    stage = np.asarray(fast.stage)
    flagged = np.flatnonzero(stage == Stage.QR)
    assert len(flagged) >= 3 and not np.any(stage == Stage.SAFEGUARD), np.bincount(stage)
    qr = _stage(qr_stage, batch, prev=fast)
    assert np.all(np.asarray(qr.stage)[flagged] == Stage.DONE)
    sol = solve_qp_batch(*(jnp.asarray(x) for x in batch[:4]))
    assert np.all(np.asarray(sol.status)[flagged] == QPStatus.SOLVED)
    # (the same QR solve; gathered into other lane counts it may round differently)
    np.testing.assert_allclose(np.asarray(sol.z)[flagged], np.asarray(qr.z)[flagged],
                               rtol=1e-12, atol=1e-14)
    sub = type(batch)(*(np.asarray(x)[flagged] for x in batch))
    r = compare_to_reference(sub, np.asarray(sol.z)[flagged], np.asarray(sol.status)[flagged])
    assert r["disagree"] == 0 and r["agree"] + r["certified"] == len(flagged), r


def test_box_face_solve_is_the_row_face_solve_without_bound_rows():
    """The QR face solve with bounds as bounds (free variables only in the QR) reaches
    DAQP's point from the empty face and from DAQP's own face, with the bound rows' QR
    (face_solve on the rows-only view) agreeing."""
    from prioqp_jax.qp.face import box_face_solve, face_solve
    from prioqp_jax.qp.problems import reference_solve
    from prioqp_jax.qp.rows import RowQP

    rng = np.random.default_rng(3)
    B, n, k = 40, 4, 3
    C = rng.normal(size=(B, k, n))
    C /= np.linalg.norm(C, axis=-1, keepdims=True)
    d = rng.uniform(-0.5, 0.5, size=(B, k))
    q = rng.normal(size=(B, n)) * 2
    lo, hi = -rng.uniform(0.2, 1, size=(B, n)), rng.uniform(0.2, 1, size=(B, n))
    lo[:, 0] = -np.inf  # an absent bound
    is_eq = np.zeros(k, bool)
    ref, faces = [], []
    for i in range(B):
        fin = np.isfinite(lo[i])
        G2 = np.vstack([C[i], np.eye(n), -np.eye(n)[fin]])
        h2 = np.concatenate([d[i], hi[i], -lo[i][fin]])
        x, ok = reference_solve(np.ones(n), q[i], G2, h2)
        assert ok
        ref.append(x)
        faces.append((np.abs(C[i] @ x - d[i]) <= 1e-10, np.abs(x - hi[i]) <= 1e-10,
                      np.abs(x - lo[i]) <= 1e-10))
    ref = np.array(ref)
    a0 = np.array([f[0] for f in faces], float)
    fh0, fl0 = np.array([f[1] for f in faces]), np.array([f[2] for f in faces])
    eq = jnp.asarray(is_eq)

    @jax.jit
    @jax.vmap
    def both(C, d, q, lo, hi, w, fh, fl):
        pt = box_face_solve(C, d, q, lo, hi, eq, w, fh, fl, 1e-13, passes=16)
        eye = jnp.eye(n)
        has_lo = lo > -jnp.inf
        Cr = jnp.concatenate([C, eye, jnp.where(has_lo[:, None], -eye, 0.0)])
        dr = jnp.concatenate([d, hi, jnp.where(has_lo, -lo, 1.0)])
        er = jnp.concatenate([eq, jnp.zeros(2 * n, bool)])
        wr = jnp.concatenate([w, fh.astype(w.dtype), fl.astype(w.dtype)])
        rq = RowQP(Cr, dr, q, er, Cr @ Cr.T, dr + Cr @ q)
        zr, _, err_r = face_solve(rq, wr, 1e-13, passes=16)
        return pt.zt, pt.err, zr, err_r

    args = tuple(map(jnp.asarray, (C, d, q, lo, hi)))
    none = jnp.zeros((B, n), bool)
    for w, fh, fl in [(jnp.zeros((B, k)), none, none), (jnp.asarray(a0), fh0, fl0)]:
        z, err, zr, err_r = both(*args, w, jnp.asarray(fh), jnp.asarray(fl))
        assert float(jnp.max(err)) <= 1e-12
        np.testing.assert_allclose(np.asarray(z), ref, atol=1e-9)
        np.testing.assert_allclose(np.asarray(zr), ref, atol=1e-9)
