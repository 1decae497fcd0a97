"""Batched, differentiable dense QP solvers (no robotics inside).

Public API:
    solve_qp: one problem ``min 1/2 z'Pz + q'z  s.t.  Gz <= h, Az = b`` (vmap it for batches).
    solve_qp_batch: the fast batch-innermost path for many problems of one shape.
    QPSolution, QPStatus: result pytree and status codes.
"""

from __future__ import annotations

from functools import partial

import jax
import jax.numpy as jnp
import numpy as np

from prioqp_jax.qp import active_set as _as
from prioqp_jax.qp.batch import _batched_forward, as_dtype, common_float_dtype, solve_qp_batch
from prioqp_jax.qp.chunks import DEFAULT_CHUNK, with_batch_rule
from prioqp_jax.qp.diff import differentiable as _differentiable
from prioqp_jax.qp.solution import QPSolution, QPStatus, cold_start

__all__ = ["QPSolution", "QPStatus", "cold_start", "solve_qp", "solve_qp_batch", "validate_qp"]

_METHODS = ("active_set", "osqp")


def _is_concrete(x) -> bool:
    return not isinstance(x, jax.core.Tracer)


def validate_qp(P, q, G, h, A=None, b=None):
    """Check shapes (always) and, for concrete arrays, that ``P`` is positive definite.

    Returns the arrays in one floating dtype (JAX or NumPy arrays already of that dtype are
    returned as they are, anything else as a JAX array), ``A``/``b`` replaced by empty NumPy
    arrays when absent. Raises ``ValueError`` naming the offending argument.
    """
    dtype = common_float_dtype(P, q, G, h, A, b)
    q = as_dtype(q, dtype)
    if q.ndim != 1:
        raise ValueError(f"q must be a vector (n,), got shape {q.shape}")
    n = q.shape[0]
    P = as_dtype(P, dtype)
    if P.shape not in ((n,), (n, n)):
        raise ValueError(f"P must have shape ({n},) (diagonal) or ({n}, {n}), got {P.shape}")
    if G is None:  # empty NumPy arrays: no device dispatch
        G = np.zeros((0, n), dtype)
        h = np.zeros((0,), dtype) if h is None else h
    G = as_dtype(G, dtype)
    if G.ndim != 2 or G.shape[1] != n:
        raise ValueError(f"G must have shape (m, {n}), got {G.shape}")
    m = G.shape[0]
    if h is None:
        raise ValueError("h is required when G is given")
    h = as_dtype(h, dtype)
    if h.shape != (m,):
        raise ValueError(f"h must have shape ({m},) to match G, got {h.shape}")
    if (A is None) != (b is None):
        raise ValueError("A and b must be given together")
    if A is None:
        A = np.zeros((0, n), dtype)
        b = np.zeros((0,), dtype)
    A = as_dtype(A, dtype)
    if A.ndim != 2 or A.shape[1] != n:
        raise ValueError(f"A must have shape (p, {n}), got {A.shape}")
    b = as_dtype(b, dtype)
    if b.shape != (A.shape[0],):
        raise ValueError(f"b must have shape ({A.shape[0]},) to match A, got {b.shape}")
    if _is_concrete(P):
        Pn = np.asarray(P)
        if Pn.ndim == 1:
            bad = np.isfinite(Pn) & (Pn <= 0)
            if bad.any():
                raise ValueError(
                    f"P (diagonal Hessian) must be positive; entries {np.flatnonzero(bad)[:5]} "
                    f"are <= 0 (min {Pn[bad].min():.3g})")
        elif np.all(np.isfinite(Pn)):
            if not np.allclose(Pn, Pn.T, rtol=1e-6, atol=1e-12 * max(1.0, np.abs(Pn).max())):
                raise ValueError("P must be symmetric")
            try:
                np.linalg.cholesky(Pn.astype(np.float64))
            except np.linalg.LinAlgError:
                raise ValueError("P must be positive definite (Cholesky failed)") from None
    return P, q, G, h, A, b


def solve_qp(P, q, G, h, A=None, b=None, *, method: str = "active_set",
             init: QPSolution | None = None, max_iter: int | None = None,
             tol: float | None = None) -> QPSolution:
    """Solve one dense convex QP.

    .. math::  \\min_z\\ \\tfrac12 z^\\top P z + q^\\top z \\quad
               \\text{s.t.}\\quad G z \\le h,\\ A z = b

    Args:
        P: ``(n,)`` diagonal of a positive definite diagonal Hessian (fast path), or
            ``(n, n)`` symmetric positive definite.
        q: ``(n,)`` linear term.
        G: ``(m, n)`` inequality rows (all-zero rows with ``h >= 0`` are harmless padding;
            linearly dependent rows are fine). May be ``None`` (with ``h=None``).
        h: ``(m,)`` inequality right-hand side.
        A: optional ``(p, n)`` equality rows. b: optional ``(p,)``.
        method: ``"active_set"`` (default: exact, warm-startable proximal dual active set)
            or ``"osqp"`` (jaxopt's OSQP, ADMM; moderate accuracy, for comparison).
        init: a previous :class:`QPSolution` of a problem of the same shape (warm start from
            its multipliers; in a closed loop the active set rarely changes, so this usually
            finishes in one or two iterations).
        max_iter: iteration cap (static). Default ``3 (m + p) + 20`` (active set), 4000 (osqp).
        tol: KKT tolerance on the scaled problem (rows of unit norm, data of order 1).
            Default 1e-13 (float64) / 1e-6 (float32) for the active set, 1e-6 / 1e-4 for osqp.

    Returns:
        :class:`QPSolution` with ``z (n,)``, ``y_ineq (m,) >= 0``, ``y_eq (p,)``, ``status``,
        ``iterations``, ``kkt_residual``. Never NaN: non-finite data gives status
        ``NONFINITE_INPUT`` and ``z = 0``; hitting the cap gives ``MAX_ITER`` and the last
        iterate; an infeasible problem gives ``PRIMAL_INFEASIBLE``; a converged but
        ill-conditioned one (huge multipliers) ``INACCURATE``. See ``QPStatus.message``.

    Raises:
        ValueError: wrong shapes (always, before tracing), a non-positive diagonal or a
            non-positive-definite dense ``P`` (concrete inputs only), unknown ``method``.

    Works under ``jit`` and ``vmap`` and in float32/float64 (dtype follows the inputs).
    Reverse-mode derivatives w.r.t. ``P, q, G, h, A, b`` come from implicit
    differentiation of the KKT conditions (:mod:`prioqp_jax.qp.diff`), not from unrolling.
    """
    if method not in _METHODS:
        raise ValueError(f"method must be one of {_METHODS}, got {method!r}")
    P, q, G, h, A, b = validate_qp(P, q, G, h, A, b)
    dtype = q.dtype
    m, p = G.shape[0], A.shape[0]
    warm = init is not None
    if warm:
        y0_ineq = as_dtype(init.y_ineq, dtype)
        y0_eq = as_dtype(init.y_eq, dtype)
        if y0_ineq.shape != (m,) or y0_eq.shape != (p,):
            raise ValueError(
                f"init must come from a problem with m={m}, p={p}; got y_ineq "
                f"{y0_ineq.shape}, y_eq {y0_eq.shape}")
        y0_ineq = jax.lax.stop_gradient(y0_ineq)
        y0_eq = jax.lax.stop_gradient(y0_eq)
    else:  # zeros made inside the compiled program (no eager dispatch)
        y0_ineq = y0_eq = None

    if method == "active_set":
        tol = _as.default_tol(dtype) if tol is None else float(tol)
        max_iter = _as.default_max_iter(m, p) if max_iter is None else int(max_iter)
    else:
        is64 = jnp.dtype(dtype).itemsize >= 8
        tol = (1e-6 if is64 else 1e-4) if tol is None else float(tol)
        max_iter = 4000 if max_iter is None else int(max_iter)
    return _solve(P, q, G, h, A, b, y0_ineq, y0_eq, method=method, warm=warm,
                  max_iter=max_iter, tol=tol)


@partial(jax.jit, static_argnames=("method", "warm", "max_iter", "tol"))
def _solve(P, q, G, h, A, b, y0_ineq, y0_eq, *, method, warm, max_iter, tol):
    # jitted so that eager calls run as one compiled program (inlined under an outer jit).
    if not warm:
        y0_ineq = jnp.zeros(h.shape, q.dtype)
        y0_eq = jnp.zeros(b.shape, q.dtype)
    eps = _as.default_eps(q.dtype)
    if method == "active_set":
        def single(P, q, G, h, A, b, yi, ye):
            return _as.solve_active_set(P, q, G, h, A, b, yi, ye, warm,
                                        max_iter=max_iter, tol=tol, eps=eps)

        # Under vmap: the fast path on every lane, in chunks as in solve_qp_batch (one
        # chunk for a whole 4,096-team closed loop made every lane wait for the slowest QP
        # at each step: 13k -> 19k team-steps/s), then the safeguarded path on the lanes it
        # could not certify only (gathered), instead of on the whole batch.
        forward = with_batch_rule(single, partial(
            _batched_forward, warm=warm, max_iter=max_iter, tol=tol, eps=eps,
            chunk=DEFAULT_CHUNK))

        fn = _differentiable(forward, eps=eps, act_tol=0.0)
    else:
        from prioqp_jax.qp.osqp import solve_osqp

        def forward(P, q, G, h, A, b, yi, ye):
            return solve_osqp(P, q, G, h, A, b, yi, ye, warm, max_iter=max_iter, tol=tol)

        fn = _differentiable(forward, eps=eps, act_tol=float(np.sqrt(tol)))
    return fn(P, q, G, h, A, b, y0_ineq, y0_eq)
