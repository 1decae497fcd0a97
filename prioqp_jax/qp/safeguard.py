"""The safeguarded path: a proximal dual active-set loop, face refinement, Farkas rays.

Runs on the few problems the fast path and the QR face solve cannot certify, in row form
(:mod:`prioqp_jax.qp.rows`). A working set ``W`` of free dual variables is kept. Each
iteration takes a proximal step on the face ``{w_i = 0, i not in W}``::

    (H_WW + eps I) w+_W = -c_W + eps w_W        (repeated R times, one factorization)

which is well posed for singular ``H_WW`` (the regularized matrix is positive definite,
and on a fixed face the iteration converges to a face minimizer; ``z`` only depends on
``C'w``, which is unique). The step ``w -> w + t (w+ - w)`` is cut at the first inequality
multiplier that would become negative (that index leaves ``W``), which keeps the dual
objective monotonically decreasing (so there is no cycling); after a full step every
violated primal constraint enters ``W``. The loop stops when the primal is feasible to
``tol`` and ``|s_i| <= tol`` on every positive multiplier (complementarity); stationarity
holds by construction.

Infeasibility: a primal-infeasible problem has an unbounded dual; ``w`` grows along a
Farkas ray (``C'w = 0``, ``d'w < 0``). :func:`farkas_ray` extracts that ray from any
multiplier vector that points along it (the loop's, or the regularized fast path's, whose
size is ~violation / eps) and says whether it proves infeasibility. When it cannot (in
float32 the ray part of the multipliers is not separable from a large bounded part),
:func:`least_violation_ray` computes the ray from the primal side, as the residual of the
point that violates the rows least.

The result is refined on its face (:func:`polish` through ``H``, and
:func:`prioqp_jax.qp.face.face_solve` by a QR of the active rows, for huge multipliers).
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
from jax import lax

from prioqp_jax.qp.batching import run_if
from prioqp_jax.qp.face import face_solve, low_precision
from prioqp_jax.qp.linalg import cho_solve, cholesky, masked_face_matrix
from prioqp_jax.qp.pivot import scaled_kkt_error
from prioqp_jax.qp.rows import RowQP

#: Proximal steps per factorization in the safeguarded loop.
PROX_REPEATS = 3
#: Primal refinement steps after the safeguarded loop. It only runs on the rare problems the
#: fast path could not certify, typically faces with nearly dependent rows where each step
#: gains a constant factor only (3 steps left 1e-8 errors on l ~ 1e-6 stacks).
POLISH_STEPS = 10
#: A multiplier vector larger than this (scaled units) is a candidate Farkas ray in the loop.
FARKAS_SIZE = 1e10
#: Inverse iterations that sharpen a Farkas ray candidate.
RAY_ITERATIONS = 2
#: Proximal Gauss-Newton steps of the least-violation problem (:func:`least_violation_ray`).
VIOLATION_STEPS = 12
#: Their proximal weight (scaled units, rows of unit norm): small enough that a step is
#: nearly the Gauss-Newton step, large enough that the stacked least-squares matrix keeps a
#: condition number near ``1e4`` when the violated rows are dependent.
VIOLATION_PROXIMAL = 1e-8
#: Step lengths tried along each Gauss-Newton step; the one with the least violation is taken.
VIOLATION_STEP_LENGTHS = (1.0, 0.5, 0.25, 0.125, 1 / 16, 1 / 64, 1 / 256)


class LoopResult(NamedTuple):
    """Outcome of :func:`dual_active_set`: ``w (K,)``, ``iterations``, ``converged``,
    ``infeasible`` (a multiplier grew past ``FARKAS_SIZE`` along a ray)."""

    w: jax.Array
    iterations: jax.Array
    converged: jax.Array
    infeasible: jax.Array


class _LoopState(NamedTuple):
    w: jax.Array  # (K,) dual iterate (inequality part >= 0)
    W: jax.Array  # (K,) bool working set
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


def _ray_candidate(w, s, rq: RowQP):
    """Cheap in-loop test: ``w`` is large, ``|C'w| ~ 0`` and ``d'w < 0`` (the loop stops
    there; :func:`farkas_ray` then extracts and checks the ray)."""
    wmax = jnp.max(jnp.abs(w), initial=0.0)
    big = wmax > FARKAS_SIZE
    wn = w / jnp.where(big, wmax, 1.0)
    Hw = s - rq.c  # H w
    ctw = jnp.sqrt(jnp.maximum(jnp.dot(wn, Hw) / jnp.where(big, wmax, 1.0), 0.0))
    dtw = jnp.dot(rq.d, wn)
    # For any feasible z~: 0 >= w'(C z~ - d) >= -|C'w| |z~| - d'w, so no feasible point has
    # |z~| < -d'w / |C'w|; the data are scaled to O(1), so 1e8 is conclusive here.
    return big & (dtw < 0) & (-dtw > 1e8 * ctw)


def _proves_infeasible(gap, resid, size_terms, dtype):
    """``gap = -d'r > 0`` and ``resid = |C'r|``: no feasible point has ``|z~| <
    gap / resid``; conclusive when that is beyond what the precision resolves on O(1) data
    (``1 / sqrt(ulp)``) and the gap is not rounding noise."""
    ulp = jnp.finfo(dtype).eps
    return (gap > 0) & (gap * jnp.sqrt(ulp) >= resid) & (gap >= 64 * ulp * size_terms)


def _unit_max(r):
    """``r`` scaled to ``|r|_inf = 1`` (zero stays zero)."""
    return r / jnp.maximum(jnp.max(jnp.abs(r), initial=0.0), jnp.finfo(r.dtype).tiny)


def _ray_gap_and_residual(rq: RowQP, r):
    """``(-d'r, |C'r|_2)`` of a candidate ray ``r (K,)``."""
    return -(rq.d @ r), jnp.sqrt(jnp.sum(jnp.square(rq.C.T @ r)))


def _ray_proves(rq: RowQP, r):
    """``r`` proves the rows infeasible (:func:`_proves_infeasible`), finite and nonzero."""
    gap, resid = _ray_gap_and_residual(rq, r)
    proves = _proves_infeasible(gap, resid, jnp.abs(rq.d) @ jnp.abs(r), r.dtype)
    return proves & jnp.all(jnp.isfinite(r)) & jnp.any(r != 0)


def dual_active_set(rq: RowQP, w0, W0, *, eps, tol, max_iter, skip=False) -> LoopResult:
    """Run the proximal dual active-set loop (module docstring) from ``w0`` on ``W0``.

    Args:
        rq: the row-form scaled problem. w0: ``(K,)`` start, ``W0`` bool ``(K,)``.
        skip: bool, the problem is already solved (no iteration; under ``vmap`` the loop
            only runs while some lane is not skipped).
    """
    H, c, is_eq = rq.H, rq.c, rq.is_eq

    def body(st: _LoopState) -> _LoopState:
        w, W = st.w, st.W
        L = cholesky(masked_face_matrix(H, W, eps))
        wp = lax.fori_loop(0, PROX_REPEATS,
                           lambda _, wp: cho_solve(L, jnp.where(W, -c + eps * wp, 0.0)), w)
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
        infeasible = ~done & _ray_candidate(w_new, s, rq)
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
    return LoopResult(st.w, st.it, st.done, st.infeasible)


def farkas_ray(rq: RowQP, w, eps):
    """A Farkas ray from a multiplier vector ``w (K,)`` that grew along one, and whether it
    proves infeasibility. Returns ``(r (K,), proves)`` with ``r >= 0`` on inequality rows,
    ``|r|_inf = 1``.

    On the face ``a`` of ``w``, a ray lies in the null space of ``H_aa``; the regularized
    inverse ``(H_aa + eps I)^{-1}`` amplifies that space ``1/eps`` times more than the rest,
    so ``RAY_ITERATIONS`` inverse iterations from ``w`` leave the ray to working precision.
    It proves infeasibility when ``-d'r`` exceeds ``|C'r|`` by ``1 / sqrt(ulp)`` (no
    feasible point with ``|z~|`` below that on O(1) data) and is not rounding noise.
    """
    is_eq = rq.is_eq
    a = is_eq | (w > 0)
    L = cholesky(masked_face_matrix(rq.H, a, eps))

    def inverse_iteration(_, r):
        r = cho_solve(L, r)
        return _unit_max(jnp.where(is_eq, r, jnp.maximum(r, 0.0)))

    r = lax.fori_loop(0, RAY_ITERATIONS, inverse_iteration, jnp.where(a, w, 0.0))
    r = jnp.where(a, r, 0.0)
    return r, _ray_proves(rq, r)


def least_violation_ray(rq: RowQP, z0):
    """A Farkas ray as the residual of the least-violation point, and whether it proves
    infeasibility. Returns ``(r (K,), proves)`` like :func:`farkas_ray`.

    At a minimizer ``z*`` of ``f(z) = 1/2 |(C z - d)_+|^2`` (on equality rows the whole
    residual), ``v = (C z* - d)_+`` satisfies ``C'v = 0`` (stationarity) and ``d'v = z*'C'v
    - |v|^2 = -|v|^2``: on an infeasible problem ``v`` is a Farkas ray. ``f`` is minimized
    from ``z0 (n,)`` by ``VIOLATION_STEPS`` proximal Gauss-Newton steps on the violated rows
    ``S``, ``z+ = argmin |C_S z - d_S|^2 + mu |z - z_k|^2``, each solved by a QR of the rows
    themselves (not through ``H = C C'``, whose rounding is that of the squared condition
    number) and taken at the best of ``VIOLATION_STEP_LENGTHS``. The best ray over the steps
    is kept (``f`` may be least only at infinity, along a recession direction of the slack
    variables, so the iterates need not converge while ``v`` does).
    """
    C, d, is_eq = rq.C, rq.d, rq.is_eq
    n = C.shape[1]
    dtype = C.dtype
    root_mu = jnp.sqrt(jnp.asarray(VIOLATION_PROXIMAL, dtype))
    lengths = jnp.asarray(VIOLATION_STEP_LENGTHS, dtype)

    def violation(z):
        s = C @ z - d
        return jnp.where(is_eq, s, jnp.maximum(s, 0.0))

    def ray_score(v):
        """``(r, |C'r| / -d'r)`` of ``v`` scaled to max 1 (``inf`` where not a ray)."""
        r = _unit_max(v)
        gap, resid = _ray_gap_and_residual(rq, r)
        score = jnp.where(gap > 0, resid / jnp.where(gap > 0, gap, 1.0), jnp.inf)
        return r, jnp.where(jnp.isfinite(score), score, jnp.inf)

    def step(_, carry):
        z, v, best_r, best_score = carry
        S = is_eq | (v > 0)
        A = jnp.concatenate([jnp.where(S[:, None], C, 0.0), root_mu * jnp.eye(n, dtype=dtype)])
        rhs = jnp.concatenate([jnp.where(S, d, 0.0), root_mu * z])
        Q, R = jnp.linalg.qr(A)
        dz = jax.scipy.linalg.solve_triangular(R, Q.T @ rhs) - z
        f = jax.vmap(lambda t: jnp.sum(jnp.square(violation(z + t * dz))))(lengths)
        z_next = z + lengths[jnp.argmin(f)] * dz
        z = jnp.where(jnp.all(jnp.isfinite(z_next)), z_next, z)
        v = violation(z)
        r, score = ray_score(v)
        better = score < best_score
        return z, v, jnp.where(better, r, best_r), jnp.where(better, score, best_score)

    v0 = violation(z0)
    r0, score0 = ray_score(v0)
    _, _, r, _ = lax.fori_loop(0, VIOLATION_STEPS, step, (z0, v0, r0, score0))
    return r, _ray_proves(rq, r)


def polish(rq: RowQP, w, eps, steps=3):
    """Primal iterative refinement on the final face; returns ``(z~, w, err)``, ``err`` the
    scaled KKT error of the pair, stationarity ``z~ + q~ + C'w = 0`` included.

    The dual loop measures slacks through ``Hw + c``, whose rounding error is that of the
    Gram matrix ``H = C C'`` (condition number squared). Here the slack is recomputed from
    ``z~`` directly, ``s = d - C z~``, and corrected with the regularized face factor,
    ``w <- w - (H_WW + eps I)^{-1} s_W``, ``z~ <- -(q~ + C'w)`` incrementally; this brings
    the error in ``z`` down to the conditioning of the active rows themselves.
    """
    is_eq = rq.is_eq
    W = is_eq | (w > 0)
    L = cholesky(masked_face_matrix(rq.H, W, eps))

    def refine(_, zw):
        zt, w = zw
        dw = cho_solve(L, jnp.where(W, -(rq.d - rq.C @ zt), 0.0))
        return zt - rq.C.T @ dw, w + dw

    zt, w = lax.fori_loop(0, steps, refine, (-(rq.qt + rq.C.T @ w), w))
    clipped = jnp.where(is_eq, w, jnp.maximum(w, 0.0))
    # final scaled KKT error measured on z~ itself (used to flag INACCURATE results). On a
    # face of dependent rows the corrections also move w along the null space of C_W' and
    # can take a multiplier below zero while z~ stays put; clipping it breaks stationarity
    # by C'(clipped - w), which the error must count (it is not small then: a face of 17
    # active constraints in 16 variables lost 1.8 here).
    err = jnp.maximum(scaled_kkt_error(rq.d - rq.C @ zt, clipped, is_eq),
                      jnp.max(jnp.abs(rq.C.T @ (clipped - w)), initial=0.0))
    return zt, clipped, err


def refine_face(rq: RowQP, w, eps, tol):
    """The better (smaller scaled KKT error) of :func:`polish` and the QR face solve; in
    float32 the QR point whenever it is within ``5 tol`` (it is the more accurate one)."""
    zp, wp, ep = polish(rq, w, eps, steps=POLISH_STEPS)
    # (the QRs only where polish did not reach tol, or in float32: most safeguarded float64
    # solves end here)
    need_qr = (ep > tol) | low_precision(w.dtype)
    zf, wf, ef = run_if(need_qr, lambda: face_solve(rq, wp, tol), (zp, wp, ep))
    better = ef < ep
    if low_precision(w.dtype):
        better = better | (ef <= 5 * tol)
    return jnp.where(better, zf, zp), jnp.where(better, wf, wp), jnp.where(better, ef, ep)


class SafeguardResult(NamedTuple):
    """What the safeguarded stage returns for one problem.

    Attributes:
        zt: ``(n,)`` scaled point. w: ``(K,)`` row-form multipliers (the Farkas ray,
            ``|r|_inf = 1``, when ``infeasible``).
        err: scaled KKT error of ``(zt, w)``. iterations: loop iterations.
        converged: the loop converged. infeasible: ``w`` is a Farkas ray that proves it.
    """

    zt: jax.Array
    w: jax.Array
    err: jax.Array
    iterations: jax.Array
    converged: jax.Array
    infeasible: jax.Array


def safeguarded_solve(rq: RowQP, w0, *, eps, tol, max_iter) -> SafeguardResult:
    """Check ``w0`` for a Farkas ray, run the loop from it, refine the face, and, if the
    point is not certified, look for a Farkas ray in the loop's multipliers and then as the
    residual of the least-violation point."""
    w0 = jnp.where(jnp.isfinite(w0), w0, 0.0)
    r0, inf0 = farkas_ray(rq, w0, eps)
    loop = dual_active_set(rq, w0, rq.is_eq | (w0 > 0), eps=eps, tol=tol, max_iter=max_iter,
                           skip=inf0)
    converged = loop.converged & ~inf0  # (a skipped loop reports converged)
    zt, w, err = refine_face(rq, loop.w, eps, tol)
    # A loop that stopped at a point the refinement cannot certify may have grown along a
    # ray: in float32 the regularized multipliers of an infeasible problem saturate near
    # violation / eps, and the loop's roundoff-relative tolerance then accepts them.
    certified = converged & (err <= tol)
    r, inf = run_if(~certified & ~inf0, lambda: farkas_ray(rq, loop.w, eps), (r0, inf0))
    r, inf = run_if(~certified & ~inf, lambda: least_violation_ray(rq, zt), (r, inf))
    infeasible = ~certified & inf
    return SafeguardResult(zt=zt, w=jnp.where(infeasible, r, w), err=err,
                           iterations=loop.iterations, converged=converged,
                           infeasible=infeasible)
