"""The solver's small dense kernels against batched LAPACK, by size: where each is faster.

:mod:`prioqp_jax.qp.linalg` factors face matrices by a loop of fused vector operations
(``cholesky_loop``, ``cho_solve_loop``) up to ``LAPACK_CHOLESKY_MIN`` / ``LAPACK_SOLVE_MIN``
rows and by batched LAPACK calls (``cholesky_lapack``, ``cho_solve_lapack``) from there
on; this script measures that choice. For each dtype, batch and size ``k``: random SPD
matrices ``A A' + I`` (``A`` of ``k x 2k``), the answers first (both factors
agree, both solves solve), then both variants timed in alternating rounds under ``vmap``
(best round, microseconds per matrix). Writes ``linalg_kernels.json``.

    python benchmarks/linalg_kernels.py --out results/benchmarks
"""

from __future__ import annotations

import argparse
import os
import platform
import time

import jax

jax.config.update("jax_enable_x64", True)  # the benchmark is a script, not library code

import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

from prioqp_jax.outputs import check_output_dir, output_set  # noqa: E402
from prioqp_jax.qp.linalg import (  # noqa: E402
    LAPACK_CHOLESKY_MIN,
    LAPACK_SOLVE_MIN,
    cho_solve_lapack,
    cho_solve_loop,
    cholesky_lapack,
    cholesky_loop,
)


def best_times(fns, args, rounds):
    """Best seconds per call of each function, timed in alternating rounds."""
    for f in fns:
        jax.block_until_ready(f(*args))
    best = [np.inf] * len(fns)
    for _ in range(rounds):
        for i, f in enumerate(fns):
            t = time.perf_counter()
            jax.block_until_ready(f(*args))
            best[i] = min(best[i], time.perf_counter() - t)
    return best


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sizes", default="4,7,10,12,16,24,32,48,80", help="comma list of k")
    ap.add_argument("--batches", default="256,4096", help="comma list of batch sizes")
    ap.add_argument("--rounds", type=int, default=7)
    ap.add_argument("--out", default="results/benchmarks/")
    args = ap.parse_args()
    try:
        sizes = [int(v) for v in args.sizes.split(",")]
        batches = [int(v) for v in args.batches.split(",")]
        if min(sizes + batches) < 1 or args.rounds < 1:
            raise ValueError
    except ValueError:
        raise SystemExit("--sizes, --batches and --rounds must be positive integers") from None
    try:
        out_dir = check_output_dir(args.out)
    except ValueError as err:
        raise SystemExit(str(err)) from None

    ours_chol, lap_chol = jax.jit(jax.vmap(cholesky_loop)), jax.jit(jax.vmap(cholesky_lapack))
    ours_solve, lap_solve = jax.jit(jax.vmap(cho_solve_loop)), jax.jit(jax.vmap(cho_solve_lapack))
    rows = []
    for dtype in (jnp.float32, jnp.float64):
        tol = 1e-3 if dtype == jnp.float32 else 1e-10
        for B in batches:
            for k in sizes:
                key = jax.random.PRNGKey(k)
                A = jax.random.normal(key, (B, k, 2 * k), dtype)
                M = A @ jnp.swapaxes(A, 1, 2) + jnp.eye(k, dtype=dtype)
                r = jax.random.normal(jax.random.split(key)[0], (B, k), dtype)
                L1, L2 = ours_chol(M), lap_chol(M)
                x1, x2 = ours_solve(L2, r), lap_solve(L2, r)
                scale = float(jnp.max(jnp.abs(L2)))
                chol_diff = float(jnp.max(jnp.abs(L1 - L2))) / scale
                res = jnp.einsum("bij,bj->bi", M, x1) - r
                solve_res = float(jnp.max(jnp.abs(res)) / jnp.max(jnp.abs(r)))
                if not (chol_diff <= tol and solve_res <= tol
                        and float(jnp.max(jnp.abs(x1 - x2))) <= tol * float(jnp.max(jnp.abs(x2)))):
                    raise SystemExit(f"answers differ at k={k}, B={B}: factor {chol_diff:.1e}, "
                                     f"solve residual {solve_res:.1e}")
                tc = best_times((ours_chol, lap_chol), (M,), args.rounds)
                ts = best_times((ours_solve, lap_solve), (L2, r), args.rounds)
                row = dict(dtype=jnp.dtype(dtype).name, batch=B, k=k,
                           cholesky_loop_us=tc[0] / B * 1e6, cholesky_lapack_us=tc[1] / B * 1e6,
                           solve_loop_us=ts[0] / B * 1e6, solve_lapack_us=ts[1] / B * 1e6,
                           factor_rel_diff=chol_diff, solve_rel_residual=solve_res)
                rows.append(row)
                print(f"{row['dtype']} B={B:5d} k={k:3d}  Cholesky: loop "
                      f"{row['cholesky_loop_us']:8.3f} LAPACK {row['cholesky_lapack_us']:8.3f} us"
                      f" ({tc[0] / tc[1]:5.2f}x)   solve: loop {row['solve_loop_us']:8.3f} LAPACK "
                      f"{row['solve_lapack_us']:8.3f} us ({ts[0] / ts[1]:5.2f}x)", flush=True)
    res = dict(machine=platform.machine(), cpus=os.cpu_count(), jax=jax.__version__,
               date=time.strftime("%Y-%m-%d"), lapack_cholesky_min=LAPACK_CHOLESKY_MIN,
               lapack_solve_min=LAPACK_SOLVE_MIN, rows=rows)
    with output_set() as outs:
        path = outs.write_json(out_dir / "linalg_kernels.json", res, indent=1)
    print("wrote", path)


if __name__ == "__main__":
    main()
