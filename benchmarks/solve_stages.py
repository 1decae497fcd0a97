"""Where a batched solve's time goes: cumulative stages of ``solve_qp_batch``, side by side.

Each stage is the same chunked program (``lax.map`` over chunks of ``--chunk`` problems,
``vmap`` inside, as :func:`prioqp_jax.qp.solve_qp_batch` runs its fast path) cut after one
more step of the method, on the paper family (N = 6, M = 4: 16 variables, 10 rows):

* ``read``: the inputs only (the cost of streaming them through the chunks);
* ``gram``: + the rows in the metric of the Hessian, ``G / sqrt(p)``, and their Gram product;
* ``scale``: + the rest of the scaling (row norms, data scale, dual linear term);
* ``pivot``: + principal pivoting on the regularized dual (:mod:`prioqp_jax.qp.pivot`);
* ``polish``: + the tableau polish (one refinement step on the face);
* ``fast_path``: the library's fast path (adds the finiteness checks, the unscaling, the
  statuses and the KKT residual);
* ``solve_qp_batch``: the public call (adds the gathered QR and safeguarded re-solves and
  the dispatch).

Before timing, the stages' outputs are checked against the library: on the lanes the fast
path certifies, ``polish`` (and so the stages it builds on) reproduces the fast path's
multipliers bit for bit, ``pivot`` has finished, and ``fast_path`` reproduces
``solve_qp_batch``'s ``z`` bit for bit; ``solve_qp_batch`` agrees with DAQP on a sample.
The stages run interleaved (``--rounds`` rounds, best of each) so that machine noise hits
them alike. Timed, a stage returns one checksum per problem of everything it
and the stages before it computed (writing a whole tableau back to memory would cost more
than computing it), except ``fast_path``, which writes its solution as the public call does.
The JSON has microseconds per QP, each stage's increment and the Gram product's GFLOP/s,
and the scaled rows plus their Gram product written four ways (XLA's batched ``dot``, an
unrolled multiply-add, a broadcast-reduce, the chunk as the minor axis), checked to agree.

    taskset -c 0 python benchmarks/solve_stages.py --out results/benchmarks   # one core
"""

from __future__ import annotations

import argparse
import json
import os
import time

import jax

jax.config.update("jax_enable_x64", True)

import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

from prioqp_jax.qp import active_set as _as  # noqa: E402
from prioqp_jax.qp import pivot as _pivot  # noqa: E402
from prioqp_jax.qp.batch import solve_qp_batch  # noqa: E402
from prioqp_jax.qp.chunks import DEFAULT_CHUNK, chunked  # noqa: E402
from prioqp_jax.qp.problems import controller_family, reference_solve, relative_error  # noqa: E402


def checksum(tree):
    """One number that depends on every leaf (so that nothing computed is dead code)."""
    return sum(jnp.sum(x.astype(jnp.float64)) for x in jax.tree_util.tree_leaves(tree))


def interleaved_times(fns, args, rounds):
    """Seconds per call of each function, ``rounds`` alternating rounds after a warm-up."""
    for f in fns.values():
        jax.block_until_ready(f(*args))
    times = {k: [] for k in fns}
    for _ in range(rounds):
        for name, f in fns.items():
            t = time.perf_counter()
            jax.block_until_ready(f(*args))
            times[name].append(time.perf_counter() - t)
    return times


def hessian_metric_rows(P, G):
    """``G / sqrt(p)``: the rows in the metric of one problem's diagonal Hessian."""
    return G / jnp.sqrt(P)[None, :]


def stage_functions(m, n, tol, eps, max_iter):
    """Single-problem functions, one per cumulative stage. Each returns what it and the
    stages before it computed (a superset of the previous stage's outputs, so that the
    timed checksums of consecutive stages differ by the new outputs only)."""
    is_eq = jnp.zeros((m,), bool)
    no_eq = (jnp.zeros((0, n)), jnp.zeros((0,)))

    def read(P, q, G, h):
        return P, q, G, h

    def gram(P, q, G, h):
        Ct = hessian_metric_rows(P, G)
        return Ct, Ct @ Ct.T, P, q, h

    def scale(P, q, G, h):
        return _as._scale(jnp.sqrt(P), q, G, h, is_eq)

    def pivot(P, q, G, h):
        sq = scale(P, q, G, h)
        return sq, _pivot.principal_pivoting(sq.H, sq.c, is_eq, is_eq, eps=eps, tol=tol,
                                             max_pivots=max_iter // 2)

    def polish(P, q, G, h):
        sq, pr = pivot(P, q, G, h)
        return sq, pr, _pivot.tableau_polish(sq.C, sq.qt, sq.c - sq.Cq, is_eq, pr)

    def fast_path(P, q, G, h):
        return _as.solve_active_set_staged(
            P, q, G, h, *no_eq, jnp.zeros((m,)), jnp.zeros((0,)), False, max_iter=max_iter,
            tol=tol, eps=eps, fallback=False)

    return dict(read=read, gram=gram, scale=scale, pivot=pivot, polish=polish,
                fast_path=fast_path)


def gram_variants():
    """The Gram product ``C~ C~'`` of ``(k, n)`` scaled rows, written four ways."""
    def dot(Ct):
        return Ct @ Ct.T

    def unrolled(Ct):  # n broadcast multiply-adds, one elementwise kernel
        return sum(Ct[:, j, None] * Ct[None, :, j] for j in range(Ct.shape[1]))

    def broadcast_reduce(Ct):
        return jnp.sum(Ct[:, None, :] * Ct[None, :, :], axis=-1)

    return dict(dot=dot, unrolled=unrolled, broadcast_reduce=broadcast_reduce)


def batch_minor_gram(Ct):
    """The same for a chunk ``(C, k, n)``, computed with the chunk as the minor axis."""
    t = jnp.transpose(Ct, (1, 2, 0))  # (k, n, C)
    H = sum(t[:, None, j, :] * t[None, :, j, :] for j in range(t.shape[1]))
    return jnp.transpose(H, (2, 0, 1))


def time_gram_variants(data, chunk, rounds):
    """Microseconds per QP of the scaled rows plus each Gram variant (chunked, checked to
    agree with ``dot`` to 1e-13 relative first), interleaved rounds."""
    fns = {name: jax.jit(lambda P, G, g=g: chunked(
        jax.vmap(lambda P, G: jnp.sum(g(hessian_metric_rows(P, G)))), (P, G), chunk))
        for name, g in gram_variants().items()}
    fns["batch_minor"] = jax.jit(lambda P, G: chunked(
        lambda P, G: jnp.sum(batch_minor_gram(jax.vmap(hessian_metric_rows)(P, G)),
                             axis=(1, 2)), (P, G), chunk))
    P, G = data[0], data[2]
    ref = np.asarray(fns["dot"](P, G))
    for name, f in fns.items():
        if not np.allclose(np.asarray(f(P, G)), ref, rtol=1e-13, atol=0):
            raise SystemExit(f"Gram variant {name} disagrees with dot")
    times = interleaved_times(fns, (P, G), rounds)
    B = P.shape[0]
    best = {k: min(v) for k, v in times.items()}
    return {k: dict(us_per_qp=t / B * 1e6, ratio_to_dot=t / best["dot"]) for k, t in best.items()}


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", default="results/benchmarks/")
    ap.add_argument("--batch", type=int, default=32768)
    ap.add_argument("--chunk", type=int, default=DEFAULT_CHUNK)
    ap.add_argument("--rounds", type=int, default=7)
    args = ap.parse_args()
    if args.batch < 1 or args.chunk < 1 or args.rounds < 1:
        raise SystemExit("--batch, --chunk and --rounds must be positive")
    os.makedirs(args.out, exist_ok=True)
    B = args.batch
    fam = controller_family(np.random.default_rng(0), B, 6, 4, repeat=0)
    data = [jnp.asarray(x) for x in fam[:4]]
    m, n = fam.G.shape[1], fam.G.shape[2]
    tol, eps = _as.default_tol(jnp.float64), _as.default_eps(jnp.float64)
    max_iter = _as.default_max_iter(m, 0)

    fns = stage_functions(m, n, tol, eps, max_iter)
    outputs = {name: jax.jit(lambda *d, f=f: chunked(jax.vmap(f), d, args.chunk))
               for name, f in fns.items()}
    stages = {name: jax.jit(lambda *d, f=f: chunked(jax.vmap(lambda *a: checksum(f(*a))), d,
                                                    args.chunk))
              for name, f in fns.items() if name != "fast_path"}
    stages["fast_path"] = outputs["fast_path"]
    stages["solve_qp_batch"] = lambda *d: solve_qp_batch(*d, chunk=args.chunk)

    # answers first
    full = stages["solve_qp_batch"](*data)
    fast, stage = outputs["fast_path"](*data)
    certified = np.asarray(stage) == _as.DONE
    if not np.array_equal(np.asarray(fast.z)[certified], np.asarray(full.z)[certified]):
        raise SystemExit("fast_path differs from solve_qp_batch on certified lanes")
    w_fast = np.asarray(fast.y_ineq)[certified]
    sq, pr, (_, w_pol, _) = outputs["polish"](*data)
    y_pol = np.asarray(w_pol * sq.sigma[:, None] / sq.row_scale)[certified]
    if not np.array_equal(y_pol, w_fast):
        raise SystemExit("polish differs from the fast path's multipliers")
    if not np.all(np.asarray(pr.done)[certified]):
        raise SystemExit("pivot stage did not finish on a lane the fast path certified")
    n_ref = min(B, 300)
    X = np.array([reference_solve(*(a[k] for a in fam[:4]))[0] for k in range(n_ref)])
    err = relative_error(np.asarray(full.z[:n_ref]), X)
    if np.median(err) > 1e-8 or np.max(err) > 1e-6:
        raise SystemExit(f"solve_qp_batch disagrees with DAQP (max {np.max(err):.2e})")
    print(f"checked: {certified.mean():.2%} of lanes certified by the fast path; "
          f"vs DAQP on {n_ref}: max rel err {np.max(err):.1e}")

    times = interleaved_times(stages, data, args.rounds)
    res = dict(batch=B, chunk=args.chunk, n=int(n), m=int(m), rounds=args.rounds,
               devices=[str(d) for d in jax.devices()], load_avg=os.getloadavg(),
               certified_fraction=float(certified.mean()), stages={})
    prev = 0.0
    for name, ts in times.items():
        us = min(ts) / B * 1e6
        res["stages"][name] = dict(us_per_qp=us, increment_us=us - prev,
                                   median_us_per_qp=float(np.median(ts)) / B * 1e6)
        print(f"{name:15s} {us:6.3f} us/QP  (+{us - prev:6.3f})")
        prev = us
    gram_s = (res["stages"]["gram"]["us_per_qp"] - res["stages"]["read"]["us_per_qp"]) * 1e-6
    res["gram_gflops"] = 2 * m * m * n / gram_s / 1e9 if gram_s > 0 else None
    print(f"Gram product (+ scaled rows): {res['gram_gflops'] or float('nan'):.2f} GFLOP/s")
    res["gram_variants"] = time_gram_variants(data, args.chunk, args.rounds)
    for name, r in res["gram_variants"].items():
        print(f"  Gram {name:16s} {r['us_per_qp']:6.3f} us/QP  x{r['ratio_to_dot']:.2f} of dot")
    path = os.path.join(args.out, "solve_stages.json")
    with open(path, "w") as f:
        json.dump(res, f, indent=1)
    print("wrote", path)


if __name__ == "__main__":
    main()
