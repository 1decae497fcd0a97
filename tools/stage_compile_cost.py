"""What each stage of the solver costs a new program: seconds of tracing, lowering and XLA
compilation of ``jit(solve_qp_batch)``, and its size, with every stage and with the rare
stages left out.

Every solve program holds all the stages of :mod:`prioqp_jax.qp.driver` (fast path, QR face
stage, safeguarded stage), whichever of them its problems reach, so each new shape, dtype
or static option pays for compiling all of them (the test suite compiles about a hundred
such programs). This tool builds, in this fresh process, the program for a few problem
shapes three ways: the solver as it is; with the safeguarded stage replaced by a
pass-through; with the QR face stage replaced too. The last two are *not* solvers (a lane
that needs the missing stage keeps the point it had): they only measure what those stages
add to a program. The full solver's answers are checked first (every problem SOLVED).
Compiled at the test suite's XLA flags (``tests/conftest.py``: lowest optimization level)
unless ``--xla-defaults``; the persistent compilation cache is off. Writes
``stage_compile_cost.json``::

    python tools/stage_compile_cost.py --out results/stage-compile
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))
from compile_flags import FAST_COMPILE_FLAGS  # noqa: E402

VARIANTS = ("all stages", "without safeguarded stage", "without QR and safeguarded stages")
#: (variables, inequality rows) of the programs built per variant, batch 64, float64
SHAPES = ((8, 10), (5, 3), (9, 4))


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", default="results/stage-compile")
    ap.add_argument("--variant", choices=VARIANTS, default=None, help=argparse.SUPPRESS)
    ap.add_argument("--xla-defaults", action="store_true",
                    help="XLA's default optimization level instead of the test suite's")
    args = ap.parse_args(argv)
    if args.variant is None:  # one fresh process per variant (JAX caches traces)
        return _run_all(args)
    return _measure(args.variant)


def _run_all(args) -> int:
    import json
    import subprocess

    from prioqp_jax.outputs import check_output_dir, output_set

    out = check_output_dir(args.out)
    env = dict(os.environ)
    if not args.xla_defaults:
        env["XLA_FLAGS"] = f"{env.get('XLA_FLAGS', '')} {FAST_COMPILE_FLAGS}".strip()
    env["JAX_ENABLE_COMPILATION_CACHE"] = "false"
    rows = []
    for variant in VARIANTS:
        res = subprocess.run([sys.executable, __file__, "--variant", variant], env=env,
                             capture_output=True, text=True, check=True)
        row = json.loads(res.stdout.strip().splitlines()[-1])
        rows.append(row)
        print(f"{variant:36s} trace {row['trace_s']:5.2f} s  lower {row['lower_s']:5.2f} s  "
              f"compile {row['compile_s']:6.2f} s  StableHLO lines {row['hlo_lines']:6d}",
              flush=True)
    info = {"command": " ".join([os.path.basename(sys.argv[0])] + sys.argv[1:]),
            "date": time.strftime("%Y-%m-%d %H:%M:%S"), "cpu_count": os.cpu_count(),
            "xla_flags": "defaults" if args.xla_defaults else FAST_COMPILE_FLAGS,
            "shapes": [list(s) for s in SHAPES], "batch": 64, "dtype": "float64"}
    with output_set() as outs:
        path = outs.write_json(out / "stage_compile_cost.json",
                               {"info": info, "variants": rows}, indent=2)
    print(f"wrote {path}")
    return 0


def _measure(variant: str) -> int:
    import json

    import jax.numpy as jnp
    import numpy as np
    from trace_time import time_program  # (this folder; sets jax_enable_x64)

    import prioqp_jax.qp.driver as driver
    from prioqp_jax.qp import QPStatus, solve_qp_batch
    from prioqp_jax.qp.stages import Stage

    def pass_through(data, center, prev, cfg):
        del data, center, cfg
        return prev._replace(stage=jnp.asarray(Stage.DONE, jnp.int32))

    if variant != VARIANTS[0]:
        driver.safeguard_stage = pass_through
    if variant == VARIANTS[2]:
        driver.qr_stage = pass_through
    rng = np.random.default_rng(0)
    totals = {"trace_s": 0.0, "lower_s": 0.0, "compile_s": 0.0, "hlo_lines": 0}
    for n, m in SHAPES:
        B = 64
        P = jnp.asarray(rng.uniform(1, 2, (B, n)))
        q = jnp.asarray(rng.normal(size=(B, n)))
        G = jnp.asarray(rng.normal(size=(B, m, n)))
        h = jnp.asarray(rng.uniform(0, 1, (B, m)))  # z = 0 is feasible: every problem solvable
        trace_s, lower_s, compile_s, lowered, compiled = time_program(
            lambda *a: solve_qp_batch(*a), (P, q, G, h))
        sol = compiled(P, q, G, h)
        if variant == VARIANTS[0] and not bool(jnp.all(sol.status == QPStatus.SOLVED)):
            raise SystemExit(f"the solver left problems of shape {(n, m)} unsolved")
        totals["trace_s"] += trace_s
        totals["lower_s"] += lower_s
        totals["compile_s"] += compile_s
        totals["hlo_lines"] += lowered.as_text().count("\n")
    print(json.dumps({"variant": variant, **totals}))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
