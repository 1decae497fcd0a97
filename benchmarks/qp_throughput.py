"""QP throughput, side by side with peer solvers, on the controller's QP family.

Usage::

    python benchmarks/qp_throughput.py            # default run (a few minutes)
    python benchmarks/qp_throughput.py --quick    # smaller batches, ~1 minute
    python benchmarks/qp_throughput.py --out results/benchmarks/ --N 6 --M 4

One process, the same problems for every solver. First every solver's solutions are checked
against DAQP (float64) on a sample; then each is timed (warm-up first, block_until_ready,
compile time reported apart). Writes ``qp_throughput.json`` and ``qp_throughput.png`` into
``--out``. Entry points timed for ours: ``prioqp_jax.qp.solve_qp_batch`` (chunked
principal-pivoting fast path + gathered safeguarded fallback; also split over the host's
cores with ``shard_map``), ``jax.vmap(solve_qp)``, and the gradient (reverse mode through the
implicit-differentiation VJP of ``solve_qp``).
"""

from __future__ import annotations

import os

# Two host devices so that the batch can be split over both cores (must precede jax import).
_NCORES = os.cpu_count() or 1
if "--xla_force_host_platform_device_count" not in os.environ.get("XLA_FLAGS", ""):
    os.environ["XLA_FLAGS"] = (os.environ.get("XLA_FLAGS", "")
                               + f" --xla_force_host_platform_device_count={_NCORES}").strip()

import argparse  # noqa: E402
import json  # noqa: E402
import platform  # noqa: E402
import time  # noqa: E402

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

jax.config.update("jax_enable_x64", True)  # the benchmark is a script, not library code

from prioqp_jax.qp import solve_qp, solve_qp_batch  # noqa: E402
from prioqp_jax.qp.batching import DEFAULT_CHUNK  # noqa: E402
from prioqp_jax.qp.problems import (  # noqa: E402
    controller_family,
    float32_sensitivity,
    reference_solve,
    relative_error,
)


def log(*a):
    print(*a, flush=True)


def _first_call(fn, *args):
    """Seconds of the first call (compilation included)."""
    t0 = time.perf_counter()
    jax.block_until_ready(fn(*args))
    return time.perf_counter() - t0


def _per_call(fn, *args, min_time):
    """Mean seconds per call over calls repeated for ``min_time`` (at most 50)."""
    n, t0 = 0, time.perf_counter()
    while True:
        jax.block_until_ready(fn(*args))
        n += 1
        el = time.perf_counter() - t0
        if el >= min_time or n >= 50:
            return el / n


def timeit(fn, *args, reps=3, min_time=0.5):
    """(compile_or_first_call_s, best_per_call_s) with block_until_ready."""
    first = _first_call(fn, *args)
    return first, min(_per_call(fn, *args, min_time=min_time) for _ in range(reps))


def timeit_interleaved(fns, *args, rounds=7, min_time=0.3):
    """``{name: (first_call_s, best_per_call_s)}`` for functions of the same arguments, timed
    in alternation (round by round), so that the machine's drifts hit all of them alike:
    for ratios between them."""
    first = {name: _first_call(fn, *args) for name, fn in fns.items()}
    best = dict.fromkeys(fns, np.inf)
    for _ in range(rounds):
        for name, fn in fns.items():
            best[name] = min(best[name], _per_call(fn, *args, min_time=min_time))
    return {name: (first[name], best[name]) for name in fns}


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", default="results/benchmarks/")
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--N", type=int, default=6)
    ap.add_argument("--M", type=int, default=4)
    ap.add_argument("--chunk", type=int, default=DEFAULT_CHUNK)
    ap.add_argument("--target-batch", type=int, default=32768)
    args = ap.parse_args()
    os.makedirs(args.out, exist_ok=True)
    quick = args.quick
    batches = [1, 16, 256, 4096] + ([] if quick else [args.target_batch, 65536])
    if quick:
        args.target_batch = 4096
    Bmax = max(batches)
    n_check = 300 if quick else 1000
    n_loop = 500 if quick else 3000

    info = dict(machine=platform.machine(), processor=platform.processor(),
                python=platform.python_version(), cpu_count=os.cpu_count(),
                jax=jax.__version__, devices=[str(d) for d in jax.devices()],
                load_avg=os.getloadavg())
    from importlib.metadata import PackageNotFoundError, version

    for mod in ("jaxlib", "jaxopt", "daqp", "quadprog", "osqp", "qpax", "numpy"):
        try:
            info[mod] = version(mod)
        except PackageNotFoundError:
            info[mod] = None
    log("machine:", info)

    rng = np.random.default_rng(0)
    fam = controller_family(rng, Bmax, args.N, args.M, repeat=0)
    n, m = fam.q.shape[1], fam.h.shape[1]
    log(f"family: N={args.N} robots, M={args.M} tasks -> n={n} variables, m={m} rows "
        f"(all-pairs/chain priority rows zero-padded), batch up to {Bmax}")
    d64 = [jnp.asarray(x) for x in fam[:4]]
    d32 = [jnp.asarray(x, jnp.float32) for x in fam[:4]]
    res = dict(info=info, n=n, m=m, N=args.N, M=args.M, results={}, agreement={})

    # ---------------- references on a sample ----------------
    log("references (DAQP) on", n_check, "problems ...")
    xs, oks = [], []
    for k in range(n_check):
        x, ok = reference_solve(fam.P[k], fam.q[k], fam.G[k], fam.h[k])
        xs.append(x)
        oks.append(ok)
    X = np.array(xs)
    ok = np.array(oks)

    # ---------------- peers -----------------
    import daqp
    import osqp
    import qpax
    import quadprog
    import scipy.sparse as sp
    from jaxopt import OSQP as JOSQP

    def sample(d, k=n_check):
        return [x[:k] for x in d]

    def ours_batch(P, q, G, h):  # solve_qp_batch is jitted inside
        return solve_qp_batch(P, q, G, h, chunk=args.chunk)
    ours_vmap = jax.jit(jax.vmap(solve_qp))

    ndev = len(jax.devices())  # the sharded entries are named after it
    mesh = jax.make_mesh((ndev,), ("x",))
    spec = jax.sharding.PartitionSpec("x")
    _sharded = jax.jit(jax.shard_map(
        lambda P, q, G, h: solve_qp_batch(P, q, G, h, chunk=args.chunk),
        mesh=mesh, in_specs=spec, out_specs=spec, check_vma=False))
    shard = jax.sharding.NamedSharding(mesh, spec)

    def presharded(d, B):
        return [jax.device_put(x, shard) for x in sample(d, B)]

    def qpax_one(P, q, G, h):
        x = qpax.solve_qp(jnp.diag(P), q, jnp.zeros((0, n), q.dtype), jnp.zeros((0,), q.dtype),
                          G, h, solver_tol=1e-8)[0]
        return x
    qpax_b = jax.jit(jax.vmap(qpax_one))
    josqp = JOSQP(tol=1e-6, maxiter=4000)
    josqp_b = jax.jit(jax.vmap(lambda P, q, G, h: josqp.run(
        params_obj=(jnp.diag(P), q), params_ineq=(G, h)).params.primal))

    def daqp_loop(k0, k1):
        tot = 0.0
        for k in range(k0, k1):
            H = np.diag(fam.P[k])
            _, _, _, inf = daqp.solve(H, fam.q[k], fam.G[k], fam.h[k])
            tot += inf["solve_time"] + inf["setup_time"]
        return tot

    def quadprog_loop(k0, k1):
        for k in range(k0, k1):
            keep = np.any(fam.G[k] != 0, axis=1)
            quadprog.solve_qp(np.diag(fam.P[k]), -fam.q[k], -fam.G[k][keep].T, -fam.h[k][keep])

    def osqp_loop(k0, k1, out=None):
        for k in range(k0, k1):
            s = osqp.OSQP()
            s.setup(sp.csc_matrix(np.diag(fam.P[k])), fam.q[k], sp.csc_matrix(fam.G[k]),
                    -np.inf * np.ones(m), fam.h[k], verbose=False, eps_abs=1e-8,
                    eps_rel=1e-8, polishing=True)
            r = s.solve()
            if out is not None:
                out.append(r.x)

    # ---------------- agreement -----------------
    log("agreement vs DAQP on", int(ok.sum()), "problems:")
    cand = {
        "ours_batch_f64": lambda: np.asarray(ours_batch(*sample(d64)).z),
        "ours_vmap_f64": lambda: np.asarray(ours_vmap(*sample(d64)).z),
        "ours_batch_f32": lambda: np.asarray(ours_batch(*sample(d32)).z, np.float64),
        "ours_batch_f64_sharded": lambda: np.asarray(_sharded(*presharded(d64, n_check)).z),
        "qpax_vmap": lambda: np.asarray(qpax_b(*sample(d64))),
        "jaxopt_osqp_vmap": lambda: np.asarray(josqp_b(*sample(d64, 200))),
    }
    for name, f in cand.items():
        Z = f()
        e = relative_error(Z, X[:len(Z)])[ok[:len(Z)]]
        tol = 1e-4 if "f32" in name else 1e-8
        res["agreement"][name] = {"max_rel_err": float(np.max(e)), "n": int(len(e)),
                                  "within_1e-8": int(np.sum(e <= 1e-8)),
                                  "within_1e-4": int(np.sum(e <= 1e-4)),
                                  "within_1e-3": int(np.sum(e <= 1e-3))}
        log(f"  {name:18s} max rel err {np.max(e):.2e}; within 1e-8: {np.sum(e <= 1e-8)}/{len(e)},"
            f" 1e-4: {np.sum(e <= 1e-4)}, 1e-3: {np.sum(e <= 1e-3)} (own target {tol:g})")
        if "f32" in name:
            # float32 misses next to what float32 allows: the exact solution's change under
            # data perturbations at float32's unit roundoff (see float32_sensitivity)
            idx = np.flatnonzero(ok[:len(Z)])
            misses = []
            for j, ej in zip(idx[e > 1e-4], e[e > 1e-4], strict=True):
                s = float32_sensitivity(fam.P[j], fam.q[j], fam.G[j], fam.h[j], x=X[j])
                misses.append(dict(problem=int(j), rel_err=float(ej), float32_sensitivity=s))
                log(f"    problem {j}: error {ej:.2e}, float32 sensitivity {s:.2e}")
            res["agreement"][name]["misses_1e-4"] = misses
            res["agreement"][name]["within_1e-4_or_2x_sensitivity"] = int(
                np.sum(e <= 1e-4) + sum(m["rel_err"] <= 2 * m["float32_sensitivity"]
                                        for m in misses))
    Zq = []
    for k in range(n_check):
        keep = np.any(fam.G[k] != 0, axis=1)
        Zq.append(quadprog.solve_qp(np.diag(fam.P[k]), -fam.q[k], -fam.G[k][keep].T,
                                    -fam.h[k][keep])[0])
    e = relative_error(np.array(Zq), X)[ok]
    res["agreement"]["quadprog_loop"] = dict(max_rel_err=float(e.max()), n=int(len(e)))
    log(f"  quadprog_loop      max rel err {e.max():.2e}")
    Zo = []
    osqp_loop(0, n_check, Zo)
    e = relative_error(np.array(Zo), X)[ok]
    res["agreement"]["osqp_loop"] = dict(max_rel_err=float(e.max()), n=int(len(e)))
    log(f"  osqp_loop          max rel err {e.max():.2e}")

    # ---------------- timing -----------------
    R = res["results"]

    def record(name, B, first, per):
        R.setdefault(name, []).append(dict(batch=B, first_call_s=first, per_call_s=per,
                                           qp_per_s=B / per))
        log(f"  {name:22s} B={B:6d}: {B / per:12,.0f} QP/s  (first call incl. compile "
            f"{first:.2f} s)")

    log("timing ours (solve_qp_batch) ...")
    for dname, d in (("f64", d64), ("f32", d32)):
        for B in batches:
            first, per = timeit(ours_batch, *sample(d, B))
            record(f"ours_batch_{dname}", B, first, per)
        for B in [b for b in batches if b >= args.target_batch // 8 and b % ndev == 0][:2]:
            first, per = timeit(_sharded, *presharded(d, B))
            record(f"ours_batch_{dname}_{ndev}cores", B, first, per)
    Bv = 4096 if not quick else 1024
    first, per = timeit(ours_vmap, *sample(d64, Bv))
    record("ours_vmap_solve_qp_f64", Bv, first, per)

    log("timing gradient (vmap(grad) through solve_qp, wrt q, G, h) ...")
    def loss(P, q, G, h):
        return jnp.sum(jax.vmap(solve_qp)(P, q, G, h).z ** 2)
    g = jax.jit(jax.grad(loss, argnums=(1, 2, 3)))
    fwd = jax.jit(loss)
    t = timeit_interleaved({"forward": fwd, "grad": g}, *sample(d64, Bv))
    (f1, pf), (f2, pg) = t["forward"], t["grad"]
    record("ours_vmap_forward_f64", Bv, f1, pf)
    record("ours_vmap_value_and_grad_f64", Bv, f2, pg)
    res["gradient_cost_ratio"] = pg / pf
    log(f"  gradient (forward + backward) / forward = {pg / pf:.2f}")

    log("timing peers ...")
    Bq = 1024 if not quick else 256
    first, per = timeit(qpax_b, *sample(d64, Bq), reps=2)
    record("qpax_vmap_f64", Bq, first, per)
    Bo = 256 if not quick else 64
    first, per = timeit(josqp_b, *sample(d64, Bo), reps=1, min_time=0.1)
    record("jaxopt_osqp_vmap_f64", Bo, first, per)
    t0 = time.perf_counter()
    internal = daqp_loop(0, n_loop)
    wall = time.perf_counter() - t0
    R["daqp_loop_wall"] = [dict(batch=n_loop, per_call_s=wall, qp_per_s=n_loop / wall)]
    R["daqp_internal_1core"] = [dict(batch=n_loop, per_call_s=internal,
                                     qp_per_s=n_loop / internal)]
    R["daqp_internal_spread_over_cores"] = [dict(batch=n_loop, per_call_s=internal / _NCORES,
                                                 qp_per_s=_NCORES * n_loop / internal)]
    log(f"  daqp loop: {n_loop / wall:,.0f} QP/s wall (Python loop); internal C setup+solve "
        f"{n_loop / internal:,.0f} QP/s on 1 core, ideally x{_NCORES} = "
        f"{_NCORES * n_loop / internal:,.0f} QP/s")
    t0 = time.perf_counter()
    quadprog_loop(0, n_loop)
    wall = time.perf_counter() - t0
    R["quadprog_loop"] = [dict(batch=n_loop, per_call_s=wall, qp_per_s=n_loop / wall)]
    log(f"  quadprog loop: {n_loop / wall:,.0f} QP/s")
    t0 = time.perf_counter()
    osqp_loop(0, n_loop // 3)
    wall = time.perf_counter() - t0
    R["osqp_loop"] = [dict(batch=n_loop // 3, per_call_s=wall, qp_per_s=(n_loop // 3) / wall)]
    log(f"  osqp loop: {(n_loop // 3) / wall:,.0f} QP/s")

    # ---------- head to head: ours on all cores, DAQP's C and qpax in alternating rounds ----
    # (the machine drifts by up to 1.75x between runs: per-round ratios are the robust ones)
    Bh = min(args.target_batch, Bmax)
    ours_args, qpax_args = presharded(d64, Bh), sample(d64, Bq)
    _first_call(_sharded, *ours_args)
    rounds = []
    for _ in range(2 if quick else 5):
        rounds.append(dict(
            ours_f64_qp_per_s=Bh / _per_call(_sharded, *ours_args, min_time=0.3),
            daqp_internal_spread_over_cores=_NCORES * n_loop / daqp_loop(0, n_loop),
            qpax_vmap_f64=Bq / _per_call(qpax_b, *qpax_args, min_time=0.3)))
    # DAQP's loop runs faster once warm (its first, cold loop above: ~0.65x): the best-of
    # rows below include these rounds, for the peers and for ours alike
    for x in rounds:
        spread = x["daqp_internal_spread_over_cores"]
        for name, B, qps in ((f"ours_batch_f64_{ndev}cores", Bh,
                              x["ours_f64_qp_per_s"]),
                             ("daqp_internal_spread_over_cores", n_loop, spread),
                             ("daqp_internal_1core", n_loop, spread / _NCORES),
                             ("qpax_vmap_f64", Bq, x["qpax_vmap_f64"])):
            R[name].append(dict(batch=B, per_call_s=B / qps, qp_per_s=qps, round=True))
    h2h = dict(batch=Bh, rounds=rounds)
    for peer in ("daqp_internal_spread_over_cores", "qpax_vmap_f64"):
        r = [x["ours_f64_qp_per_s"] / x[peer] for x in rounds]
        h2h[f"ratio_to_{peer}"] = dict(median=float(np.median(r)), min=min(r), max=max(r))
        log(f"  head to head, batch {Bh}, {len(r)} alternating rounds: ours f64 / {peer} "
            f"median {np.median(r):.2f} (range {min(r):.2f}-{max(r):.2f})")
    res["head_to_head"] = h2h

    # ---------------- ratios at the target batch -----------------
    def best(name, B=None):
        rows = R.get(name, [])
        if B is not None:
            rows = [r for r in rows if r["batch"] == B] or rows
        return max(r["qp_per_s"] for r in rows) if rows else float("nan")

    Bt = args.target_batch
    ours64 = max(best("ours_batch_f64", Bt), best(f"ours_batch_f64_{ndev}cores", Bt))
    ours32 = max(best("ours_batch_f32", Bt), best(f"ours_batch_f32_{ndev}cores", Bt))
    peers = {k: best(k) for k in ("daqp_internal_spread_over_cores", "daqp_internal_1core",
                                  "daqp_loop_wall", "quadprog_loop", "osqp_loop",
                                  "qpax_vmap_f64", "jaxopt_osqp_vmap_f64")}
    res["target"] = dict(batch=Bt, ours_f64_qp_per_s=ours64, ours_f32_qp_per_s=ours32,
                         ratios_f64={k: ours64 / v for k, v in peers.items()},
                         ratios_f32={k: ours32 / v for k, v in peers.items()},
                         target_1M_f64_met=bool(ours64 >= 1e6))
    log(f"\nat batch {Bt}: ours f64 {ours64:,.0f} QP/s, f32 {ours32:,.0f} QP/s")
    for k, v in peers.items():
        log(f"  ratio ours_f64 / {k:32s} = {ours64 / v:8.2f}   (peer {v:,.0f} QP/s)")
    log(f"  1,000,000 QP/s target in float64: {'met' if ours64 >= 1e6 else 'NOT met'}")

    with open(os.path.join(args.out, "qp_throughput.json"), "w") as f:
        json.dump(res, f, indent=1, default=float)
    try:
        plot(res, os.path.join(args.out, "qp_throughput.png"))
    except Exception as e:  # plotting must not lose the measurements
        log("plot failed:", e)
    log("wrote", os.path.join(args.out, "qp_throughput.json"))


def plot(res: dict, path: str) -> None:
    """QP/s against batch size for our entry points; one dashed line per peer."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(8, 5))
    colors = plt.rcParams["axes.prop_cycle"].by_key()["color"]
    for k, (name, rows) in enumerate(res["results"].items()):
        c = colors[k % len(colors)]
        bs = sorted({r["batch"] for r in rows})  # best rate per batch size
        qs = [max(r["qp_per_s"] for r in rows if r["batch"] == b) for b in bs]
        if len(bs) > 1:
            ax.loglog(bs, qs, "o-", color=c, label=name)
        else:  # one batch size (a peer, or one of ours): its best rate
            ax.axhline(qs[0], ls=(0, (4, 2)) if k % 2 else ":", lw=1.2, color=c,
                       label=f"{name} (B = {bs[0]})")
    ax.axhline(1e6, color="k", lw=2, alpha=0.4, label="target 1,000,000 QP/s (float64)")
    ax.set_xscale("log")
    ax.set_yscale("log")
    ax.set_xlabel("batch size")
    ax.set_ylabel("QP/s")
    ax.set_title(f"n={res['n']}, m={res['m']} (N={res['N']}, M={res['M']}), "
                 f"{res['info']['cpu_count']} CPU cores")
    ax.legend(fontsize=6, loc="lower right", ncol=2)
    fig.tight_layout()
    fig.savefig(path, dpi=130)
    plt.close(fig)


if __name__ == "__main__":
    main()
