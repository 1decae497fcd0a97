"""Small dense linear algebra written for ``vmap``.

Everything here is written for one problem and loops over columns with ``lax.fori_loop``
(the program size stays linear in the dimension): on the solver's typical faces (a few
rows) a loop of fused vector operations is as fast as a batched LAPACK call, or faster.
The loops cost ``k^3`` and copy a column per step, so from ``LAPACK_CHOLESKY_MIN`` rows on
the Cholesky factor, and from ``LAPACK_SOLVE_MIN`` rows its triangular solves, are
batched LAPACK calls instead (``benchmarks/linalg_kernels.py``, batches of 256 and 4,096:
at 24 rows LAPACK's factor is 1.4-9.6x faster than the loop, at 80 rows 5-16x; its
solves 1.1-1.9x at 48 rows; below those sizes the loop is as fast or faster on 256).

In a process with several CPU devices the loops are used at every size: two devices'
programs running at once in batched LAPACK calls can deadlock in XLA's CPU runtime (both
kernels wait for the shared intra-op thread pool; seen with the closed-loop benchmark's
6 robots and 16 tasks, 2 forced host devices, jax 0.10.2;
``--xla_cpu_multi_thread_eigen=false`` does not prevent it). The safeguarded stage's QR
and a dense Hessian's factorization in :mod:`prioqp_jax.qp.scaling` remain LAPACK calls.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
from jax import lax

#: Rows from which :func:`cholesky` is LAPACK's (``jnp.linalg.cholesky``).
LAPACK_CHOLESKY_MIN = 24
#: Rows from which :func:`cho_solve` is LAPACK's (two triangular solves).
LAPACK_SOLVE_MIN = 48


def lapack_allowed() -> bool:
    """False in a process with several CPU devices (see the module docstring), where the
    loops stand in for LAPACK at every size. Read when a program is traced."""
    return not (jax.default_backend() == "cpu" and jax.local_device_count() > 1)


def cholesky(M: jax.Array) -> jax.Array:
    """Lower Cholesky factor of a small SPD matrix ``M (k, k)``: :func:`cholesky_loop`, or
    LAPACK's from ``LAPACK_CHOLESKY_MIN`` rows (unless :func:`lapack_allowed` says no). A
    matrix that is not positive definite gives NaN entries."""
    if M.shape[-1] >= LAPACK_CHOLESKY_MIN and lapack_allowed():
        return cholesky_lapack(M)
    return cholesky_loop(M)


def cho_solve(L: jax.Array, r: jax.Array) -> jax.Array:
    """Solve ``L L' x = r`` for ``L (k, k)`` lower triangular, ``r (k,)``:
    :func:`cho_solve_loop`, or LAPACK's from ``LAPACK_SOLVE_MIN`` rows (unless
    :func:`lapack_allowed` says no)."""
    if L.shape[-1] >= LAPACK_SOLVE_MIN and lapack_allowed():
        return cho_solve_lapack(L, r)
    return cho_solve_loop(L, r)


def cholesky_lapack(M: jax.Array) -> jax.Array:
    """LAPACK's lower Cholesky factor of ``M (k, k)``, from its lower triangle (as
    :func:`cholesky_loop` reads it)."""
    return jnp.linalg.cholesky(M, symmetrize_input=False)


def cho_solve_lapack(L: jax.Array, r: jax.Array) -> jax.Array:
    """Solve ``L L' x = r`` by LAPACK's two triangular solves."""
    return jax.scipy.linalg.cho_solve((L, True), r)


def cholesky_loop(M: jax.Array) -> jax.Array:
    """Lower Cholesky factor of ``M (k, k)``, left-looking: one matrix-vector product per
    column."""
    k = M.shape[-1]
    rows = jnp.arange(k)

    def step(j, L):
        col = M[:, j] - L @ L[j, :]  # columns >= j of L are still zero
        piv = jnp.sqrt(col[j])
        return L.at[:, j].set(jnp.where(rows >= j, col / piv, 0.0))

    return lax.fori_loop(0, k, step, jnp.zeros_like(M))


def cho_solve_loop(L: jax.Array, r: jax.Array) -> jax.Array:
    """Solve ``L L' x = r`` by a forward and a backward substitution loop."""
    k = L.shape[-1]

    def fwd(i, u):  # L u = r; entries >= i of u are still zero
        return u.at[i].set((r[i] - L[i, :] @ u) / L[i, i])

    u = lax.fori_loop(0, k, fwd, jnp.zeros_like(r))

    def bwd(t, x):  # L' x = u, i = k-1..0; entries <= i of x are still zero
        i = k - 1 - t
        return x.at[i].set((u[i] - L[:, i] @ x) / L[i, i])

    return lax.fori_loop(0, k, bwd, jnp.zeros_like(r))


def masked_face_matrix(H: jax.Array, face: jax.Array, eps) -> jax.Array:
    """``H_ff + eps I`` on the face ``f`` (bool ``(k,)``), the identity elsewhere: an SPD
    ``(k, k)`` matrix whose factor solves the face system with zeros off the face."""
    k = H.shape[-1]
    diag = jnp.eye(k, dtype=bool)
    both = face[:, None] & face[None, :]
    return jnp.where(both, H, 0.0) + jnp.where(diag, jnp.where(face, eps, 1.0)[:, None], 0.0)


class FaceQR(NamedTuple):
    """QR ``C_a = R Q`` of face rows (see :func:`face_qr`).

    Attributes:
        Q: ``(k, n)`` orthonormal rows (zero on rows not taken).
        R: ``(k, k)``; ``R[i, j]`` is the coefficient of ``Q[j]`` in ``C[i]`` (j taken
            before i).
        taken: ``(k,)`` bool, the row is on the face and independent of the rows before it.
    """

    Q: jax.Array
    R: jax.Array
    taken: jax.Array


def face_qr(C: jax.Array, a: jax.Array, dependent_threshold: float) -> FaceQR:
    """Gram-Schmidt QR of the face rows ``C[a]`` (``C (k, n)``, ``a (k,)`` bool), in index
    order.

    Classical Gram-Schmidt with one reorthogonalization (as accurate as Householder here).
    A row whose component orthogonal to the earlier taken rows is at most
    ``dependent_threshold`` of its norm is not taken (its multiplier will be 0). The loop
    visits the face rows only (in index order), not all ``k``: a face is often a small part
    of the rows.
    """
    k, n = C.shape
    dtype = C.dtype
    order = jnp.nonzero(a, size=k, fill_value=0)[0]  # the face rows, in index order
    count = jnp.sum(a.astype(jnp.int32))

    def gram_schmidt(t, st):
        Q, R, taken = st
        i = order[t]
        ci = C[i]
        coef = Q @ ci
        v = ci - Q.T @ coef
        c2 = Q @ v
        v = v - Q.T @ c2
        coef = coef + c2
        nrm = jnp.sqrt(jnp.sum(v * v))
        ok = a[i] & (nrm > dependent_threshold * jnp.sqrt(jnp.sum(ci * ci)))
        Q = Q.at[i].set(jnp.where(ok, v / jnp.where(ok, nrm, 1.0), 0.0))
        R = R.at[i].set(jnp.where(a[i], coef, 0.0)).at[i, i].set(jnp.where(ok, nrm, 0.0))
        return Q, R, taken.at[i].set(ok)

    init = (jnp.zeros((k, n), dtype), jnp.zeros((k, k), dtype), jnp.zeros((k,), bool))
    return FaceQR(*lax.fori_loop(0, count, gram_schmidt, init))


def face_forward(f: FaceQR, r: jax.Array) -> jax.Array:
    """``alpha`` with ``R alpha = r`` on the taken rows (0 elsewhere)."""
    piv = jnp.where(f.taken, jnp.diagonal(f.R), 1.0)

    def step(i, al):  # R[i] only holds coefficients of rows before i
        return al.at[i].set(jnp.where(f.taken[i], (r[i] - f.R[i] @ al) / piv[i], 0.0))

    return lax.fori_loop(0, r.shape[0], step, jnp.zeros_like(r))


def face_backward(f: FaceQR, r: jax.Array) -> jax.Array:
    """``w`` with ``R' w = r`` on the taken rows (0 elsewhere)."""
    k = r.shape[0]
    piv = jnp.where(f.taken, jnp.diagonal(f.R), 1.0)

    def step(t, w):  # rows after j are already done
        j = k - 1 - t
        return w.at[j].set(jnp.where(f.taken[j], (r[j] - f.R[:, j] @ w) / piv[j], 0.0))

    return lax.fori_loop(0, k, step, jnp.zeros_like(r))


def robust_row_norms(C: jax.Array) -> tuple[jax.Array, jax.Array]:
    """Euclidean norms of the rows of ``C (k, n)`` without overflow or underflow, and a
    flag for rows that are exactly zero. Returns ``(norms (k,), zero (k,))``; a zero row
    gets norm 1.

    The plain sum of squares first; rows whose sum under- or overflowed (norms beyond
    ~1e+-150 in float64, 1e+-18 in float32) are recomputed after dividing by their
    largest entry."""
    ss = jnp.sum(C * C, axis=-1)
    amax = jnp.max(jnp.abs(C), axis=-1, initial=0.0)
    tiny = jnp.finfo(C.dtype).tiny
    suspect = (amax > 0) & ~((ss > tiny / jnp.finfo(C.dtype).eps) & (ss < jnp.finfo(C.dtype).max))

    def careful():
        safe = jnp.where(amax == 0, 1.0, amax)
        scaled = C / safe[..., None]
        return jnp.where(amax == 0, 0.0, safe * jnp.sqrt(jnp.sum(scaled * scaled, axis=-1)))

    from prioqp_jax.qp.batching import run_if

    r = jnp.where(suspect, run_if(jnp.any(suspect), careful, jnp.sqrt(ss)), jnp.sqrt(ss))
    zero = amax == 0
    return jnp.where(zero, 1.0, r), zero
