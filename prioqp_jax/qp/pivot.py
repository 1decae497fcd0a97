"""Principal pivoting on the regularized dual: the fast path of the active-set solver.

The scaled dual of :mod:`prioqp_jax.qp.active_set` is the bound-constrained QP
``min_w 1/2 w'Hw + c'w`` (``w_i >= 0`` for inequality rows, free for equalities), i.e. the
linear complementarity problem (LCP)

    s = M w + c,    w >= 0,  s >= 0,  w's = 0,        M = H + eps I   (positive definite).

A *principal pivot* on index ``k`` exchanges the roles of ``w_k`` and ``s_k`` in the linear
system ``s = M w + c`` (Gauss-Jordan on the diagonal entry ``M_kk``). After pivoting on a set
``a`` the system reads ``[w_a; s_b] = T [s_a; w_b] + v``: the *basic* variables equal ``v``
when the others are zero, so the basis ``a`` solves the LCP when ``v >= 0``. Each iteration
pivots on the most negative entry of ``v`` (a multiplier that must leave the face or a
violated constraint that must enter it); after ``k`` such pivots it switches to the least
index with a negative entry (Murty's rule, finite for P-matrices), because in floating point
the first rule can cycle on degenerate problems. For positive definite ``M`` every
principal pivot is well defined (``T_kk >= min(eps, 1/|M|) > 0``), and the iteration is an
active-set method whose steps are rank-one updates of the ``k x k`` tableau ``T``:

    T' = T~ - u rho',   u = T[:, k] + e_k,   rho_j = T_kj / T_kk (j != k),  rho_k = -1 / T_kk,

with ``T~`` equal to ``T`` whose column ``k`` is replaced by ``-e_k``. ``T`` is a principal
pivot transform of a symmetric matrix, so its row ``k`` is its column ``k`` up to signs
(``T_kj = T_jk`` when ``j`` and ``k`` are on the same side of the basis, ``-T_jk`` otherwise):
one column extraction per step. Compared with re-factorizing the face matrix at every
active-set change (what :func:`prioqp_jax.qp.active_set.dual_active_set` does), a step is
``O(k^2)`` elementwise work with no sequential dependency, which is what makes the method
fast under ``vmap`` on a CPU.

The block ``T_aa = (H_aa + eps I)^{-1}`` of the final tableau is the regularized inverse of
the face matrix, used by :func:`tableau_polish` to remove the regularization error.

Warm start: the indices of a previous active set (and every equality row) are pivoted into
the basis first, whatever the sign of ``v``; the usual rule then repairs any mistake. When
the previous active set is still optimal, no further pivot is needed.

The kernel is single-instance (``H (k, k)``); batch it with ``jax.vmap``. Lanes that do not
finish (cycling is possible in floating point, iteration cap) or meet a pivot that roundoff
made non-positive report ``done = False``; the caller then falls back to the safeguarded
method.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
from jax import lax

__all__ = ["PivotResult", "principal_pivoting", "scaled_kkt_error", "tableau_polish"]


class PivotResult(NamedTuple):
    """Outcome of :func:`principal_pivoting` for one problem with ``k`` dual variables.

    Attributes:
        w: ``(k,)`` dual solution of the regularized LCP (inequality part ``>= 0``).
        basis: ``(k,)`` bool, the final basis ``a`` (the face of free multipliers).
        T: ``(k, k)`` final tableau; ``T[a][:, a] = (H_aa + eps I)^{-1}``.
        iterations: ``int32`` pivots chosen by the rule (active-set changes; the pivots
            that factor a warm-start face are not counted).
        done: bool, a complementary basis was found with healthy pivots.
    """

    w: jax.Array
    basis: jax.Array
    T: jax.Array
    iterations: jax.Array
    done: jax.Array


class _State(NamedTuple):
    T: jax.Array
    v: jax.Array
    basis: jax.Array
    tried: jax.Array  # forced (warm-start / equality) pivots already made
    it: jax.Array  # pivots chosen by the rule (active-set changes)
    broken: jax.Array
    # the next pivot, chosen once per step (the loop condition and the body both need it)
    kk: jax.Array  # its index
    act: jax.Array  # some pivot is due
    by_force: jax.Array  # it is a forced (warm-start / equality) pivot


def principal_pivoting(H, c, is_eq, W0, *, eps, tol, max_pivots) -> PivotResult:
    """Solve the regularized dual LCP by principal pivoting (see module docstring).

    Args:
        H: ``(k, k)`` symmetric PSD dual Hessian (unit diagonal for nonzero rows).
        c: ``(k,)`` dual linear term.
        is_eq: ``(k,)`` bool, free multipliers (equality rows).
        W0: ``(k,)`` bool, warm-start face (pivoted in first).
        eps: proximal regularization, ``M = H + eps I``. tol: a basic variable below
            ``-tol`` is infeasible. max_pivots: static cap on rule pivots (forced pivots
            come on top, at most ``k``).
    """
    k = H.shape[0]
    dtype = c.dtype
    iota = jnp.arange(k)
    T0 = H + eps * jnp.eye(k, dtype=dtype)
    forced = is_eq | W0
    tiny = 0.1 * eps

    def select(v, basis, tried, it):
        """``(kk, act, by_force)`` of the next pivot."""
        # Every choice is a least index found by plain min reductions: XLA's argmin/argmax
        # (variadic value-index reductions) cost several times as much under vmap.
        def first(mask):  # least index where mask holds, k if none
            return jnp.min(jnp.where(mask, iota, k))

        i_rem = first(forced & ~tried)
        any_rem = i_rem < k
        # A basic free multiplier never leaves the basis; its value has no sign constraint.
        cand = jnp.where(is_eq & basis, jnp.inf, v)
        i_inf = first(cand < -tol)
        # Most negative first (few pivots); after k rule pivots, Murty's least-index rule,
        # which cannot cycle on a P-matrix (rounding can make the first rule cycle). (The
        # clamp keeps the index in range when v holds a NaN; such a lane ends not done.)
        i_min = jnp.minimum(first(cand == jnp.min(cand)), k - 1)
        kn = jnp.where(it < k, i_min, i_inf)
        kk = jnp.where(any_rem, i_rem, kn)
        return kk, any_rem | (i_inf < k), any_rem

    def cond(st: _State):
        # At most max_pivots rule pivots and k forced ones (each index once: ``tried``).
        return st.act & ~st.broken & (st.by_force | (st.it < max_pivots))

    def body(st: _State) -> _State:
        # dynamic indexing (a gather under vmap) rather than one-hot contractions: XLA
        # gathers one column in a fraction of the time it takes to reduce the whole tableau
        col = st.T[:, st.kk]
        T, v, basis, tried, it, broken = _pivot_step(st, col, col[st.kk], st.v[st.kk],
                                                     st.basis[st.kk], forced, tiny)
        return _State(T, v, basis, tried, it, broken, *select(v, basis, tried, it))

    basis0 = jnp.zeros((k,), bool)
    it0 = jnp.zeros((), jnp.int32)
    st0 = _State(T0, c, basis0, basis0, it0, jnp.zeros((), bool),
                 *select(c, basis0, basis0, it0))
    return _pivot_result(lax.while_loop(cond, body, st0), is_eq)


def _pivot_step(st: _State, col, piv, vk, in_k, forced, tiny):
    """The principal pivot on ``st.kk`` as a rank-one update (module docstring), given the
    pivot's tableau column ``col (k,)``, value ``piv``, ``vk = v[kk]`` and side ``in_k``
    (``kk`` in the basis). Returns ``(T, v, basis, tried, it, broken)`` of the next state;
    ``broken`` flags a pivot that roundoff made non-positive (or non-finite)."""
    k = col.shape[0]
    dtype = col.dtype
    eb = jnp.arange(k) == st.kk
    e = eb.astype(dtype)
    sgn = jnp.where(st.basis == in_k, 1.0, -1.0).astype(dtype)
    ok = jnp.isfinite(piv) & (piv > tiny)
    ip = 1.0 / jnp.where(ok, piv, 1.0)
    u = col + e
    rho = jnp.where(eb, -ip, sgn * col * ip)
    T = jnp.where(eb[None, :], -e[:, None], st.T) - u[:, None] * rho[None, :]
    v = jnp.where(eb, -vk * ip, st.v - col * (vk * ip))
    it = st.it + (~st.by_force).astype(jnp.int32)
    return T, v, st.basis ^ eb, st.tried | (eb & forced), it, ~ok


def _pivot_result(st: _State, is_eq) -> PivotResult:
    """The :class:`PivotResult` of the loop's final state."""
    done = ~st.act & ~st.broken & jnp.all(jnp.isfinite(st.v))
    w = jnp.where(st.basis, st.v, 0.0)
    w = jnp.where(is_eq, w, jnp.maximum(w, 0.0))
    return PivotResult(w=w, basis=st.basis, T=st.T, iterations=st.it, done=done)


def scaled_kkt_error(s, w, is_eq):
    """``max(primal infeasibility, |s_i| on positive multipliers, negative multipliers)``
    in scaled units.

    Args:
        s: ``(k,)`` slacks ``d~ - C~ z~``. w: ``(k,)`` multipliers. is_eq: ``(k,)`` bool
            (equality rows: ``|s_i|`` counts as infeasibility, ``w_i`` is free).
            Stationarity is not measured: every caller builds ``z~ = -(q~ + C~'w)``.
    """
    err = jnp.max(jnp.where(is_eq, jnp.abs(s), jnp.maximum(-s, 0.0)), initial=0.0)
    err = jnp.maximum(err, jnp.max(jnp.where(~is_eq & (w > 0), jnp.abs(s), 0.0),
                                   initial=0.0))
    return jnp.maximum(err, jnp.max(jnp.where(is_eq, 0.0, -w), initial=0.0))


def tableau_polish(C, qt, dt, is_eq, pr: PivotResult, steps: int = 1):
    """Primal refinement on the final face with the tableau's regularized face inverse.

    With ``a`` the basis and ``R = T_aa = (H_aa + eps I)^{-1}``, each step recomputes the
    slack from ``z~`` itself, ``s = d~ - C~ z~``, and corrects ``w_a <- w_a - R s_a``,
    ``z~ <- -(q~ + C~'w)``: iterative refinement towards the unregularized face solution,
    at the accuracy of the rows themselves rather than of the Gram matrix ``H``.

    Args:
        C: ``(k, n)`` scaled rows. qt: ``(n,)``. dt: ``(k,)`` scaled right-hand sides.
        is_eq: ``(k,)`` bool. pr: the pivoting result. steps: refinement steps (static).

    Returns:
        ``(z~, w, err)``: scaled primal point, multipliers, and the scaled KKT error
        ``max(primal infeasibility, |s_i| on positive multipliers, negative multipliers)``.
    """
    af = pr.basis.astype(C.dtype)
    R = pr.T * af[:, None] * af[None, :]

    def kkt_error(zt, w):
        s = dt - C @ zt
        return scaled_kkt_error(s, w, is_eq), s

    w = pr.w
    zt = -(qt + C.T @ w)
    err, s = kkt_error(zt, w)
    for _ in range(steps):
        dw = -(R @ (s * af))
        zt_n = zt - C.T @ dw
        w_n = w + dw
        err_n, s_n = kkt_error(zt_n, w_n)
        # On a singular face (dependent active rows) R has entries ~1/eps and amplifies
        # rounding in s: keep the better of the two points.
        better = err_n < err
        zt = jnp.where(better, zt_n, zt)
        w = jnp.where(better, w_n, w)
        s = jnp.where(better, s_n, s)
        err = jnp.minimum(err, err_n)
    w = jnp.where(is_eq, w, jnp.maximum(w, 0.0))
    return zt, w, err
