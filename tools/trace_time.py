"""Seconds of tracing and lowering that a new problem shape costs before XLA compiles it.

Traces and lowers, in this fresh process, six solve programs of the paper family (N = 6
robots; each program with its own number of tasks, so none finds another's trace cached):
``jit(vmap(solve_qp))``, ``jit(solve_qp)``, a vmapped solve with two warm starts,
``vmap(grad)``, ``grad`` and ``solve_qp_batch``; then compiles and runs them and records a
digest of their outputs, so that two revisions can be compared for answers too. Writes
``trace_time.json`` (per program: trace and lower seconds; the outputs' digest).

Tracing shares JAX's own caches (the jitted helpers of ``jax.numpy`` at each shape) within
a process, so two revisions are compared in separate processes, alternating::

    git worktree add /tmp/rev HEAD~1
    for i in 1 2; do for d in /tmp/rev .; do
        PYTHONPATH=$d python tools/trace_time.py --out results/trace/$(basename $d)$i; done; done
"""

from __future__ import annotations

import argparse
import hashlib
import os
import time

import jax

jax.config.update("jax_enable_x64", True)

import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

import prioqp_jax  # noqa: E402
from prioqp_jax import solve_qp  # noqa: E402
from prioqp_jax.outputs import check_output_dir, output_set  # noqa: E402
from prioqp_jax.qp import solve_qp_batch  # noqa: E402
from prioqp_jax.qp.problems import controller_family  # noqa: E402


def programs(batch: int):
    """``name -> (function, arguments)``: the six solve programs, each on its own shape."""
    def family(tasks):
        fam = controller_family(np.random.default_rng(tasks), batch, 6, tasks)
        return [jnp.asarray(x) for x in fam[:4]]

    def warm(P, q, G, h):
        s = solve_qp(P, q, G, h)
        return solve_qp(P, q, G, h, init=(s, s))

    loss = jax.grad(lambda P, q, G, h: jnp.sum(solve_qp(P, q, G, h).z ** 2), argnums=(0, 1, 2, 3))
    return {"vmap": (jax.vmap(lambda *a: solve_qp(*a)), family(2)),
            "single": (lambda *a: solve_qp(*a), [x[0] for x in family(3)]),
            "vmap, two warm starts": (jax.vmap(warm), family(4)),
            "vmap(grad)": (jax.vmap(loss), family(5)),
            "grad": (loss, [x[0] for x in family(6)]),
            "solve_qp_batch": (lambda *a: solve_qp_batch(*a), family(7))}


def time_program(f, args):
    """Trace, lower and compile ``jax.jit(f)`` on ``args``: ``(trace_s, lower_s, compile_s,
    lowered, compiled)``."""
    t0 = time.perf_counter()
    traced = jax.jit(f).trace(*args)
    t1 = time.perf_counter()
    lowered = traced.lower()
    t2 = time.perf_counter()
    compiled = lowered.compile()
    return t1 - t0, t2 - t1, time.perf_counter() - t2, lowered, compiled


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--batch", type=int, default=16, help="problems per batched program")
    ap.add_argument("--out", default="results/trace/")
    args = ap.parse_args()
    if args.batch < 1:
        raise SystemExit("--batch must be positive")
    try:
        out_dir = check_output_dir(args.out)
    except ValueError as err:
        raise SystemExit(str(err)) from None
    rows = {}
    for name, (f, a) in programs(args.batch).items():
        trace_s, lower_s, _, _, compiled = time_program(f, a)
        out = jax.device_get(compiled(*a))
        digest = hashlib.sha256(b"".join(np.asarray(x).tobytes()
                                         for x in jax.tree_util.tree_leaves(out))).hexdigest()
        rows[name] = dict(trace_s=trace_s, lower_s=lower_s, outputs_sha256=digest)
        print(f"{name:22s} trace {trace_s:5.2f} s  lower {lower_s:5.2f} s  {digest[:12]}")
    total = sum(r["trace_s"] + r["lower_s"] for r in rows.values())
    print(f"trace + lower: {total:.2f} s ({prioqp_jax.__file__})")
    res = dict(package=prioqp_jax.__file__, batch=args.batch, total_s=total, programs=rows,
               devices=[str(d) for d in jax.devices()], load_avg=os.getloadavg(),
               jax_compilation_cache=os.environ.get("JAX_ENABLE_COMPILATION_CACHE", "default"))
    with output_set() as outs:
        print("wrote", outs.write_json(out_dir / "trace_time.json", res, indent=1))


if __name__ == "__main__":
    main()
