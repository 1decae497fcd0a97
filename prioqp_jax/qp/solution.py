"""Result type and status codes shared by every QP method in :mod:`prioqp_jax.qp`."""

from __future__ import annotations

import enum
from typing import NamedTuple

import jax


class QPStatus(enum.IntEnum):
    """Why a solve stopped. Stored as an ``int32`` scalar in :class:`QPSolution.status`.

    Use :meth:`QPStatus.message` for a human-readable explanation and a suggested fix.
    """

    SOLVED = 0
    MAX_ITER = 1
    NONFINITE_INPUT = 2
    PRIMAL_INFEASIBLE = 3
    NOT_CONVEX = 4
    INACCURATE = 5

    @classmethod
    def message(cls, code) -> str:
        """Human message for a status code (``int``, ``QPStatus`` or a 0-d array)."""
        try:
            code = cls(int(code))
        except (ValueError, TypeError):
            return f"unknown QP status code {code!r}"
        return _MESSAGES[code]


_MESSAGES = {
    QPStatus.SOLVED: "solved: KKT conditions hold to the requested tolerance.",
    QPStatus.MAX_ITER: (
        "iteration cap reached: z is the last (best, the dual objective decreases "
        "monotonically) iterate and may violate constraints by up to kkt_residual. "
        "Raise max_iter, warm-start from the previous solution, or loosen tol."
    ),
    QPStatus.NONFINITE_INPUT: (
        "non-finite (NaN/inf) entries in P, q, G, h, A or b: nothing was solved and z = 0 "
        "is returned. Check the code that builds the QP data (e.g. gradients of a value "
        "function at the current state)."
    ),
    QPStatus.PRIMAL_INFEASIBLE: (
        "the constraints Gz <= h, Az = b admit no solution (a Farkas certificate was "
        "found: multipliers grew without bound). z is the last iterate. Relax the "
        "constraints (e.g. add slack variables) or check h and b."
    ),
    QPStatus.INACCURATE: (
        "converged, but the KKT conditions hold only to a loose tolerance: the problem is "
        "ill-conditioned (huge multipliers, e.g. slacks of order 1/l^levels or nearly "
        "parallel active rows), so z may be off in its trailing digits (see kkt_residual). "
        "Rescale the problem, use float64, or bound the slack variables."
    ),
    QPStatus.NOT_CONVEX: (
        "P is not positive definite (a non-positive diagonal entry or a failed Cholesky "
        "factorization inside jit): z = 0 is returned. Pass a positive definite Hessian."
    ),
}


class QPSolution(NamedTuple):
    """Solution of ``min 1/2 z'Pz + q'z  s.t.  Gz <= h, Az = b`` (a pytree).

    Attributes:
        z: ``(n,)`` primal solution.
        y_ineq: ``(m,)`` multipliers of ``Gz <= h`` (``>= 0``).
        y_eq: ``(p,)`` multipliers of ``Az = b`` (free sign).
        status: ``int32`` scalar, a :class:`QPStatus` code.
        iterations: ``int32`` scalar, iterations used.
        kkt_residual: scalar, ``max(|Pz + q + G'y + A'nu|_inf, |max(Gz - h, 0)|_inf,
            |Az - b|_inf, max_i |y_i (h - Gz)_i|)`` in the units of the data.

    Under ``vmap`` every field gains a leading batch axis.
    """

    z: jax.Array
    y_ineq: jax.Array
    y_eq: jax.Array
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
    import jax.numpy as jnp

    dtype = jnp.zeros(()).dtype if dtype is None else dtype
    return QPSolution(
        z=jnp.zeros((n,), dtype), y_ineq=jnp.zeros((m,), dtype), y_eq=jnp.zeros((p,), dtype),
        status=jnp.zeros((), jnp.int32), iterations=jnp.zeros((), jnp.int32),
        kkt_residual=jnp.zeros((), dtype))
