"""Principal pivoting on the regularized dual, with bounds as bounds: the fast path.

The scaled problem (:mod:`prioqp_jax.qp.scaling`) is ``min 1/2 |z~|^2 + q~'z~`` s.t.
``C~ z~ <= d~`` (equality rows: ``=``) and ``lo <= z~ <= hi``. Its dual, with every bound
written as a row ``+-e_j``, is the linear complementarity problem (LCP)

    s = M w + c,   w >= 0,  s >= 0,  w's = 0,      M = H + eps I   (positive definite),

over the rows' and the bounds' multipliers (equality multipliers free).

A *principal pivot* on index ``k`` exchanges the roles of ``w_k`` and ``s_k`` in
``s = M w + c`` (Gauss-Jordan on the diagonal entry). After pivoting on a set ``a`` the
system reads ``[w_a; s_b] = T [s_a; w_b] + v``: the basic variables equal ``v`` when the
others are zero, so the basis solves the LCP when ``v >= 0``. Each iteration pivots on the
most negative value (a multiplier that must leave or a violated constraint that must enter);
after as many such pivots as there are indices it switches to the least index with a
negative value (Murty's rule, finite for P-matrices), because in floating point the first
rule can cycle on degenerate problems. A pivot on a row is a rank-one update of the
``k x k`` tableau ``T``:

    T' = T~ - u rho',   u = T[:, k] + e_k,   rho_j = T_kj / T_kk (j != k),  rho_k = -1 / T_kk,

with ``T~`` equal to ``T`` whose column ``k`` is replaced by ``-e_k`` (``T`` is a principal
pivot transform of a symmetric matrix, so its row ``k`` is its column ``k`` up to signs).

Bounds. The tableau holds the rows only. A bound ``z~_j <= hi_j`` is the row ``e_j`` with
dual coupling ``c_j = C~[:, j]`` to the rows and diagonal ``pi0 = 1 + eps``; bounds of
different variables are orthogonal, so pivoting one never changes another's coupling. A
pivot on it *fixes* the variable (``z~_j`` leaves the reduced problem): the rows' block
becomes the Schur complement ``M - c_j c_j' / pi0``, which in the current tableau's
coordinates is one rank-one update with

    r = (c_j on a)' T + (c_j off a),   u = -r on a, +r off a,
    piv = pi0 - r_a' c_ja,             T' = T - u r' / piv,   v' = v - s u rho0 / piv,

where ``rho0 = s (beta - zhat_j)`` is the bound's slack, ``s = +1`` for an upper bound and
``-1`` for a lower one, ``beta`` the bound and ``zhat = -(q~ + C~'w)`` the unconstrained
value of ``z~`` at the current row multipliers ``w``. Freeing the variable again (its
multiplier ``s (zhat_j - beta) / pi0`` went negative) is the same update with ``-pi0`` in
place of ``pi0``. Bound values are read from ``zhat`` (an ``n x k`` product per pivot), never
stored in the tableau: a problem with ``k`` rows and ``n`` bounded variables pivots on a
``k x k`` tableau instead of a ``(k + 2n) x (k + 2n)`` one.

The block ``T_aa`` of the final tableau is the regularized inverse of the face matrix (the
Gram matrix of the active rows over the free variables, plus ``eps I``), used by
:func:`tableau_polish` to remove the regularization error.

Warm start: the previous face's bounds are fixed by building the reduced matrix directly,
and its rows (with every equality row) are pivoted into the basis first, whatever their
sign; the usual rule then repairs any mistake.

The kernel is single-instance; batch it with ``jax.vmap``. Lanes that do not finish
(cycling is possible in floating point, iteration cap) or meet a pivot that roundoff made
the wrong sign report ``done = False``; the caller then falls back to another stage.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
from jax import lax

__all__ = ["PivotResult", "bound_values", "principal_pivoting", "reduced_dual",
           "scaled_kkt_error", "tableau_polish"]


class PivotResult(NamedTuple):
    """Outcome of :func:`principal_pivoting` for one problem with ``k`` rows, ``n`` variables.

    Attributes:
        w: ``(k,)`` row multipliers of the regularized LCP (inequality part ``>= 0``).
        basis: ``(k,)`` bool, the rows in the final basis (the face).
        fix_hi, fix_lo: ``(n,)`` bool, variables fixed at their upper / lower bound.
        T: ``(k, k)`` final tableau; ``T[a][:, a]`` is the regularized face inverse.
        iterations: ``int32`` pivots chosen by the rule (active-set changes; the pivots
            that factor a warm-start face are not counted).
        done: bool, a complementary basis was found with healthy pivots.
    """

    w: jax.Array
    basis: jax.Array
    fix_hi: jax.Array
    fix_lo: jax.Array
    T: jax.Array
    iterations: jax.Array
    done: jax.Array


class _State(NamedTuple):
    T: jax.Array
    v: jax.Array
    basis: jax.Array
    fix_hi: jax.Array
    fix_lo: jax.Array
    tried: jax.Array  # forced (warm-start / equality) pivots already made
    it: jax.Array  # pivots chosen by the rule (active-set changes)
    broken: jax.Array
    # the next pivot, chosen once per step (the loop condition and the body both need it)
    kk: jax.Array  # its index: a row (< k), an upper bound (k + j) or a lower one (k + n + j)
    act: jax.Array  # some pivot is due
    by_force: jax.Array  # it is a forced (warm-start / equality) pivot


def reduced_dual(c, C, qt, lo, hi, fix_hi, fix_lo, eps):
    """The rows' dual ``(H_F (k, k), c_F (k,))`` with the variables in ``fix_hi | fix_lo``
    fixed at their bound, built directly (a warm start's bounds): ``M_F = H_F + eps I`` is
    the regularized dual that pivoting on those bounds one by one gives.

    With ``c_j = C~[:, j]`` and ``pi0 = 1 + eps``, over the fixed ``j``:
    ``M_F = C~ C~' + eps I - sum_j c_j c_j' / pi0`` and
    ``c_F = c - sum_j c_j (q~_j + beta_j) / pi0``. ``H_F`` is one product,
    ``C~ diag(keep) C~'`` with ``keep_j = eps / pi0`` on fixed and 1 on free variables: the
    dual Hessian ``C~ C~'`` itself is not needed (a second ``k x k x n`` product, the
    largest cost of a warm face with many rows).
    """
    fixed = fix_hi | fix_lo
    pi0 = 1.0 + eps
    beta = jnp.where(fix_hi, hi, jnp.where(fix_lo, lo, 0.0))
    wt = jnp.where(fixed, 1.0 / pi0, 0.0)
    keep = jnp.where(fixed, eps / pi0, 1.0)  # 1 - wt, without its rounding
    return (C * keep[None, :]) @ C.T, c - (C * wt[None, :]) @ (qt + beta)


def bound_values(C, qt, lo, hi, w, fix_hi, fix_lo, pi0):
    """The pivoting rule's values of the bounds at row multipliers ``w``: ``(hi_val,
    lo_val)``, each ``(n,)``: the bound's slack for a free variable, its multiplier
    ``s (zhat_j - beta) / pi0`` for a fixed one (``+inf`` for an absent bound)."""
    zhat = -(qt + C.T @ w)
    z = jnp.where(fix_hi, hi, jnp.where(fix_lo, lo, zhat))
    hi_val = jnp.where(fix_hi, (zhat - hi) / pi0, hi - z)
    lo_val = jnp.where(fix_lo, (lo - zhat) / pi0, z - lo)
    return jnp.where(jnp.isnan(hi_val), jnp.inf, hi_val), jnp.where(jnp.isnan(lo_val),
                                                                     jnp.inf, lo_val)


def principal_pivoting(H, c, is_eq, W0, *, eps, tol, max_pivots, box=None,
                       fix0=None) -> PivotResult:
    """Solve the regularized dual LCP by principal pivoting (see module docstring).

    Args:
        H: ``(k, k)`` symmetric PSD dual Hessian of the rows (unit diagonal for nonzero
            rows; not read with ``box``, whose reduced dual is built from ``C``).
            c: ``(k,)`` dual linear term.
        is_eq: ``(k,)`` bool, free multipliers (equality rows).
        W0: ``(k,)`` bool, warm-start rows (pivoted in first).
        eps: proximal regularization, ``M = H + eps I``. tol: a basic variable below
            ``-tol`` is infeasible. max_pivots: static cap on rule pivots (forced pivots
            come on top, at most ``k``).
        box: ``None`` (no bounds), or ``(C (k, n), q~ (n,), lo (n,), hi (n,))`` of the
            scaled problem (static presence; ``+-inf`` entries are absent bounds).
        fix0: with ``box``, ``(fix_hi, fix_lo)`` bool ``(n,)`` warm-start bounds.
    """
    k = c.shape[0]
    dtype = c.dtype
    iota = jnp.arange(k)
    forced = is_eq | W0
    tiny = 0.1 * eps
    pi0 = 1.0 + eps
    if box is None:
        n = 0
        T0, v0 = H + eps * jnp.eye(k, dtype=dtype), c
        fh0 = fl0 = jnp.zeros((0,), bool)
    else:
        C, qt, lo, hi = box
        n = C.shape[1]
        fh0, fl0 = fix0 if fix0 is not None else (jnp.zeros((n,), bool),) * 2
        HF, v0 = reduced_dual(c, C, qt, lo, hi, fh0, fl0, eps)
        T0 = HF + eps * jnp.eye(k, dtype=dtype)
    K = k + 2 * n
    kiota = jnp.arange(K)

    def first(mask, size):  # least index where mask holds, size if none
        # (plain min reductions: XLA's argmin/argmax cost several times as much under vmap)
        return jnp.min(jnp.where(mask, kiota[:size], size), initial=size)

    def select(v, basis, fix_hi, fix_lo, tried, it):
        """``(kk, act, by_force)`` of the next pivot."""
        i_rem = first(forced & ~tried, k)
        any_rem = i_rem < k
        # A basic free multiplier never leaves the basis; its value has no sign constraint.
        cand = jnp.where(is_eq & basis, jnp.inf, v)
        if n:
            w = jnp.where(basis, v, 0.0)
            hv, lv = bound_values(C, qt, lo, hi, w, fix_hi, fix_lo, pi0)
            cand = jnp.concatenate([cand, hv, lv])
        i_inf = first(cand < -tol, K)
        # Most negative first (few pivots); after K rule pivots, Murty's least-index rule,
        # which cannot cycle on a P-matrix (rounding can make the first rule cycle). (The
        # clamp keeps the index in range when v holds a NaN; such a lane ends not done.)
        i_min = jnp.minimum(first(cand == jnp.min(cand, initial=jnp.inf), K), K - 1)
        kn = jnp.where(it < K, i_min, i_inf)
        kk = jnp.where(any_rem, i_rem, kn)
        return kk, any_rem | (i_inf < K), any_rem

    def cond(st: _State):
        # At most max_pivots rule pivots and k forced ones (each index once: ``tried``).
        return st.act & ~st.broken & (st.by_force | (st.it < max_pivots))

    def body(st: _State) -> _State:
        kg = jnp.clip(st.kk, 0, max(k - 1, 0))
        eb = iota == kg
        e = eb.astype(dtype)
        if k:
            # dynamic indexing (a gather under vmap) rather than one-hot contractions: XLA
            # gathers one column in a fraction of the time it takes to reduce the tableau
            col = st.T[:, kg]
            piv = col[kg]
            vk = st.v[kg]
            in_k = st.basis[kg]
            sgn = jnp.where(st.basis == in_k, 1.0, -1.0).astype(dtype)
            ok = jnp.isfinite(piv) & (piv > tiny)
            ip = 1.0 / jnp.where(ok, piv, 1.0)
            u = col + e
            rho = jnp.where(eb, -ip, sgn * col * ip)
            v = jnp.where(eb, -vk * ip, st.v - col * (vk * ip))
        else:  # bounds only: every pivot is a bound's
            u = rho = v = st.v
            ok = jnp.ones((), bool)
        basis, fix_hi, fix_lo = st.basis ^ eb, st.fix_hi, st.fix_lo
        replace = eb[None, :]
        if n:
            bound = st.kk >= k
            j = jnp.clip((st.kk - k) % n, 0, n - 1)
            upper = st.kk < k + n
            s = jnp.where(upper, 1.0, -1.0).astype(dtype)
            cj = C[:, j]
            a = st.basis
            r = jnp.where(a, cj, 0.0) @ st.T + jnp.where(a, 0.0, cj)
            ub_ = jnp.where(a, -r, r)
            fixing = jnp.where(upper, ~st.fix_hi[j], ~st.fix_lo[j])
            bpiv = jnp.where(fixing, pi0, -pi0) - jnp.sum(jnp.where(a, r * cj, 0.0))
            bok = jnp.isfinite(bpiv) & jnp.where(fixing, bpiv > tiny, bpiv < -tiny)
            ibp = 1.0 / jnp.where(bok, bpiv, 1.0)
            w = jnp.where(a, st.v, 0.0)
            zhat_j = -(qt[j] + cj @ w)
            beta = jnp.where(upper, hi[j], lo[j])
            rho0 = s * (beta - zhat_j)
            u = jnp.where(bound, ub_, u)
            rho = jnp.where(bound, r * ibp, rho)
            v = jnp.where(bound, st.v - s * ub_ * (rho0 * ibp), v)
            ok = jnp.where(bound, bok, ok)
            basis = jnp.where(bound, st.basis, basis)
            replace = replace & ~bound
            ej = jnp.arange(n) == j
            fix_hi = jnp.where(bound & upper, st.fix_hi ^ ej, st.fix_hi)
            fix_lo = jnp.where(bound & ~upper, st.fix_lo ^ ej, st.fix_lo)
        T = jnp.where(replace, -e[:, None], st.T) - u[:, None] * rho[None, :]
        it = st.it + (~st.by_force).astype(jnp.int32)
        tried = st.tried | (eb & forced & (st.kk < k))
        return _State(T, v, basis, fix_hi, fix_lo, tried, it, ~ok,
                      *select(v, basis, fix_hi, fix_lo, tried, it))

    basis0 = jnp.zeros((k,), bool)
    it0 = jnp.zeros((), jnp.int32)
    st0 = _State(T0, v0, basis0, fh0, fl0, basis0, it0, jnp.zeros((), bool),
                 *select(v0, basis0, fh0, fl0, basis0, it0))
    st = lax.while_loop(cond, body, st0)
    done = ~st.act & ~st.broken & jnp.all(jnp.isfinite(st.v))
    w = jnp.where(st.basis, st.v, 0.0)
    w = jnp.where(is_eq, w, jnp.maximum(w, 0.0))
    return PivotResult(w=w, basis=st.basis, fix_hi=st.fix_hi, fix_lo=st.fix_lo, T=st.T,
                       iterations=st.it, done=done)


def scaled_kkt_error(s, w, is_eq):
    """``max(primal infeasibility, |s_i| on positive multipliers, negative multipliers)``
    of the rows, in scaled units.

    Args:
        s: ``(k,)`` slacks ``d~ - C~ z~``. w: ``(k,)`` multipliers. is_eq: ``(k,)`` bool
            (equality rows: ``|s_i|`` counts as infeasibility, ``w_i`` is free).
            Stationarity is not measured: every caller builds ``z~`` from ``w``.
    """
    err = jnp.max(jnp.where(is_eq, jnp.abs(s), jnp.maximum(-s, 0.0)), initial=0.0)
    err = jnp.maximum(err, jnp.max(jnp.where(~is_eq & (w > 0), jnp.abs(s), 0.0),
                                   initial=0.0))
    return jnp.maximum(err, jnp.max(jnp.where(is_eq, 0.0, -w), initial=0.0))


class FacePoint(NamedTuple):
    """A point of the scaled problem with its multipliers (what a stage hands on).

    Attributes:
        zt: ``(n,)`` scaled primal point.
        w: ``(k,)`` row multipliers (inequality part ``>= 0``).
        mu_hi, mu_lo: ``(n,)`` bound multipliers (``>= 0``; 0 without bounds).
        err: scaled KKT error (:func:`box_kkt_error`).
    """

    zt: jax.Array
    w: jax.Array
    mu_hi: jax.Array
    mu_lo: jax.Array
    err: jax.Array


def box_point(C, d, qt, lo, hi, is_eq, w, fix_hi, fix_lo) -> FacePoint:
    """The point of row multipliers ``w`` with the variables in ``fix_hi | fix_lo`` at their
    bounds, its bound multipliers and its scaled KKT error (rows as
    :func:`scaled_kkt_error`; free variables' bound violations; negative bound multipliers).
    """
    zhat = -(qt + C.T @ w)
    zt = jnp.where(fix_hi, hi, jnp.where(fix_lo, lo, zhat))
    mu_hi = jnp.where(fix_hi, zhat - hi, 0.0)
    mu_lo = jnp.where(fix_lo, lo - zhat, 0.0)
    err = box_kkt_error(d - C @ zt, zt, w, lo, hi, is_eq, ~(fix_hi | fix_lo), mu_hi, mu_lo)
    return FacePoint(zt, w, jnp.maximum(mu_hi, 0.0), jnp.maximum(mu_lo, 0.0), err)


def box_kkt_error(s, zt, w, lo, hi, is_eq, free, mu_hi, mu_lo):
    """:func:`scaled_kkt_error` of the rows (slacks ``s``), the free variables' bound
    violations and the negative bound multipliers (``mu_hi, mu_lo (n,)``, signed)."""
    err = scaled_kkt_error(s, w, is_eq)
    viol = jnp.where(free, jnp.maximum(jnp.maximum(zt - hi, lo - zt), 0.0), 0.0)
    err = jnp.maximum(err, jnp.max(viol, initial=0.0))
    return jnp.maximum(err, jnp.max(jnp.maximum(-mu_hi, -mu_lo), initial=0.0))


def _better(new: FacePoint, old: FacePoint) -> FacePoint:
    """The point with the smaller scaled KKT error."""
    take = new.err < old.err
    return jax.tree_util.tree_map(lambda a, b: jnp.where(take, a, b), new, old)


def tableau_polish(C, qt, dt, is_eq, pr: PivotResult, steps: int = 1, box=None) -> FacePoint:
    """Primal refinement on the final face with the tableau's regularized face inverse.

    With ``a`` the basis and ``R = T_aa``, each step recomputes the slack from ``z~`` itself,
    ``s = d~ - C~ z~``, and corrects ``w_a <- w_a - R s_a``, ``z~ <- -(q~ + C~'w)`` on the
    free variables (fixed ones stay at their bounds): iterative refinement towards the
    unregularized face solution, at the accuracy of the rows themselves rather than of the
    Gram matrix. A step is kept only if it lowers the scaled KKT error (on a singular face
    ``R`` has entries ~1/eps and amplifies rounding).

    Args:
        C: ``(k, n)`` scaled rows. qt: ``(n,)``. dt: ``(k,)`` scaled right-hand sides.
        is_eq: ``(k,)`` bool. pr: the pivoting result. steps: refinement steps (static).
        box: ``None`` or ``(lo, hi)`` scaled bounds ``(n,)``.
    """
    n = qt.shape[0]
    if box is None:
        lo = jnp.full((n,), -jnp.inf, qt.dtype)
        hi = jnp.full((n,), jnp.inf, qt.dtype)
        fix_hi = fix_lo = jnp.zeros((n,), bool)
    else:
        lo, hi = box
        fix_hi, fix_lo = pr.fix_hi, pr.fix_lo
    af = pr.basis.astype(C.dtype)
    R = pr.T * af[:, None] * af[None, :]
    best = box_point(C, dt, qt, lo, hi, is_eq, pr.w, fix_hi, fix_lo)
    w = pr.w
    for _ in range(steps):
        s = dt - C @ best.zt
        w = w - R @ (s * af)
        new = box_point(C, dt, qt, lo, hi, is_eq, w, fix_hi, fix_lo)
        best = _better(new, best)
        w = best.w
    w = jnp.where(is_eq, best.w, jnp.maximum(best.w, 0.0))
    return best._replace(w=w)
