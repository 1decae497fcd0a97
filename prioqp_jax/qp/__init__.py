"""Batched, differentiable dense QP solvers (no robotics inside).

Public API:
    solve_qp: one problem ``min 1/2 z'Pz + q'z  s.t.  Gz <= h, Az = b, lb <= z <= ub``
        (vmap it for batches).
    solve_qp_batch: the same for many problems of one shape, organized for throughput.
    QPSolution, QPStatus, cold_start: result pytree, status codes, an all-zero warm start.

Layout: :mod:`~prioqp_jax.qp.validate` (argument checks) -> :mod:`~prioqp_jax.qp.driver`
(the stages over a batch) -> :mod:`~prioqp_jax.qp.stages` (warm faces, principal pivoting
:mod:`~prioqp_jax.qp.pivot`, QR face solve :mod:`~prioqp_jax.qp.face`, safeguarded path
:mod:`~prioqp_jax.qp.safeguard`; problems scaled by :mod:`~prioqp_jax.qp.scaling`), proximal
steps for singular Hessians (in the driver), the statuses' checks
(:mod:`~prioqp_jax.qp.certificate`), reverse-mode derivatives (:mod:`~prioqp_jax.qp.diff`).
"""

from __future__ import annotations

from functools import partial

import jax
import jax.numpy as jnp
import numpy as np

from prioqp_jax.qp.batching import DEFAULT_CHUNK, with_batch_rule
from prioqp_jax.qp.diff import differentiable
from prioqp_jax.qp.driver import SolveSettings, batched_solve
from prioqp_jax.qp.solution import QPSolution, QPStatus, cold_start
from prioqp_jax.qp.stages import LaneData, Settings
from prioqp_jax.qp.validate import (
    validate_init,
    validate_max_iter,
    validate_problem,
    validate_tol,
)

__all__ = ["OSQP_DEFAULT_TOL", "QPSolution", "QPStatus", "cold_start", "default_tol", "solve_qp",
           "solve_qp_batch"]

_METHODS = ("active_set", "osqp")

# The stages' scaled KKT tolerance (pivoting threshold, refinement target) and proximal
# regularization of the dual. The float32 tolerance is ~17 unit roundoffs: a scaled
# violation of tol on a row whose other coefficients are ~l (priority rows) moves z by
# ~tol / l.
_STAGE_TOL = {8: 1e-13, 4: 1e-6}
_EPS = {8: 1e-12, 4: 1e-5}
# The certificate's default tolerance (kkt_residual, relative, in the caller's units).
_CERT_TOL = {8: 1e-9, 4: 1e-4}
# float64: a stage's point is final once its kkt_residual is within this fraction of tol
# (1e-13 at the default). float32 keeps the stages' own tests: a Gram-based float32 point
# can meet its residual while z is 4e-3 off on an ill-conditioned face (stages.py).
_ACCEPT_FRACTION = {8: 1e-4, 4: 0.0}
#: ``method="osqp"``'s default ``tol`` by itemsize: what ADMM reaches in its 4,000
#: iterations on the tests' families (``SOLVED`` promises ``kkt_residual <= tol`` all the same).
OSQP_DEFAULT_TOL = {8: 1e-4, 4: 1e-2}


def _size(dtype) -> int:
    return 8 if jnp.dtype(dtype).itemsize >= 8 else 4


def default_tol(dtype) -> float:
    """The default ``tol`` of :func:`solve_qp` for ``dtype``: ``SOLVED`` promises every
    relative KKT violation at most this (1e-9 in float64, 1e-4 in float32)."""
    return _CERT_TOL[_size(dtype)]


def solve_settings(dtype, m, p, n, has_bounds, dense, tol=None, max_iter=None,
                   chunk=DEFAULT_CHUNK) -> SolveSettings:
    """The static settings ``solve_qp`` and ``solve_qp_batch`` use for a problem of ``n``
    variables, ``m`` inequality and ``p`` equality rows (``has_bounds``: lb/ub given;
    ``dense``: a dense ``(n, n)`` Hessian) at ``tol`` and ``max_iter`` (``None``: the
    defaults). For running the stages of :mod:`prioqp_jax.qp.stages` one by one, as the
    solver does (``tools/closed_loop_stages.py``)."""
    k = m + p + (2 * n if has_bounds else 0)
    tol = default_tol(dtype) if tol is None else validate_tol(tol, dtype)
    max_iter = 3 * k + 20 if max_iter is None else validate_max_iter(max_iter)
    size = _size(dtype)
    stages = Settings(tol=min(_STAGE_TOL[size], tol / 100), eps=_EPS[size], max_iter=max_iter,
                      box=has_bounds and not dense, bound_rows=has_bounds and dense,
                      accept=_ACCEPT_FRACTION[size] * tol)
    return SolveSettings(stages=stages, tol=tol, chunk=int(chunk))


def solve_qp(P, q, G=None, h=None, A=None, b=None, *, lb=None, ub=None,
             method: str = "active_set",
             init: QPSolution | tuple[QPSolution, ...] | None = None,
             max_iter: int | None = None, tol: float | None = None) -> QPSolution:
    """Solve one dense convex QP.

    .. math::  \\min_z\\ \\tfrac12 z^\\top P z + q^\\top z \\quad
               \\text{s.t.}\\quad G z \\le h,\\ A z = b,\\ lb \\le z \\le ub

    Args:
        P: ``(n,)`` diagonal of a diagonal Hessian (fast path; bounds stay bounds), or
            ``(n, n)`` symmetric; positive semidefinite (a singular ``P`` is solved by
            proximal outer steps).
        q: ``(n,)`` linear term.
        G: ``(m, n)`` inequality rows (all-zero rows with ``h >= 0`` are harmless padding;
            a row of tiny norm is a constraint like any other; linearly dependent rows are
            fine). May be ``None`` (with ``h=None``).
        h: ``(m,)`` inequality right-hand side; ``+inf`` marks an absent row.
        A: optional ``(p, n)`` equality rows. b: optional ``(p,)``.
        lb, ub: optional ``(n,)`` bounds (``-inf`` / ``+inf``: none). With a diagonal
            ``P`` a variable at its bound leaves the reduced problem (no dual rows); with a
            dense ``P`` bounds enter as rows.
        method: ``"active_set"`` (default: exact, warm-startable dual active set) or
            ``"osqp"`` (jaxopt's OSQP, ADMM; moderate accuracy, for comparison).
        init: a previous :class:`QPSolution` of a problem of the same shape: its face (the
            rows and bounds with positive multipliers) is solved first, by one
            factorization and a certificate; in a closed loop the face rarely changes. Or
            a tuple of such solutions, newest first: each face is tried in turn on the
            problems whose earlier faces failed, and the first one stays the warm start
            of the full solver (a closed loop that alternates between two faces, e.g. a
            saturated input chattering about its goal, passes ``(previous, the one
            before)``).
        max_iter: iteration cap (static). Default ``3 k + 20`` with ``k = m + p`` (``+ 2n``
            with bounds), 4000 for osqp.
        tol: what ``SOLVED`` promises: ``kkt_residual <= tol`` (every row, bound and KKT
            condition relative to its own scale, in the caller's units), with either
            method. Default :func:`default_tol` (1e-9 float64, 1e-4 float32); for
            ``"osqp"`` ``OSQP_DEFAULT_TOL`` (1e-4 float64, 1e-2 float32: ADMM's accuracy),
            whose iterations then run to ``tol / 100``. At most 0.1.

    Returns:
        :class:`QPSolution` with ``z (n,)``, ``y_ineq (m,) >= 0``, ``y_eq (p,)``,
        ``y_lb, y_ub (n,) >= 0``, ``status``, ``iterations``, ``kkt_residual``. Never NaN:
        non-finite data gives ``NONFINITE_INPUT`` and ``z = 0``; an indefinite ``P`` inside
        jit ``NOT_CONVEX``; an infeasible problem ``PRIMAL_INFEASIBLE`` with a Farkas
        certificate in the multipliers; an objective unbounded below ``DUAL_INFEASIBLE``
        with the direction in ``z``; the cap ``MAX_ITER`` and the last iterate; a point
        that fails the certificate ``INACCURATE``. See ``QPStatus.message``.

    Derivatives: reverse mode w.r.t. ``P, q, G, h, A, b, lb, ub`` by implicit
    differentiation of the KKT conditions on the active set (:mod:`prioqp_jax.qp.diff`),
    not by unrolling; at a weakly active constraint they are one of the one-sided
    derivatives. A problem whose status is not ``SOLVED`` has no derivative: its
    cotangents are zero (so a batch's failed lanes do not poison the others' gradients).
    The warm start gets no gradient.

    Raises:
        ValueError: wrong shapes (always, before tracing), an asymmetric or indefinite
            ``P`` (concrete inputs only), an unknown ``method``, ``tol`` or ``max_iter``
            out of range, an ``init`` of another shape.

    Works under ``jit`` and ``vmap`` and in float32/float64 (dtype follows the inputs).
    """
    if method not in _METHODS:
        raise ValueError(f"method must be one of {_METHODS}, got {method!r}")
    pb = validate_problem(P, q, G, h, A, b, lb, ub)
    dtype = pb.q.dtype
    n, m, p = pb.q.shape[0], pb.G.shape[0], pb.A.shape[0]
    init_arrays = None if init is None else validate_init(init, pb, dtype, batched=False)
    if method == "osqp":
        tol_o = OSQP_DEFAULT_TOL[_size(dtype)] if tol is None else validate_tol(tol, dtype)
        it_o = 4000 if max_iter is None else validate_max_iter(max_iter)
        return _solve_osqp(*pb[:8], tol=tol_o, max_iter=it_o, bounds=pb.has_bounds)
    s = solve_settings(dtype, m, p, n, pb.has_bounds, pb.P.ndim == 2, tol, max_iter)
    return _solve_one(*pb[:8], init_arrays, settings=s)


def solve_qp_batch(P, q, G=None, h=None, A=None, b=None, *, lb=None, ub=None,
                   init: QPSolution | tuple[QPSolution, ...] | None = None,
                   max_iter: int | None = None,
                   tol: float | None = None, chunk: int = DEFAULT_CHUNK) -> QPSolution:
    """Solve ``B`` problems of one shape (every argument of :func:`solve_qp` with a leading
    batch axis ``B``: ``P (B, n)`` or ``(B, n, n)``, ``q (B, n)``, ``G (B, m, n)``, ...).

    Same problem, statuses and gradients as ``jax.vmap(solve_qp)``, organized for
    throughput on a CPU (:mod:`prioqp_jax.qp.driver`): the fast path in chunks of ``chunk``
    problems, the rare stages on gathered buffers.

    Args:
        init: batched :class:`QPSolution` to warm start from, or a tuple of them, newest
            first (as in :func:`solve_qp`).
        chunk: problems per chunk of the fast path (static).
        Others: as :func:`solve_qp`.

    Returns:
        :class:`QPSolution` with a leading batch axis on every field. Works under ``jit``
        (the program depends on ``B``, not on the data).

    Raises:
        ValueError: inconsistent shapes, an empty batch, (concrete inputs) an asymmetric or
            indefinite Hessian, bad options; before anything is traced.
    """
    pb = validate_problem(P, q, G, h, A, b, lb, ub, batched=True)
    dtype = pb.q.dtype
    B, n = pb.q.shape
    m, p = pb.G.shape[1], pb.A.shape[1]
    if isinstance(chunk, bool) or not isinstance(chunk, (int, np.integer)) or int(chunk) < 1:
        raise ValueError(f"chunk must be a positive integer, got {chunk!r}")
    init_arrays = None if init is None else validate_init(init, pb, dtype, batched=True)
    s = solve_settings(dtype, m, p, n, pb.has_bounds, pb.P.ndim == 3, tol, max_iter,
                       min(int(chunk), B))
    return _solve_batch(*pb[:8], init_arrays, settings=s)


def _forward(P, q, G, h, A, b, lb, ub, init, *, settings: SolveSettings):
    """The batched forward on arrays with a leading batch axis."""
    starts = None if init is None else tuple(
        QPSolution(z=c["z"], y_ineq=c["y_ineq"], y_eq=c["y_eq"], y_lb=c["y_lb"],
                   y_ub=c["y_ub"], status=None, iterations=None, kkt_residual=None)
        for c in init)
    return batched_solve(LaneData(P, q, G, h, A, b, lb, ub), starts, settings)


@partial(jax.jit, static_argnames=("settings",))
def _solve_batch(P, q, G, h, A, b, lb, ub, init, *, settings: SolveSettings):
    eps = settings.stages.eps
    bounds = settings.stages.box or settings.stages.bound_rows
    return differentiable(partial(_forward, settings=settings), eps=eps, batched=True,
                          bounds=bounds)(P, q, G, h, A, b, lb, ub, init)


@partial(jax.jit, static_argnames=("settings",))
def _solve_one(P, q, G, h, A, b, lb, ub, init, *, settings: SolveSettings):
    # jitted so that eager calls run as one compiled program (inlined under an outer jit).
    def single(*args):
        batch = jax.tree_util.tree_map(lambda x: x[None], args)
        return jax.tree_util.tree_map(lambda x: x[0], batched(*batch))

    def batched(P, q, G, h, A, b, lb, ub, init):
        return _forward(P, q, G, h, A, b, lb, ub, init, settings=settings)

    def shapes(P, q, G, h, A, b, lb, ub, init):
        # the solution's shapes and dtypes, as cold_start lays them out
        return jax.eval_shape(partial(cold_start, q.shape[0], h.shape[0], b.shape[0], q.dtype))

    # Under vmap the batch rule runs the batched driver on the whole batch instead of one
    # problem at a time.
    forward = with_batch_rule(single, batched, shapes)
    bounds = settings.stages.box or settings.stages.bound_rows
    return differentiable(forward, eps=settings.stages.eps, bounds=bounds)(
        P, q, G, h, A, b, lb, ub, init)


@partial(jax.jit, static_argnames=("tol", "max_iter", "bounds"))
def _solve_osqp(P, q, G, h, A, b, lb, ub, *, tol, max_iter, bounds):
    from prioqp_jax.qp.osqp import solve_osqp

    def forward(P, q, G, h, A, b, lb, ub, init):
        del init
        return solve_osqp(P, q, G, h, A, b, lb, ub, max_iter=max_iter, tol=tol)

    return differentiable(forward, eps=1e-12 if _size(q.dtype) == 8 else 1e-5,
                          act_tol=float(np.sqrt(tol)), bounds=bounds)(
        P, q, G, h, A, b, lb, ub, None)
