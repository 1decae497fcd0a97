"""``method="osqp"``: jaxopt's OSQP behind the :func:`prioqp_jax.solve_qp` interface.

For comparison and as a fallback; ADMM reaches moderate accuracy only (``tol`` ~ 1e-3..1e-6),
needs many iterations and is much slower than the active-set method on small dense QPs.
Bounds enter as rows. ``SOLVED`` needs jaxopt's own convergence flag and the same
certificate as the active-set method (:func:`prioqp_jax.qp.certificate.kkt_residual`
``<= tol``); ADMM runs to ``tol / ADMM_FACTOR``, since its stopping test is absolute on
scaled residuals and lands within ``tol`` of the certificate only with room to spare.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from prioqp_jax.qp.certificate import kkt_residual
from prioqp_jax.qp.scaling import bound_rows, inspect
from prioqp_jax.qp.solution import QPSolution, QPStatus

#: ADMM's stopping tolerance is ``tol / ADMM_FACTOR``.
ADMM_FACTOR = 100.0


def solve_osqp(P, q, G, h, A, b, lb, ub, *, max_iter, tol):
    """Solve one QP with ``jaxopt.OSQP``; same data as the active-set method; ``SOLVED``
    promises ``kkt_residual <= tol``."""
    from jaxopt import OSQP  # imported lazily: jaxopt is only needed for this method

    dtype = q.dtype
    if dtype != jnp.float64 and jax.config.jax_enable_x64:
        # With x64 on, jaxopt's OSQP mixes float64 constants into a float32 run and fails
        # to trace ("cond branches must have equal output types"): run it in float64 and
        # return float32 results.
        up = [x.astype(jnp.float64) for x in (P, q, G, h, A, b, lb, ub)]
        sol = solve_osqp(*up, max_iter=max_iter, tol=tol)
        return sol._replace(**{f: getattr(sol, f).astype(dtype)
                               for f in ("z", "y_ineq", "y_eq", "y_lb", "y_ub",
                                         "kkt_residual")})
    n = q.shape[0]
    m, p = G.shape[0], A.shape[0]
    insp = inspect(P, q, G, h, A, b, lb, ub)
    good = insp.good & ~insp.trivially_infeasible
    Pm = jnp.diag(P) if P.ndim == 1 else P
    Pm = jnp.where(good, Pm, jnp.eye(n, dtype=dtype))
    q_s = jnp.where(good, q, 0.0)
    Cb, db = bound_rows(lb, ub)
    present = h < jnp.inf
    Gs = jnp.concatenate([jnp.where(present[:, None], G, 0.0), Cb])
    hs = jnp.concatenate([jnp.where(present, h, 1.0), db])
    Gs = jnp.where(good, Gs, 0.0)
    hs = jnp.where(good, hs, 1.0)
    # jaxopt's own implicit differentiation is not used: solve_qp wraps every method in the
    # same KKT VJP (prioqp_jax.qp.diff).
    # jaxopt's infeasibility check gives false positives at tight tolerances: off.
    solver = OSQP(tol=tol / ADMM_FACTOR, maxiter=max_iter,
                  check_primal_dual_infeasability=False)
    params_eq = (jnp.where(good, A, 0.0), jnp.where(good, b, 0.0)) if p > 0 else None
    out = solver.run(params_obj=(Pm, q_s), params_eq=params_eq, params_ineq=(Gs, hs))
    z = jnp.where(good, out.params.primal, 0.0)
    z = jnp.where(jnp.isfinite(z), z, 0.0)
    y_all = jnp.where(good & jnp.isfinite(out.params.dual_ineq),
                      jnp.maximum(out.params.dual_ineq, 0.0), 0.0)
    y_ineq = jnp.where(present, y_all[:m], 0.0)
    y_ub, y_lb = y_all[m:m + n], y_all[m + n:]
    if p > 0:
        y_eq = jnp.where(good & jnp.isfinite(out.params.dual_eq), out.params.dual_eq, 0.0)
    else:
        y_eq = jnp.zeros((0,), dtype)
    res = kkt_residual(P, q, G, h, A, b, lb, ub, z, y_ineq, y_eq, y_lb, y_ub)
    res = jnp.where(good, res, 0.0)
    st = out.state.status
    # jaxopt BoxOSQP: 0 unsolved, 1 solved, 2 dual infeasible, 3 primal infeasible.
    status = jnp.where(
        ~insp.finite, QPStatus.NONFINITE_INPUT,
        jnp.where(~insp.convex, QPStatus.NOT_CONVEX,
                  jnp.where(insp.trivially_infeasible, QPStatus.PRIMAL_INFEASIBLE,
                            jnp.where((st == 1) & (res <= tol), QPStatus.SOLVED,
                                      jnp.where(st == 1, QPStatus.INACCURATE,
                                                QPStatus.MAX_ITER)))),
    ).astype(jnp.int32)
    return QPSolution(z=z, y_ineq=y_ineq, y_eq=y_eq, y_lb=y_lb, y_ub=y_ub, status=status,
                      iterations=jnp.asarray(out.state.iter_num, jnp.int32),
                      kkt_residual=res.astype(dtype))
