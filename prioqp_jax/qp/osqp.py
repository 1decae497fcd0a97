"""``method="osqp"``: jaxopt's OSQP behind the :func:`prioqp_jax.solve_qp` interface.

For comparison and as a fallback; ADMM reaches moderate accuracy only (``tol`` ~ 1e-3..1e-6),
needs many iterations and is much slower than the active-set method on small dense QPs.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from prioqp_jax.qp.active_set import kkt_residual
from prioqp_jax.qp.solution import QPSolution, QPStatus


def solve_osqp(P, q, G, h, A, b, y0_ineq, y0_eq, warm, *, max_iter, tol):
    """Solve one QP with ``jaxopt.OSQP``; same arguments as the active-set kernel."""
    from jaxopt import OSQP  # imported lazily: jaxopt is only needed for this method

    dtype = q.dtype
    if dtype != jnp.float64 and jax.config.jax_enable_x64:
        # With x64 on, jaxopt's OSQP mixes float64 constants into a float32 run and fails
        # to trace ("cond branches must have equal output types"): run it in float64 and
        # return float32 results.
        up = [x.astype(jnp.float64) for x in (P, q, G, h, A, b, y0_ineq, y0_eq)]
        sol = solve_osqp(*up, warm, max_iter=max_iter, tol=tol)
        return sol._replace(**{f: getattr(sol, f).astype(dtype)
                               for f in ("z", "y_ineq", "y_eq", "kkt_residual")})
    n = q.shape[0]
    m, p = G.shape[0], A.shape[0]
    finite = (jnp.all(jnp.isfinite(P)) & jnp.all(jnp.isfinite(q)) & jnp.all(jnp.isfinite(G))
              & jnp.all(jnp.isfinite(h)) & jnp.all(jnp.isfinite(A)) & jnp.all(jnp.isfinite(b)))
    Pm = jnp.diag(P) if P.ndim == 1 else P
    pd_ok = jnp.all(P > 0) if P.ndim == 1 else jnp.all(jnp.isfinite(jnp.linalg.cholesky(Pm)))
    good = finite & pd_ok
    Pm = jnp.where(good, Pm, jnp.eye(n, dtype=dtype))
    q_s = jnp.where(good, q, 0.0)
    # jaxopt wants at least one inequality row: a zero row 0 <= 1 is harmless.
    Gs = jnp.where(good, G, 0.0) if m > 0 else jnp.zeros((1, n), dtype)
    hs = jnp.where(good, h, 1.0) if m > 0 else jnp.ones((1,), dtype)
    # jaxopt's own implicit differentiation is not used: solve_qp wraps every method in the
    # same KKT VJP (prioqp_jax.qp.diff).
    # jaxopt's infeasibility check gives false positives at tight tolerances: off.
    solver = OSQP(tol=tol, maxiter=max_iter, check_primal_dual_infeasability=False)
    params_eq = (jnp.where(good, A, 0.0), jnp.where(good, b, 0.0)) if p > 0 else None
    # Warm start is not forwarded: jaxopt's OSQP warm start needs its internal box-form
    # iterates, which a QPSolution does not carry; ADMM from a cold start is robust.
    del y0_ineq, y0_eq, warm
    out = solver.run(params_obj=(Pm, q_s), params_eq=params_eq,
                     params_ineq=(Gs, hs))
    z = jnp.where(good, out.params.primal, 0.0)
    z = jnp.where(jnp.isfinite(z), z, 0.0)
    y_ineq = out.params.dual_ineq[:m] if m > 0 else jnp.zeros((0,), dtype)
    y_ineq = jnp.where(good & jnp.isfinite(y_ineq), jnp.maximum(y_ineq, 0.0), 0.0)
    if p > 0:
        y_eq = jnp.where(good & jnp.isfinite(out.params.dual_eq), out.params.dual_eq, 0.0)
    else:
        y_eq = jnp.zeros((0,), dtype)
    st = out.state.status
    # jaxopt BoxOSQP: 0 unsolved, 1 solved, 2 dual infeasible, 3 primal infeasible.
    status = jnp.where(
        ~finite, QPStatus.NONFINITE_INPUT,
        jnp.where(~pd_ok, QPStatus.NOT_CONVEX,
                  jnp.where(st == 1, QPStatus.SOLVED,
                            jnp.where(st == 3, QPStatus.PRIMAL_INFEASIBLE, QPStatus.MAX_ITER))),
    ).astype(jnp.int32)
    res = kkt_residual(jnp.where(good, P, 1.0), q_s, Gs[:m], hs[:m], jnp.where(good, A, 0.0),
                       jnp.where(good, b, 0.0), z, y_ineq, y_eq)
    return QPSolution(z=z, y_ineq=y_ineq, y_eq=y_eq, status=status,
                      iterations=jnp.asarray(out.state.iter_num, jnp.int32), kkt_residual=res)
