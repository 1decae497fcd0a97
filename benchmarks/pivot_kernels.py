"""Pivot-kernel variants: five versions of the principal-pivoting loop, side by side.

Each variant makes exactly the same pivots as :func:`prioqp_jax.qp.pivot.principal_pivoting`
(checked bit for bit before timing), organized differently for XLA's CPU backend:

* ``one_hot``: the library kernel up to the sixth session: the pivot's column, value,
  ``v_kk`` and side by one-hot contractions, the choice by ``argmin``/``argmax`` (the
  library now gathers them by dynamic indexing and chooses by plain min reductions);

The other four are a record of what did *not* pay off (benchmarks/README_qp.md):

* ``carried``: the pivot selection as one variadic reduction that also returns the pivot's
  value, diagonal entry and side, carried in the loop state (fewer reductions per pivot);
* ``batch_explicit``: the chunk's loop written over an explicit batch axis instead of as a
  vmapped ``while_loop`` (8 kernels per pivot instead of ~25);
* ``batch_last``: batch-last layout ``(k, k, chunk)`` with the reductions over the k rows
  unrolled into elementwise operations across lanes;
* ``augmented``: the per-index state as extra rows of the tableau, so that one reduction
  extracts the pivot column with the pivot, ``v_kk`` and its side, and the selection as two
  plain reductions (about 7 kernels per pivot).

Run: ``python benchmarks/pivot_kernels.py --out results/benchmarks`` (one process, float64,
the paper family's scaled dual Hessians, B = 32,768, chunks of 32, 64 and 128); writes
``pivot_kernels.json`` with microseconds per QP and the ratio to the library kernel.
"""

from __future__ import annotations

import argparse
import json
import os
import time
from typing import NamedTuple

import jax

jax.config.update("jax_enable_x64", True)

import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402
from jax import lax  # noqa: E402

from prioqp_jax.qp import active_set as _as  # noqa: E402
from prioqp_jax.qp import pivot as _pivot  # noqa: E402
from prioqp_jax.qp.pivot import PivotResult  # noqa: E402
from prioqp_jax.qp.problems import controller_family  # noqa: E402


def _selection_key(v, basis, tried, forced, is_eq, rule_due, tol, big):
    """The library's pivot rule as one key per index, shared by the variants: forced
    (warm-start / equality) pivots first (``-inf``, least index wins the tie), then the most
    negative infeasible entry, or after ``k`` rule pivots (``rule_due`` False) the least
    infeasible index (all ``-big``); ``+inf`` where nothing is due. Arguments broadcast
    (per lane, ``(C, k)`` or ``(k, C)``)."""
    cand = jnp.where(is_eq & basis, jnp.inf, v)
    rule = jnp.where(rule_due, jnp.maximum(cand, -big), -big)
    return jnp.where(forced & ~tried, -jnp.inf, jnp.where(cand < -tol, rule, jnp.inf))


class _S2(NamedTuple):
    T: jax.Array
    v: jax.Array
    diag: jax.Array
    basis: jax.Array
    tried: jax.Array
    it: jax.Array
    total: jax.Array
    broken: jax.Array
    kk: jax.Array
    key: jax.Array   # selection key of kk: -inf forced, +inf nothing due
    vk: jax.Array
    pk: jax.Array
    ink: jax.Array

def _pick2(key, *vals):
    """(min key, its first index, vals at that index): one variadic reduction."""
    k = key.shape[0]
    iota = lax.iota(jnp.int32, k)
    def comb(a, b):
        ka, ia = a[0], a[1]
        kb, ib = b[0], b[1]
        take_b = (kb < ka) | ((kb == ka) & (ib < ia))
        return tuple(jnp.where(take_b, y, x) for x, y in zip(a, b, strict=True))
    init = (jnp.array(jnp.inf, key.dtype), jnp.array(k, jnp.int32)) + tuple(
        jnp.zeros((), x.dtype) for x in vals)
    return lax.reduce((key, iota) + vals, init, comb, (0,))

def _prologue(H, c, is_eq, W0, eps):
    """What the single-lane variants share: ``k``, dtype, index vector, regularized
    tableau, forced indices, the healthy-pivot floor."""
    k = H.shape[0]
    return (k, c.dtype, jnp.arange(k), H + eps * jnp.eye(k, dtype=c.dtype), is_eq | W0,
            0.1 * eps)


def principal_pivoting2(H, c, is_eq, W0, *, eps, tol, max_pivots):
    """Variant ``carried``: one variadic selection reduction, pivot data in the state."""
    k, dtype, iota, T0, forced, tiny = _prologue(H, c, is_eq, W0, eps)
    big = jnp.finfo(dtype).max

    def select(v, diag, basis, tried, it):
        key = _selection_key(v, basis, tried, forced, is_eq, it < k, tol, big)
        kmin, kk, vk, pk, ink = _pick2(key, v, diag, basis)
        return kk, kmin, vk, pk, ink

    def cond(st):
        by_force = st.key == -jnp.inf
        return ((st.key < jnp.inf) & ~st.broken & (by_force | (st.it < max_pivots))
                & (st.total < max_pivots + k))

    def body(st):
        eb = iota == st.kk
        e = eb.astype(dtype)
        col = jnp.sum(st.T * e[None, :], axis=1)
        piv = st.pk
        ok = jnp.isfinite(piv) & (piv > tiny)
        ip = 1.0 / jnp.where(ok, piv, 1.0)
        sgn = jnp.where(st.basis == st.ink, 1.0, -1.0).astype(dtype)
        u = col + e
        rho = jnp.where(eb, -ip, sgn * col * ip)
        T = jnp.where(eb[None, :], -e[:, None], st.T) - u[:, None] * rho[None, :]
        diag = jnp.where(eb, -1.0, st.diag) - u * rho
        v = jnp.where(eb, -st.vk * ip, st.v - col * (st.vk * ip))
        basis = st.basis ^ eb
        tried = st.tried | (eb & forced)
        by_force = st.key == -jnp.inf
        it = st.it + (~by_force).astype(jnp.int32)
        return _S2(T, v, diag, basis, tried, it, st.total + 1, ~ok,
                  *select(v, diag, basis, tried, it))

    basis0 = jnp.zeros((k,), bool)
    it0 = jnp.zeros((), jnp.int32)
    d0 = jnp.diagonal(T0)
    st0 = _S2(T0, c, d0, basis0, basis0, it0, it0, jnp.zeros((), bool),
             *select(c, d0, basis0, basis0, it0))
    st = lax.while_loop(cond, body, st0)
    done = ~(st.key < jnp.inf) & ~st.broken & jnp.all(jnp.isfinite(st.v))
    w = jnp.where(st.basis, st.v, 0.0)
    w = jnp.where(is_eq, w, jnp.maximum(w, 0.0))
    return PivotResult(w=w, basis=st.basis, T=st.T, iterations=st.it, done=done)


def principal_pivoting_onehot(H, c, is_eq, W0, *, eps, tol, max_pivots):
    """Variant ``one_hot``: the library kernel before the sixth session (on the library's
    loop state and rank-one update; its former total-pivot counter changed no pivot): the
    pivot's column, value, ``v_kk`` and side by one-hot contractions, ``argmin``/``argmax``."""
    k, dtype, iota, T0, forced, tiny = _prologue(H, c, is_eq, W0, eps)
    State = _pivot._State

    def select(v, basis, tried, it):
        rem = forced & ~tried
        any_rem = jnp.any(rem)
        cand = jnp.where(is_eq & basis, jnp.inf, v)
        infeasible = cand < -tol
        kn = jnp.where(it < k, jnp.argmin(cand), jnp.argmax(infeasible))
        kk = jnp.where(any_rem, jnp.argmax(rem), kn)
        return kk, any_rem | jnp.any(infeasible), any_rem

    def cond(st):
        return st.act & ~st.broken & (st.by_force | (st.it < max_pivots))

    def body(st):
        eb = iota == st.kk
        e = eb.astype(dtype)
        col = jnp.sum(st.T * e[None, :], axis=1)
        T, v, basis, tried, it, broken = _pivot._pivot_step(
            st, col, jnp.sum(col * e), jnp.sum(st.v * e), jnp.any(st.basis & eb), forced, tiny)
        return State(T, v, basis, tried, it, broken, *select(v, basis, tried, it))

    b0 = jnp.zeros((k,), bool)
    z0 = jnp.zeros((), jnp.int32)
    return _pivot._pivot_result(lax.while_loop(cond, body, State(
        T0, c, b0, b0, z0, jnp.zeros((), bool), *select(c, b0, b0, z0))), is_eq)


class _S3(NamedTuple):
    T: jax.Array      # (C, k, k)
    V: jax.Array      # (C, 4, k) rows: v, diag, basis (0/1), tried (0/1)
    S: jax.Array      # (C, 8): it, total, broken, kk, key, vk, pk, ink

def _pick3(key, vals):
    """key (C,k), vals (C, r, k) -> (min key (C,), index (C,) f, vals at index (C, r))."""
    C, k = key.shape
    iota = jnp.broadcast_to(lax.iota(key.dtype, k), key.shape)
    def comb(a, b):
        take_b = (b[0] < a[0]) | ((b[0] == a[0]) & (b[1] < a[1]))
        return tuple(jnp.where(take_b, y, x) for x, y in zip(a, b, strict=True))
    ops = (key, iota) + tuple(vals[:, r] for r in range(vals.shape[1]))
    init = ((jnp.array(jnp.inf, key.dtype), jnp.array(k, key.dtype))
            + (jnp.zeros((), key.dtype),) * vals.shape[1])
    out = lax.reduce(ops, init, comb, (1,))
    return out[0], out[1], jnp.stack(out[2:], axis=1)

def principal_pivoting_batch(H, c, is_eq, W0, *, eps, tol, max_pivots):
    """Variant ``batch_explicit``: H (C,k,k), c (C,k), is_eq (k,), W0 (C,k) bool."""
    C, k = c.shape
    dtype = c.dtype
    iota = jnp.arange(k, dtype=dtype)
    T0 = H + eps * jnp.eye(k, dtype=dtype)
    forced = (is_eq[None, :] | W0)
    tiny = 0.1 * eps
    big = jnp.finfo(dtype).max
    eqf = is_eq[None, :]

    def select(v, diag, basis, tried, it):
        key = _selection_key(v, basis, tried, forced, eqf, it[:, None] < k, tol, big)
        kmin, kk, picked = _pick3(key, jnp.stack([v, diag, basis.astype(dtype)], axis=1))
        return kmin, kk, picked

    def cond(st):
        it, total, broken, kk, key = (st.S[:, i] for i in range(5))
        by_force = key == -jnp.inf
        act = ((key < jnp.inf) & (broken == 0) & (by_force | (it < max_pivots))
               & (total < max_pivots + k))
        return jnp.any(act)

    def body(st):
        it, total, broken, kk, key, vk, pk, ink = (st.S[:, i] for i in range(8))
        v, diag, basis, tried = st.V[:, 0], st.V[:, 1], st.V[:, 2] > 0, st.V[:, 3] > 0
        by_force = key == -jnp.inf
        act = ((key < jnp.inf) & (broken == 0) & (by_force | (it < max_pivots))
               & (total < max_pivots + k))
        eb = (iota[None, :] == kk[:, None]) & act[:, None]   # inactive lanes: no pivot
        e = eb.astype(dtype)
        col = jnp.sum(st.T * e[:, None, :], axis=2)
        ok = jnp.isfinite(pk) & (pk > tiny)
        ip = 1.0 / jnp.where(ok, pk, 1.0)
        ipa = jnp.where(act, ip, 0.0)
        sgn = jnp.where(basis == (ink > 0)[:, None], 1.0, -1.0).astype(dtype)
        u = col + e
        rho = jnp.where(eb, -ipa[:, None], sgn * col * ipa[:, None])
        T = jnp.where(eb[:, None, :], -e[:, :, None], st.T) - u[:, :, None] * rho[:, None, :]
        diag = jnp.where(eb, -1.0, diag) - u * rho
        v = jnp.where(eb, -vk[:, None] * ipa[:, None], v - col * (vk * ipa)[:, None])
        basis = basis ^ eb
        tried = tried | (eb & forced)
        it = it + (act & ~by_force).astype(dtype)
        total = total + act.astype(dtype)
        broken = jnp.where(act, (~ok).astype(dtype), broken)
        kmin, kk, picked = select(v, diag, basis, tried, it)
        V = jnp.stack([v, diag, basis.astype(dtype), tried.astype(dtype)], axis=1)
        S = jnp.concatenate([jnp.stack([it, total, broken, kk, kmin], axis=1), picked], axis=1)
        return _S3(T, V, S)

    zeros = jnp.zeros((C,), dtype)
    d0 = jnp.diagonal(T0, axis1=1, axis2=2)
    b0 = jnp.zeros((C, k), bool)
    kmin, kk, picked = select(c, d0, b0, b0, zeros)
    st0 = _S3(T0, jnp.stack([c, d0, b0.astype(dtype), b0.astype(dtype)], axis=1),
             jnp.concatenate([jnp.stack([zeros, zeros, zeros, kk, kmin], axis=1), picked], axis=1))
    st = lax.while_loop(cond, body, st0)
    v, basis = st.V[:, 0], st.V[:, 2] > 0
    key, broken = st.S[:, 4], st.S[:, 2]
    done = ~(key < jnp.inf) & (broken == 0) & jnp.all(jnp.isfinite(v), axis=1)
    w = jnp.where(basis, v, 0.0)
    w = jnp.where(eqf, w, jnp.maximum(w, 0.0))
    return PivotResult(w=w, basis=basis, T=st.T, iterations=st.S[:, 0].astype(jnp.int32), done=done)


class _S4(NamedTuple):
    T: jax.Array      # (k, k, C)
    v: jax.Array      # (k, C)
    diag: jax.Array   # (k, C)
    basis: jax.Array  # (k, C) bool
    tried: jax.Array  # (k, C) bool
    it: jax.Array     # (C,) int32
    total: jax.Array  # (C,)
    broken: jax.Array # (C,) bool
    kk: jax.Array     # (C,) int32
    key: jax.Array    # (C,)
    vk: jax.Array
    pk: jax.Array
    ink: jax.Array    # (C,) bool

def _pick4(key, v, diag, basis):
    """Unrolled first-argmin over the k rows of (k, C) arrays: elementwise over lanes."""
    k = key.shape[0]
    bk, bi, bv, bd, bb = key[0], jnp.zeros(key.shape[1:], jnp.int32), v[0], diag[0], basis[0]
    for i in range(1, k):
        t = key[i] < bk
        bk = jnp.where(t, key[i], bk)
        bi = jnp.where(t, i, bi)
        bv = jnp.where(t, v[i], bv)
        bd = jnp.where(t, diag[i], bd)
        bb = jnp.where(t, basis[i], bb)
    return bi, bk, bv, bd, bb

def principal_pivoting_bl(H, c, is_eq, W0, *, eps, tol, max_pivots):
    """Variant ``batch_last``: H (k,k,C), c (k,C), is_eq (k,), W0 (k,C)."""
    k, C = c.shape
    dtype = c.dtype
    iota = jnp.arange(k, dtype=jnp.int32)[:, None]
    T0 = H + eps * jnp.eye(k, dtype=dtype)[:, :, None]
    eqc = is_eq[:, None]
    forced = eqc | W0
    tiny = 0.1 * eps
    big = jnp.finfo(dtype).max

    def select(v, diag, basis, tried, it):
        key = _selection_key(v, basis, tried, forced, eqc, it[None, :] < k, tol, big)
        return _pick4(key, v, diag, basis)

    def active(st):
        by_force = st.key == -jnp.inf
        return ((st.key < jnp.inf) & ~st.broken & (by_force | (st.it < max_pivots))
                & (st.total < max_pivots + k))

    def body(st):
        act = active(st)
        by_force = st.key == -jnp.inf
        eb = (iota == st.kk[None, :]) & act[None, :]
        e = eb.astype(dtype)
        col = st.T[:, 0, :] * e[0][None, :]
        for j in range(1, k):
            col = col + st.T[:, j, :] * e[j][None, :]
        ok = jnp.isfinite(st.pk) & (st.pk > tiny)
        ip = jnp.where(act, 1.0 / jnp.where(ok, st.pk, 1.0), 0.0)
        sgn = jnp.where(st.basis == st.ink[None, :], 1.0, -1.0).astype(dtype)
        u = col + e
        rho = jnp.where(eb, -ip[None, :], sgn * col * ip[None, :])
        T = jnp.where(eb[None, :, :], -e[:, None, :], st.T) - u[:, None, :] * rho[None, :, :]
        diag = jnp.where(eb, -1.0, st.diag) - u * rho
        v = jnp.where(eb, -(st.vk * ip)[None, :], st.v - col * (st.vk * ip)[None, :])
        basis = st.basis ^ eb
        tried = st.tried | (eb & forced)
        it = st.it + (act & ~by_force).astype(jnp.int32)
        total = st.total + act.astype(jnp.int32)
        broken = st.broken | (act & ~ok)
        return _S4(T, v, diag, basis, tried, it, total, broken, *select(v, diag, basis, tried, it))

    zc = jnp.zeros((C,), jnp.int32)
    d0 = jnp.stack([T0[i, i] for i in range(k)])
    b0 = jnp.zeros((k, C), bool)
    st0 = _S4(T0, c, d0, b0, b0, zc, zc, jnp.zeros((C,), bool), *select(c, d0, b0, b0, zc))
    st = lax.while_loop(lambda st: jnp.any(active(st)), body, st0)
    done = ~(st.key < jnp.inf) & ~st.broken & jnp.all(jnp.isfinite(st.v), axis=0)
    w = jnp.where(st.basis, st.v, 0.0)
    w = jnp.where(eqc, w, jnp.maximum(w, 0.0))
    return PivotResult(w=w, basis=st.basis, T=st.T, iterations=st.it, done=done)


class _S5(NamedTuple):
    A: jax.Array      # (C, k + 4, k): the tableau's k rows, then diag, v, basis, tried
    cnt: jax.Array    # (C, 3) int32: it, total, broken
    kk: jax.Array     # (C,) next pivot (k: none this step)
    due: jax.Array    # (C,) a pivot is due, caps ignored


def principal_pivoting_aug(H, c, is_eq, W0, *, eps, tol, max_pivots):
    """Variant ``augmented``: H (C,k,k), c (C,k), is_eq (k,), W0 (C,k) bool.

    The per-index state (diagonal, v, basis, tried) rides as four extra rows of the
    tableau, so one reduction extracts column ``kk`` of the tableau and, in the same pass,
    the pivot, ``v_kk`` and its side; the selection is two plain reductions (min key, then
    its least index) instead of a variadic one. About 7 kernels per pivot instead of ~15.
    """
    C, k = c.shape
    dtype = c.dtype
    iota = jnp.arange(k, dtype=jnp.int32)
    T0 = H + eps * jnp.eye(k, dtype=dtype)
    eqf = jnp.broadcast_to(is_eq, (C, k))
    forced = eqf | W0
    tiny = 0.1 * eps
    big = jnp.finfo(dtype).max
    DI, V, BA, TR = k, k + 1, k + 2, k + 3

    def select(A, cnt):
        it, total, broken = cnt[:, 0], cnt[:, 1], cnt[:, 2] > 0
        key = _selection_key(A[:, V], A[:, BA] > 0, A[:, TR] > 0, forced, eqf,
                             (it < k)[:, None], tol, big)
        kmin = jnp.min(key, axis=1)
        kk = jnp.min(jnp.where(key == kmin[:, None], iota, k), axis=1)
        by_force = kmin == -jnp.inf
        act = (kmin < jnp.inf) & ~broken & (by_force | (it < max_pivots)) & (
            total < max_pivots + k)
        return jnp.where(act, kk, k), kmin < jnp.inf

    def body(st):
        A, cnt = st.A, st.cnt
        eb = iota == st.kk[:, None]  # all False on lanes without a pivot
        lane = st.kk < k
        e = eb.astype(dtype)
        x = jnp.sum(A * e[:, None, :], axis=2)  # column kk of every row of A
        col, piv, vk, ink = x[:, :k], x[:, DI], x[:, V], x[:, BA] > 0
        ok = jnp.isfinite(piv) & (piv > tiny)
        ipa = jnp.where(ok & lane, 1.0 / jnp.where(ok, piv, 1.0), 0.0)
        basis, tried = A[:, BA] > 0, A[:, TR] > 0
        sgn = jnp.where(basis == ink[:, None], 1.0, -1.0).astype(dtype)
        rho = jnp.where(eb, -ipa[:, None], sgn * col * ipa[:, None])
        u = col + e
        T = jnp.where(eb[:, None, :], -e[:, :, None], A[:, :k]) - u[:, :, None] * rho[:, None, :]
        diag = jnp.where(eb, -1.0, A[:, DI]) - u * rho
        a = (vk * ipa)[:, None]
        v = jnp.where(eb, -a, A[:, V] - col * a)
        meta = jnp.stack([diag, v, jnp.where(eb, 1.0 - A[:, BA], A[:, BA]),
                          jnp.where(eb & forced, 1.0, A[:, TR])], axis=1)
        by_force = jnp.any(eb & forced & ~tried, axis=1)
        cnt = cnt + jnp.stack([lane & ~by_force, lane, lane & ~ok & (cnt[:, 2] == 0)],
                              axis=1).astype(jnp.int32)
        A = jnp.concatenate([T, meta], axis=1)
        return _S5(A, cnt, *select(A, cnt))

    z = jnp.zeros((C, k), dtype)
    A0 = jnp.concatenate([T0, jnp.stack([jnp.diagonal(T0, axis1=1, axis2=2), c, z, z],
                                        axis=1)], axis=1)
    cnt0 = jnp.zeros((C, 3), jnp.int32)
    st = lax.while_loop(lambda st: jnp.any(st.kk < k), body, _S5(A0, cnt0, *select(A0, cnt0)))
    v, basis = st.A[:, V], st.A[:, BA] > 0
    done = ~st.due & (st.cnt[:, 2] == 0) & jnp.all(jnp.isfinite(v), axis=1)
    w = jnp.where(basis, v, 0.0)
    w = jnp.where(eqf, w, jnp.maximum(w, 0.0))
    return PivotResult(w=w, basis=basis, T=st.A[:, :k], iterations=st.cnt[:, 0], done=done)


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", default="results/benchmarks/")
    ap.add_argument("--batch", type=int, default=32768)
    args = ap.parse_args()
    os.makedirs(args.out, exist_ok=True)
    B = args.batch
    fam = controller_family(np.random.default_rng(0), B, 6, 4, repeat=0)
    P, q, G, h = [jnp.asarray(x) for x in fam[:4]]
    m = G.shape[1]
    is_eq = jnp.zeros((m,), bool)
    tol, eps = _as.default_tol(jnp.float64), _as.default_eps(jnp.float64)
    sq = jax.jit(jax.vmap(lambda P, q, G, h: _as._scale(jnp.sqrt(P), q, G, h, is_eq)))(
        P, q, G, h)
    kw = dict(eps=eps, tol=tol, max_pivots=_as.default_max_iter(m, 0) // 2)

    def per_lane(fn):
        def run(H, c):
            return fn(H, c, is_eq, jnp.zeros((m,), bool), **kw)
        return jax.vmap(run)

    def explicit(H, c):
        return principal_pivoting_batch(H, c, is_eq, jnp.zeros(c.shape, bool), **kw)

    def batch_last(H, c):
        pr = principal_pivoting_bl(jnp.transpose(H, (1, 2, 0)), c.T, is_eq,
                                   jnp.zeros(c.T.shape, bool), **kw)
        return PivotResult(pr.w.T, pr.basis.T, jnp.transpose(pr.T, (2, 0, 1)),
                           pr.iterations, pr.done)

    def augmented(H, c):
        return principal_pivoting_aug(H, c, is_eq, jnp.zeros(c.shape, bool), **kw)

    variants = {"library": per_lane(_pivot.principal_pivoting),
                "one_hot": per_lane(principal_pivoting_onehot),
                "carried": per_lane(principal_pivoting2),
                "batch_explicit": explicit, "batch_last": batch_last, "augmented": augmented}

    def chunked(fn, chunk):
        @jax.jit
        def g(H, c):
            out = lax.map(lambda a: fn(*a), (H.reshape((B // chunk, chunk, m, m)),
                                             c.reshape((B // chunk, chunk, m))))
            return jax.tree_util.tree_map(lambda x: x.reshape((B,) + x.shape[2:]), out)
        return g

    res = dict(batch=B, n=int(q.shape[1]), m=int(m), devices=[str(d) for d in jax.devices()],
               load_avg=os.getloadavg(), results={})
    for chunk in (32, 64, 128):
        fns = {k: chunked(v, chunk) for k, v in variants.items()}
        ref = fns["library"](sq.H, sq.c)
        for name, f in fns.items():  # answers first: the same pivots, bit for bit
            out = f(sq.H, sq.c)
            same = all(bool(jnp.all(a == b)) for a, b in zip(out, ref, strict=True))
            if not same:
                raise SystemExit(f"{name} (chunk {chunk}) differs from the library kernel")
        times = {k: [] for k in fns}
        for _ in range(5):  # interleaved, so that machine noise hits all variants alike
            for name, f in fns.items():
                t = time.perf_counter()
                jax.block_until_ready(f(sq.H, sq.c))
                times[name].append(time.perf_counter() - t)
        base = min(times["library"])
        for name, ts in times.items():
            r = dict(chunk=chunk, us_per_qp=min(ts) / B * 1e6, ratio_to_library=min(ts) / base)
            res["results"].setdefault(name, []).append(r)
            print(f"chunk {chunk:4d} {name:15s} {r['us_per_qp']:.3f} us/QP  "
                  f"x{r['ratio_to_library']:.2f} of the library kernel")
    with open(os.path.join(args.out, "pivot_kernels.json"), "w") as f:
        json.dump(res, f, indent=1)
    print("wrote", os.path.join(args.out, "pivot_kernels.json"))


if __name__ == "__main__":
    main()
