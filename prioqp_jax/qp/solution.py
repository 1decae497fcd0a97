"""Result type and status codes shared by every QP method in :mod:`prioqp_jax.qp`."""

from __future__ import annotations

import enum
from typing import NamedTuple

import jax
import jax.numpy as jnp


class QPStatus(enum.IntEnum):
    """Why a solve stopped. Stored as an ``int32`` scalar in :class:`QPSolution.status`.

    Use :meth:`QPStatus.message` for a human-readable explanation and a suggested fix.
    Only ``SOLVED`` promises a point: every row and bound satisfied, and the KKT
    conditions holding, to ``tol`` relative to their own scale in the caller's units
    (``QPSolution.kkt_residual <= tol``, checked on the returned point; a bound's scale is
    ``max(|ub_j|, |z_j|)``, a row's ``max(|h_i|, max_j |G_ij z_j|)``, at least
    ``|G_i|_inf |z|_inf / 64``, with 64 ulp of the latter counted as rounding).
    """

    SOLVED = 0
    MAX_ITER = 1
    NONFINITE_INPUT = 2
    PRIMAL_INFEASIBLE = 3
    NOT_CONVEX = 4
    INACCURATE = 5
    DUAL_INFEASIBLE = 6

    @classmethod
    def message(cls, code) -> str:
        """Human message for a status code (``int``, ``QPStatus`` or a 0-d array)."""
        try:
            code = cls(int(code))
        except (ValueError, TypeError):
            return f"unknown QP status code {code!r}"
        return _MESSAGES[code]


_MESSAGES = {
    QPStatus.SOLVED: (
        "solved: every row and bound holds, and the KKT conditions hold, to tol relative to "
        "their own scale, checked on the returned point in the caller's units."
    ),
    QPStatus.MAX_ITER: (
        "iteration cap reached: z is the last iterate and may violate constraints (see "
        "kkt_residual). Raise max_iter, warm-start from the previous solution, or loosen tol."
    ),
    QPStatus.NONFINITE_INPUT: (
        "NaN in the data, or an infinite entry where none is allowed (P, q, G, A, b; h may "
        "be +inf for an absent row, lb -inf and ub +inf for an absent bound): nothing was "
        "solved and z = 0 is returned. Check the code that builds the QP data (e.g. "
        "gradients of a value function at the current state)."
    ),
    QPStatus.PRIMAL_INFEASIBLE: (
        "the constraints Gz <= h, Az = b, lb <= z <= ub admit no solution. The multipliers "
        "hold a Farkas certificate, scaled to max 1: y_ineq >= 0, y_lb >= 0, y_ub >= 0 and "
        "y_eq with G'y_ineq + A'y_eq + y_ub - y_lb ~ 0 and h'y_ineq + b'y_eq + ub'y_ub - "
        "lb'y_lb < 0 (so no z satisfies all rows). z is the last iterate. Relax the "
        "constraints (e.g. add slack variables) or check h, b and the bounds."
    ),
    QPStatus.NOT_CONVEX: (
        "P is not positive semidefinite (a negative diagonal entry, or a negative eigenvalue "
        "beyond rounding, found inside jit): z = 0 is returned. Pass a positive "
        "semidefinite Hessian."
    ),
    QPStatus.INACCURATE: (
        "the solver stopped at a point that it cannot certify: some row, bound or KKT "
        "condition is off by more than tol relative to its scale (see kkt_residual). The "
        "problem is ill-conditioned (huge multipliers, nearly parallel active rows, or data "
        "of extreme magnitudes). Rescale the problem, use float64, or loosen tol."
    ),
    QPStatus.DUAL_INFEASIBLE: (
        "the objective is unbounded below on the feasible set (P is singular and q pushes "
        "along a direction the constraints do not block). z holds that direction d, scaled "
        "to max 1: P d ~ 0, A d = 0, q'd < 0, and from a feasible point the objective "
        "decreases along d at least until |z|_inf = 1/ulp (no curvature, row or bound stops "
        "it before). Add bounds or rows that block it."
    ),
}


class QPSolution(NamedTuple):
    """Solution of ``min 1/2 z'Pz + q'z  s.t.  Gz <= h, Az = b, lb <= z <= ub`` (a pytree).

    Attributes:
        z: ``(n,)`` primal solution.
        y_ineq: ``(m,)`` multipliers of ``Gz <= h`` (``>= 0``).
        y_eq: ``(p,)`` multipliers of ``Az = b`` (free sign).
        y_lb: ``(n,)`` multipliers of ``z >= lb`` (``>= 0``; 0 where there is no bound).
        y_ub: ``(n,)`` multipliers of ``z <= ub`` (``>= 0``).
        status: ``int32`` scalar, a :class:`QPStatus` code.
        iterations: ``int32`` scalar, active-set changes (pivots and safeguarded steps)
            plus proximal outer steps.
        kkt_residual: scalar, the largest relative KKT violation of the returned point in
            the caller's units (what ``SOLVED`` is checked against, ``<= tol``): each row's
            violation over its own scale ``max(|h_i|, max_j |G_ij z_j|)`` (at least
            ``|G_i|_inf |z|_inf / 64``; 0 within 64 ulp of ``|G_i|_inf |z|_inf``), each
            bound's over its own scale ``max(|bound|, |z_j|)`` (its complementarity over
            ``max(|bound|, |z|_inf)``), stationarity
            ``|Pz + q + G'y + A'y_eq + y_ub - y_lb|_inf`` over the largest of its terms and
            each of its components over the sum of that component's own terms' magnitudes
            (unless it is within ``64 ulp`` of the largest terms: rounding), and
            complementarity (the smaller of a row's relative slack and its multiplier
            relative to the stationarity scale). ``inf`` when it cannot be evaluated.

    Stationarity: ``P z + q + G' y_ineq + A' y_eq + y_ub - y_lb = 0``. Under ``vmap`` every
    field gains a leading batch axis.
    """

    z: jax.Array
    y_ineq: jax.Array
    y_eq: jax.Array
    y_lb: jax.Array
    y_ub: jax.Array
    status: jax.Array
    iterations: jax.Array
    kkt_residual: jax.Array

    @property
    def solved(self) -> jax.Array:
        """Boolean (array) ``status == SOLVED``."""
        return self.status == QPStatus.SOLVED


def cold_start(n: int, m: int, p: int = 0, dtype=None) -> QPSolution:
    """An all-zero :class:`QPSolution` usable as ``init``: warm-starting from it is exactly a
    cold start. Handy as the initial carry of a ``lax.scan`` that feeds each step's solution
    to the next (the carry then keeps one pytree structure)."""
    dtype = jnp.zeros(()).dtype if dtype is None else dtype
    zeros = jnp.zeros((n,), dtype)
    return QPSolution(
        z=zeros, y_ineq=jnp.zeros((m,), dtype), y_eq=jnp.zeros((p,), dtype), y_lb=zeros,
        y_ub=zeros, status=jnp.zeros((), jnp.int32), iterations=jnp.zeros((), jnp.int32),
        kkt_residual=jnp.zeros((), dtype))
