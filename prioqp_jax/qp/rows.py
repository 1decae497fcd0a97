"""The scaled problem with its bounds written as rows: what the rare stages work on.

The fast path (:mod:`prioqp_jax.qp.pivot`) and the QR face solve
(:func:`prioqp_jax.qp.face.box_face_solve`) keep bounds as bounds. The safeguarded dual
active-set loop (:mod:`prioqp_jax.qp.safeguard`) and the infeasibility certificate work on
rows only: every finite bound becomes the row ``e_j' z~ <= hi_j`` or
``-e_j' z~ <= -lo_j`` (absent bounds are zero padding rows). Their multipliers are the
bound multipliers.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp

from prioqp_jax.qp.scaling import ScaledQP


class RowQP(NamedTuple):
    """``min 1/2 |z~|^2 + q~'z~  s.t.  C z~ <= d`` (equality rows ``=``), ``K`` rows.

    Attributes:
        C: ``(K, n)`` rows (the problem's rows, then upper bounds, then lower bounds).
        d: ``(K,)`` right-hand sides.
        qt: ``(n,)``.
        is_eq: ``(K,)`` bool.
        H: ``(K, K)`` dual Hessian ``C C'``.
        c: ``(K,)`` dual linear term ``d + C q~``.
    """

    C: jax.Array
    d: jax.Array
    qt: jax.Array
    is_eq: jax.Array
    H: jax.Array
    c: jax.Array


def row_view(sq: ScaledQP, box: bool) -> RowQP:
    """The rows of ``sq``, with its bounds as rows when ``box`` (static)."""
    if not box:
        return RowQP(sq.C, sq.d, sq.qt, sq.is_eq, sq.H, sq.c)
    n = sq.qt.shape[0]
    eye = jnp.eye(n, dtype=sq.C.dtype)
    has_hi, has_lo = sq.hi < jnp.inf, sq.lo > -jnp.inf
    B = jnp.concatenate([jnp.where(has_hi[:, None], eye, 0.0),
                         jnp.where(has_lo[:, None], -eye, 0.0)])
    db = jnp.concatenate([jnp.where(has_hi, sq.hi, 1.0), jnp.where(has_lo, -sq.lo, 1.0)])
    CB = sq.C @ B.T  # (k, 2n): the rows' coupling to the bound rows
    H = jnp.block([[sq.H, CB], [CB.T, B @ B.T]])
    C = jnp.concatenate([sq.C, B])
    d = jnp.concatenate([sq.d, db])
    is_eq = jnp.concatenate([sq.is_eq, jnp.zeros((2 * n,), bool)])
    return RowQP(C, d, sq.qt, is_eq, H, d + C @ sq.qt)


def split_multipliers(w, k: int, n: int, box: bool):
    """``(w_rows (k,), mu_hi (n,), mu_lo (n,))`` of a row-form multiplier vector."""
    if not box:
        return w, jnp.zeros((n,), w.dtype), jnp.zeros((n,), w.dtype)
    return w[:k], w[k:k + n], w[k + n:]


def join_multipliers(w, mu_hi, mu_lo, box: bool):
    """The row-form multiplier vector of rows ``w`` and bounds ``mu_hi``, ``mu_lo``."""
    return jnp.concatenate([w, mu_hi, mu_lo]) if box else w
