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
"""

from __future__ import annotations

import jax.numpy as jnp
from jax import lax

from prioqp_jax.qp.linalg import face_backward, face_forward, face_qr
from prioqp_jax.qp.pivot import scaled_kkt_error
from prioqp_jax.qp.rows import RowQP

#: QR passes (face changes) at most.
FACE_PASSES = 8


def low_precision(dtype) -> bool:
    """float32 (and smaller): Gram-based face solves lose ``kappa(H_aa) ulp`` in ``z``."""
    return jnp.finfo(dtype).eps > 1e-10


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
