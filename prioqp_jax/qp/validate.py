"""Argument checks of ``solve_qp`` and ``solve_qp_batch``, before anything is traced.

One validator for both: shapes (always), and for concrete data the Hessian (symmetric,
positive semidefinite up to rounding) and the solver options. Every failure is a
``ValueError`` naming the argument. Arrays already of the solve dtype pass through
untouched (an eager conversion costs tens of microseconds, as much as a small batch's
whole solve); absent ``A, b`` become empty NumPy arrays and absent bounds infinite ones.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from prioqp_jax.qp.scaling import psd_tolerance


def common_float_dtype(*arrs):
    """The one floating dtype the data are solved in (integers promote to float32)."""
    def dtype_of(x):
        if isinstance(x, (jax.Array, jax.core.Tracer)):
            return x.dtype
        if isinstance(x, np.ndarray):  # no transfer just to read the dtype
            return jax.dtypes.canonicalize_dtype(x.dtype)
        return jnp.asarray(x).dtype  # lists, scalars: as JAX would type them

    dtype = jnp.result_type(*(dtype_of(x) for x in arrs if x is not None))
    if not jnp.issubdtype(dtype, jnp.floating):
        dtype = jnp.result_type(dtype, jnp.float32)
    return dtype


def as_dtype(x, dtype):
    """``x`` as an array of ``dtype``: unchanged when it already is one (a JAX or NumPy
    array: the compiled solver takes both), else ``jnp.asarray(x, dtype)``."""
    if isinstance(x, (jax.Array, jax.core.Tracer, np.ndarray)) and x.dtype == dtype:
        return x
    return jnp.asarray(x, dtype)


def is_concrete(x) -> bool:
    return not isinstance(x, jax.core.Tracer)


class Problem(NamedTuple):
    """Validated data (one problem, or a batch with a leading axis ``B``)."""

    P: object
    q: object
    G: object
    h: object
    A: object
    b: object
    lb: object
    ub: object
    has_bounds: bool


def _check_hessian(P, n: int, batched: bool, dtype) -> None:
    """Concrete ``P``: symmetric and positive semidefinite up to rounding."""
    Pn = np.asarray(P)
    where = (lambda k: f" in problem {k}") if batched else (lambda k: "")
    if Pn.ndim == (2 if batched else 1):  # diagonals
        flat = Pn.reshape(-1, n)
        for k, row in enumerate(flat):
            fin = row[np.isfinite(row)]
            top = max(float(np.max(fin, initial=0.0)), 0.0)
            bad = np.isfinite(row) & (row < -psd_tolerance(dtype, 1) * top)
            if bad.any():
                raise ValueError(
                    f"P (diagonal Hessian) must be positive semidefinite{where(k)}: entries "
                    f"{np.flatnonzero(bad)[:5].tolist()} are negative (min {row[bad].min():.3g})")
        return
    mats = Pn.reshape(-1, n, n)
    for k, Pk in enumerate(mats):
        if not np.all(np.isfinite(Pk)):
            continue  # NONFINITE_INPUT inside
        scale = max(1.0, float(np.abs(Pk).max()))
        if not np.allclose(Pk, Pk.T, rtol=1e-6, atol=1e-12 * scale):
            raise ValueError(f"P must be symmetric{where(k)} (max |P - P'| = "
                             f"{np.abs(Pk - Pk.T).max():.3g})")
        ev = np.linalg.eigvalsh(0.5 * (Pk + Pk.T).astype(np.float64))
        if ev[0] < -psd_tolerance(dtype, n) * max(ev[-1], 0.0):
            raise ValueError(f"P must be positive semidefinite{where(k)}: smallest eigenvalue "
                             f"{ev[0]:.3g} (largest {ev[-1]:.3g})")


def validate_problem(P, q, G, h, A=None, b=None, lb=None, ub=None, *,
                     batched: bool = False) -> Problem:
    """Check shapes (always) and, for concrete data, the Hessian; one floating dtype.

    Shapes (``batched`` adds a leading axis ``B`` to every argument): ``P (n,)`` (diagonal)
    or ``(n, n)``, ``q (n,)``, ``G (m, n)``, ``h (m,)``, ``A (p, n)``, ``b (p,)``,
    ``lb (n,)``, ``ub (n,)``. ``G``/``h``, ``A``/``b`` and ``lb``/``ub`` may be None.

    Raises:
        ValueError: naming the argument.
    """
    dtype = common_float_dtype(P, q, G, h, A, b, lb, ub)
    lead = 1 if batched else 0
    q = as_dtype(q, dtype)
    if q.ndim != 1 + lead:
        raise ValueError(f"q must have shape {'(B, n)' if batched else '(n,)'}, got {q.shape}")
    B = q.shape[0] if batched else None
    if batched and B == 0:
        raise ValueError("q must hold at least one problem (B >= 1), got B = 0")
    bs = (B,) if batched else ()
    n = q.shape[-1]
    P = as_dtype(P, dtype)
    if P.shape not in (bs + (n,), bs + (n, n)):
        raise ValueError(f"P must have shape {bs + (n,)} (diagonal) or {bs + (n, n)}, got "
                         f"{P.shape}")
    if G is None:
        if h is not None:
            raise ValueError("G is required when h is given")
        G = np.zeros(bs + (0, n), dtype)
        h = np.zeros(bs + (0,), dtype)
    G = as_dtype(G, dtype)
    if G.ndim != 2 + lead or G.shape[:lead] != bs or G.shape[-1] != n:
        raise ValueError(f"G must have shape {bs + ('m', n)}, got {G.shape}")
    m = G.shape[-2]
    if h is None:
        raise ValueError("h is required when G is given")
    h = as_dtype(h, dtype)
    if h.shape != bs + (m,):
        raise ValueError(f"h must have shape {bs + (m,)} to match G, got {h.shape}")
    if (A is None) != (b is None):
        raise ValueError("A and b must be given together")
    if A is None:
        A = np.zeros(bs + (0, n), dtype)
        b = np.zeros(bs + (0,), dtype)
    A = as_dtype(A, dtype)
    if A.ndim != 2 + lead or A.shape[:lead] != bs or A.shape[-1] != n:
        raise ValueError(f"A must have shape {bs + ('p', n)}, got {A.shape}")
    b = as_dtype(b, dtype)
    if b.shape != A.shape[:-1]:
        raise ValueError(f"b must have shape {A.shape[:-1]} to match A, got {b.shape}")
    has_bounds = lb is not None or ub is not None
    lb = np.full(bs + (n,), -np.inf, dtype) if lb is None else as_dtype(lb, dtype)
    ub = np.full(bs + (n,), np.inf, dtype) if ub is None else as_dtype(ub, dtype)
    for name, x in (("lb", lb), ("ub", ub)):
        if x.shape != bs + (n,):
            raise ValueError(f"{name} must have shape {bs + (n,)}, got {x.shape}")
    if is_concrete(P):
        _check_hessian(P, n, batched, dtype)
    return Problem(P, q, G, h, A, b, lb, ub, has_bounds)


def validate_tol(tol, dtype) -> float:
    """``tol`` as a float: finite, at least 10 ulp of ``dtype``, at most 0.1."""
    try:
        t = float(tol)
    except (TypeError, ValueError):
        raise ValueError(f"tol must be a number, got {tol!r}") from None
    lo = 10 * float(jnp.finfo(dtype).eps)
    if not math.isfinite(t) or not lo <= t <= 0.1:
        raise ValueError(f"tol must be in [{lo:.2g}, 0.1] for {jnp.dtype(dtype).name}, "
                         f"got {tol!r}")
    return t


def validate_max_iter(max_iter) -> int:
    if isinstance(max_iter, bool) or not isinstance(max_iter, (int, np.integer)) \
            or int(max_iter) < 1:
        raise ValueError(f"max_iter must be a positive integer, got {max_iter!r}")
    return int(max_iter)


def validate_init(init, problem: Problem, dtype, batched: bool) -> tuple:
    """The warm starts' arrays in the solve dtype, with stopped gradients: a tuple of dicts
    (``z, y_ineq, y_eq, y_lb, y_ub``), one per candidate (``init`` is one
    :class:`QPSolution` or a non-empty tuple or list of them)."""
    if isinstance(init, (tuple, list)) and not hasattr(init, "_fields"):
        if not init:
            raise ValueError("init must be a QPSolution or a non-empty tuple of them, got ()")
        return tuple(_one_init(c, problem, dtype, batched, f"init[{i}]")
                     for i, c in enumerate(init))
    return (_one_init(init, problem, dtype, batched, "init"),)


def _one_init(init, problem: Problem, dtype, batched: bool, name: str) -> dict:
    bs = problem.q.shape[:1] if batched else ()
    n = problem.q.shape[-1]
    m, p = problem.G.shape[-2], problem.A.shape[-2]
    want = dict(z=bs + (n,), y_ineq=bs + (m,), y_eq=bs + (p,), y_lb=bs + (n,),
                y_ub=bs + (n,))
    out = {}
    for field, shape in want.items():
        x = getattr(init, field, None)
        if x is None:
            raise ValueError(f"{name} must be a QPSolution, got {type(init).__name__}")
        x = as_dtype(x, dtype)
        if x.shape != shape:
            raise ValueError(f"{name}.{field} must have shape {shape} ({name} must come from "
                             f"a problem of the same shape), got {x.shape}")
        out[field] = jax.lax.stop_gradient(x)
    return out
