"""Fast batched path: many diagonal-Hessian QPs of one shape, batch-innermost.

:func:`solve_qp_batch` runs the same proximal dual active-set method as
:func:`prioqp_jax.qp.active_set.solve_active_set` (same scaling, face steps, blocking,
polish and status codes), but on arrays laid out ``(rows, ..., batch)`` with the small dense
algebra (Gram matrix, Cholesky, triangular solves) unrolled over the static row count, so
that every operation is an elementwise SIMD kernel over the batch instead of many tiny
matrix calls. The batch is processed in chunks (``lax.map``): a chunk iterates as long as
its slowest lane, so chunks keep one hard problem from holding up the whole batch.

Only inequality constraints and a diagonal Hessian are supported here (the controller's
case); use ``jax.vmap(solve_qp)`` for anything else. The math is documented in
:mod:`prioqp_jax.qp.active_set`.
"""

from __future__ import annotations

from functools import partial

import jax
import jax.numpy as jnp
from jax import lax

from prioqp_jax.qp import active_set as _as
from prioqp_jax.qp.solution import QPSolution, QPStatus

__all__ = ["solve_qp_batch"]


def _chol(Mfun, m, eps_diag):
    """Unrolled Cholesky; ``Mfun(i, j)`` gives entry (i, j) of the (masked) matrix, (C,)."""
    L = [[None] * m for _ in range(m)]
    inv = [None] * m
    for j in range(m):
        acc = Mfun(j, j)
        for t in range(j):
            acc = acc - L[j][t] * L[j][t]
        d = jnp.sqrt(acc)
        inv[j] = 1.0 / d
        L[j][j] = d
        for i in range(j + 1, m):
            acc = Mfun(i, j)
            for t in range(j):
                acc = acc - L[i][t] * L[j][t]
            L[i][j] = acc * inv[j]
        # Materialize column j: without the barrier XLA fuses (and so recomputes) the whole
        # dependency cone of every entry, which grows like a tree in the unrolled DAG.
        col = lax.optimization_barrier(tuple(L[i][j] for i in range(j, m)) + (inv[j],))
        for i in range(j, m):
            L[i][j] = col[i - j]
        inv[j] = col[-1]
    return L, inv


def _solve(L, inv, r):
    m = len(r)
    u = [None] * m
    for i in range(m):
        acc = r[i]
        for j in range(i):
            acc = acc - L[i][j] * u[j]
        u[i] = lax.optimization_barrier(acc * inv[i])
    x = [None] * m
    for i in reversed(range(m)):
        acc = u[i]
        for j in range(i + 1, m):
            acc = acc - L[j][i] * x[j]
        x[i] = lax.optimization_barrier(acc * inv[i])
    return x


def _chunk_solve(P, q, G, h, y0, *, warm, max_iter, tol, eps, refine, polish_steps):
    """Solve one chunk. Batch-innermost: P, q (n, C); G (m, n, C); h, y0 (m, C)."""
    m, n, C = G.shape
    dtype = q.dtype
    finite = (jnp.all(jnp.isfinite(P), 0) & jnp.all(jnp.isfinite(q), 0)
              & jnp.all(jnp.isfinite(G), (0, 1)) & jnp.all(jnp.isfinite(h), 0))
    pd_ok = jnp.all(P > 0, 0)
    good = finite & pd_ok
    P = jnp.where(good, P, 1.0)
    q = jnp.where(good, q, 0.0)
    G = jnp.where(good, G, 0.0)
    h = jnp.where(good, h, 1.0)
    sp = jnp.sqrt(P)
    qt = q / sp
    Gt = G / sp[None]
    r = jnp.sqrt(jnp.sum(Gt * Gt, axis=1))
    r = jnp.where(r > 0, r, 1.0)
    Gt = Gt / r[:, None]
    dt = h / r
    sigma = jnp.maximum(jnp.max(jnp.abs(qt), 0), jnp.max(jnp.abs(dt), 0))
    sigma = jnp.where(sigma > 0, sigma, 1.0)
    qt = qt / sigma
    dt = dt / sigma
    # Gram matrix, symmetric: entries (i, j), i >= j, as (C,) arrays
    Hs = {}
    for i in range(m):
        for j in range(i + 1):
            Hs[i, j] = jnp.sum(Gt[i] * Gt[j], axis=0)
    Cq = jnp.sum(Gt * qt[None], axis=1)  # (m, C)
    c = dt + Cq
    # Materialize the setup: otherwise XLA fuses (recomputes) it into every consumer.
    keys = list(Hs)
    vals = lax.optimization_barrier((tuple(Hs[k_] for k_ in keys), Cq, c, Gt, qt, dt))
    Hs = dict(zip(keys, vals[0], strict=True))
    Cq, c, Gt, qt, dt = vals[1:]

    def Hf(i, j):
        return Hs[(i, j)] if i >= j else Hs[(j, i)]

    def Hw(w):
        return [sum(Hf(i, j) * w[j] for j in range(m)) for i in range(m)]

    def face_factor(Wf):
        # M = W H W + diag(W eps + (1 - W)) with W as 0/1 floats
        def Mf(i, j):
            if i == j:
                return Wf[i] * (Hf(i, i) + eps) + (1.0 - Wf[i])
            return Wf[i] * Wf[j] * Hf(i, j)
        return _chol(Mf, m, eps)

    ulp = jnp.finfo(dtype).eps * 4 * m

    def converged(s, w, W):
        t = tol + ulp * jnp.max(jnp.abs(jnp.stack(w)), 0)
        ok = jnp.ones((C,), bool)
        for i in range(m):
            ok = ok & (s[i] >= -t) & ~(W[i] & (w[i] > 0) & (jnp.abs(s[i]) > t))
        return ok

    def farkas(w, s):
        ws = jnp.stack(w)
        wmax = jnp.max(jnp.abs(ws), 0)
        big = wmax > 1e10
        sc = jnp.where(big, wmax, 1.0)
        hw = jnp.stack(s) - c
        ctw = jnp.sqrt(jnp.maximum(jnp.sum(ws * hw, 0) / (sc * sc), 0.0))
        dtw = jnp.sum((c - Cq) * ws, 0) / sc
        return big & (dtw < 0) & (-dtw > 1e8 * ctw)

    # initial point
    if warm:
        w0 = jnp.where(jnp.isfinite(y0), y0, 0.0) * r / sigma
        w0 = jnp.where(good, jnp.maximum(w0, 0.0), 0.0)
    else:
        w0 = jnp.zeros((m, C), dtype)
    w0l = [w0[i] for i in range(m)]
    s0 = [a + ci for a, ci in zip(Hw(w0l), c, strict=True)] if warm else [c[i] for i in range(m)]
    W0 = [(w0l[i] > 0) | (s0[i] < -tol) for i in range(m)]
    done0 = converged(s0, w0l, [w0l[i] > 0 for i in range(m)]) & jnp.all(
        jnp.stack([(w0l[i] > 0) | ~W0[i] for i in range(m)]), 0)

    def body(st):
        w, W, it, done, infeas = st
        wl = [w[i] for i in range(m)]
        Wb = [W[i] for i in range(m)]
        Wf = [x.astype(dtype) for x in Wb]
        L, inv = face_factor(Wf)
        wp = wl
        for _ in range(refine):
            wp = _solve(L, inv, [Wf[i] * (eps * wp[i] - c[i]) for i in range(m)])
        dw = list(lax.optimization_barrier(tuple(wp[i] - wl[i] for i in range(m))))
        neg = [Wb[i] & (dw[i] < 0) for i in range(m)]
        ratio = [jnp.where(neg[i], wl[i] / jnp.where(neg[i], -dw[i], 1.0), jnp.inf)
                 for i in range(m)]
        t = jnp.minimum(1.0, jnp.min(jnp.stack(ratio), 0))
        full = t >= 1.0
        block = [neg[i] & (ratio[i] <= t) & ~full for i in range(m)]
        Wn = [Wb[i] & ~block[i] for i in range(m)]
        wn = [jnp.where(Wn[i], jnp.maximum(wl[i] + t * dw[i], 0.0), 0.0) for i in range(m)]
        wn = list(lax.optimization_barrier(tuple(wn)))
        s = list(lax.optimization_barrier(tuple(a + ci for a, ci in zip(Hw(wn), c, strict=True))))
        Wn = [jnp.where(full, Wn[i] | (s[i] < -tol), Wn[i]) for i in range(m)]
        dn = full & converged(s, wn, Wn)
        inf_ = ~dn & farkas(wn, s)
        keep = done | infeas
        w_out = jnp.where(keep, w, jnp.stack(wn))
        W_out = jnp.where(keep, W, jnp.stack(Wn))
        return (w_out, W_out, jnp.where(keep, it, it + 1), done | (~keep & dn),
                infeas | (~keep & inf_))

    def cond(st):
        _, _, it, done, infeas = st
        return jnp.any(~(done | infeas) & (it < max_iter))

    st = (w0, jnp.stack(W0), jnp.zeros((C,), jnp.int32), done0, jnp.zeros((C,), bool))
    w, W, it, done, infeas = lax.while_loop(cond, body, st)

    # polish on the final face (see active_set.polish)
    wl = [w[i] for i in range(m)]
    Wf = [(wl[i] > 0).astype(dtype) for i in range(m)]
    L, inv = face_factor(Wf)
    zt = -(qt + jnp.sum(Gt * w[:, None], 0))  # (n, C)
    for _ in range(polish_steps):
        s = dt - jnp.sum(Gt * zt[None], 1)
        dwl = _solve(L, inv, [-Wf[i] * s[i] for i in range(m)])
        dws = jnp.stack(dwl)
        zt = zt - jnp.sum(Gt * dws[:, None], 0)
        w = w + dws
    w = jnp.maximum(w, 0.0)
    s = dt - jnp.sum(Gt * zt[None], 1)
    perr = jnp.maximum(jnp.max(jnp.maximum(-s, 0.0), 0),
                       jnp.max(jnp.where(w > 0, jnp.abs(s), 0.0), 0))
    z = jnp.where(good, zt * sigma / sp, 0.0)
    y = jnp.where(good, w * sigma / r, 0.0)
    status = jnp.where(
        ~finite, QPStatus.NONFINITE_INPUT,
        jnp.where(~pd_ok, QPStatus.NOT_CONVEX,
                  jnp.where(done, jnp.where(perr <= 50 * tol, QPStatus.SOLVED,
                                            QPStatus.INACCURATE),
                            jnp.where(infeas, QPStatus.PRIMAL_INFEASIBLE,
                                      QPStatus.MAX_ITER)))).astype(jnp.int32)
    # KKT residual in data units (stationarity is exact up to rounding)
    slack = h - jnp.sum(G * z[None], 1)
    stat = P * z + q + jnp.sum(G * y[:, None], 0)
    res = jnp.maximum(jnp.max(jnp.abs(stat), 0), jnp.max(jnp.maximum(-slack, 0.0), 0))
    res = jnp.maximum(res, jnp.max(jnp.abs(y * slack), 0))
    return z, y, status, it, res


@partial(jax.jit, static_argnames=("max_iter", "tol", "chunk", "warm"))
def _solve_batch(P, q, G, h, y0, *, warm, max_iter, tol, chunk):
    B, m, n = G.shape
    dtype = q.dtype
    eps = _as.default_eps(dtype)
    nch = -(-B // chunk)
    pad = nch * chunk - B

    def prep(x, fill):
        x = jnp.concatenate([x, jnp.full((pad,) + x.shape[1:], fill, x.dtype)]) if pad else x
        x = x.reshape((nch, chunk) + x.shape[1:])
        return jnp.moveaxis(x, 1, -1)  # (nch, ..., chunk)

    Pc, qc, Gc, hc, yc = prep(P, 1.0), prep(q, 0.0), prep(G, 0.0), prep(h, 1.0), prep(y0, 0.0)
    fn = partial(_chunk_solve, warm=warm, max_iter=max_iter, tol=tol, eps=eps,
                 refine=_as._REFINE, polish_steps=3)
    z, y, st, it, res = lax.map(lambda a: fn(*a), (Pc, qc, Gc, hc, yc))

    def post(x):
        x = jnp.moveaxis(x, -1, 1)
        return x.reshape((nch * chunk,) + x.shape[2:])[:B]

    z, y, st, it, res = map(post, (z, y, st, it, res))
    return QPSolution(z=z, y_ineq=y, y_eq=jnp.zeros((B, 0), dtype), status=st,
                      iterations=it, kkt_residual=res)


def solve_qp_batch(P, q, G, h, *, init: QPSolution | None = None, max_iter: int | None = None,
                   tol: float | None = None, chunk: int = 256) -> QPSolution:
    """Solve ``B`` problems ``min 1/2 z'diag(P)z + q'z  s.t.  Gz <= h`` (batch-first I/O).

    Args:
        P: ``(B, n)`` positive diagonals. q: ``(B, n)``. G: ``(B, m, n)``. h: ``(B, m)``.
        init: batched :class:`QPSolution` to warm start from (its ``y_ineq (B, m)``).
        max_iter: per-lane iteration cap (default ``3 m + 20``).
        tol: scaled KKT tolerance (default as :func:`prioqp_jax.solve_qp`).
        chunk: lanes per chunk (static); each chunk iterates until its slowest lane is done.

    Returns:
        :class:`QPSolution` with a leading batch axis on every field; same statuses and
        accuracy as ``jax.vmap(solve_qp)``. Not differentiable by a custom VJP (use
        ``solve_qp`` under ``vmap`` for gradients); works under ``jit``.
    """
    P, q, G, h = (jnp.asarray(x) for x in (P, q, G, h))
    dtype = jnp.result_type(P, q, G, h)
    if not jnp.issubdtype(dtype, jnp.floating):
        dtype = jnp.result_type(dtype, jnp.float32)
    P, q, G, h = (x.astype(dtype) for x in (P, q, G, h))
    if q.ndim != 2:
        raise ValueError(f"q must have shape (B, n), got {q.shape}")
    B, n = q.shape
    if P.shape != (B, n):
        raise ValueError(f"P must be a batch of diagonals (B, n) = {(B, n)}, got {P.shape}")
    if G.ndim != 3 or G.shape[0] != B or G.shape[2] != n:
        raise ValueError(f"G must have shape ({B}, m, {n}), got {G.shape}")
    m = G.shape[1]
    if h.shape != (B, m):
        raise ValueError(f"h must have shape ({B}, {m}), got {h.shape}")
    if not isinstance(P, jax.core.Tracer):
        import numpy as np

        Pn = np.asarray(P)
        if np.any(np.isfinite(Pn) & (Pn <= 0)):
            raise ValueError("P (diagonal Hessians) must be positive")
    warm = init is not None
    y0 = jnp.asarray(init.y_ineq, dtype) if warm else jnp.zeros((B, m), dtype)
    if y0.shape != (B, m):
        raise ValueError(f"init.y_ineq must have shape ({B}, {m}), got {y0.shape}")
    tol = _as.default_tol(dtype) if tol is None else float(tol)
    max_iter = _as.default_max_iter(m, 0) if max_iter is None else int(max_iter)
    chunk = int(max(1, min(chunk, B)))
    if isinstance(q, jax.core.Tracer) or B <= chunk:
        return _solve_batch(P, q, G, h, y0, warm=warm, max_iter=max_iter, tol=tol, chunk=chunk)
    # Concrete inputs: dispatch one compiled chunk kernel per chunk from Python (asynchronous
    # dispatch keeps the core busy). The program then compiles once per chunk shape instead
    # of once per batch size, and each chunk stops as soon as its own lanes are done.
    nch = -(-B // chunk)
    pad = nch * chunk - B

    def padded(x, fill):
        return jnp.concatenate([x, jnp.full((pad,) + x.shape[1:], fill, x.dtype)]) if pad else x

    Pp, qp_, Gp, hp, yp = padded(P, 1.0), padded(q, 0.0), padded(G, 0.0), padded(h, 1.0), \
        padded(y0, 0.0)
    outs = []
    for c in range(nch):
        sl = slice(c * chunk, (c + 1) * chunk)
        outs.append(_solve_batch(Pp[sl], qp_[sl], Gp[sl], hp[sl], yp[sl], warm=warm,
                                 max_iter=max_iter, tol=tol, chunk=chunk))
    return jax.tree_util.tree_map(lambda *xs: jnp.concatenate(xs)[:B], *outs)
