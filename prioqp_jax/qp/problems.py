"""Random QP families for tests and benchmarks (plain NumPy; nothing here is traced).

``controller_family`` draws problems with the structure of a prioritized CLF-QP without any
robotics: variables ``z = [u (2N), delta (M)]``, diagonal Hessian ``2 [1..1, kappa..kappa]``,
``q = 0``; ``M`` "task" rows ``[a_i', -e_i'] z <= b_i``; "priority" rows
``delta_i - l delta_j <= 0`` from a random ordered partition of the tasks into levels
(all-pairs form: every task above every task of every lower level, which makes rows linearly
dependent; or chain form, consecutive levels only; optionally with repeated pairs), padded
with all-zero rows to a fixed count; optionally ``4N`` box rows ``+-u_k <= vmax``.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np


class QPBatch(NamedTuple):
    """A batch of problems of one shape. ``P (B, n)`` (diagonal) or ``(B, n, n)``,
    ``q (B, n)``, ``G (B, m, n)``, ``h (B, m)``, ``A (B, p, n)``, ``b (B, p)``."""

    P: np.ndarray
    q: np.ndarray
    G: np.ndarray
    h: np.ndarray
    A: np.ndarray
    b: np.ndarray


def priority_rows(levels, l, M, form="all_pairs", repeat=0, rng=None):
    """Rows ``delta_i - l delta_j <= 0`` (as ``(r, M)`` arrays) for an ordered partition."""
    pairs = []
    for a, upper in enumerate(levels):
        lower_levels = levels[a + 1:] if form == "all_pairs" else levels[a + 1:a + 2]
        for lower in lower_levels:
            for i in upper:
                for j in lower:
                    pairs.append((i, j))
    if repeat and pairs:
        extra = rng.integers(0, len(pairs), size=repeat)
        pairs += [pairs[e] for e in extra]
    rows = np.zeros((len(pairs), M))
    for r, (i, j) in enumerate(pairs):
        rows[r, i] = 1.0
        rows[r, j] = -l
    return rows


def max_priority_rows(M: int, repeat: int = 0) -> int:
    """Upper bound on the number of all-pairs priority rows for ``M`` tasks (+ repeats)."""
    return M * (M - 1) // 2 + repeat


def random_levels(rng, M):
    perm = rng.permutation(M)
    nlev = rng.integers(1, M + 1)
    cuts = np.sort(rng.choice(np.arange(1, M), size=nlev - 1, replace=False)) if nlev > 1 else []
    return [list(g) for g in np.split(perm, cuts)]


def controller_family(rng, batch, N, M, *, speed_limits=False, repeat=2, pad_to=None,
                      l_range=(1e-6, 0.5), kappa_range=(1e-2, 1e4), form=None):
    """Draw ``batch`` controller-like QPs of one shape (see module docstring).

    Args:
        rng: ``np.random.Generator``. batch: number of problems. N: robots (2N inputs).
        M: tasks. speed_limits: add ``4N`` rows ``+-u_k <= vmax``. repeat: repeated
            priority pairs per problem. pad_to: number of priority rows after zero padding
            (default ``max_priority_rows(M, repeat)``).
        form: ``"all_pairs"``, ``"chain"`` or None (each problem picks one at random).
    """
    nu = 2 * N
    n = nu + M
    R = max_priority_rows(M, repeat) if pad_to is None else pad_to
    m = M + R + (2 * nu if speed_limits else 0)
    P = np.empty((batch, n))
    G = np.zeros((batch, m, n))
    h = np.zeros((batch, m))
    for k in range(batch):
        kappa = np.exp(rng.uniform(np.log(kappa_range[0]), np.log(kappa_range[1])))
        l = np.exp(rng.uniform(np.log(l_range[0]), np.log(l_range[1])))
        P[k, :nu] = 2.0
        P[k, nu:] = 2.0 * kappa
        # Task rows: L_f1 J_i / lambda_i, often touching a few robots only, of varied scale.
        a = rng.normal(size=(M, nu)) * np.exp(rng.normal(size=(M, 1)))
        mask = rng.random((M, N)) < 0.6
        mask[np.arange(M), rng.integers(0, N, M)] = True
        a *= np.repeat(mask, 2, axis=1)
        G[k, :M, :nu] = a
        G[k, :M, nu:] = -np.eye(M)
        h[k, :M] = -np.abs(rng.normal(size=M)) * np.exp(rng.normal(size=M)) * (
            rng.random(M) < 0.9) + 0.1 * rng.normal(size=M) * (rng.random(M) < 0.2)
        f = form or ("all_pairs" if rng.random() < 0.6 else "chain")
        rows = priority_rows(random_levels(rng, M), l, M, form=f, repeat=repeat, rng=rng)
        rows = rows[:R]
        G[k, M:M + len(rows), nu:] = rows  # rest stays zero: padding (0 <= 0)
        if speed_limits:
            vmax = np.exp(rng.uniform(np.log(0.05), np.log(5.0)))
            G[k, M + R:M + R + nu, :nu] = np.eye(nu)
            G[k, M + R + nu:, :nu] = -np.eye(nu)
            h[k, M + R:] = vmax
    q = np.zeros((batch, n))
    return QPBatch(P, q, G, h, np.zeros((batch, 0, n)), np.zeros((batch, 0)))


def dense_family(rng, batch, n, m, p=0, *, diagonal=False, feasible=True):
    """General dense QPs: random SPD ``P`` (or diagonal), rows around a feasible point."""
    if diagonal:
        P = np.exp(rng.uniform(-2, 2, size=(batch, n)))
    else:
        X = rng.normal(size=(batch, n, n))
        P = X @ np.swapaxes(X, 1, 2) / n + 0.1 * np.eye(n)
    q = rng.normal(size=(batch, n))
    G = rng.normal(size=(batch, m, n))
    A = rng.normal(size=(batch, p, n))
    if feasible:
        z0 = rng.normal(size=(batch, n))
        h = np.einsum("bmn,bn->bm", G, z0) + np.abs(rng.normal(size=(batch, m))) * (
            rng.random((batch, m)) < 0.5)
        b = np.einsum("bpn,bn->bp", A, z0)
    else:
        h = rng.normal(size=(batch, m))
        b = rng.normal(size=(batch, p))
    return QPBatch(P, q, G, h, A, b)


def reference_solve(P, q, G, h, A=None, b=None, solver="daqp"):
    """Solve one problem with DAQP (default) or quadprog in float64. Returns ``(z, ok)``."""
    H = np.diag(P) if P.ndim == 1 else P
    H = np.ascontiguousarray(H, dtype=np.float64)
    p = 0 if A is None else A.shape[0]
    if solver == "daqp":
        import daqp

        if p:
            Ab = np.ascontiguousarray(np.vstack([A, G]), dtype=np.float64)
            bu = np.concatenate([b, h]).astype(np.float64)
            bl = np.concatenate([b, np.full(h.shape, -1e30)]).astype(np.float64)
            sense = np.concatenate([np.full(p, 5), np.zeros(len(h))]).astype(np.int32)
            x, _, flag, _ = daqp.solve(H, q.astype(np.float64), Ab, bu, bl, sense,
                                       primal_tol=1e-12)
        else:
            x, _, flag, _ = daqp.solve(H, q.astype(np.float64),
                                       np.ascontiguousarray(G, dtype=np.float64),
                                       h.astype(np.float64), primal_tol=1e-12)
        return np.asarray(x), flag in (1, 2)
    import quadprog

    keep = np.any(G != 0, axis=1)  # quadprog rejects all-zero rows (0 <= h is trivially true)
    Cq = -G[keep].T
    bq = -h[keep]
    if p:
        Cq = np.hstack([A.T, Cq])
        bq = np.concatenate([b, bq])
    try:
        x = quadprog.solve_qp(H, -q.astype(np.float64), np.ascontiguousarray(Cq), bq, meq=p)[0]
    except ValueError:
        return np.full(q.shape, np.nan), False
    return x, True


def relative_error(z, x):
    """``|z - x|_inf / max(1, |x|_inf)`` along the last axis (the error metric of the tests and
    the benchmarks: relative to the solution's scale, absolute below 1)."""
    z, x = np.asarray(z, np.float64), np.asarray(x, np.float64)
    return np.abs(z - x).max(axis=-1) / np.maximum(1.0, np.abs(x).max(axis=-1))


def float32_sensitivity(P, q, G, h, x=None):
    """How far the exact solution of one problem moves when one datum is perturbed at
    float32's unit roundoff ``u = 2^-24``, normwise per row (a backward-stable float32 solver
    returns the exact solution of a problem that near).

    Deterministic: every datum in turn, by ``+-`` its allowance, solved in float64 with DAQP
    (:func:`reference_solve`): each entry of a nonzero row ``G_i`` (zeros included) by
    ``u |G_i|_2``, ``h_i`` by ``u max(|h_i|, |G_i|_2)``, ``P_j`` by ``u P_j``, ``q_j`` by
    ``u |q|_inf`` (all-zero padding rows are no constraints and stay zero). One datum at a
    time, because on the priority rows (coefficients ~l) the effects of simultaneous random
    perturbations largely cancel: the largest single move is the sharper lower bound.

    Args:
        P: ``(n,)`` diagonal Hessian. q: ``(n,)``. G: ``(m, n)``. h: ``(m,)``.
        x: the unperturbed reference solution (solved here if None).

    Returns:
        The largest :func:`relative_error` of a perturbed solution to ``x``: a lower bound
        on the worst case over the normwise ball (``2 (m n + m + 2 n)`` solves; perturbed
        problems DAQP does not solve are skipped).
    """
    u = 2.0 ** -24
    P, q, G, h = (np.asarray(a, np.float64) for a in (P, q, G, h))
    if x is None:
        x, _ = reference_solve(P, q, G, h)
    rn = np.linalg.norm(G, axis=1)
    data = dict(P=P, q=q, G=G, h=h)
    allowance = dict(P=u * np.abs(P), q=np.full(q.shape, u * np.abs(q).max(initial=0.0)),
                     G=u * np.broadcast_to(rn[:, None], G.shape),
                     h=u * np.maximum(np.abs(h), rn) * (rn > 0))
    worst = 0.0
    for name, a in allowance.items():
        for idx in zip(*np.nonzero(a), strict=True):
            for sign in (1.0, -1.0):
                d = dict(data)
                d[name] = data[name].copy()
                d[name][idx] += sign * a[idx]
                xp, ok = reference_solve(d["P"], d["q"], d["G"], d["h"])
                if ok:
                    worst = max(worst, float(relative_error(xp, x)))
    return worst


def _objective_ld(P, q, z):
    L = np.longdouble
    z = z.astype(L)
    Pz = P.astype(L) * z if P.ndim == 1 else P.astype(L) @ z
    return 0.5 * np.sum(z * Pz) + np.sum(q.astype(L) * z)


def _violation_ld(G, h, A, b, z):
    L = np.longdouble
    z = z.astype(L)
    v = np.max(G.astype(L) @ z - h.astype(L), initial=0.0)
    if A is not None and A.shape[0]:
        v = max(v, np.max(np.abs(A.astype(L) @ z - b.astype(L))))
    return float(v)


def compare_to_reference(batch: QPBatch, z, status=None, *, tol=1e-8, solver="daqp"):
    """Compare solutions ``z (B, n)`` with DAQP/quadprog (fallback) problem by problem.

    A problem *agrees* when ``|z - z_ref|_inf <= tol * max(1, |z_ref|_inf)``. On
    ill-conditioned problems (tiny ``l`` with dependent rows) the references themselves are
    only accurate to ~1e-8 (a reference point that violates the constraints by more than
    1e-9 is replaced by the other solver's when that one is more feasible); a disagreement
    is *certified* when, in extended precision, our
    ``z`` is at least as feasible (violation <= 1e-12 scale) and its objective is not larger
    than the reference's (then ours is the better point of the two).

    Returns a dict: n, agree, certified, disagree, ref_failed, flagged (reference solved it
    but our status is not SOLVED), max_err (over agreeing and
    certified problems), worst (index of the largest error), errs (array, NaN where the
    reference failed).
    """
    z = np.asarray(z, dtype=np.float64)
    B = z.shape[0]
    errs = np.full(B, np.nan)
    agree = cert = dis = failed = flagged = 0
    bad = []
    other = "quadprog" if solver == "daqp" else "daqp"
    for k in range(B):
        A = batch.A[k] if batch.A.shape[1] else None
        b = batch.b[k] if batch.A.shape[1] else None
        data = (batch.P[k], batch.q[k], batch.G[k], batch.h[k], A, b)
        x, ok = reference_solve(*data, solver)
        tried_other = not ok
        if not ok:
            x, ok = reference_solve(*data, other)
        if not ok:
            failed += 1
            continue
        gscale = max(1.0, np.abs(batch.G[k]).max(), np.abs(batch.h[k]).max())
        v_ref = _violation_ld(batch.G[k], batch.h[k], A, b, x)
        if v_ref > 1e-9 * gscale and not tried_other:
            # The reference itself is infeasible (DAQP on slacks ~ 1/l^levels): use the
            # other reference solver when its point is more feasible.
            x2, ok2 = reference_solve(*data, other)
            if ok2 and _violation_ld(batch.G[k], batch.h[k], A, b, x2) < v_ref:
                x = x2
        if status is not None and int(status[k]) != 0:
            flagged += 1  # we did not claim SOLVED (e.g. INACCURATE): reported, not compared
            continue
        e = float(relative_error(z[k], x))
        errs[k] = e
        if e <= tol:
            agree += 1
            continue
        f_ours = _objective_ld(batch.P[k], batch.q[k], z[k])
        f_ref = _objective_ld(batch.P[k], batch.q[k], x)
        v_ours = _violation_ld(batch.G[k], batch.h[k], A, b, z[k])
        if v_ours <= 1e-12 * gscale and f_ours <= f_ref + 1e-13 * max(1.0, abs(float(f_ref))):
            cert += 1
        else:
            dis += 1
            bad.append(k)
    return dict(n=B, agree=agree, certified=cert, disagree=dis, ref_failed=failed,
                flagged=flagged,
                max_err=float(np.nanmax(errs)) if np.isfinite(errs).any() else 0.0,
                worst=int(np.nanargmax(errs)) if np.isfinite(errs).any() else -1,
                bad=bad, errs=errs)
