"""solve_qp (active set) against DAQP/quadprog, statuses, validation, jit/vmap/loop agreement."""

from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from prioqp_jax import QPSolution, QPStatus, solve_qp, solve_qp_batch
from prioqp_jax.qp import cold_start, default_tol, solve_settings
from prioqp_jax.qp.problems import (
    QPBatch,
    compare_to_reference,
    controller_family,
    dense_family,
    reference_solve,
)
from prioqp_jax.qp.scaling import bound_rows
from prioqp_jax.qp.stages import LaneData, Stage, empty_result, face_slots, warm_stage

#: ``jit(vmap(solve_qp))`` on ``(P, q, G, h, A, b)``: one jitted function, so that tests of
#: one shape share its compiled program.
_vm = jax.jit(jax.vmap(solve_qp))
#: The same on ``(P, q, G, h, lb, ub, init)`` (``init``: a batched warm start, or None).
_vm_bounded = jax.jit(jax.vmap(lambda P, q, G, h, lb, ub, init: solve_qp(
    P, q, G, h, lb=lb, ub=ub, init=init)))


def _check_against_reference(batch, sol, solver="daqp", tol=1e-8, max_cert=0.015,
                             max_flagged=0.0, max_ref_failed=0.0):
    st = np.asarray(sol.status)
    assert np.all(np.isfinite(np.asarray(sol.z)))
    r = compare_to_reference(batch, sol.z, st, tol=tol, solver=solver)
    assert r["disagree"] == 0, f"{r['disagree']} disagreements, e.g. problem {r['bad'][:5]}"
    # references fail only on absurdly scaled members (slacks ~ 1/l^levels)
    assert r["ref_failed"] <= max_ref_failed * r["n"], r
    assert r["certified"] <= max_cert * r["n"], r
    # ill-conditioned members may come back INACCURATE (never a wrong SOLVED)
    assert r["flagged"] <= max_flagged * r["n"], r
    return r


# (N, M, speed limits, tolerance, allowed INACCURATE fraction, allowed reference failures).
# With speed limits and l ~ 1e-6 the slacks reach 1/l^levels: DAQP and quadprog fail on
# ~8% of those, and we flag ~10% INACCURATE (see the README note).
@pytest.mark.parametrize("N,M,speed,tol,flag,rfail", [
    (6, 4, True, 1e-8, 0.15, 0.12)])  # without speed limits: tests/test_qp_family.py
def test_controller_family_small_vs_daqp(N, M, speed, tol, flag, rfail):
    rng = np.random.default_rng(N * 100 + M + speed)
    batch = controller_family(rng, 300, N, M, speed_limits=speed)
    sol = _vm(*map(jnp.asarray, batch))
    _check_against_reference(batch, sol, tol=tol, max_flagged=flag, max_ref_failed=rfail)


# (the dense Hessian in the full suite; in the edit loop dense Hessians are solved by
# test_max_iter_gives_status_and_best_iterate, with an equality row by test_qp_diff's VJP)
@pytest.mark.parametrize("diagonal", [True, pytest.param(False, marks=pytest.mark.slow)])
def test_dense_vs_quadprog(diagonal):
    rng = np.random.default_rng(1 + diagonal)
    batch = dense_family(rng, 300, 8, 12, p=2, diagonal=diagonal)
    sol = _vm(*map(jnp.asarray, batch))
    _check_against_reference(batch, sol, solver="quadprog", max_flagged=0.01)


def test_result_is_named_pytree():
    sol = solve_qp(jnp.ones(2), jnp.array([1.0, -1.0]), jnp.array([[1.0, 1.0]]), jnp.array([0.5]))
    assert isinstance(sol, QPSolution)
    assert sol.z.shape == (2,) and sol.y_ineq.shape == (1,) and sol.y_eq.shape == (0,)
    assert sol.status.dtype == jnp.int32 and sol.iterations.dtype == jnp.int32
    leaves = jax.tree_util.tree_leaves(sol)
    assert len(leaves) == 8
    assert sol.y_lb.shape == (2,) and sol.y_ub.shape == (2,)
    assert int(sol.status) == QPStatus.SOLVED
    # unconstrained minimizer (-1, 1) satisfies z1 + z2 <= 0.5
    np.testing.assert_allclose(sol.z, [-1.0, 1.0], atol=1e-12)


def test_status_messages():
    for code in QPStatus:
        assert isinstance(QPStatus.message(code), str) and len(QPStatus.message(code)) > 20
    assert QPStatus.SOLVED == 0 and QPStatus.MAX_ITER == 1 and QPStatus.NONFINITE_INPUT == 2
    assert "unknown" in QPStatus.message(99)


def test_nonfinite_input_gives_status_and_finite_z():
    P = jnp.ones(3)
    G = jnp.eye(3)
    f = jax.jit(solve_qp)
    # (h = +inf is an absent row, see tests/test_qp_honest.py; -inf and NaN are not data)
    for bad in [("q", jnp.array([jnp.nan, 0.0, 1.0])), ("h", jnp.array([1.0, -jnp.inf, 0.0])),
                ("h", jnp.array([1.0, jnp.nan, 0.0]))]:
        q = bad[1] if bad[0] == "q" else jnp.zeros(3)
        h = bad[1] if bad[0] == "h" else jnp.ones(3)
        sol = f(P, q, G, h)
        assert int(sol.status) == QPStatus.NONFINITE_INPUT
        assert np.all(np.isfinite(sol.z)) and np.all(np.isfinite(sol.y_ineq))
        assert np.isfinite(float(sol.kkt_residual))


def test_max_iter_gives_status_and_best_iterate():
    # (a problem that one iteration cannot solve: a point that already satisfies the KKT
    # conditions within tol is SOLVED however it was reached)
    rng = np.random.default_rng(6)
    batch = dense_family(rng, 1, 8, 14)
    args = [jnp.asarray(x[0]) for x in batch]
    sol = solve_qp(*args, max_iter=1)
    assert int(sol.status) == QPStatus.MAX_ITER
    assert int(sol.iterations) == 1
    assert np.all(np.isfinite(sol.z))
    full = solve_qp(*args)
    assert int(full.status) == QPStatus.SOLVED
    assert float(full.kkt_residual) < float(sol.kkt_residual)


def test_primal_infeasible_detected():
    # z1 <= -1 and -z1 <= -1 (z1 >= 1): infeasible
    G = jnp.array([[1.0, 0.0], [-1.0, 0.0]])
    h = jnp.array([-1.0, -1.0])
    sol = jax.jit(solve_qp)(jnp.ones(2), jnp.zeros(2), G, h)
    assert int(sol.status) == QPStatus.PRIMAL_INFEASIBLE
    assert np.all(np.isfinite(sol.z))
    # an all-zero row with h < 0 (0 <= -1) is infeasible too
    sol = jax.jit(solve_qp)(jnp.ones(2), jnp.zeros(2), jnp.zeros((1, 2)), jnp.array([-1.0]))
    assert int(sol.status) == QPStatus.PRIMAL_INFEASIBLE


def test_random_infeasible_agrees_with_daqp():
    rng = np.random.default_rng(11)
    batch = dense_family(rng, 400, 6, 10, diagonal=True, feasible=False)
    sol = _vm(*map(jnp.asarray, batch))
    st = np.asarray(sol.status)
    n_inf = n_detected = 0
    for k in range(400):
        _, ok = reference_solve(batch.P[k], batch.q[k], batch.G[k], batch.h[k])
        assert (st[k] == QPStatus.SOLVED) == ok, (k, st[k])
        if not ok:
            n_inf += 1
            n_detected += st[k] == QPStatus.PRIMAL_INFEASIBLE
    assert n_inf > 50 and n_detected >= 0.9 * n_inf, (n_inf, n_detected)
    assert np.all(np.isfinite(np.asarray(sol.z)))


_OK = dict(P=np.ones(2), q=np.zeros(2), G=np.ones((2, 2)), h=np.ones(2))


@pytest.mark.parametrize(
    "kw,match",
    [
        (dict(q=np.zeros(3)), "P"),
        (dict(q=np.zeros((2, 1))), "q"),
        (dict(G=np.ones((2, 3))), "G"),
        (dict(h=np.ones(3)), "h"),
        (dict(P=np.ones(3)), "P"),
        (dict(P=np.array([[1.0, 0.5], [0.0, 1.0]])), "P"),
        (dict(P=np.array([1.0, -2.0])), "P"),
        (dict(P=np.array([[1.0, 2.0], [2.0, 1.0]])), "P"),
        (dict(A=np.ones((1, 3)), b=np.ones(1)), "A"),
        (dict(A=np.ones((1, 2)), b=np.ones(2)), "b"),
    ],
)
def test_value_errors_name_the_argument(kw, match):
    args = {**_OK, **kw}
    with pytest.raises(ValueError, match=rf"\b{match}\b"):
        solve_qp(**args)


def test_value_error_before_tracing_under_jit_for_shapes():
    with pytest.raises(ValueError, match="h"):
        jax.jit(solve_qp)(jnp.ones(2), jnp.zeros(2), jnp.ones((2, 2)), jnp.ones(3))


def test_nonpositive_hessian_inside_jit_is_a_status():
    sol = jax.jit(solve_qp)(jnp.array([1.0, -1.0]), jnp.zeros(2), jnp.ones((1, 2)), jnp.ones(1))
    assert int(sol.status) == QPStatus.NOT_CONVEX
    assert np.all(np.isfinite(sol.z))


@pytest.mark.slow
def test_loop_vmap_jit_agree():
    rng = np.random.default_rng(3)
    batch = controller_family(rng, 4, 3, 3)
    data = list(map(jnp.asarray, batch))
    vm = jax.vmap(solve_qp)(*data)
    jt = _vm(*data)
    one_fn = jax.jit(solve_qp)
    for k in range(4):
        one = one_fn(*[x[k] for x in data])
        np.testing.assert_allclose(one.z, vm.z[k], rtol=1e-12, atol=1e-12)
        np.testing.assert_allclose(one.z, jt.z[k], rtol=1e-12, atol=1e-12)


@pytest.mark.slow
def test_warm_start_is_exact_and_cheaper():
    rng = np.random.default_rng(4)
    batch = controller_family(rng, 200, 6, 4)
    data = list(map(jnp.asarray, batch))
    cold = _vm(*data)
    # a nearby problem: perturbed right-hand side
    data2 = list(data)
    data2[3] = data[3] + 1e-3 * jnp.asarray(rng.normal(size=batch.h.shape)) * (data[3] != 0)
    warmf = jax.jit(jax.vmap(lambda P, q, G, h, A, b, s: solve_qp(P, q, G, h, A, b, init=s)))
    warm = warmf(*data2, cold)
    cold2 = _vm(*data2)
    assert np.all(np.asarray(warm.status) == 0)
    np.testing.assert_allclose(warm.z, cold2.z, rtol=1e-9, atol=1e-9)
    assert np.asarray(warm.iterations).mean() < np.asarray(cold2.iterations).mean()
    # warm start from the exact solution of the same problem: zero or one iteration
    same = warmf(*data, cold)
    assert np.asarray(same.iterations).max() <= 1


# (rows only in the full suite; the closed loop's bounded problems in the edit loop)
@pytest.mark.parametrize("bounds", [pytest.param(False, marks=pytest.mark.slow), True])
def test_a_chunks_warm_faces_are_solved_at_its_largest_face_size(bounds):
    """The warm stage gathers a chunk's faces into the smallest of ``face_slots(k)`` that
    holds its largest face. With 38 rows (sizes 16, 32, 38), a chunk of faces of at most 16
    rows is solved at 16; the same lanes beside one face of every row are solved at 38:
    both give each lane the same outcome (but a lane at the certification threshold), and
    a certified point is the cold solve's."""
    rng = np.random.default_rng(3)
    batch = controller_family(rng, 48, 3, 8)
    P, q, G, h = (jnp.asarray(a) for a in (batch.P, batch.q, batch.G, batch.h))
    B, k, n = G.shape
    # (inputs within +-1: ~3 of the 6 at a bound; some problems are infeasible then)
    lb = jnp.where(jnp.arange(n) < 6, -1.0, -jnp.inf) * jnp.ones((B, 1))
    lb = lb if bounds else jnp.full((B, n), -jnp.inf)
    ub = -lb
    cold = solve_qp_batch(P, q, G, h, lb=lb, ub=ub)
    solved = np.asarray(cold.status) == QPStatus.SOLVED
    assert solved.sum() >= 0.75 * B
    face = np.sum(np.asarray(cold.y_ineq) > 0, axis=1)
    small = np.nonzero((face <= 16) & solved)[0][:12]
    assert face_slots(k) == (16, 32, 38) and len(small) == 12 and face[small].max() > 8
    if bounds:
        assert np.sum(np.asarray(cold.y_lb + cold.y_ub)[small] > 0) >= 12
    lanes = np.concatenate([small, [np.argmax(np.where(solved, face, 0))]])

    def chunk_of(idx, y):
        data = LaneData(P[idx], q[idx], G[idx], h[idx], jnp.zeros((len(idx), 0, n)),
                        jnp.zeros((len(idx), 0)), lb[idx], ub[idx])
        blank = jax.vmap(lambda s: empty_result(n, k, P.dtype, s))(
            jnp.full((len(idx),), Stage.FAST, jnp.int32))
        prev = blank._replace(z=cold.z[idx], y=y, y_lb=cold.y_lb[idx], y_ub=cold.y_ub[idx])
        return data, jnp.zeros((len(idx), n)), prev

    cfg = solve_settings(P.dtype, k, 0, n, bounds, False).stages
    at16 = warm_stage(*chunk_of(small, cold.y_ineq[small]), cfg=cfg).result
    # the last lane's warm start has every row on its face: the chunk is solved at 38
    y_all = jnp.concatenate([cold.y_ineq[small], jnp.ones((1, k))])
    at38 = warm_stage(*chunk_of(lanes, y_all), cfg=cfg).result
    done16 = np.asarray(at16.stage) == Stage.DONE
    done38 = np.asarray(at38.stage[:-1]) == Stage.DONE
    # (a face of dependent rows goes on to the fast path: here 1 of the 12 without bounds,
    # 5 or 6 with them)
    assert done16.sum() >= (6 if bounds else 10)
    # The two sizes' systems round differently, so a lane whose scaled error is at the
    # certification threshold may be certified at one size only (with bounds, one lane
    # at 1.8e-13 and 5.7e-13 against 5e-13 on an AVX-512 CPU at the suite's XLA flags; two
    # at 1.7e-13 on an AMD EPYC, where their residuals in the caller's units, rows at their
    # own scale, do not finish them first). Any other lane has one outcome; a certified
    # lane's error is on the result.
    differ = done16 != done38
    certified_err = np.where(done16, np.asarray(at16.err), np.asarray(at38.err[:-1]))
    assert differ.sum() <= 2 and np.all(certified_err[differ] >= cfg.certified_error / 10), (
        done16, done38, certified_err)
    for done, at in ((done16, at16.z), (done38, at38.z[:-1])):
        np.testing.assert_allclose(at[done], cold.z[small][done], rtol=1e-9, atol=1e-9)
    same = ~differ
    np.testing.assert_allclose(at16.z[same], at38.z[:-1][same], rtol=1e-10, atol=1e-10)
    # (the family repeats priority rows, so only the multipliers' sum G'y is unique)
    force16, force38 = (jnp.einsum("bkn,bk->bn", G[small], y) for y in (at16.y, at38.y[:-1]))
    np.testing.assert_allclose(force16[same], force38[same], rtol=1e-10, atol=1e-9)


# (the full suite; the newest warm face and its steps in the edit loop:
# test_warm_faces_take_active_set_steps_to_a_nearby_face)
@pytest.mark.slow
def test_older_warm_starts_are_tried_in_turn():
    """``init=(newest, older)``: a problem whose newest face is wrong but whose older one is
    right (a closed loop alternating between two faces) is solved on the older face without
    pivoting; every problem's status and point are the cold solve's, whichever candidate
    holds its face, in solve_qp under vmap and in solve_qp_batch."""
    rng = np.random.default_rng(4)
    batch = controller_family(rng, 200, 6, 4)
    data = list(map(jnp.asarray, batch))
    cold = _vm(*data)
    other = list(data)
    other[3] = -data[3]  # the rows' right-hand sides reversed: other faces
    far = _vm(*other)
    warmf = jax.jit(jax.vmap(lambda P, q, G, h, A, b, s: solve_qp(P, q, G, h, A, b, init=s)))
    from_far = warmf(*data, (far, far))  # the newest face alone, in the same program
    for sol in (warmf(*data, (far, cold)), warmf(*data, (cold, far)),
                solve_qp_batch(*data, init=(far, cold))):
        assert np.all(np.asarray(sol.status) == QPStatus.SOLVED)
        np.testing.assert_allclose(sol.z, cold.z, rtol=1e-9, atol=1e-9)
        assert np.asarray(sol.iterations).max() <= 1
    moved = np.asarray(from_far.iterations) > 1
    assert moved.sum() > 100  # the newest face alone needs pivots on most problems
    with pytest.raises(ValueError, match=r"init\[1\]\.z"):
        solve_qp_batch(*data, init=(far, far._replace(z=far.z[:, :2])))
    with pytest.raises(ValueError, match="init"):
        solve_qp(*[d[0] for d in data], init=())


def test_warm_faces_take_active_set_steps_to_a_nearby_face():
    """A warm face that is wrong only in which inputs sit at their bounds (a closed loop's
    step where saturated inputs leave or reach a bound) is not certified as it is; the
    active-set steps from its point reach the optimal face on most such problems, which
    are then solved in the warm stage, without a pivot (0 iterations). Every problem keeps
    the cold solve's status and point."""
    rng = np.random.default_rng(0)
    B, n, m = 64, 8, 5
    P = jnp.asarray(rng.uniform(0.5, 2.0, (B, n)))
    G = jnp.asarray(rng.normal(size=(B, m, n)))
    h = jnp.asarray(rng.normal(size=(B, m)) + 0.3)
    q = jnp.asarray(2 * rng.normal(size=(B, n)))
    lb, ub = -0.5 * jnp.ones((B, n)), 0.5 * jnp.ones((B, n))
    before = solve_qp_batch(P, q, G, h, lb=lb, ub=ub)
    q = q + 0.3 * jnp.asarray(rng.normal(size=q.shape))  # the next step's problem
    cold = solve_qp_batch(P, q, G, h, lb=lb, ub=ub)
    warm = solve_qp_batch(P, q, G, h, lb=lb, ub=ub, init=before)
    np.testing.assert_array_equal(warm.status, cold.status)
    solved = (np.asarray(cold.status) == QPStatus.SOLVED) & (np.asarray(before.status)
                                                             == QPStatus.SOLVED)
    np.testing.assert_allclose(warm.z[solved], cold.z[solved], rtol=1e-9, atol=1e-9)

    def at_bounds(s):
        return np.concatenate([np.asarray(s.y_lb) > 0, np.asarray(s.y_ub) > 0], axis=1)

    same_rows = np.all((np.asarray(before.y_ineq) > 0) == (np.asarray(cold.y_ineq) > 0), axis=1)
    moved = solved & same_rows & np.any(at_bounds(before) != at_bounds(cold), axis=1)
    assert moved.sum() >= 15  # (22 of the 64)
    # the old face as it is: not certified on any of them
    data = LaneData(P, q, G, h, jnp.zeros((B, 0, n)), jnp.zeros((B, 0)), lb, ub)
    blank = jax.vmap(lambda s: empty_result(n, m, P.dtype, s))(
        jnp.full((B,), Stage.FAST, jnp.int32))
    prev = blank._replace(z=before.z, y=before.y_ineq, y_lb=before.y_lb, y_ub=before.y_ub)
    cfg = solve_settings(P.dtype, m, 0, n, True, False).stages
    as_it_is = warm_stage(data, jnp.zeros((B, n)), prev, cfg=cfg)
    assert not np.any(np.asarray(as_it_is.result.stage)[moved] == Stage.DONE)
    # its active-set steps: most of them without a pivot (19 of 22)
    no_pivot = np.asarray(warm.iterations) == 0
    assert no_pivot[moved].sum() >= 0.75 * moved.sum(), (no_pivot[moved], moved.sum())


def test_no_recompile_on_new_data():
    f = jax.jit(solve_qp)
    rng = np.random.default_rng(0)
    b = dense_family(rng, 2, 4, 5, diagonal=True)
    f(*[jnp.asarray(x[0]) for x in b])
    n0 = f._cache_size()
    f(*[jnp.asarray(x[1]) for x in b])
    assert f._cache_size() == n0


@pytest.mark.slow
def test_cold_start_init_equals_cold_and_scan_carry():
    from prioqp_jax.qp import cold_start

    rng = np.random.default_rng(9)
    batch = controller_family(rng, 1, 3, 3)
    P, q, G, h, A, b = [jnp.asarray(x[0]) for x in batch]
    a = solve_qp(P, q, G, h)
    c = solve_qp(P, q, G, h, init=cold_start(q.shape[0], h.shape[0]))
    np.testing.assert_array_equal(a.z, c.z)
    assert int(a.iterations) == int(c.iterations)

    def step(sol, dh):
        new = solve_qp(P, q, G, h + dh, init=sol)
        return new, new.iterations

    hs = 1e-3 * jnp.asarray(rng.normal(size=(5,) + h.shape)) * (h != 0)
    _, its = jax.jit(lambda hs: jax.lax.scan(step, cold_start(q.shape[0], h.shape[0]), hs))(hs)
    assert int(its[0]) >= 1 and np.all(np.asarray(its[1:]) <= 2)


def _with_bound_rows(d) -> QPBatch:
    """Problems ``d`` (arrays ``P q G h lb ub`` with a leading batch axis) with their bounds
    as rows (an absent bound: a zero row), in float64: for the reference solvers."""
    Cb, db = jax.vmap(bound_rows)(jnp.asarray(d["lb"], jnp.float64),
                                  jnp.asarray(d["ub"], jnp.float64))
    B, n = d["q"].shape
    return QPBatch(np.asarray(d["P"], np.float64), np.asarray(d["q"], np.float64),
                   np.concatenate([d["G"], Cb], 1), np.concatenate([d["h"], db], 1),
                   np.zeros((B, 0, n)), np.zeros((B, 0)))


def _assert_solved_as_daqp(d, sol, tol, ref_tol):
    """Every problem of ``d`` (as in :func:`_with_bound_rows`) ``SOLVED`` by ``sol`` with
    ``kkt_residual <= tol``, and ``z`` within ``ref_tol`` of DAQP's (float64, same data)."""
    assert np.all(np.asarray(sol.status) == QPStatus.SOLVED), np.asarray(sol.status)
    assert np.all(np.asarray(sol.kkt_residual) <= tol), np.asarray(sol.kkt_residual)
    r = compare_to_reference(_with_bound_rows(d), sol.z, sol.status, tol=ref_tol)
    assert r["agree"] == d["h"].shape[0], r


def test_montecarlo_degenerate_vertices_vs_daqp():
    """25 QPs from the 10,000-team Monte-Carlo (teams 5145, 7105, 8057 at seed 0) that used
    to come back INACCURATE: vertices with 16 active rows in 16 dimensions, one or two more
    rows through nearly the same point, multipliers up to 1.7e5. They need the face
    exchange of `face_solve` (dual simplex ratio test); the fast path cannot certify them."""
    d = np.load(Path(__file__).parent / "data" / "montecarlo_degenerate_vertices.npz")
    B, m = d["h"].shape
    init = jax.vmap(lambda y: cold_start(d["q"].shape[1], m, 0, jnp.float64)._replace(
        y_ineq=y))(jnp.asarray(d["y0"]))
    sol = jax.jit(jax.vmap(lambda P, q, G, h, init: solve_qp(P, q, G, h, init=init, tol=1e-11)))(
        *(jnp.asarray(d[k]) for k in "PqGh"), init)
    assert np.all(np.asarray(sol.status) == QPStatus.SOLVED), np.asarray(sol.status)
    batch = QPBatch(d["P"], d["q"], d["G"], d["h"], np.zeros((B, 0, d["q"].shape[1])),
                    np.zeros((B, 0)))
    r = compare_to_reference(batch, sol.z, sol.status, tol=1e-12)
    assert r["agree"] == B, r


# (the full suite; test_montecarlo_degenerate_vertices_vs_daqp in the edit loop)
@pytest.mark.slow
def test_montecarlo_dependent_faces_vs_daqp():
    """6 QPs from the Monte-Carlo at dt 0.01 (team 164 of 300 at seed 0, steps 1824-1838)
    that used to come back INACCURATE with a KKT residual of 0.2: their optimal face has
    17 active constraints (rows and bounds) in 16 variables. The fast path's point met the
    caller's tol (residual 5e-12) but not its stage margin; the safeguarded refinement moved
    the multipliers along the face's null space below zero and clipped them, and its error
    did not count the stationarity that broke. Solved cold, and warm from one another."""
    d = np.load(Path(__file__).parent / "data" / "montecarlo_dependent_faces.npz")
    args = [jnp.asarray(d[k]) for k in ("P", "q", "G", "h", "lb", "ub")]
    cold = _vm_bounded(*args, None)
    warm = _vm_bounded(*args, jax.tree_util.tree_map(lambda a: jnp.roll(a, 1, axis=0), cold))
    for sol in (cold, warm):
        _assert_solved_as_daqp(d, sol, tol=1e-9, ref_tol=1e-9)


def test_float32_faces_many_exchanges_from_the_fast_paths_face_are_solved():
    """10 float32 QPs of a closed loop with 16 go-to-goal tasks in two levels (l = 0.05) on 6
    robots (80 rows over 28 variables; at the start and after 10 steps of 10 ms, 64 teams at
    random starts) that came back INACCURATE with a KKT residual of 3e-4..2.5e-2: up to 41
    rows are active, dependent, with multipliers up to 3e3, and the fast path's regularized
    face is 5-19 row exchanges from an optimal one. The QR face stage reaches it in float32
    (`face_passes`); DAQP (float64, on the same data) is the reference."""
    d = np.load(Path(__file__).parent / "data" / "scaling_dependent_faces_float32.npz")
    args = [jnp.asarray(d[k], jnp.float32) for k in ("P", "q", "G", "h", "lb", "ub")]
    sol = _vm_bounded(*args, None)
    _assert_solved_as_daqp(d, sol, tol=default_tol(jnp.float32), ref_tol=1e-3)


@pytest.mark.slow
@pytest.mark.parametrize("batch", ["a", "b"])
def test_float32_warm_started_closed_loop_batches_are_solved(batch):
    """Two whole 64-team batches (the program depends on the chunk's other lanes) of the
    same closed loop (16 go-to-goal tasks on 6 robots, two levels, l = 0.05; float32), each
    with the warm starts of the two steps before it as the rollout passes them, at steps 11
    and 23 of rollouts from x0 + 0.5 N(0, 1) (PRNGKey 4 and 5): 4 and 6 of the 64 came back
    INACCURATE. A pivot that roundoff broke on the dependent priority rows went straight to
    the safeguarded loop, and the QR face stage, given the chance, needed more than 32
    exchanges; DAQP (float64, on the same data) is the reference."""
    d = np.load(Path(__file__).parent / "data" / "scaling_warm_started_batches_float32.npz")
    d = {k[2:]: d[k] for k in d.files if k.startswith(batch + "_")}
    args = [jnp.asarray(d[k]) for k in ("P", "q", "G", "h", "lb", "ub")]
    init = tuple(QPSolution(**{f: jnp.asarray(d[f"init{i}_{f}"]) for f in QPSolution._fields})
                 for i in range(2))
    sol = _vm_bounded(*args, init)
    _assert_solved_as_daqp(d, sol, tol=default_tol(jnp.float32), ref_tol=1e-3)
