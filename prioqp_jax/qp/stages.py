"""The stages of one solve, each a function of one problem (batched with ``vmap``), except
the warm stage, which takes a chunk of problems.

Every stage takes the problem's data and what the previous stage left (a
:class:`LaneResult` in the caller's units), scales the problem itself
(:func:`scaled_problem`), and returns a new :class:`LaneResult` whose ``stage`` says what
the problem still needs:

1. :func:`warm_stage` (warm starts only): the previous solution's face -- its active rows
   and the variables at a bound -- solved as it is, by one factorization of the reduced
   system and a certificate. No loop: in a closed loop the face rarely changes, and every
   problem of a chunk costs the same, the chunk's face systems gathered into the smallest
   size that holds its largest face (:func:`face_slots`). It also returns the face one
   primal-dual active-set step takes from its point (:func:`next_face`), which the driver
   solves the same way on the problems it did not certify: where saturated inputs reach
   or leave their bounds between two steps of a closed loop.
2. :func:`fast_stage`: principal pivoting with bounds as bounds
   (:mod:`prioqp_jax.qp.pivot`), from the warm face or from scratch, then one refinement
   step with the tableau's face inverse. Every point it cannot certify goes to the QR
   stage (dependent active rows, a pivot broken by roundoff), in float32 also a certified
   point of an ill-conditioned face (a Gram-based point loses ``kappa(H_aa)`` ulp).
3. :func:`qr_stage`: the QR face solve (:mod:`prioqp_jax.qp.face`) from the fast path's own
   face.
4. :func:`safeguard_stage`: the proximal dual active-set loop, face refinement and the
   Farkas ray (:mod:`prioqp_jax.qp.safeguard`); every problem ends here at the latest.

:mod:`prioqp_jax.qp.driver` runs them over a batch, each stage on the problems that need it.
Each stage (the warm stage: each of its three parts), and the scaling and certificate that
every stage shares, is jitted on one problem's shapes with its :class:`Settings` static: a
process traces it once per problem shape and settings, whatever the chunk size, for both
traces of a vmapped ``solve_qp`` (the unbatched one and its batch rule's) and for every
later program of that shape; only its batching is repeated. XLA inlines the calls, so the
compiled program is unchanged.
A stage *certifies* a point when its scaled KKT error is within ``FAST_MARGIN * tol``, or
(``Settings.accept``, float64) when its ``kkt_residual`` in the caller's units is already
within a small fraction of the caller's tol; the final status is decided on the unscaled
point (:mod:`prioqp_jax.qp.certificate`).
"""

from __future__ import annotations

import enum
from functools import partial
from typing import NamedTuple

import jax
import jax.numpy as jnp
from jax import lax

from prioqp_jax.qp.batching import run_if
from prioqp_jax.qp.certificate import farkas_certificate, kkt_residual
from prioqp_jax.qp.face import box_face_solve, face_passes, face_solve, low_precision
from prioqp_jax.qp.linalg import cho_solve, cholesky, masked_face_matrix
from prioqp_jax.qp.pivot import box_point, principal_pivoting, reduced_dual, tableau_polish
from prioqp_jax.qp.rows import join_multipliers, row_view, split_multipliers
from prioqp_jax.qp.safeguard import safeguarded_solve
from prioqp_jax.qp.scaling import (
    Inspection,
    ScaledQP,
    bound_rows,
    inspect,
    scale,
    unscale_bounds,
    unscale_primal,
    unscale_rows,
)

#: A stage certifies its point when the scaled KKT error is within this many ``tol``:
#: points borderline to ``tol`` get the next stage's refinement.
FAST_MARGIN = 5.0
#: float32 only: a face whose regularized inverse ``(H_aa + eps I)^{-1}`` has an entry above
#: this (``kappa(H_aa) >= 100``, as ``H`` has a unit diagonal) is re-solved by QR: on the
#: paper family (priority rows with l ~ 1e-6..1e-3) the Gram-based point is then off by up
#: to 4e-3 in z although its scaled KKT error is ~1e-7.
ILL_CONDITIONED_FACE = 100.0
#: QR passes (face changes) for such a face when the fast path certified its point (the
#: point stays the answer if the QR does not certify one of its own; an uncertified point
#: gets :func:`prioqp_jax.qp.face.face_passes`). A face of dependent rows (many priority
#: rows active at once) can take them all without reaching the tolerance, at ~1 ms a pass
#: with 80 rows over 208 variables. On 2,000 float32 problems of the controller family
#: with l in [1e-6, 0.5], 4 passes bring every point within 1e-4 of DAQP's, as 8 do; 2 or
#: 3 leave two of them 1e-3 away.
CERTIFIED_FACE_PASSES = 4
#: A variable beyond a bound by at most this many ulp of ``max(|bound|, |z|_inf)`` is
#: returned on the bound (rounding; see :func:`_result`). Maros-Meszaros QAFIRO ends with a
#: variable at -2.6e-16 below a bound of 0 without a multiplier (0.12 ulp of |z|_inf = 10).
#: Not more: at 64, float32 controller QPs whose slacks are ~1e4 had inputs moved onto a
#: speed limit of 0.17 and certified at wrong points.
SNAP_ULPS = 4.0
#: ... or by at most this many ulp of the largest term ``|G_ik z_k| / |G_ij|`` of the active
#: and equality rows it sits in (:func:`face_row_scale`: what rounding those rows' terms
#: moves it by). Maros-Meszaros QPCBLEND ends with two variables beyond a bound of 0
#: without a multiplier by 37 and 43 ulp of |z|_inf, but 14 and 25 ulp of this; the float32
#: controller QP that 64 ulp of |z|_inf certified at a wrong point has its input 3.3e4 ulp
#: of this beyond its speed limit. The rows' allowance never exceeds ROW_SNAP_CAP_ULPS ulp
#: of ``max(|bound|, |z|_inf)`` (a tiny coefficient would make it unbounded).
ROW_SNAP_ULPS = 32.0
ROW_SNAP_CAP_ULPS = 64.0


class Stage(enum.IntEnum):
    """What a problem still needs (``LaneResult.stage``)."""

    DONE = 0  # a final outcome: certified, infeasible, or out of stages
    FAST = 1  # principal pivoting (from the warm face, or cold)
    QR = 2  # the QR face solve from the fast path's face
    SAFEGUARD = 3  # the safeguarded loop


class Settings(NamedTuple):
    """Static settings of one solve (hashable).

    Attributes:
        tol: scaled KKT tolerance of the stages. eps: proximal regularization of the dual.
        max_iter: iteration cap (pivots + safeguarded steps).
        box: bounds are handled as bounds (diagonal Hessian with bounds).
        bound_rows: bounds enter as rows (dense Hessian with bounds).
        accept: a stage's point is final (``DONE``, converged) once its ``kkt_residual`` on
            the original problem is at most this, whatever its scaled error (0: never).
    """

    tol: float
    eps: float
    max_iter: int
    box: bool
    bound_rows: bool
    accept: float = 0.0

    @property
    def certified_error(self) -> float:
        """The scaled KKT error up to which a stage certifies its point:
        ``FAST_MARGIN * tol``."""
        return FAST_MARGIN * self.tol


class LaneData(NamedTuple):
    """One problem: ``P (n,)`` or ``(n, n)``, ``q (n,)``, ``G (m, n)``, ``h (m,)``, ``A (p, n)``,
    ``b (p,)``, ``lb (n,)``, ``ub (n,)`` (``+-inf``: no bound)."""

    P: jax.Array
    q: jax.Array
    G: jax.Array
    h: jax.Array
    A: jax.Array
    b: jax.Array
    lb: jax.Array
    ub: jax.Array


class LaneResult(NamedTuple):
    """A stage's outcome for one problem, in the caller's units.

    Attributes:
        z: ``(n,)`` point. y: ``(k,)`` row multipliers, equality rows first (then bound
            rows for a dense Hessian with bounds). y_lb, y_ub: ``(n,)`` bound multipliers
            (bounds as bounds).
        err: the scaled KKT error of the point (what the stages certify).
        residual: ``kkt_residual`` of the point on the original problem.
        iterations: int32.
        converged: a stage certified the point.
        infeasible: ``y`` (with ``y_lb, y_ub``) is a Farkas certificate that proves the
            problem infeasible, checked in the caller's units.
        finite, convex, singular: the inspection's verdicts (:class:`Inspection`).
        stage: int32 :class:`Stage`.
    """

    z: jax.Array
    y: jax.Array
    y_lb: jax.Array
    y_ub: jax.Array
    err: jax.Array
    residual: jax.Array
    iterations: jax.Array
    converged: jax.Array
    infeasible: jax.Array
    finite: jax.Array
    convex: jax.Array
    singular: jax.Array
    stage: jax.Array


class Face(NamedTuple):
    """A warm face as the warm stage reads it: the signs of a result's multipliers, ``y``
    ``(k,)`` (positive: the row is on the face), ``y_lb``, ``y_ub`` ``(n,)`` (positive: the
    variable is at that bound); the other fields of a :class:`LaneResult` are not read."""

    y: jax.Array
    y_lb: jax.Array
    y_ub: jax.Array


def face_of(result: LaneResult) -> Face:
    """The :class:`Face` of ``result`` (its multipliers)."""
    return Face(result.y, result.y_lb, result.y_ub)


def empty_result(n: int, k: int, dtype, stage) -> LaneResult:
    """A zero :class:`LaneResult` at ``stage``."""
    zn = jnp.zeros((n,), dtype)
    no, inf = jnp.zeros((), bool), jnp.asarray(jnp.inf, dtype)
    return LaneResult(z=zn, y=jnp.zeros((k,), dtype), y_lb=zn, y_ub=zn, err=inf, residual=inf,
                      iterations=jnp.zeros((), jnp.int32), converged=no, infeasible=no,
                      finite=no, convex=no, singular=no, stage=jnp.asarray(stage, jnp.int32))


def split_rows(r: LaneResult, p: int, m: int, n: int, bound_rows: bool):
    """``(y_ineq (m,), y_eq (p,), y_lb (n,), y_ub (n,))`` of a result in the caller's layout
    (works with or without a leading batch axis)."""
    y_eq, y_ineq = r.y[..., :p], r.y[..., p:p + m]
    if bound_rows:
        return y_ineq, y_eq, r.y[..., p + m + n:], r.y[..., p + m:p + m + n]
    return y_ineq, y_eq, r.y_lb, r.y_ub


def join_rows(y_ineq, y_eq, y_lb, y_ub, bound_rows: bool):
    """The row multipliers ``y`` of a result from the caller's layout (inverse of
    :func:`split_rows`)."""
    parts = [y_eq, y_ineq] + ([y_ub, y_lb] if bound_rows else [])
    return jnp.concatenate(parts, axis=-1)


def scaled_problem(data: LaneData, insp: Inspection, center, cfg: Settings) -> ScaledQP:
    """The scaled problem of ``data`` (:mod:`prioqp_jax.qp.scaling`), with the proximal
    shift ``P + rho I``, ``q - rho center`` of a singular Hessian."""
    good = insp.good & ~insp.trivially_infeasible
    q = data.q - insp.rho * center
    p = data.A.shape[0]
    C = jnp.concatenate([data.A, data.G])
    d = jnp.concatenate([data.b, data.h])
    if cfg.bound_rows:
        Cb, db = bound_rows(data.lb, data.ub)
        C = jnp.concatenate([C, Cb])
        d = jnp.concatenate([d, db])
    is_eq = jnp.arange(C.shape[0]) < p
    return scale(insp.factor, q, C, d, is_eq, data.lb, data.ub, good)


@partial(jax.jit, static_argnames=("cfg",))
def _prepare(data: LaneData, center, cfg: Settings):
    insp = inspect(*data)
    return insp, scaled_problem(data, insp, center, cfg)


def _to_scaled(sq: ScaledQP, r: Face | LaneResult):
    """Scaled ``(w (k,), mu_hi (n,), mu_lo (n,))`` of a result's or a face's multipliers
    (finite, signs enforced)."""
    w = r.y * sq.row_scale / sq.sigma
    w = jnp.where(jnp.isfinite(w), w, 0.0)
    w = jnp.where(sq.is_eq, w, jnp.maximum(w, 0.0))
    den = sq.sigma * sq.factor if sq.factor.ndim == 1 else sq.sigma
    mu_hi = jnp.where(sq.hi < jnp.inf, jnp.maximum(r.y_ub / den, 0.0), 0.0)
    mu_lo = jnp.where(sq.lo > -jnp.inf, jnp.maximum(r.y_lb / den, 0.0), 0.0)
    mu_hi = jnp.where(jnp.isfinite(mu_hi), mu_hi, 0.0)
    mu_lo = jnp.where(jnp.isfinite(mu_lo) & (mu_hi == 0), mu_lo, 0.0)
    return w, mu_hi, mu_lo


@partial(jax.jit, static_argnames=("cfg",))
def _result(data: LaneData, insp: Inspection, sq: ScaledQP, zt, w, mu_hi, mu_lo, err,
            iterations, converged, ray, stage, cfg: Settings) -> LaneResult:
    """The :class:`LaneResult` of a stage's scaled point: unscaled, with its certificate.

    ``ray``: the stage found a Farkas ray in ``w`` (scaled proof); it counts as infeasible
    once the caller-unit check agrees. A trivially infeasible problem gets its own ray.
    """
    z = unscale_primal(sq, zt)
    y = unscale_rows(sq, w)
    if cfg.box:
        y_ub, y_lb = unscale_bounds(sq, mu_hi), unscale_bounds(sq, mu_lo)
    else:
        y_ub = y_lb = jnp.zeros_like(z)
    trivial = insp.trivially_infeasible
    y = jnp.where(trivial, join_rows(insp.ray_ineq, insp.ray_eq, insp.ray_lb, insp.ray_ub,
                                     cfg.bound_rows), y)
    y_lb = jnp.where(trivial & ~cfg.bound_rows, insp.ray_lb, y_lb)
    y_ub = jnp.where(trivial & ~cfg.bound_rows, insp.ray_ub, y_ub)
    ray = ray | trivial
    # a Farkas ray is returned scaled to max 1
    big = jnp.max(jnp.abs(jnp.concatenate([y, y_lb, y_ub])), initial=0.0)
    norm = jnp.where(ray & (big > 0), big, 1.0)
    r = LaneResult(z=z, y=y / norm, y_lb=y_lb / norm, y_ub=y_ub / norm, err=err,
                   residual=jnp.zeros((), z.dtype), iterations=iterations.astype(jnp.int32),
                   converged=converged & insp.good & ~trivial, infeasible=ray,
                   finite=insp.finite, convex=insp.convex, singular=insp.singular,
                   stage=jnp.asarray(jnp.where(insp.good & ~trivial, stage, Stage.DONE),
                                     jnp.int32))
    p, m, n = data.A.shape[0], data.G.shape[0], data.q.shape[0]
    y_ineq, y_eq, ylb, yub = split_rows(r, p, m, n, cfg.bound_rows)
    # A variable that rounding (unscaling, the proximal centres) put beyond a bound sits
    # on it: the bound's own scale would count 1e-13 beyond a bound of 0 as a violation of
    # 100 %. That is a bound of its face (a positive multiplier), or one it passes by at
    # most SNAP_ULPS ulp of the bound's or the point's size, or by at most ROW_SNAP_ULPS
    # ulp of the largest term of its face rows and ROW_SNAP_CAP_ULPS of that size (a
    # degenerate variable at a bound of 0 without a multiplier). The point is then checked
    # as it is returned.
    # (a problem without bounds has none to snap to: skipped at trace time)
    if cfg.box or cfg.bound_rows:
        zinf = jnp.max(jnp.abs(r.z), initial=0.0)
        eps = jnp.finfo(r.z.dtype).eps
        settled = jnp.maximum(face_row_scale(data.G, r.z, y_ineq > 0),
                              face_row_scale(data.A, r.z, jnp.ones((p,), bool)))

        def near(gap, bound):
            size = jnp.maximum(jnp.abs(bound), zinf)
            return (gap <= SNAP_ULPS * eps * size) | (
                (gap <= ROW_SNAP_ULPS * eps * settled) & (gap <= ROW_SNAP_CAP_ULPS * eps * size))

        low = (r.z < data.lb) & ((ylb > 0) | near(data.lb - r.z, data.lb)) & ~ray
        high = (r.z > data.ub) & ((yub > 0) | near(r.z - data.ub, data.ub)) & ~ray
        r = r._replace(z=jnp.where(low, data.lb, jnp.where(high, data.ub, r.z)))
    residual = kkt_residual(data.P, data.q, data.G, data.h, data.A, data.b, data.lb, data.ub,
                            r.z, y_ineq, y_eq, ylb, yub, bounds=cfg.box or cfg.bound_rows)
    farkas = run_if(ray, lambda: farkas_certificate(data.G, data.h, data.A, data.b, data.lb,
                                                    data.ub, y_ineq, y_eq, ylb, yub),
                    jnp.zeros((), bool))
    # A point that already keeps the solver's promise in the caller's units is final: the
    # scaled error is measured in other units, and on degenerate or dependent faces it
    # stays above the stage margin at points whose residual is 1e-14..1e-11.
    accepted = (residual <= cfg.accept) & insp.good & ~trivial & ~ray & jnp.all(jnp.isfinite(z))
    return r._replace(residual=residual, infeasible=ray & farkas & insp.good,
                      converged=r.converged | accepted,
                      stage=jnp.where(accepted, Stage.DONE, r.stage).astype(jnp.int32))


def face_row_scale(M, z, active):
    """``(n,)``: for each variable ``j``, the largest ``max_k |M_ik z_k| / |M_ij|`` over the
    rows ``i`` of ``active`` that contain it (0 where none does).

    A face row ``M_i z = h_i`` fixes ``z_j = (h_i - sum_{k != j} M_ik z_k) / M_ij``, so
    rounding its terms moves ``z_j`` by a few ulp of this (``M (r, n)``, ``z (n,)``,
    ``active (r,)`` bool)."""
    absM = jnp.abs(M)
    largest = jnp.max(absM * jnp.abs(z)[None, :], axis=1, initial=0.0)
    held = active[:, None] & (absM > 0)
    ratio = jnp.where(held, largest[:, None] / jnp.where(held, absM, 1.0), 0.0)
    return jnp.max(ratio, axis=0, initial=0.0)


def _certified(err, zt, w, cfg: Settings):
    """A stage's point ``(zt, w)`` of scaled KKT error ``err`` is certified: finite, and
    ``err`` within :attr:`Settings.certified_error`."""
    return (err <= cfg.certified_error) & jnp.all(jnp.isfinite(zt)) & jnp.all(jnp.isfinite(w))


def face_slots(k: int) -> tuple[int, ...]:
    """The sizes a warm face system of ``k`` rows is solved at: the powers of two from 16
    below ``k``, then ``k`` itself (``k`` alone up to 16 rows). A chunk's faces are
    gathered into the smallest size that holds its largest face (:func:`warm_stage`);
    each size is one more branch to compile."""
    sizes, s = [], 16
    while s < k:
        sizes.append(s)
        s *= 2
    return (*sizes, k)


@partial(jax.jit, static_argnames=("cfg",))
def _warm_start(data: LaneData, center, prev: Face | LaneResult, cfg: Settings):
    """One lane's scaled problem and the scaled multipliers of its warm start."""
    insp, sq = _prepare(data, center, cfg)
    return insp, sq, _to_scaled(sq, prev)


@partial(jax.jit, static_argnames=("cfg", "slots"))
def _warm_face(sq: ScaledQP, w0, mh0, ml0, cfg: Settings, slots: int):
    """The point of one lane's warm face (rows ``w0 > 0`` and the equality rows, variables
    with a positive bound multiplier at their bound): the reduced face system factored
    once, its multipliers, then one refinement step from the point's own slacks.

    Returns ``(point, rows (k,), at_hi (n,), at_lo (n,), moved)``: the
    :class:`~prioqp_jax.qp.pivot.FacePoint` and the face a primal-dual active-set step
    takes from it (:func:`next_face`).

    ``slots``: the face's rows are gathered, in index order, into a ``(slots, slots)``
    system (at least the face's size; the empty slots hold the identity); ``slots = k`` is
    the ``(k, k)`` system with the identity off the face. The system costs
    ``slots^2 n + slots^3 / 3``: a face of 32 of 80 rows in 32 slots takes a sixth of the
    full system's products and a fifteenth of its factorization.
    """
    k = sq.C.shape[0]
    a = sq.is_eq | (w0 > 0)
    if cfg.box:
        fix_hi, fix_lo = mh0 > 0, ml0 > 0
    else:
        fix_hi = fix_lo = jnp.zeros_like(sq.qt, bool)
    if slots == k:
        on = a

        def gather(v):
            return v

        def scatter(x):
            return x
    else:
        order = jnp.nonzero(a, size=slots, fill_value=k)[0]  # the face rows, in index order
        on = order < k
        take = jnp.minimum(order, k - 1)

        def gather(v):  # (k, ...) -> the face's (slots, ...)
            return v[take]

        def scatter(x):  # the face's (slots,) -> (k,), 0 off the face (slot k: dropped)
            return jnp.zeros((k,), x.dtype).at[order].set(x, mode="drop")
    if cfg.box:
        M, cF = reduced_dual(gather(sq.c), gather(sq.C), sq.qt, sq.lo, sq.hi, fix_hi, fix_lo,
                             cfg.eps)
    else:
        M, cF = (sq.H if slots == k else sq.H[take][:, take]), gather(sq.c)
    L = cholesky(masked_face_matrix(M, on, cfg.eps))

    def solve(r):  # (H_aa + eps I)^{-1} r_a on the face's slots, 0 on the others
        return jnp.where(on, cho_solve(L, jnp.where(on, r, 0.0)), 0.0)

    w = scatter(solve(-cF))
    pt = box_point(sq.C, sq.d, sq.qt, sq.lo, sq.hi, sq.is_eq, w, fix_hi, fix_lo)
    w2 = w - scatter(solve(gather(sq.d - sq.C @ pt.zt)))
    pt2 = box_point(sq.C, sq.d, sq.qt, sq.lo, sq.hi, sq.is_eq, w2, fix_hi, fix_lo)
    pt = jax.tree_util.tree_map(lambda x, y: jnp.where(pt2.err < pt.err, x, y), pt2, pt)
    return (pt, *next_face(sq, pt, a, fix_hi, fix_lo, cfg))


def next_face(sq: ScaledQP, pt, rows, fix_hi, fix_lo, cfg: Settings):
    """The face one primal-dual active-set step takes from the point ``pt`` of the face
    ``rows`` (``(k,)`` bool) with the variables ``fix_hi``, ``fix_lo`` (``(n,)`` bool) at
    their bounds: ``(rows, at_hi, at_lo, moved)``, ``moved`` whether it differs from that
    face. A face without inequality rows or bounds (a cold start, such as
    :func:`prioqp_jax.qp.cold_start`'s) does not move: the fast path's pivots from it are
    the cold solve, bit for bit.

    A face row stays while its multiplier is positive, a row off the face enters where the
    point violates it; a variable is at its upper bound where the unconstrained minimizer
    of the Lagrangian, ``zhat = -(q~ + C~'w)``, lies above it (for a fixed variable: where
    its multiplier ``zhat - hi`` is positive), at its lower bound where ``zhat`` lies below.
    This is the active-set step of Hintermueller, Ito and Kunisch (2002), a semismooth
    Newton step on the KKT conditions. From a closed loop's previous face, where saturated
    inputs reach or leave their bounds, two such steps finish about half of the problems
    whose warm face fails (the Monte-Carlo study mid-motion, ``tools/closed_loop_stages.py``),
    without a pivot; the others go on to the fast path.
    """
    s = sq.d - sq.C @ pt.zt
    rows2 = sq.is_eq | (rows & (pt.w > 0)) | (~rows & (s < 0))
    if cfg.box:
        zhat = -(sq.qt + sq.C.T @ pt.w)
        at_hi = zhat > sq.hi
        at_lo = (zhat < sq.lo) & ~at_hi
    else:
        at_hi = at_lo = jnp.zeros_like(sq.qt, bool)
    started = jnp.any(rows & ~sq.is_eq) | jnp.any(fix_hi) | jnp.any(fix_lo)
    moved = started & (jnp.any(rows2 != rows) | jnp.any(at_hi != fix_hi)
                       | jnp.any(at_lo != fix_lo))
    return rows2, at_hi, at_lo, moved


@partial(jax.jit, static_argnames=("cfg",))
def _warm_result(data: LaneData, insp: Inspection, sq: ScaledQP, pt, iterations,
                 kept: LaneResult, cfg: Settings) -> LaneResult:
    """One lane's warm-face outcome: ``DONE`` when certified, else ``kept`` (``FAST``)."""
    ok = _certified(pt.err, pt.zt, pt.w, cfg)
    out = _result(data, insp, sq, pt.zt, pt.w, pt.mu_hi, pt.mu_lo, pt.err, iterations,
                  ok, jnp.zeros((), bool), jnp.where(ok, Stage.DONE, Stage.FAST), cfg)
    # (a certified point is DONE; _result may also finish an uncertified one)
    return jax.tree_util.tree_map(lambda new, old: jnp.where(out.stage == Stage.DONE, new, old),
                                  out, kept._replace(stage=out.stage))


class WarmOutcome(NamedTuple):
    """What :func:`warm_stage` returns for a chunk of lanes.

    Attributes:
        result: the :class:`LaneResult` (``DONE`` when the face's point is certified,
            else ``kept`` at stage ``FAST``).
        next_face: the :class:`Face` one primal-dual active-set step takes from the face's
            point (:func:`next_face`; 1 on its rows and bounds, 0 elsewhere): the next warm
            face to try on a lane that was not certified.
        moved: ``(chunk,)`` bool, ``next_face`` differs from the face just solved (never
            from a face without inequality rows or bounds: a cold start).
    """

    result: LaneResult
    next_face: Face
    moved: jax.Array


def warm_stage(data: LaneData, center, prev: Face | LaneResult, cfg: Settings,
               kept: LaneResult | None = None) -> WarmOutcome:
    """Solve the face of ``prev`` on a *chunk* of lanes (every argument with a leading lane
    axis; unlike the other stages, which take one lane): its positive multipliers and
    equality rows, its variables with a positive bound multiplier, by one Cholesky
    factorization of the reduced face system plus one refinement step; ``DONE`` when
    certified, else ``kept`` (a :class:`LaneResult`, whose iterations the result keeps;
    default ``prev``, which must then be one) at stage ``FAST``: its multipliers are then
    the fast path's warm start. Also the face an active-set step takes from the point
    (:class:`WarmOutcome`), which the driver tries next where this one failed.

    The chunk's face systems are solved at the smallest of :func:`face_slots` that holds
    its largest face (``lax.switch`` on the chunk, so one size's work runs): in a closed
    loop with many priority rows the face is a small part of the rows.
    """
    insp, sq, (w0, mh0, ml0) = jax.vmap(partial(_warm_start, cfg=cfg))(data, center, prev)
    sizes = face_slots(sq.C.shape[1])

    def at(slots):
        return lambda ops: jax.vmap(partial(_warm_face, cfg=cfg, slots=slots))(*ops)

    ops = (sq, w0, mh0, ml0)
    if len(sizes) == 1:
        pt, rows2, hi2, lo2, moved = at(sizes[0])(ops)
    else:
        largest = jnp.max(jnp.sum(sq.is_eq | (w0 > 0), axis=1))
        pt, rows2, hi2, lo2, moved = lax.switch(jnp.searchsorted(jnp.asarray(sizes), largest),
                                                [at(s) for s in sizes], ops)
    kept = prev if kept is None else kept
    result = jax.vmap(partial(_warm_result, cfg=cfg))(data, insp, sq, pt, kept.iterations,
                                                      kept)
    dtype = prev.y.dtype
    marker = Face(y=rows2.astype(dtype), y_lb=lo2.astype(dtype), y_ub=hi2.astype(dtype))
    return WarmOutcome(result, marker, moved)


@partial(jax.jit, static_argnames=("cfg",))
def fast_stage(data: LaneData, center, prev: LaneResult, cfg: Settings) -> LaneResult:
    """Principal pivoting from ``prev``'s face (none: a cold start), then the tableau polish
    (module docstring). Hands on to ``QR`` what it cannot certify."""
    insp, sq = _prepare(data, center, cfg)
    w0, mh0, ml0 = _to_scaled(sq, prev)
    W0, fix0 = w0 > 0, ((mh0 > 0, ml0 > 0) if cfg.box else None)
    box = (sq.C, sq.qt, sq.lo, sq.hi) if cfg.box else None
    pr = principal_pivoting(sq.H, sq.c, sq.is_eq, W0, eps=cfg.eps, tol=cfg.tol,
                            max_pivots=max(cfg.max_iter // 2, 1), box=box, fix0=fix0)
    pt = tableau_polish(sq.C, sq.qt, sq.d, sq.is_eq, pr,
                        box=(sq.lo, sq.hi) if cfg.box else None)
    fast = pr.done & _certified(pt.err, pt.zt, pt.w, cfg)
    # Everything not certified goes to the QR face solve first, also after a pivot that
    # roundoff broke: that happens on faces of dependent rows (float64 at rest with
    # saturated inputs: 8 rows and up to 12 bounds meet in 16 variables; float32 with 16
    # priority rows on 16 slacks, multipliers ~1e4), where the QR stage's face exchanges
    # finish ~70 % of such float64 lanes at a quarter of the safeguarded loop's cost; the
    # float32 ones the safeguarded loop (through the Gram matrix) left INACCURATE
    # (:data:`prioqp_jax.qp.face.LOW_PRECISION_FACE_PASSES`).
    certified = fast
    if low_precision(sq.C.dtype):
        # float32: a certified point of an ill-conditioned face goes to the QR too
        face = pr.basis[:, None] & pr.basis[None, :]
        ill = jnp.max(jnp.where(face, jnp.abs(pr.T), 0.0), initial=0.0) > ILL_CONDITIONED_FACE
        certified = fast & ~ill
    stage = jnp.where(certified, Stage.DONE, Stage.QR)
    # (``converged`` also on a certified point sent to the QR stage: it stays the answer
    # when the QR cannot certify a point of its own)
    return _result(data, insp, sq, pt.zt, pt.w, pt.mu_hi, pt.mu_lo, pt.err,
                   prev.iterations + pr.iterations, fast, jnp.zeros((), bool), stage, cfg)


@partial(jax.jit, static_argnames=("cfg",))
def qr_stage(data: LaneData, center, prev: LaneResult, cfg: Settings) -> LaneResult:
    """The QR face solve from ``prev``'s face (the fast path's): ``DONE`` when certified;
    otherwise ``prev`` goes on to the safeguarded path (a certified Gram-based point of a
    float32 ill-conditioned face that the QR could not improve is kept as it is)."""
    insp, sq = _prepare(data, center, cfg)
    k, n = sq.C.shape
    if k + (2 * n if cfg.box else 0) == 0:  # no rows, no bounds: the fast path's answer
        return prev._replace(stage=jnp.asarray(Stage.DONE, jnp.int32))
    w0, mh0, ml0 = _to_scaled(sq, prev)
    # a certified point only needs the QR to confirm or sharpen it, not to repair its face
    passes = jnp.where(prev.converged, CERTIFIED_FACE_PASSES, face_passes(sq.C.dtype))
    if cfg.box:  # bounds as bounds: the QR of the face rows over the free variables
        zt, w, mu_hi, mu_lo, err = box_face_solve(sq.C, sq.d, sq.qt, sq.lo, sq.hi, sq.is_eq,
                                                  w0, mh0 > 0, ml0 > 0, cfg.tol, passes)
    else:
        zt, w, err = face_solve(row_view(sq, False), w0, cfg.tol, passes)
        mu_hi = mu_lo = jnp.zeros_like(zt)
    ok = _certified(err, zt, w, cfg)
    out = _result(data, insp, sq, zt, w, mu_hi, mu_lo, err, prev.iterations, ok,
                  jnp.zeros((), bool), jnp.where(ok, Stage.DONE, Stage.SAFEGUARD), cfg)
    # not certified: a certified fast-path point (float32, ill-conditioned face) is the
    # answer as it is; any other goes on to the safeguarded path from its multipliers
    take = ok | out.converged
    kept = jnp.where(prev.converged, Stage.DONE, out.stage).astype(jnp.int32)
    return jax.tree_util.tree_map(lambda a, b: jnp.where(take, a, b), out,
                                  prev._replace(stage=kept))


@partial(jax.jit, static_argnames=("cfg",))
def safeguard_stage(data: LaneData, center, prev: LaneResult, cfg: Settings) -> LaneResult:
    """The safeguarded loop from ``prev``'s multipliers, face refinement, Farkas ray:
    always ``DONE`` (converged, infeasible, or out of iterations)."""
    insp, sq = _prepare(data, center, cfg)
    k, n = sq.C.shape
    if k + (2 * n if cfg.box else 0) == 0:
        return prev._replace(stage=jnp.asarray(Stage.DONE, jnp.int32))
    rq = row_view(sq, cfg.box)
    w0, mh0, ml0 = _to_scaled(sq, prev)
    res = safeguarded_solve(rq, join_multipliers(w0, mh0, ml0, cfg.box), eps=cfg.eps,
                            tol=cfg.tol, max_iter=jnp.maximum(cfg.max_iter - prev.iterations, 0))
    w, mu_hi, mu_lo = split_multipliers(res.w, k, n, cfg.box)
    out = _result(data, insp, sq, res.zt, w, mu_hi, mu_lo, res.err,
                  prev.iterations + res.iterations, res.converged, res.infeasible, Stage.DONE,
                  cfg)
    # The point this stage came with (the fast path's or the QR stage's) is kept when it
    # satisfies the original problem better: on a face of dependent rows the earlier
    # point can be within the caller's tol while the loop's face refinement is not.
    earlier = ~out.infeasible & (prev.residual < out.residual)
    return jax.tree_util.tree_map(
        lambda old, new: jnp.where(earlier, old, new),
        prev._replace(iterations=out.iterations, converged=out.converged, stage=out.stage),
        out)


