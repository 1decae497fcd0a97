"""QR face solve: the exact point of a face, at the condition number of its rows.

The fast path and the safeguarded loop solve face systems through the Gram matrix
``H = C C'`` (condition number of the rows squared). With huge multipliers on nearly
dependent rows (lower slacks ~ 1/l^levels) that stalls at errors of 1e-6 although
DAQP/quadprog solve the problem to 1e-15, and in float32 a Gram-based point loses
``kappa(H_aa)`` unit roundoffs. Here the face point comes from a QR of the face rows
(:func:`prioqp_jax.qp.linalg.face_qr`): ``z~ = -q~ + Q' alpha`` with ``R alpha = c_a``,
multipliers ``R' w = -alpha``. The face is then repaired as in a primal-dual active-set
method, one change per pass:

* a negative multiplier: the most negative row leaves;
* otherwise a violated row ``j`` enters; if it depends on the face rows, ``C_j = beta' C_a``
  (a vertex: in Monte-Carlo rollouts 16 rows in 16 dimensions, with more rows through
  nearly the same point), it replaces the row ``i = argmin {w_i / beta_i : beta_i > 0}``
  (the dual simplex ratio test), which keeps the multipliers nonnegative.

It stops once the scaled KKT error is at most ``tol`` or nothing is left to change (most
calls: after the first QR), and after ``passes`` QRs at most; the best point is kept.

With bounds as bounds (:func:`box_face_solve`) the variables at a bound are fixed and leave
the QR: it factors the face rows restricted to the free variables, ``k`` rows instead of
``k + 2n`` (a bound row ``e_j`` is orthogonal to every free column, so this is the same QR
with the face's bound rows taken first). Bounds enter, leave and are exchanged like rows.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from jax import lax

from prioqp_jax.qp.linalg import face_backward, face_forward, face_qr
from prioqp_jax.qp.pivot import FacePoint, box_kkt_error, scaled_kkt_error
from prioqp_jax.qp.rows import RowQP

#: QR passes (face changes: one row or bound into or out of the face each) at most, in
#: float64.
FACE_PASSES = 8
#: The same in float32. There the fast path's regularized pivoting can end on a face many
#: exchanges away from an optimal one where many dependent rows meet with large multipliers
#: (``eps |w|`` is then no longer small), and the Gram-based safeguarded loop cannot certify
#: such a face either. Closed loops with 16 tasks in two levels of l = 0.05 on 6 robots (80
#: rows, up to 41 of them active on 28 variables, multipliers up to 1e4), 64 teams from
#: x0 + 0.5 N(0, 1), 30 steps, 5 draws: 32 passes left 279 of the 9,600 team-steps
#: INACCURATE, 64 left 7, 128 left 2 (512 the same 2). A pass costs only the lanes of a QR
#: chunk that do not certify: the fast path's certified points take CERTIFIED_FACE_PASSES,
#: and most faces certify on the first. In float64 the safeguarded loop settles what 8
#: passes leave, and more passes only cost time (the lanes that do not certify hold up
#: their QR chunk).
LOW_PRECISION_FACE_PASSES = 128


def low_precision(dtype) -> bool:
    """float32 (and smaller): Gram-based face solves lose ``kappa(H_aa) ulp`` in ``z``."""
    return jnp.finfo(dtype).eps > 1e-10


def face_passes(dtype) -> int:
    """The QR passes a face solve of ``dtype`` may take to reach an optimal face."""
    return LOW_PRECISION_FACE_PASSES if low_precision(dtype) else FACE_PASSES


def dependent_threshold(dtype) -> float:
    """A row whose component orthogonal to earlier face rows is below this fraction of its
    norm counts as dependent on them. float32 cannot resolve angles between rows much below
    sqrt(ulp) ~ 3e-4: a smaller threshold there keeps nearly dependent rows and an
    ill-conditioned ``R`` (on the benchmark's 1,000-problem paper-family sample: 1e-10 ->
    994, 1e-4 -> 996 problems within 1e-4)."""
    return 1e-4 if low_precision(dtype) else 1e-10


def face_solve(rq: RowQP, w, tol, passes: int = FACE_PASSES):
    """Solve the face of ``w > 0`` (and the equality rows) by QR and repair it (module
    docstring). Returns ``(z~ (n,), w (K,), err)`` with ``err`` the scaled KKT error."""
    is_eq = rq.is_eq
    K = w.shape[0]
    C = rq.C
    thr = dependent_threshold(C.dtype)
    idx = jnp.arange(K)

    def one_pass(carry):
        p, a, best, _ = carry
        f = face_qr(C, a, thr)
        alpha = face_forward(f, rq.c)  # c = d + C q~
        zt = f.Q.T @ alpha - rq.qt
        wa = face_backward(f, -alpha)
        s = rq.d - C @ zt
        err = scaled_kkt_error(s, wa, is_eq)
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
                     <= thr * jnp.sqrt(jnp.sum(cj * cj)))
        beta = face_backward(f, coef)
        ratio = jnp.where(f.taken & ~is_eq & (beta > 0), wa / jnp.where(beta > 0, beta, 1.0),
                          jnp.inf)
        leave = (idx == jnp.argmin(ratio)) & enter & dependent & jnp.isfinite(jnp.min(ratio))
        a = f.taken & ~drop & ~leave | (enter & (idx == j))
        return p + 1, a, best, (best[2] > tol) & (jnp.any(drop) | enter)

    a0 = is_eq | (w > 0)
    inf = jnp.asarray(jnp.inf, rq.d.dtype)
    init = (jnp.zeros((), jnp.int32), a0, (jnp.zeros_like(rq.qt), jnp.zeros_like(w), inf),
            jnp.ones((), bool))
    _, _, (zt, wa, err), _ = lax.while_loop(lambda c: c[3] & (c[0] < passes), one_pass, init)
    return zt, jnp.where(is_eq, wa, jnp.maximum(wa, 0.0)), err


def box_face_solve(C, d, qt, lo, hi, is_eq, w, fix_hi, fix_lo, tol,
                   passes: int = FACE_PASSES) -> FacePoint:
    """:func:`face_solve` with bounds as bounds: the face of rows ``w > 0`` (and the
    equality rows) with the variables ``fix_hi`` / ``fix_lo`` at their bounds.

    Args:
        C: ``(k, n)`` scaled rows. d: ``(k,)``. qt: ``(n,)``. lo, hi: ``(n,)`` scaled bounds
            (``-inf`` / ``+inf``: none). is_eq: ``(k,)`` bool. w: ``(k,)`` multipliers of the
            starting face; fix_hi, fix_lo: ``(n,)`` bool, its variables at a bound.
        tol: scaled KKT tolerance. passes: QRs at most (an int, or a traced int scalar).

    Returns:
        The best :class:`~prioqp_jax.qp.pivot.FacePoint` (``z~``, multipliers, scaled KKT
        error, :func:`~prioqp_jax.qp.pivot.box_kkt_error`).

    For a face of rows ``a`` and fixed variables ``F`` (values ``b_F``), the free variables
    solve ``min 1/2 |z_f|^2 + q~_f'z_f`` s.t. ``C_af z_f = d_a - C_aF b_F``: with
    ``C_af = R Q``, ``R alpha = d_a - C_aF b_F + C_af q~_f`` and ``R' w_a = -alpha``, and
    the bound multipliers follow from stationarity on ``F``.
    """
    if C.shape[0] == 0:  # bounds only: one all-zero padding row (never violated, never taken)
        pt = box_face_solve(jnp.zeros((1, C.shape[1]), C.dtype), jnp.ones((1,), C.dtype), qt,
                            lo, hi, jnp.zeros((1,), bool), jnp.zeros((1,), C.dtype), fix_hi,
                            fix_lo, tol, passes)
        return pt._replace(w=pt.w[:0])
    k, n = C.shape
    dtype = C.dtype
    thr = dependent_threshold(dtype)
    cols = jnp.arange(n)
    inf = jnp.asarray(jnp.inf, dtype)

    def one_pass(carry):
        p, a, fh, fl, best, _ = carry
        free = ~(fh | fl)
        Cf = jnp.where(free[None, :], C, 0.0)
        f = face_qr(Cf, a, thr)
        fixed = jnp.where(fh, hi, jnp.where(fl, lo, 0.0))
        alpha = face_forward(f, d - C @ fixed + Cf @ qt)
        wa = face_backward(f, -alpha)
        # z~ from Q' alpha (at the condition number of the rows; -(q~ + C'w) would go
        # through R^{-1} twice), the bound multipliers from stationarity on F
        zt = jnp.where(fh, hi, jnp.where(fl, lo, f.Q.T @ alpha - qt))
        zhat = -(qt + C.T @ wa)
        mu_hi, mu_lo = jnp.where(fh, zhat - hi, 0.0), jnp.where(fl, lo - zhat, 0.0)
        s = d - C @ zt
        err = box_kkt_error(s, zt, wa, lo, hi, is_eq, free, mu_hi, mu_lo)
        ok = jnp.all(jnp.isfinite(zt)) & jnp.all(jnp.isfinite(wa))
        pt = FacePoint(zt, wa, jnp.maximum(mu_hi, 0.0), jnp.maximum(mu_lo, 0.0),
                       jnp.where(ok, err, inf))
        best = jax.tree_util.tree_map(lambda x, y: jnp.where(pt.err < best.err, x, y), pt, best)
        # drop: the most negative multiplier (rows not taken carry none and leave the face)
        cand = jnp.concatenate([jnp.where(is_eq | ~f.taken, inf, wa),
                                jnp.where(fh, mu_hi, inf), jnp.where(fl, mu_lo, inf)])
        drop = (jnp.arange(k + 2 * n) == jnp.argmin(cand)) & (jnp.min(cand) < 0)
        # enter: the most violated row or bound
        viol = jnp.concatenate([jnp.where(f.taken, 0.0, -s), jnp.where(free, zt - hi, 0.0),
                                jnp.where(free, lo - zt, 0.0)])
        viol = jnp.where(jnp.isnan(viol), 0.0, viol)
        j = jnp.argmax(viol)
        enter = (jnp.max(viol) > 0) & ~jnp.any(drop)
        sign = jnp.where(j < k + n, 1.0, -1.0).astype(dtype)
        unit = sign * (cols == (j - k) % n).astype(dtype)  # a bound's row, +-e_i
        cj = jnp.where(j < k, C[jnp.minimum(j, k - 1)], unit)
        cjf = jnp.where(free, cj, 0.0)
        coef = f.Q @ cjf
        dependent = (jnp.sqrt(jnp.sum(jnp.square(cjf - f.Q.T @ coef)))
                     <= thr * jnp.sqrt(jnp.sum(cj * cj)))
        # c_j = beta_a' C_a + sum_F beta_i (+-e_i): the exchange keeps the multipliers >= 0
        beta = face_backward(f, coef)
        rest = cj - C.T @ beta
        beta_all = jnp.concatenate([beta, jnp.where(fh, rest, 0.0), jnp.where(fl, -rest, 0.0)])
        mult = jnp.concatenate([wa, mu_hi, mu_lo])
        on = jnp.concatenate([f.taken & ~is_eq, fh, fl])
        ratio = jnp.where(on & (beta_all > 0), mult / jnp.where(beta_all > 0, beta_all, 1.0),
                          inf)
        leave = ((jnp.arange(k + 2 * n) == jnp.argmin(ratio)) & enter & dependent
                 & jnp.isfinite(jnp.min(ratio)))
        out = ~drop & ~leave
        come = enter & (jnp.arange(k + 2 * n) == j)
        a = f.taken & out[:k] | come[:k]
        fh = fh & out[k:k + n] | come[k:k + n]
        fl = fl & out[k + n:] | come[k + n:]
        return p + 1, a, fh, fl, best, (best.err > tol) & (jnp.any(drop) | enter)

    zero_n = jnp.zeros((n,), dtype)
    start = FacePoint(zero_n, jnp.zeros((k,), dtype), zero_n, zero_n, inf)
    init = (jnp.zeros((), jnp.int32), is_eq | (w > 0), fix_hi, fix_lo & ~fix_hi, start,
            jnp.ones((), bool))
    best = lax.while_loop(lambda c: c[5] & (c[0] < passes), one_pass, init)[4]
    return best._replace(w=jnp.where(is_eq, best.w, jnp.maximum(best.w, 0.0)))
