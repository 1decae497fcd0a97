"""Many problems of one shape: ``solve_qp_batch``, the throughput path.

Same problem, method, statuses and gradients as ``jax.vmap(solve_qp)``, organized for
throughput on a CPU:

1. *Fast path in chunks.* The batch is cut into chunks of ``chunk`` problems
   (``lax.map``); each chunk runs the vmapped fast path (principal pivoting + tableau
   polish, :mod:`prioqp_jax.qp.pivot`) only as long as its own slowest problem, and stays in
   cache. A vmapped ``while_loop`` runs every lane as long as the slowest one, so small
   chunks keep a rare long pivot sequence from holding up the whole batch.
2. *QR face solves on the lanes that need them only.* The fast path flags (``NEEDS_QR``,
   see :mod:`prioqp_jax.qp.active_set`) the faces to re-solve by the QR face solve, from
   its own face: in float32 those whose Gram matrix is ill-conditioned (gathered ``B/16``
   per round), in float64 those it could not certify (dependent active rows, ~0.5 % of the
   paper family; a small buffer per round).
3. *Safeguarded path on the rest only.* The few problems still not certified (dependent
   active rows at roundoff level, huge multipliers, infeasibility, ...) are gathered into a
   small buffer (``jnp.nonzero`` with a static size) and solved by the full single-instance
   solver, as many rounds as needed. ``vmap(solve_qp)`` runs this same program (its
   ``custom_vmap`` rule), so one hard lane does not make the whole batch take the
   safeguarded path.

Reverse-mode derivatives use the same implicit KKT differentiation as ``solve_qp``
(:mod:`prioqp_jax.qp.diff`), vmapped.
"""

from __future__ import annotations

from functools import partial

import jax
import jax.numpy as jnp
import numpy as np
from jax import lax

from prioqp_jax.qp import active_set as _as
from prioqp_jax.qp.chunks import DEFAULT_CHUNK, chunked
from prioqp_jax.qp.diff import differentiable
from prioqp_jax.qp.solution import QPSolution

__all__ = ["solve_qp_batch"]

# Problems per round of the safeguarded path and of float64's QR stage (static): typically
# well under 1 % of a batch needs either, so a few small rounds suffice (rounds of 32 or 256
# for the QR stage were no faster, benchmarks/README_qp.md); more rounds run if needed.
_FALLBACK_BUFFER = 64


def _in_rounds(solve, args, sol, stage, code, size):
    """Re-solve the lanes whose ``stage == code`` with ``solve``, ``size`` lanes per round
    (gathered by ``jnp.nonzero`` with a static size), as many rounds as needed."""
    B = stage.shape[0]

    def body(carry):
        sol, stage = carry
        idx = jnp.nonzero(stage == code, size=size, fill_value=B)[0]
        safe_idx = jnp.minimum(idx, B - 1)  # padding slots re-solve the last problem
        sub, sub_stage = solve(*(x[safe_idx] for x in args))
        sol = jax.tree_util.tree_map(lambda a, s: a.at[idx].set(s, mode="drop"), sol, sub)
        return sol, stage.at[idx].set(sub_stage, mode="drop")

    return lax.while_loop(lambda carry: jnp.any(carry[1] == code), body, (sol, stage))


def _batched_forward(P, q, G, h, A, b, y0_ineq, y0_eq, *, warm, max_iter, tol, eps, chunk):
    B = q.shape[0]
    staged = partial(_as.solve_active_set_staged, warm=warm, max_iter=max_iter, tol=tol,
                     eps=eps)
    args = (P, q, G, h, A, b, y0_ineq, y0_eq)

    # 1. fast path, chunk by chunk (float32 defers the QR of ill-conditioned faces)
    fast = jax.vmap(partial(staged, fallback=False, defer_qr=True))
    sol, stage = chunked(fast, args, chunk)

    # 2. those faces re-solved with the QR, on the lanes that need it only, starting from
    #    the fast path's own face (no second pivoting) and keeping its pivot count. float32:
    #    the ill-conditioned faces, in rounds of B/16 lanes (about 15 % of the paper family;
    #    inline, every chunk with one such lane paid for all of it); float64: the faces the
    #    fast path could not certify (about 0.5 %), a small buffer at a time
    if _as._low_precision(q.dtype):
        size = min(B, max(chunk, B // 16 // chunk * chunk))
    else:
        size = min(B, _FALLBACK_BUFFER)
    qr = jax.vmap(partial(staged, warm=True, fallback=False, face_only=True))

    def qr_round(P, q, G, h, A, b, y_ineq, y_eq, iterations):
        sub, sub_stage = chunked(qr, (P, q, G, h, A, b, y_ineq, y_eq), chunk)
        return sub._replace(iterations=iterations), sub_stage

    sol, stage = _in_rounds(qr_round, args[:6] + (sol.y_ineq, sol.y_eq, sol.iterations),
                            sol, stage, _as.NEEDS_QR, size)

    # 3. safeguarded path on the flagged lanes, a small buffer at a time
    full = jax.vmap(partial(staged, fallback=True))
    sol, _ = _in_rounds(full, args, sol, stage, _as.NEEDS_SAFEGUARD, min(B, _FALLBACK_BUFFER))
    return sol


@partial(jax.jit, static_argnames=("warm", "max_iter", "tol", "chunk"))
def _solve_batch(P, q, G, h, A, b, y0_ineq, y0_eq, *, warm, max_iter, tol, chunk):
    if not warm:
        y0_ineq = jnp.zeros(h.shape, q.dtype)
        y0_eq = jnp.zeros(b.shape, q.dtype)
    eps = _as.default_eps(q.dtype)
    forward = partial(_batched_forward, warm=warm, max_iter=max_iter, tol=tol, eps=eps,
                      chunk=chunk)
    return differentiable(forward, eps=eps, act_tol=0.0, batched=True)(
        P, q, G, h, A, b, y0_ineq, y0_eq)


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
    """``x`` as an array of ``dtype``: unchanged when it already is one (a JAX or NumPy array:
    the compiled solver takes both), else ``jnp.asarray(x, dtype)``. An eager conversion or
    transfer costs tens of microseconds, as much as a small batch's whole solve."""
    if isinstance(x, (jax.Array, jax.core.Tracer, np.ndarray)) and x.dtype == dtype:
        return x
    return jnp.asarray(x, dtype)


def _validate_batch(P, q, G, h, A, b):
    """Shapes (and, for concrete data, positivity of ``P``); one floating dtype. Absent
    ``A, b`` become empty NumPy arrays (no device dispatch)."""
    dtype = common_float_dtype(P, q, G, h, A, b)
    q = as_dtype(q, dtype)
    if q.ndim != 2:
        raise ValueError(f"q must have shape (B, n), got {q.shape}")
    B, n = q.shape
    if B == 0:
        raise ValueError("q must hold at least one problem (B >= 1), got B = 0")
    P = as_dtype(P, dtype)
    if P.shape not in ((B, n), (B, n, n)):
        raise ValueError(f"P must have shape ({B}, {n}) (diagonals) or ({B}, {n}, {n}), "
                         f"got {P.shape}")
    G = as_dtype(G, dtype)
    if G.ndim != 3 or G.shape[0] != B or G.shape[2] != n:
        raise ValueError(f"G must have shape ({B}, m, {n}), got {G.shape}")
    m = G.shape[1]
    h = as_dtype(h, dtype)
    if h.shape != (B, m):
        raise ValueError(f"h must have shape ({B}, {m}) to match G, got {h.shape}")
    if (A is None) != (b is None):
        raise ValueError("A and b must be given together")
    A = np.zeros((B, 0, n), dtype) if A is None else as_dtype(A, dtype)
    b = np.zeros((B, 0), dtype) if b is None else as_dtype(b, dtype)
    if A.ndim != 3 or A.shape[0] != B or A.shape[2] != n:
        raise ValueError(f"A must have shape ({B}, p, {n}), got {A.shape}")
    if b.shape != A.shape[:2]:
        raise ValueError(f"b must have shape {A.shape[:2]} to match A, got {b.shape}")
    if not isinstance(P, jax.core.Tracer):
        Pn = np.asarray(P)
        if Pn.ndim == 2:
            bad = np.isfinite(Pn) & (Pn <= 0)
            if bad.any():
                k = int(np.argwhere(bad)[0, 0])
                raise ValueError(f"P (diagonal Hessians) must be positive; problem {k} has "
                                 f"an entry {Pn[bad].min():.3g}")
        elif np.all(np.isfinite(Pn)):
            if np.any(np.linalg.eigvalsh(0.5 * (Pn + np.swapaxes(Pn, 1, 2))) <= 0):
                raise ValueError("P must be positive definite in every problem")
    return P, q, G, h, A, b


def solve_qp_batch(P, q, G, h, A=None, b=None, *, init: QPSolution | None = None,
                   max_iter: int | None = None, tol: float | None = None,
                   chunk: int = DEFAULT_CHUNK) -> QPSolution:
    """Solve ``B`` problems ``min 1/2 z'P z + q'z  s.t.  G z <= h, A z = b`` of one shape.

    Args:
        P: ``(B, n)`` positive diagonals or ``(B, n, n)`` positive definite.
        q: ``(B, n)``. G: ``(B, m, n)``. h: ``(B, m)``. A: optional ``(B, p, n)``,
            b: ``(B, p)``.
        init: batched :class:`QPSolution` to warm start from (``y_ineq (B, m)``,
            ``y_eq (B, p)``).
        max_iter: per-problem iteration cap (default ``3 (m + p) + 20``).
        tol: scaled KKT tolerance (default as :func:`prioqp_jax.solve_qp`).
        chunk: problems per chunk of the fast path (static; see the module docstring).

    Returns:
        :class:`QPSolution` with a leading batch axis on every field: the same solutions,
        statuses and (reverse-mode) gradients as ``jax.vmap(solve_qp)``. Works under
        ``jit`` (the program depends on ``B``, not on the data).

    Raises:
        ValueError: inconsistent shapes, an empty batch, or (concrete inputs) a
            non-positive Hessian; before anything is traced.
    """
    P, q, G, h, A, b = _validate_batch(P, q, G, h, A, b)
    B, m, p = q.shape[0], G.shape[1], A.shape[1]
    dtype = q.dtype
    warm = init is not None
    if warm:
        y0_ineq = as_dtype(init.y_ineq, dtype)
        y0_eq = as_dtype(init.y_eq, dtype)
        if y0_ineq.shape != (B, m) or y0_eq.shape != (B, p):
            raise ValueError(f"init must hold y_ineq ({B}, {m}) and y_eq ({B}, {p}); got "
                             f"{y0_ineq.shape} and {y0_eq.shape}")
        y0_ineq, y0_eq = lax.stop_gradient(y0_ineq), lax.stop_gradient(y0_eq)
    else:  # zeros made inside the compiled program (no eager dispatch)
        y0_ineq = y0_eq = None
    if int(chunk) < 1:
        raise ValueError(f"chunk must be a positive integer, got {chunk}")
    tol = _as.default_tol(dtype) if tol is None else float(tol)
    max_iter = _as.default_max_iter(m, p) if max_iter is None else int(max_iter)
    return _solve_batch(P, q, G, h, A, b, y0_ineq, y0_eq, warm=warm, max_iter=max_iter,
                        tol=tol, chunk=int(min(chunk, B)))
