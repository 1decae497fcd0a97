"""Dense dual active-set QP solver with proximal regularization (single-instance kernel).

Problem::

    minimize_z   1/2 z'Pz + q'z      subject to   Gz <= h,   Az = b

with ``P`` positive definite, either diagonal (given as ``(n,)``) or dense ``(n, n)``.

Method (see ``docs`` in :func:`solve_qp_active_set`):

1. *Scaling.* With ``P = L L'`` (``L = diag(sqrt(p))`` for a diagonal Hessian) the change of
   variables ``z~ = L'z`` turns the objective into ``1/2 |z~|^2 + q~'z~``; the rows
   ``C = [A; G]`` become ``C L^{-T}`` and are normalized to unit Euclidean norm (an all-zero
   row, used as padding, stays zero). Finally ``q~`` and the right-hand sides are divided by
   one scalar so that the data is O(1). None of this changes the solution; it makes the
   tolerances and the regularization below dimensionless.
2. *Dual.* The dual is the bound-constrained QP ``min_w 1/2 w'Hw + c'w`` with ``w_ineq >= 0``
   (equality multipliers free), ``H = C~ C~'`` (unit diagonal, **singular** whenever rows are
   linearly dependent, e.g. all-pairs priority rows) and ``c = d~ + C~ q~``. Its gradient
   ``s = Hw + c`` is the primal slack ``d~ - C~ z~`` for ``z~ = -(q~ + C~'w)``.
3. *Fast path: principal pivoting* (:mod:`prioqp_jax.qp.pivot`). The regularized dual LCP
   with ``M = H + eps I`` is solved by principal pivots, each a rank-one update of a
   ``k x k`` tableau (elementwise work, no factorization), followed by one refinement step
   with the tableau's face inverse. When the result passes the KKT test with a margin
   (almost always), that is the answer; otherwise the safeguarded method below restarts
   from it. Under ``vmap`` the lanes that need it are gathered and solved apart.
4. *Safeguarded active set with proximal steps.* A working set ``W`` of free dual variables
   is kept. Each iteration takes a proximal step on the face ``{w_i = 0, i not in W}``::

       (H_WW + eps I) w+_W = -c_W + eps w_W        (repeated R times, one factorization)

   which is well posed for singular ``H_WW`` (the regularized matrix is positive definite,
   and on a fixed face the iteration converges to a face minimizer; ``z`` only depends on
   ``C~'w``, which is unique). The step ``w -> w + t (w+ - w)`` is cut at the first
   inequality multiplier that would become negative (that index leaves ``W``), which keeps
   the dual objective monotonically decreasing (so there is no cycling); after a full step
   every violated primal constraint enters ``W``. The loop stops when the primal is feasible
   to ``tol`` and ``|s_i| <= tol`` on every positive multiplier (complementarity);
   stationarity holds by construction.
5. *Infeasibility.* A primal-infeasible problem has an unbounded dual; ``w`` grows along a
   Farkas ray (``C'w = 0``, ``d'w < 0``), which is detected and reported.
6. *Refinement.* The safeguarded result is refined on its face (:func:`polish` through ``H``,
   and :func:`face_solve` by a QR of the active rows, for huge multipliers).

The kernel is written for one problem: batch it with ``jax.vmap`` (the fast path's lanes
then pivot as long as the slowest one) or use :func:`prioqp_jax.qp.batch.solve_qp_batch`,
which processes the batch in small chunks.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
from jax import lax

from prioqp_jax.qp import pivot as _pivot
from prioqp_jax.qp.solution import QPSolution, QPStatus

# Proximal regularization (relative to the unit-diagonal dual Hessian) and refinement steps.
# The float32 tolerance is ~17 unit roundoffs: a scaled violation of tol on a row whose other
# coefficients are ~l (priority rows) moves z by ~tol / l, and with 2e-6 that was up to
# 5.6e-4 on problems whose float32 sensitivity is below 4e-6 (tests/test_qp_family.py;
# 1e-6 costs ~6 % float32 throughput).
_EPS = {jnp.dtype("float64"): 1e-12, jnp.dtype("float32"): 1e-5}
_TOL = {jnp.dtype("float64"): 1e-13, jnp.dtype("float32"): 1e-6}
_REFINE = 3
# Primal refinement steps after the safeguarded loop. It only runs on the rare problems the
# fast path could not certify, typically faces with nearly dependent rows where each step
# gains a constant factor only (measured: 3 steps left 1e-8 errors on l ~ 1e-6 stacks).
_POLISH_STEPS = 10


def default_tol(dtype) -> float:
    """Default KKT tolerance (on the scaled problem) for ``dtype``."""
    return _TOL.get(jnp.dtype(dtype), 1e-13 if jnp.dtype(dtype).itemsize >= 8 else 1e-6)


def default_eps(dtype) -> float:
    return _EPS.get(jnp.dtype(dtype), 1e-12 if jnp.dtype(dtype).itemsize >= 8 else 1e-5)


def default_max_iter(m: int, p: int) -> int:
    """Iteration cap: every constraint may enter and leave a few times."""
    return 3 * (m + p) + 20


class ScaledQP(NamedTuple):
    """The problem after scaling (see module docstring); ``k = p + m`` rows, equalities first.

    Attributes:
        H: ``(k, k)`` dual Hessian ``C~ C~'``.
        c: ``(k,)`` dual linear term ``d~ + C~ q~``.
        Cq: ``(k,)`` ``C~ q~`` (so that ``d~ = c - Cq``).
        C: ``(k, n)`` scaled rows ``C~``.
        qt: ``(n,)`` scaled linear term ``q~``.
        row_scale: ``(k,)`` norms used to normalize the rows (1 for zero rows).
        sigma: scalar data scale.
        is_eq: ``(k,)`` bool, equality rows.
    """

    H: jax.Array
    c: jax.Array
    Cq: jax.Array
    C: jax.Array
    qt: jax.Array
    row_scale: jax.Array
    sigma: jax.Array
    is_eq: jax.Array


# --------------------------------------------------------------------------------------------
# small dense linear algebra, unrolled for small sizes (batched LAPACK on tiny matrices is slow)
# --------------------------------------------------------------------------------------------
_UNROLL_MAX = 0  # compile time grows fast with unrolling; the batch path unrolls instead


def cholesky(M: jax.Array) -> jax.Array:
    """Lower Cholesky factor of a small SPD matrix ``M (k, k)``.

    Left-looking, one matrix-vector product per column: under ``vmap`` this stays a few
    fused kernels per column instead of batched LAPACK calls (about 10x slower on tiny
    matrices), and the program size grows linearly in ``k`` (unrolled for ``k <= 16``).
    """
    k = M.shape[-1]
    rows = jnp.arange(k)

    def step(j, L):
        col = M[:, j] - L @ L[j, :]  # columns >= j of L are still zero
        piv = jnp.sqrt(col[j])
        return L.at[:, j].set(jnp.where(rows >= j, col / piv, 0.0))

    return lax.fori_loop(0, k, step, jnp.zeros_like(M), unroll=k <= _UNROLL_MAX)


def cho_solve(L: jax.Array, r: jax.Array) -> jax.Array:
    """Solve ``L L' x = r`` for ``L (k, k)`` lower triangular, ``r (k,)``."""
    k = L.shape[-1]
    unroll = k <= _UNROLL_MAX

    def fwd(i, u):  # L u = r; entries >= i of u are still zero
        return u.at[i].set((r[i] - L[i, :] @ u) / L[i, i])

    u = lax.fori_loop(0, k, fwd, jnp.zeros_like(r), unroll=unroll)

    def bwd(t, x):  # L' x = u, i = k-1..0; entries <= i of x are still zero
        i = k - 1 - t
        return x.at[i].set((u[i] - L[:, i] @ x) / L[i, i])

    return lax.fori_loop(0, k, bwd, jnp.zeros_like(r), unroll=unroll)


# --------------------------------------------------------------------------------------------
# scaling
# --------------------------------------------------------------------------------------------
def _hessian_factor(P: jax.Array):
    """Returns ``(apply_inv_LT, ok)``: ``x -> L^{-T} x`` for ``P = L L'``, and a PD flag."""
    if P.ndim == 1:
        ok = jnp.all(P > 0)
        sq = jnp.sqrt(jnp.where(P > 0, P, 1.0))
        return sq, ok
    L = jnp.linalg.cholesky(P)
    ok = jnp.all(jnp.isfinite(L)) & jnp.all(jnp.diagonal(L) > 0)
    L = jnp.where(ok, L, jnp.eye(P.shape[0], dtype=P.dtype))
    return L, ok


def _scale(Pf, q, C, d, is_eq) -> ScaledQP:
    """Scale the problem (see module docstring). ``Pf`` is ``sqrt(p)`` or the Cholesky factor."""
    if Pf.ndim == 1:
        qt = q / Pf
        Ct = C / Pf[None, :]
    else:
        qt = jax.scipy.linalg.solve_triangular(Pf, q, lower=True)
        Ct = jax.scipy.linalg.solve_triangular(Pf, C.T, lower=True).T
    r = jnp.sqrt(jnp.sum(Ct * Ct, axis=1))
    r = jnp.where(r > 0, r, 1.0)
    Ct = Ct / r[:, None]
    dt = d / r
    sigma = jnp.maximum(jnp.max(jnp.abs(qt), initial=0.0), jnp.max(jnp.abs(dt), initial=0.0))
    sigma = jnp.where(sigma > 0, sigma, 1.0)
    qt = qt / sigma
    dt = dt / sigma
    H = Ct @ Ct.T
    Cq = Ct @ qt
    return ScaledQP(H=H, c=dt + Cq, Cq=Cq, C=Ct, qt=qt, row_scale=r, sigma=sigma, is_eq=is_eq)


# --------------------------------------------------------------------------------------------
# the dual active-set loop on (H, c)
# --------------------------------------------------------------------------------------------
class _LoopState(NamedTuple):
    w: jax.Array  # (k,) dual iterate (inequality part >= 0)
    W: jax.Array  # (k,) bool working set
    it: jax.Array  # int32
    done: jax.Array  # bool: converged
    infeasible: jax.Array  # bool: Farkas ray found


def _converged(s, w, W, is_eq, tol):
    # Roundoff in s = Hw + c grows with |w|: the tolerance is relative to the multipliers.
    ulp = jnp.finfo(s.dtype).eps * 4 * s.shape[0]
    tol = tol + ulp * jnp.max(jnp.abs(w), initial=0.0)
    primal_ok = jnp.all(jnp.where(is_eq, jnp.abs(s) <= tol, s >= -tol))
    comp_ok = jnp.all(jnp.where(W & (is_eq | (w > 0)), jnp.abs(s) <= tol, True))
    return primal_ok & comp_ok


def _farkas(w, s, c, Cq, is_eq, tol):
    """``w`` (scaled) is a Farkas certificate: large, ``|C'w| ~ 0`` and ``d'w < 0``."""
    wmax = jnp.max(jnp.abs(w), initial=0.0)
    big = wmax > 1e10
    wn = w / jnp.where(big, wmax, 1.0)
    Hw = s - c  # H w
    ctw = jnp.sqrt(jnp.maximum(jnp.dot(wn, Hw) / jnp.where(big, wmax, 1.0), 0.0))
    dtw = jnp.dot(c - Cq, wn)
    # For any feasible z~: 0 >= w'(C~z~ - d~) >= -|C~'w| |z~| - d~'w, so no feasible point
    # has |z~| < -d~'w / |C~'w|; the data are scaled to O(1), so 1e8 is conclusive (a
    # feasible point would need |z~| > 1e8, beyond what float64 resolves anyway).
    return big & (dtw < 0) & (-dtw > 1e8 * ctw)


def dual_active_set(H, c, Cq, is_eq, w0, W0, *, eps, tol, max_iter, skip=False):
    """Run the proximal dual active-set loop. Returns ``(w, iterations, converged, infeasible)``.

    Args:
        H: ``(k, k)`` PSD dual Hessian.  c: ``(k,)``.  Cq: ``(k,)`` (infeasibility test).
        is_eq: ``(k,)`` bool, free (equality) multipliers.  w0: ``(k,)`` start, ``W0`` bool.
        skip: bool, the problem is already solved (no iteration; under ``vmap`` the loop
            only runs while some lane is not skipped).
    """
    k = H.shape[0]
    idx = jnp.arange(k)
    diag = idx[:, None] == idx[None, :]

    def body(st: _LoopState) -> _LoopState:
        w, W = st.w, st.W
        both = W[:, None] & W[None, :]
        M = jnp.where(both, H, 0.0) + jnp.where(diag, jnp.where(W, eps, 1.0)[:, None], 0.0)
        L = cholesky(M)
        wp = w
        for _ in range(_REFINE):
            wp = cho_solve(L, jnp.where(W, -c + eps * wp, 0.0))
        dw = wp - w
        neg = W & ~is_eq & (dw < 0)
        ratio = jnp.where(neg, w / jnp.where(neg, -dw, 1.0), jnp.inf)
        t = jnp.minimum(1.0, jnp.min(ratio, initial=jnp.inf))
        full = t >= 1.0
        block = neg & (ratio <= t) & ~full
        w_new = jnp.where(block, 0.0, w + t * dw)
        W_new = W & ~block
        w_new = jnp.where(is_eq, w_new, jnp.where(W_new, jnp.maximum(w_new, 0.0), 0.0))
        s = H @ w_new + c
        viol = ~is_eq & ~W_new & (s < -tol)
        W_new = jnp.where(full, W_new | viol, W_new)
        done = full & _converged(s, w_new, W_new, is_eq, tol)
        infeasible = ~done & _farkas(w_new, s, c, Cq, is_eq, tol)
        # lanes that already stopped keep their state (matters under vmap)
        keep = st.done | st.infeasible
        return _LoopState(
            w=jnp.where(keep, w, w_new),
            W=jnp.where(keep, W, W_new),
            it=jnp.where(keep, st.it, st.it + 1),
            done=st.done | (~keep & done),
            infeasible=st.infeasible | (~keep & infeasible),
        )

    def cond(st: _LoopState):
        return (~st.done) & (~st.infeasible) & (st.it < max_iter)

    s0 = H @ w0 + c
    done0 = skip | (_converged(s0, w0, W0, is_eq, tol) & jnp.all(~W0 | is_eq | (w0 > 0)))
    W0 = W0 | (~is_eq & (s0 < -tol))
    st = _LoopState(w0, W0, jnp.zeros((), jnp.int32), done0, jnp.zeros((), bool))
    st = lax.while_loop(cond, body, st)
    return st.w, st.it, st.done, st.infeasible


def _run_if(pred, fn, default):
    """``fn()`` if ``pred`` else ``default``, as a while loop of at most one trip.

    Unlike ``lax.cond`` (which ``vmap`` turns into running both branches for every lane),
    a batched while loop runs its body only if some lane needs it, and keeps ``default`` on
    the others: the safeguarded path costs nothing on batches the fast path solved.
    """
    def body(carry):
        return jnp.zeros_like(carry[0]), fn()

    return lax.while_loop(lambda carry: carry[0], body, (pred, default))[1]


def polish(sq: ScaledQP, w, eps, steps=3):
    """Primal iterative refinement on the final face; returns ``(z~, w)`` (scaled units).

    The dual loop measures slacks through ``Hw + c``, whose rounding error is that of the
    Gram matrix ``H = C~C~'`` (condition number squared). Here the slack is recomputed from
    ``z~`` directly, ``s = d~ - C~z~``, and corrected with the regularized face factor,
    ``w <- w - (H_WW + eps I)^{-1} s_W``, ``z~ <- -(q~ + C~'w)`` incrementally; this brings
    the error in ``z`` down to the conditioning of the active rows themselves.
    """
    is_eq = sq.is_eq
    k = w.shape[0]
    idx = jnp.arange(k)
    W = is_eq | (w > 0)
    M = jnp.where(W[:, None] & W[None, :], sq.H, 0.0) + jnp.where(
        idx[:, None] == idx[None, :], jnp.where(W, eps, 1.0)[:, None], 0.0)
    L = cholesky(M)
    dt = sq.c - sq.Cq
    zt = -(sq.qt + sq.C.T @ w)
    for _ in range(steps):
        s = dt - sq.C @ zt
        dw = cho_solve(L, jnp.where(W, -s, 0.0))
        zt = zt - sq.C.T @ dw
        w = w + dw
    w = jnp.where(is_eq, w, jnp.maximum(w, 0.0))
    # final scaled KKT error measured on z~ itself (used to flag INACCURATE results)
    err = _pivot.scaled_kkt_error(dt - sq.C @ zt, w, is_eq)
    return zt, w, err


def _low_precision(dtype) -> bool:
    """float32 (and smaller): Gram-based face solves lose ``kappa(H_aa) ulp`` in ``z``."""
    return jnp.finfo(dtype).eps > 1e-10


def _dependent_threshold(dtype) -> float:
    """A row whose component orthogonal to earlier face rows is below this fraction of its
    norm counts as dependent on them. float32 cannot resolve angles between rows much below
    sqrt(ulp) ~ 3e-4: a smaller threshold there keeps nearly dependent rows and an
    ill-conditioned ``R`` (measured with the face solve on every problem of the benchmark's
    1,000-problem paper-family sample: 1e-10 -> 994, 1e-4 -> 996 within 1e-4)."""
    return 1e-4 if _low_precision(dtype) else 1e-10


class _FaceQR(NamedTuple):
    """QR ``C_a = R Q`` of face rows (see :func:`_face_qr`); ``(k, n)``, ``(k, k)``, ``(k,)``."""

    Q: jax.Array  # orthonormal rows (zero on rows not taken)
    R: jax.Array  # R[i, j]: coefficient of Q[j] in C[i] (j taken before i)
    taken: jax.Array  # bool: row in the face and independent of the rows before it


def _face_qr(C, a) -> _FaceQR:
    """Gram-Schmidt QR of the face rows ``C[a]``, in index order.

    Classical Gram-Schmidt with one reorthogonalization (as accurate as Householder here);
    a row dependent on earlier face rows is not taken (its multiplier will be 0). No
    LAPACK: batched LAPACK on tiny matrices is slow, and its ``lstsq`` deadlocked inside a
    two-device sharded program.
    """
    k, n = C.shape
    dtype = C.dtype

    def gram_schmidt(i, st):
        Q, R, taken = st
        ci = C[i]
        coef = Q @ ci
        v = ci - Q.T @ coef
        c2 = Q @ v
        v = v - Q.T @ c2
        coef = coef + c2
        nrm = jnp.sqrt(jnp.sum(v * v))
        ok = a[i] & (nrm > _dependent_threshold(dtype) * jnp.sqrt(jnp.sum(ci * ci)))
        Q = Q.at[i].set(jnp.where(ok, v / jnp.where(ok, nrm, 1.0), 0.0))
        R = R.at[i].set(jnp.where(a[i], coef, 0.0)).at[i, i].set(jnp.where(ok, nrm, 0.0))
        return Q, R, taken.at[i].set(ok)

    init = (jnp.zeros((k, n), dtype), jnp.zeros((k, k), dtype), jnp.zeros((k,), bool))
    return _FaceQR(*lax.fori_loop(0, k, gram_schmidt, init))


def _face_forward(f: _FaceQR, r):
    """``alpha`` with ``R alpha = r`` on the taken rows (0 elsewhere)."""
    piv = jnp.where(f.taken, jnp.diagonal(f.R), 1.0)

    def step(i, al):  # R[i] only holds coefficients of rows before i
        return al.at[i].set(jnp.where(f.taken[i], (r[i] - f.R[i] @ al) / piv[i], 0.0))

    return lax.fori_loop(0, r.shape[0], step, jnp.zeros_like(r))


def _face_backward(f: _FaceQR, r):
    """``w`` with ``R' w = r`` on the taken rows (0 elsewhere)."""
    k = r.shape[0]
    piv = jnp.where(f.taken, jnp.diagonal(f.R), 1.0)

    def step(t, w):  # rows after j are already done
        j = k - 1 - t
        return w.at[j].set(jnp.where(f.taken[j], (r[j] - f.R[:, j] @ w) / piv[j], 0.0))

    return lax.fori_loop(0, k, step, jnp.zeros_like(r))


def face_solve(sq: ScaledQP, w, tol, passes: int = 8):
    """Refine the final face in the primal, at the condition number of the active rows.

    :func:`polish` works through ``H = C~C~'``, whose condition number is that of the
    rows squared: with huge multipliers on nearly dependent rows (lower slacks ~ 1/l^levels)
    it stalls at errors of 1e-6 although DAQP/quadprog solve the problem to 1e-15. Here the
    face point comes from a QR of the face rows (:func:`_face_qr`): ``z~ = -q~ + Q' alpha``
    with ``R alpha = c_a = d~_a + C~_a q~``, multipliers ``R' w = -alpha``. The face is then
    repaired as in a primal-dual active-set method, one change per pass:

    * a negative multiplier: the most negative row leaves;
    * otherwise a violated row ``j`` (the dual loop's test allows violations of
      ``ulp |w|``, which matter when ``|w|`` is huge) enters; if it depends on the face
      rows, ``C_j = beta' C_a`` (a vertex: in Monte-Carlo rollouts 16 rows in 16
      dimensions, with more rows through nearly the same point), it replaces the row
      ``i = argmin {w_i / beta_i : beta_i > 0}`` (the dual simplex ratio test), which keeps
      the multipliers nonnegative.

    It stops once the scaled KKT error is at most ``tol`` or nothing is left to change (most
    calls: after the first QR), and after ``passes`` QRs at most; the best point is kept.
    Returns ``(z~, w, err)`` as :func:`polish`.
    """
    is_eq = sq.is_eq
    k = w.shape[0]
    C = sq.C
    dt = sq.c - sq.Cq
    idx = jnp.arange(k)

    def one_pass(carry):
        p, a, best, _ = carry
        f = _face_qr(C, a)
        alpha = _face_forward(f, sq.c)  # c = d~ + C~ q~
        zt = f.Q.T @ alpha - sq.qt
        wa = _face_backward(f, -alpha)
        s = dt - C @ zt
        err = _pivot.scaled_kkt_error(s, wa, is_eq)
        err = jnp.where(jnp.all(jnp.isfinite(zt)) & jnp.all(jnp.isfinite(wa)), err, jnp.inf)
        keep = err < best[2]
        best = (jnp.where(keep, zt, best[0]), jnp.where(keep, wa, best[1]),
                jnp.minimum(err, best[2]))
        # (rows not taken carry no multiplier and leave the face: the face stays independent)
        cand = jnp.where(is_eq | ~f.taken, jnp.inf, wa)
        drop = (idx == jnp.argmin(cand)) & (jnp.min(cand) < 0)
        viol = jnp.where(f.taken, 0.0, -s)
        j = jnp.argmax(viol)
        enter = (jnp.max(viol) > 0) & ~jnp.any(drop)
        cj = C[j]
        coef = f.Q @ cj
        dependent = (jnp.sqrt(jnp.sum(jnp.square(cj - f.Q.T @ coef)))
                     <= _dependent_threshold(C.dtype) * jnp.sqrt(jnp.sum(cj * cj)))
        beta = _face_backward(f, coef)
        ratio = jnp.where(f.taken & ~is_eq & (beta > 0), wa / jnp.where(beta > 0, beta, 1.0),
                          jnp.inf)
        leave = (idx == jnp.argmin(ratio)) & enter & dependent & jnp.isfinite(jnp.min(ratio))
        a = f.taken & ~drop & ~leave | (enter & (idx == j))
        return p + 1, a, best, (best[2] > tol) & (jnp.any(drop) | enter)

    a0 = is_eq | (w > 0)
    inf = jnp.asarray(jnp.inf, dt.dtype)
    init = (jnp.zeros((), jnp.int32), a0, (jnp.zeros_like(sq.qt), jnp.zeros_like(w), inf),
            jnp.ones((), bool))
    _, _, (zt, wa, err), _ = lax.while_loop(lambda c: c[3] & (c[0] < passes), one_pass, init)
    return zt, jnp.where(is_eq, wa, jnp.maximum(wa, 0.0)), err


# float32 only: a face whose regularized inverse ``(H_aa + eps I)^{-1}`` has an entry above
# this (``kappa(H_aa) >= 100``, as ``H`` has a unit diagonal) is re-solved by QR. On the
# paper family (priority rows with l ~ 1e-6..1e-3) the Gram-based point is then off by up to
# 4e-3 in z although its scaled KKT error is ~1e-7 (measured: 986 of 1,000 problems within
# 1e-4 before, see benchmarks/README_qp.md).
_ILL_CONDITIONED_FACE = 100.0


def _prefer_qr(sq: ScaledQP, w, tol, default, pred):
    """``face_solve`` where ``pred``, kept when its scaled KKT error is within ``5 tol``."""
    zq, wq, eq = _run_if(pred, lambda: face_solve(sq, w, tol), default)
    take = pred & (eq <= 5 * tol)
    return tuple(jnp.where(take, x, d) for x, d in zip((zq, wq, eq), default, strict=True))


def _refine_face(sq: ScaledQP, w, eps, tol):
    """The better (smaller scaled KKT error) of :func:`polish` and :func:`face_solve`; in
    float32 the QR point whenever it is within ``5 tol`` (it is the more accurate one)."""
    zp, wp, ep = polish(sq, w, eps, steps=_POLISH_STEPS)
    # (the QRs only where polish did not reach tol, or in float32: most safeguarded float64
    # solves end here)
    need_qr = (ep > tol) | _low_precision(w.dtype)
    zf, wf, ef = _run_if(need_qr, lambda: face_solve(sq, wp, tol), (zp, wp, ep))
    better = ef < ep
    if _low_precision(w.dtype):
        better = better | (ef <= 5 * tol)
    return jnp.where(better, zf, zp), jnp.where(better, wf, wp), jnp.where(better, ef, ep)


# --------------------------------------------------------------------------------------------
# public single-instance solver
# --------------------------------------------------------------------------------------------
def kkt_residual(P, q, G, h, A, b, z, y, nu):
    """``max(|Pz + q + G'y + A'nu|_inf, |(Gz - h)_+|_inf, |Az - b|_inf, max |y_i (h - Gz)_i|)``."""
    Pz = P * z if P.ndim == 1 else P @ z
    stat = Pz + q + G.T @ y + A.T @ nu
    slack = h - G @ z
    res = jnp.max(jnp.abs(stat), initial=0.0)
    res = jnp.maximum(res, jnp.max(jnp.maximum(-slack, 0.0), initial=0.0))
    res = jnp.maximum(res, jnp.max(jnp.abs(A @ z - b), initial=0.0))
    res = jnp.maximum(res, jnp.max(jnp.abs(y * slack), initial=0.0))
    return res


def solve_active_set(P, q, G, h, A, b, y0_ineq, y0_eq, warm, *, max_iter, tol, eps):
    """Single-instance solve (fast path, then the safeguarded loop where needed); arguments
    already validated. See :func:`solve_active_set_staged` for the arguments."""
    return solve_active_set_staged(P, q, G, h, A, b, y0_ineq, y0_eq, warm, max_iter=max_iter,
                                   tol=tol, eps=eps, fallback=True)[0]


# What a lane still needs after a staged solve (second output of solve_active_set_staged).
DONE, NEEDS_SAFEGUARD, NEEDS_QR = 0, 1, 2


def solve_active_set_staged(P, q, G, h, A, b, y0_ineq, y0_eq, warm, *, max_iter, tol, eps,
                            fallback, defer_qr=False, face_only=False):
    """Single-instance proximal dual active-set solve; arguments already validated.

    With ``fallback=False`` only the fast path (principal pivoting + tableau polish) runs;
    the second output (``int32``) is then ``NEEDS_SAFEGUARD`` for problems it could not
    certify, which the caller must solve again with ``fallback=True`` (the batch path does
    this on the few flagged lanes only). With ``fallback=True`` it is ``DONE``.
    ``defer_qr=True`` (with ``fallback=False``): a face to be re-solved by QR is not
    re-solved here but returned as ``NEEDS_QR``, for the caller to solve again with
    ``defer_qr=False`` on those lanes only, or with ``face_only=True``: then the warm start
    must be the fast path's own result, whose face is re-solved by QR without pivoting
    again (``NEEDS_SAFEGUARD`` where the QR point misses ``5 tol``; ``iterations`` is then
    0, the caller keeps the fast path's count). In float32 those are the ill-conditioned
    faces (about 13 % of the paper family: under ``vmap`` the QR would otherwise run for
    every lane of a chunk); in float64 the faces the fast path could not certify (about
    0.5 %: dependent active rows), which would otherwise go to the safeguarded path.

    Args:
        P: ``(n,)`` or ``(n, n)``.  q: ``(n,)``.  G: ``(m, n)``.  h: ``(m,)``.
        A: ``(p, n)``.  b: ``(p,)``.  y0_ineq: ``(m,)``, y0_eq: ``(p,)`` warm-start
        multipliers (used when ``warm`` is True).
    Returns:
        :class:`QPSolution`.
    """
    n = q.shape[0]
    m, p = G.shape[0], A.shape[0]
    dtype = q.dtype
    finite = (
        jnp.all(jnp.isfinite(P))
        & jnp.all(jnp.isfinite(q))
        & jnp.all(jnp.isfinite(G))
        & jnp.all(jnp.isfinite(h))
        & jnp.all(jnp.isfinite(A))
        & jnp.all(jnp.isfinite(b))
    )
    # Replace bad data by a trivial problem so that nothing downstream sees NaN/inf.
    P_safe = jnp.where(finite, P, jnp.ones_like(P) if P.ndim == 1 else jnp.eye(n, dtype=dtype))
    Pf, pd_ok = _hessian_factor(P_safe)
    good = finite & pd_ok
    if P.ndim == 1:
        Pf = jnp.where(good, Pf, 1.0)
    else:
        Pf = jnp.where(good, Pf, jnp.eye(n, dtype=dtype))
    q_s = jnp.where(good, q, 0.0)
    C = jnp.concatenate([A, G], axis=0)
    d = jnp.concatenate([b, h], axis=0)
    C = jnp.where(good, C, 0.0)
    d = jnp.where(good, d, 1.0)
    is_eq = jnp.arange(p + m) < p

    if p + m == 0:
        zt = -q_s / Pf if P.ndim == 1 else -jax.scipy.linalg.solve_triangular(Pf, q_s, lower=True)
        w = jnp.zeros((0,), dtype)
        it = jnp.zeros((), jnp.int32)
        conv = jnp.ones((), bool)
        infeas = jnp.zeros((), bool)
        perr = jnp.zeros((), dtype)
        stage = jnp.asarray(DONE, jnp.int32)
        sq = None
    else:
        sq = _scale(Pf, q_s, C, d, is_eq)
        y0 = jnp.concatenate([y0_eq, y0_ineq])
        y0 = jnp.where(jnp.isfinite(y0), y0, 0.0)
        w0 = y0 * sq.row_scale / sq.sigma
        w0 = jnp.where(is_eq, w0, jnp.maximum(w0, 0.0))
        w0 = jnp.where(warm & good, w0, 0.0)
        W0 = is_eq | (w0 > 0)
        needs_qr = jnp.zeros((), bool)
        if face_only:
            zt_f, w_f, err_f = face_solve(sq, w0, tol)
            done_f, it_f = jnp.ones((), bool), jnp.zeros((), jnp.int32)
        else:
            # Fast path: principal pivoting with rank-one tableau updates, then one
            # refinement step with the tableau's face inverse. Problems it certifies (almost
            # all) skip the safeguarded loop below; the others restart it from the pivoting
            # result. (Half of the iteration budget at most, so that the safeguarded path
            # keeps the rest.)
            pr = _pivot.principal_pivoting(sq.H, sq.c, is_eq, W0, eps=eps, tol=tol,
                                           max_pivots=max_iter // 2)
            zt_f, w_f, err_f = _pivot.tableau_polish(sq.C, sq.qt, sq.c - sq.Cq, is_eq, pr)
            done_f, it_f = pr.done, pr.iterations
            if _low_precision(dtype):
                face = pr.basis[:, None] & pr.basis[None, :]
                ill = jnp.max(jnp.where(face, jnp.abs(pr.T), 0.0)) > _ILL_CONDITIONED_FACE
                if not defer_qr:
                    zt_f, w_f, err_f = _prefer_qr(sq, w_f, tol, (zt_f, w_f, err_f), ill)
        w_f = jnp.where(jnp.isfinite(w_f), w_f, 0.0)
        # Certified with a margin (the final status allows 50 tol): the tableau accumulates
        # rounding, so borderline points get the safeguarded refinement below.
        fast = done_f & (err_f <= 5 * tol) & jnp.all(jnp.isfinite(zt_f))
        if defer_qr and not face_only:
            # The faces the caller re-solves by QR. float32: the ill-conditioned ones (a
            # Gram-based point loses kappa(H_aa) ulp). float64: what the tableau polish
            # cannot certify, (nearly always) faces with dependent active rows, whose
            # regularized inverse has entries ~1/eps; the QR face solve from the fast
            # path's own face settles them at a fraction of the safeguarded path's cost
            # (benchmarks/README_qp.md).
            needs_qr = ill if _low_precision(dtype) else ~fast
        if fallback:
            w, it, conv, infeas = dual_active_set(
                sq.H, sq.c, sq.Cq, is_eq, w_f, is_eq | (w_f > 0), eps=eps, tol=tol,
                max_iter=max_iter - it_f, skip=fast)
            zt, w, perr = _run_if(~fast, lambda: _refine_face(sq, w, eps, tol), (zt_f, w_f, err_f))
            it = it + it_f
            stage = jnp.asarray(DONE, jnp.int32)
        else:
            zt, w, perr, it, conv = zt_f, w_f, err_f, it_f, fast
            infeas = jnp.zeros((), bool)
            # (an ill-conditioned face goes to the QR first even when the Gram-based point
            # missed the tolerance: the QR point usually passes, and the QR stage hands on
            # to the safeguarded path what it cannot certify)
            stage = jnp.where(good & needs_qr & done_f, NEEDS_QR,
                              jnp.where(good & ~fast, NEEDS_SAFEGUARD, DONE)).astype(jnp.int32)
        zt = zt * sq.sigma

    if P.ndim == 1:
        z = zt / Pf
    else:
        z = jax.scipy.linalg.solve_triangular(Pf.T, zt, lower=False)
    if sq is not None:
        y = w * sq.sigma / sq.row_scale
    else:
        y = w
    z = jnp.where(good, z, 0.0)
    y = jnp.where(good, y, 0.0)
    y_eq, y_ineq = y[:p], y[p:]
    status = jnp.where(
        ~finite,
        QPStatus.NONFINITE_INPUT,
        jnp.where(
            ~pd_ok,
            QPStatus.NOT_CONVEX,
            jnp.where(
                conv,
                jnp.where(perr <= 50 * tol, QPStatus.SOLVED, QPStatus.INACCURATE),
                jnp.where(infeas, QPStatus.PRIMAL_INFEASIBLE, QPStatus.MAX_ITER),
            ),
        ),
    ).astype(jnp.int32)
    # On the raw data, then masked: a bad problem (z = y = 0 on the trivial stand-in) has
    # residual 0, and masking the scalar spares copying every row through a select.
    res = jnp.where(good, kkt_residual(P, q, G, h, A, b, z, y_ineq, y_eq), 0.0)
    return QPSolution(z=z, y_ineq=y_ineq, y_eq=y_eq, status=status,
                      iterations=it.astype(jnp.int32), kkt_residual=res), stage
