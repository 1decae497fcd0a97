"""Implicit differentiation of a QP solution through its KKT conditions (a custom VJP).

At a solution ``(z, y, nu)`` with active inequality set ``a = {i : y_i > 0}`` (a bound with a
positive multiplier counts as the active row ``e_j' z <= ub_j`` or ``-e_j' z <= -lb_j``) the
KKT conditions that stay active under a small perturbation are

    F1 = P z + q + G'y + A'nu = 0,     F2 = G_a z - h_a = 0,     F3 = A z - b = 0,

(inactive multipliers stay 0). By the implicit function theorem the VJP of a cotangent
``(gz, gy_a, gnu)`` is ``theta_bar = -(dF/dtheta)' w`` with ``w = K^{-1} g`` and the symmetric
KKT matrix ``K = [[P, C_a'], [C_a, 0]]``, ``C_a = [A; G_a]``. With ``w = (wz, wa)``:

    (C_a P^{-1} C_a') wa = C_a P^{-1} gz - gy_a,        wz = P^{-1} (gz - C_a' wa),
    q_bar = -wz,   P_bar = -sym(wz z'),   G_bar = -(y wz' + wa_G z'),   h_bar = wa_G,
    A_bar = -(nu wz' + wa_A z'),   b_bar = wa_A,   ub_bar = wa_ub,   lb_bar = -wa_lb.

Dependent active rows make ``C_a P^{-1} C_a'`` singular; the system is then solved on
unit-diagonal scaling with a proximal regularization ``eps`` and iterative refinement from
zero, which converges to the minimum-norm ``wa`` (the pseudo-inverse choice). The regularized
inverse is built by principal pivots on the active rows (:mod:`prioqp_jax.qp.pivot`), so the
cost is that of the forward's fast path on a warm start: ``|a|`` rank-one updates.
Gradients are those of the piecewise-smooth solution map on the current active piece; at an
active-set change (weakly active constraints) they are one of the one-sided derivatives.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from prioqp_jax.qp.batching import DEFAULT_CHUNK, chunked, chunked_vmap
from prioqp_jax.qp.pivot import principal_pivoting
from prioqp_jax.qp.solution import QPSolution


def kkt_vjp(P, q, G, h, A, b, sol: QPSolution, gz, gy_ineq, gy_eq, gy_lb, gy_ub, *, eps,
            refine=3, act_tol=0.0, bounds=False):
    """Cotangents ``(P_bar, q_bar, G_bar, h_bar, A_bar, b_bar, lb_bar, ub_bar)`` of a QP
    solution (``lb_bar, ub_bar`` zero unless ``bounds``).

    Args:
        P: ``(n,)`` or ``(n, n)``; q: ``(n,)``; G: ``(m, n)``; h: ``(m,)``; A: ``(p, n)``;
            b: ``(p,)``: the problem data. sol: the solution.
        gz: ``(n,)``, gy_ineq: ``(m,)``, gy_eq: ``(p,)``, gy_lb, gy_ub: ``(n,)``: output
            cotangents.
        eps: proximal regularization of the reduced system. refine: refinement steps.
        act_tol: a constraint is active when ``y_i > act_tol * max(1, |y|_inf)``.
        bounds: static, the problem has bounds (their active ones enter as rows).
    """
    n, p, m = q.shape[0], A.shape[0], G.shape[0]
    z = sol.z
    C = jnp.concatenate([A, G], axis=0)
    y = jnp.concatenate([sol.y_eq, sol.y_ineq])
    gy = jnp.concatenate([gy_eq, gy_ineq])
    if bounds:
        eye = jnp.eye(n, dtype=q.dtype)
        C = jnp.concatenate([C, eye, -eye], axis=0)
        y = jnp.concatenate([y, sol.y_ub, sol.y_lb])
        gy = jnp.concatenate([gy, gy_ub, gy_lb])
    k = C.shape[0]
    y_all = y[p:]
    thr = act_tol * jnp.maximum(1.0, jnp.max(jnp.abs(y_all), initial=0.0))
    active = jnp.concatenate([jnp.ones((p,), bool), y_all > thr])
    # PSD P: the reduced system is solved with P + eps' I, eps' relative to P's scale
    if P.ndim == 1:
        Pr = jnp.where(P > 0, P, eps * jnp.maximum(jnp.max(P, initial=0.0), 1.0))

        def pinv(v):
            return v / Pr
        CPi = C / Pr[None, :]
    else:
        lam = eps * jnp.maximum(jnp.max(jnp.abs(jnp.diagonal(P)), initial=0.0), 1.0)
        Lp = jnp.linalg.cholesky(P + lam * jnp.eye(n, dtype=P.dtype))

        def pinv(v):
            return jax.scipy.linalg.cho_solve((Lp, True), v)
        CPi = jax.scipy.linalg.cho_solve((Lp, True), C.T).T
    if k == 0:
        wa = jnp.zeros((0,), q.dtype)
    else:
        H = CPi @ C.T
        r = jnp.sqrt(jnp.maximum(jnp.diagonal(H), 0.0))
        r = jnp.where(r > 0, r, 1.0)
        Ht = H / (r[:, None] * r[None, :])
        rhs = (CPi @ gz - gy) / r
        both = active[:, None] & active[None, :]
        Hm = jnp.where(both, Ht, 0.0)
        # (Hm_aa + eps I)^{-1} by principal pivots on the active rows (rank-one updates that
        # stay elementwise under vmap, like the forward's fast path), then refinement.
        none = jnp.zeros((k,), bool)
        pr = principal_pivoting(Hm, jnp.zeros((k,), q.dtype), none, active, eps=eps,
                                tol=0.0, max_pivots=0)
        af = active.astype(q.dtype)
        R = pr.T * af[:, None] * af[None, :]
        u = jnp.zeros((k,), q.dtype)
        for _ in range(refine):
            u = u + R @ jnp.where(active, rhs - Hm @ u, 0.0)
        wa = jnp.where(active, u / r, 0.0)
    wz = pinv(gz - C.T @ wa)
    q_bar = -wz
    if P.ndim == 1:
        P_bar = -wz * z
    else:
        P_bar = -0.5 * (jnp.outer(wz, z) + jnp.outer(z, wz))
    C_bar = -(jnp.outer(y, wz) + jnp.outer(wa, z))
    d_bar = wa
    G_bar, h_bar = C_bar[p:p + m], d_bar[p:p + m]
    A_bar, b_bar = C_bar[:p], d_bar[:p]
    if bounds:
        ub_bar, lb_bar = d_bar[p + m:p + m + n], -d_bar[p + m + n:]
    else:
        ub_bar = lb_bar = jnp.zeros((n,), q.dtype)
    return P_bar, q_bar, G_bar, h_bar, A_bar, b_bar, lb_bar, ub_bar


def differentiable(forward, *, eps, act_tol=0.0, batched=False, bounds=False):
    """Wrap ``forward(P, q, G, h, A, b, lb, ub, init) -> QPSolution`` with the KKT VJP.

    ``init`` (a dict of warm-start arrays, or None) gets zero cotangents (the solution does
    not depend on it). ``batched=True``: ``forward`` maps a leading batch axis of every
    argument (the backward pass is then the single-problem VJP, vmapped in chunks);
    otherwise the VJP's own ``vmap`` (``vmap(solve_qp)``) runs in chunks. A problem whose
    status is not ``SOLVED`` gets zero cotangents.
    """
    def vjp(P, q, G, h, A, b, sol, gz, gy_ineq, gy_eq, gy_lb, gy_ub):
        grads = kkt_vjp(P, q, G, h, A, b, sol, gz, gy_ineq, gy_eq, gy_lb, gy_ub, eps=eps,
                        act_tol=act_tol, bounds=bounds)
        # A failed solve has no meaningful derivative: zeros rather than garbage. (Per
        # problem, inside the chunks: a separate pass over the batch's G_bar costs more.)
        return tuple(jnp.where(sol.solved, g, 0.0) for g in grads)

    # Batched, the backward runs in chunks like the forward (its forced pivots are a
    # while loop too): measured 1.3x faster than one vmap over 4,096 lanes.
    if batched:
        one = vjp

        def vjp(*args):
            return chunked(jax.vmap(one), args, DEFAULT_CHUNK)
    else:
        def cotangent_shapes(P, q, G, h, A, b, *_):
            # those of P, q, G, h, A, b, lb, ub (the bounds have q's shape)
            return tuple(jax.ShapeDtypeStruct(jnp.shape(x), q.dtype)
                         for x in (P, q, G, h, A, b, q, q))

        vjp = chunked_vmap(vjp, cotangent_shapes)

    @jax.custom_vjp
    def solve(P, q, G, h, A, b, lb, ub, init):
        return forward(P, q, G, h, A, b, lb, ub, init)

    def fwd(P, q, G, h, A, b, lb, ub, init):
        sol = forward(P, q, G, h, A, b, lb, ub, init)
        return sol, (P, q, G, h, A, b, sol, init)

    def bwd(res, ct):
        P, q, G, h, A, b, sol, init = res
        P_bar, q_bar, G_bar, h_bar, A_bar, b_bar, lb_bar, ub_bar = vjp(
            P, q, G, h, A, b, sol, ct.z, ct.y_ineq, ct.y_eq, ct.y_lb, ct.y_ub)
        init_bar = jax.tree_util.tree_map(jnp.zeros_like, init)
        return P_bar, q_bar, G_bar, h_bar, A_bar, b_bar, lb_bar, ub_bar, init_bar

    solve.defvjp(fwd, bwd)
    return solve


__all__ = ["kkt_vjp", "differentiable"]
