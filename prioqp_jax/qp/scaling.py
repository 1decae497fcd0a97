"""What every stage of the solver sees: the problem checked, made convex-safe, and scaled.

Problem (one instance, arguments already validated for shapes)::

    minimize_z   1/2 z'Pz + q'z    subject to   Gz <= h,   Az = b,   lb <= z <= ub

:func:`inspect` looks at the data once: non-finite entries (``NONFINITE_INPUT``; ``h = +inf``
is an absent row and infinite bounds are absent bounds, everything else must be finite),
constraints that no point satisfies on their own (an all-zero row with ``h < 0``, an
all-zero equality row with ``b != 0``, ``lb > ub``: infeasible, with the obvious Farkas
certificate), and the Hessian: positive definite, positive semidefinite but singular (or
too ill-conditioned to factor), or indefinite beyond rounding (``NOT_CONVEX``). A singular
``P`` is solved by proximal outer steps (:mod:`prioqp_jax.qp.prox`) on ``P + rho I``.

:func:`scale` builds the problem every stage works on. With ``P = L L'`` (``L =
diag(sqrt(p))`` for a diagonal Hessian) the change of variables ``z~ = L'z`` turns the
objective into ``1/2 |z~|^2 + q~'z~``; the rows ``C = [A; G]`` become ``C L^{-T}`` and each
is normalized to unit Euclidean norm (per-row equilibration; an all-zero row is padding and
stays zero). For a diagonal ``P`` the bounds stay bounds on ``z~`` (``lo = sqrt(p) lb``,
``hi = sqrt(p) ub``); for a dense ``P`` they are not separable in ``z~`` and enter as rows
``e_j' z <= ub_j``, ``-e_j' z <= -lb_j``. Finally ``q~``, the right-hand sides and the bounds
are divided by one scalar ``sigma``, the scale of the solution: the largest of ``|q~|``
and of the right-hand sides that keep ``z~ = 0`` out (``-d~_i`` of inequality rows with
``d~_i < 0``, ``|d~_i|`` of equality rows, bounds that exclude 0). Rows and bounds that
``z~ = 0`` satisfies with room to spare (a loose bound at 1e6 or 1e300) do not set the
scale: they cannot bind unless ``q~`` or another row pushes the solution that far, and then
those set ``sigma``. A row so loose that its scaled right-hand side overflows is absent.

None of this changes the solution; it makes the tolerances and the regularization of the
dual method dimensionless. The certificate behind ``SOLVED``
(:mod:`prioqp_jax.qp.certificate`) is checked on the unscaled data.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp

from prioqp_jax.qp.batching import run_if
from prioqp_jax.qp.linalg import robust_row_norms

# A Hessian whose smallest Cholesky pivot is below this fraction of its largest (squared:
# of the eigenvalue ratio) is treated as singular and solved by proximal steps: factoring
# it as it is would make the scaled dual's conditioning 1/ratio.
_PD_MIN_RATIO = {8: 1e-12, 4: 1e-6}
# Proximal shift rho relative to the Hessian's largest eigenvalue (or to |q| for P = 0).
RHO_REL = {8: 1e-6, 4: 1e-3}


def _eps_of(dtype) -> float:
    return float(jnp.finfo(dtype).eps)


def psd_tolerance(dtype, n: int) -> float:
    """Relative eigenvalue tolerance for "positive semidefinite up to rounding":
    ``lambda_min >= -psd_tolerance * lambda_max`` (the backward error of a symmetric
    eigensolver is ~n ulp |P|)."""
    return 64.0 * max(n, 1) * _eps_of(dtype)


class Inspection(NamedTuple):
    """What :func:`inspect` found in one problem.

    Attributes:
        finite: bool, no forbidden non-finite entry.
        convex: bool, P is positive semidefinite up to rounding (False: ``NOT_CONVEX``).
        singular: bool, P is singular or too ill-conditioned to factor: solve by proximal
            steps on ``P + rho I``.
        rho: scalar proximal shift (0 when not singular).
        factor: ``sqrt(p + rho)`` ``(n,)`` or the Cholesky factor of ``P + rho I``
            ``(n, n)`` (the identity on a lane with nothing to solve).
        trivially_infeasible: bool, a row or bound that no point satisfies by itself.
        ray_ineq, ray_eq, ray_lb, ray_ub: the Farkas certificate of that row or bound
            (``(m,)``, ``(p,)``, ``(n,)``, ``(n,)``; zero when not trivially infeasible).
    """

    finite: jax.Array
    convex: jax.Array
    singular: jax.Array
    rho: jax.Array
    factor: jax.Array
    trivially_infeasible: jax.Array
    ray_ineq: jax.Array
    ray_eq: jax.Array
    ray_lb: jax.Array
    ray_ub: jax.Array

    @property
    def good(self) -> jax.Array:
        """Finite and convex: there is something to solve."""
        return self.finite & self.convex


def _first(mask):
    """One-hot of the first True entry of ``mask`` (all False if none)."""
    iota = jnp.arange(mask.shape[0])
    return mask & (iota == jnp.min(jnp.where(mask, iota, mask.shape[0]), initial=mask.shape[0]))


def _all_finite(x):
    """No NaN or inf in ``x`` (one multiply-reduce: ``x * 0`` is 0 exactly when finite)."""
    return jnp.sum(x * 0) == 0


def inspect(P, q, G, h, A, b, lb, ub) -> Inspection:
    """Check one problem's data (see the module docstring). All arrays of one dtype."""
    dtype = q.dtype
    n = q.shape[0]
    size = jnp.dtype(dtype).itemsize
    # (comparisons are False for NaN: h, lb, ub need no separate NaN test)
    finite = (_all_finite(P) & _all_finite(q) & _all_finite(G) & _all_finite(A)
              & _all_finite(b) & jnp.all(h > -jnp.inf) & jnp.all(lb < jnp.inf)
              & jnp.all(ub > -jnp.inf))
    big = _eps_of(dtype) ** -0.5
    rel = RHO_REL[size]
    qmax = jnp.max(jnp.abs(jnp.where(finite, q, 0.0)), initial=0.0)
    if P.ndim == 1:
        Ps = jnp.where(finite, P, 1.0)
        pmax = jnp.max(Ps, initial=0.0)
        convex = jnp.all(Ps >= -psd_tolerance(dtype, 1) * pmax)
        singular = convex & jnp.any(Ps <= _PD_MIN_RATIO[size] * pmax)
        lam_min = jnp.min(Ps, initial=jnp.inf)
        base = jnp.where(pmax > 0, pmax, jnp.where(qmax > 0, qmax, 1.0))
        rho = jnp.where(singular, jnp.maximum(rel * base, 2.0 * jnp.maximum(-lam_min, 0.0)),
                        0.0)
        rho = jnp.minimum(rho, big * base).astype(dtype)
        Pe = Ps + rho
        factor = jnp.sqrt(jnp.where(finite & convex & (Pe > 0), Pe, 1.0))
    else:
        eye = jnp.eye(n, dtype=dtype)
        Ps = jnp.where(finite, P, eye)
        L = jnp.linalg.cholesky(Ps)
        dL = jnp.diagonal(L)
        ok = jnp.all(jnp.isfinite(L)) & jnp.all(dL > 0)
        ratio = jnp.min(dL, initial=jnp.inf) / jnp.max(dL, initial=0.0)
        well = ok & (ratio * ratio >= _PD_MIN_RATIO[size])

        def shifted():
            # a singular or ill-conditioned Hessian: its spectrum decides NOT_CONVEX, and
            # P + rho I is factored instead
            ev = jnp.linalg.eigvalsh(Ps)
            lam_min, lam_max = ev[0], ev[-1]
            convex = lam_min >= -psd_tolerance(dtype, n) * jnp.maximum(lam_max, 0.0)
            base = jnp.where(lam_max > 0, lam_max, jnp.where(qmax > 0, qmax, 1.0))
            rho = jnp.maximum(rel * base, 2.0 * jnp.maximum(-lam_min, 0.0))
            rho = jnp.minimum(rho, big * base).astype(dtype)
            Ls = jnp.linalg.cholesky(Ps + rho * eye)
            fine = convex & jnp.all(jnp.isfinite(Ls)) & jnp.all(jnp.diagonal(Ls) > 0)
            return convex, rho, jnp.where(fine, Ls, eye)

        convex, rho, L = run_if(~well, shifted, (jnp.ones((), bool), jnp.zeros((), dtype),
                                                  jnp.where(well, L, eye)))
        singular = ~well & convex
        factor = jnp.where(finite & convex, L, eye)
    # constraints that no point satisfies on their own
    bad_ineq = (jnp.max(jnp.abs(G), axis=1, initial=0.0) == 0) & (h < 0)
    bad_eq = (jnp.max(jnp.abs(A), axis=1, initial=0.0) == 0) & (b != 0)
    bad_box = lb > ub
    trivial = finite & convex & (jnp.any(bad_ineq) | jnp.any(bad_eq) | jnp.any(bad_box))
    ray_ineq = _first(bad_ineq)
    ray_eq = _first(bad_eq) & ~jnp.any(bad_ineq)
    ray_box = _first(bad_box) & ~jnp.any(bad_ineq) & ~jnp.any(bad_eq)
    one = jnp.ones((), dtype)
    return Inspection(
        finite=finite, convex=convex, singular=singular, rho=rho, factor=factor,
        trivially_infeasible=trivial,
        ray_ineq=jnp.where(ray_ineq & trivial, one, 0.0),
        ray_eq=jnp.where(ray_eq & trivial, jnp.where(b > 0, -one, one), 0.0),
        ray_lb=jnp.where(ray_box & trivial, one, 0.0),
        ray_ub=jnp.where(ray_box & trivial, one, 0.0))


class ScaledQP(NamedTuple):
    """The problem after scaling (module docstring); ``k`` rows, equalities first.

    Attributes:
        C: ``(k, n)`` scaled rows ``C~`` (unit norm; zero rows are padding or absent).
        d: ``(k,)`` scaled right-hand sides ``d~``.
        qt: ``(n,)`` scaled linear term ``q~``.
        lo, hi: ``(n,)`` scaled bounds on ``z~`` (``-inf`` / ``+inf`` where absent; always
            absent for a dense Hessian, whose bounds are rows).
        is_eq: ``(k,)`` bool, equality rows.
        row_scale: ``(k,)`` norms the rows were divided by (1 for zero rows).
        factor: ``(n,)`` ``sqrt(p)`` or ``(n, n)`` the Cholesky factor ``L``.
        sigma: scalar data scale.
        H: ``(k, k)`` dual Hessian ``C~ C~'``.
        c: ``(k,)`` dual linear term ``d~ + C~ q~``.
    """

    C: jax.Array
    d: jax.Array
    qt: jax.Array
    lo: jax.Array
    hi: jax.Array
    is_eq: jax.Array
    row_scale: jax.Array
    factor: jax.Array
    sigma: jax.Array
    H: jax.Array
    c: jax.Array


def bound_rows(lb, ub):
    """Bounds as rows for a dense Hessian: ``([I; -I] (2n, n), [ub; -lb] (2n,), absent
    (2n,))``; an absent (infinite) bound is a zero row with right-hand side 1."""
    n = lb.shape[0]
    eye = jnp.eye(n, dtype=lb.dtype)
    absent = jnp.concatenate([ub == jnp.inf, lb == -jnp.inf])
    C = jnp.where(absent[:, None], 0.0, jnp.concatenate([eye, -eye]))
    d = jnp.where(absent, 1.0, jnp.concatenate([ub, -lb]))
    return C, d


def scale(factor, q, C, d, is_eq, lb, ub, good) -> ScaledQP:
    """Scale one problem (module docstring).

    Args:
        factor: ``Inspection.factor`` (of ``P + rho I``).
        q: ``(n,)`` linear term (with the proximal shift applied).
        C: ``(k, n)`` rows ``[A; G]`` (plus bound rows for a dense Hessian), d: ``(k,)``
            right-hand sides with ``+inf`` for absent rows.
        is_eq: ``(k,)`` bool.
        lb, ub: ``(n,)`` bounds (``-inf`` / ``+inf`` for none); ignored for a dense
            Hessian (pass them as rows).
        good: bool, the lane holds a problem to solve (otherwise a trivial stand-in).
    """
    dtype = q.dtype
    q = jnp.where(good, q, 0.0)
    if factor.ndim == 1:
        qt = q / factor
        Ct = jnp.where(good, C / factor[None, :], 0.0)
        lo = jnp.where(good, lb, -jnp.inf) * factor
        hi = jnp.where(good, ub, jnp.inf) * factor
    else:
        qt = jax.scipy.linalg.solve_triangular(factor, q, lower=True)
        Ct = jax.scipy.linalg.solve_triangular(factor, jnp.where(good, C, 0.0).T, lower=True).T
        lo = jnp.full(q.shape, -jnp.inf, dtype)
        hi = jnp.full(q.shape, jnp.inf, dtype)
    r, zero = robust_row_norms(Ct)
    d = jnp.where(good, d, 1.0)
    dt = d / r
    # the solution's scale: what keeps z~ = 0 out (module docstring); absent rows (h = +inf)
    # do not count
    pushes = jnp.where(is_eq, jnp.abs(dt), jnp.where(zero, 0.0, jnp.maximum(-dt, 0.0)))
    sigma = jnp.maximum(jnp.max(jnp.abs(qt), initial=0.0), jnp.max(pushes, initial=0.0))
    sigma = jnp.maximum(sigma, jnp.max(jnp.maximum(lo, 0.0), initial=0.0))
    sigma = jnp.maximum(sigma, jnp.max(jnp.maximum(-hi, 0.0), initial=0.0))
    sigma = jnp.where((sigma > 0) & jnp.isfinite(sigma), sigma, 1.0)
    dt = dt / sigma
    # absent rows, and rows so loose that their scaled side overflows, become zero padding
    # rows (0 <= 1); one pass over the rows normalizes and masks them
    gone = ~is_eq & ~jnp.isfinite(dt)
    Ct = Ct * jnp.where(gone, 0.0, 1.0 / r)[:, None]
    dt = jnp.where(gone, 1.0, dt)
    qt = qt / sigma
    lo = jnp.where(jnp.isfinite(lo), lo / sigma, -jnp.inf)
    hi = jnp.where(jnp.isfinite(hi), hi / sigma, jnp.inf)
    H = Ct @ Ct.T
    return ScaledQP(C=Ct, d=dt, qt=qt, lo=lo, hi=hi, is_eq=is_eq, row_scale=r,
                    factor=factor, sigma=sigma, H=H, c=dt + Ct @ qt)


def unscale_primal(sq: ScaledQP, zt):
    """``z`` from the scaled ``z~ (n,)``."""
    zt = zt * sq.sigma
    if sq.factor.ndim == 1:
        return zt / sq.factor
    return jax.scipy.linalg.solve_triangular(sq.factor.T, zt, lower=False)


def unscale_rows(sq: ScaledQP, w):
    """Row multipliers ``y (k,)`` in the caller's units from the scaled ``w (k,)``."""
    return w * sq.sigma / sq.row_scale


def unscale_bounds(sq: ScaledQP, mu):
    """Bound multipliers (diagonal Hessian) in the caller's units from the scaled ``mu``."""
    return mu * sq.sigma * sq.factor


__all__ = ["Inspection", "ScaledQP", "bound_rows", "inspect", "psd_tolerance", "scale",
           "unscale_bounds", "unscale_primal", "unscale_rows"]
