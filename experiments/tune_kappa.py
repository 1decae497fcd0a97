"""Tune kappa and the goals by gradient descent through the closed loop (optax).

The hexagon team with the learned value functions runs for a short horizon under the
stack "T2, T3, T4 above T1". The objective is a weighted sum of the final task values,

    L(kappa, goals) = sum_i w_i J_i(x(T)),

differentiated exactly through every QP (implicit KKT VJP) and the lax.scan
(`prioqp_jax.objectives`). We optimize log kappa (kappa > 0) and the three goal positions
with Adam, print and plot the objective per iteration, and, as a check, evaluate L on a
grid of kappa at the initial goals (one vmapped call) to show where the 1-D optimum lies.

    python experiments/tune_kappa.py --out results/tune_kappa [--quick]

Writes OUT/tune_kappa.json and OUT/tune_kappa.png.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import jax

jax.config.update("jax_enable_x64", True)  # scripts may set global config; the library never does

import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402
import optax  # noqa: E402

from prioqp_jax.objectives import final_task_loss, params_of  # noqa: E402
from prioqp_jax.outputs import output_set  # noqa: E402
from prioqp_jax.paper.hexagon import HexagonSettings, hexagon_problem  # noqa: E402
from prioqp_jax.priority import constant_schedule  # noqa: E402
from prioqp_jax.simulate import SimConfig  # noqa: E402


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", default="results/tune_kappa")
    ap.add_argument("--iters", type=int, default=40)
    ap.add_argument("--steps", type=int, default=100, help="rollout steps of dt = 0.02 s")
    ap.add_argument("--lr", type=float, default=0.05)
    ap.add_argument("--quick", action="store_true", help="8 iterations, 50 steps")
    args = ap.parse_args(argv)
    if args.quick:
        args.iters, args.steps = 8, 50

    scenario, config = hexagon_problem(HexagonSettings(value_functions="learned"))
    schedule = constant_schedule(((1, 2, 3), (0,)), 4, 1e-2, dtype=jnp.float64)
    scenario = scenario.replace(schedule=schedule, kappa=jnp.asarray(1.0))
    config = SimConfig(controller=config.controller, dt=0.02, num_steps=args.steps,
                       record_every=args.steps)
    # The formation energy is ~1e2 at the start and the goal values ~1: weight so both count.
    weights = jnp.array([0.05, 1.0, 1.0, 1.0])
    p0 = params_of(scenario)

    def pack(p):
        return {"log_kappa": jnp.log(p.kappa), "goals": p.goals[1:]}

    def unpack(theta):
        return p0._replace(kappa=jnp.exp(theta["log_kappa"]), goals=(None, *theta["goals"]))

    def objective(theta):
        return final_task_loss(unpack(theta), scenario, config, weights)

    value_and_grad = jax.jit(jax.value_and_grad(objective))
    theta = pack(p0)
    opt = optax.adam(args.lr)
    state = opt.init(theta)
    t0 = time.perf_counter()
    jax.block_until_ready(value_and_grad(theta))
    compile_s = time.perf_counter() - t0
    history = []
    t0 = time.perf_counter()
    for it in range(args.iters):
        val, grad = value_and_grad(theta)
        history.append({"iter": it, "objective": float(val),
                        "kappa": float(jnp.exp(theta["log_kappa"])),
                        "goals": np.asarray(jnp.stack(theta["goals"])).tolist()})
        print(f"iter {it:3d}  objective {float(val):.6f}  kappa {history[-1]['kappa']:.4g}",
              flush=True)
        updates, state = opt.update(grad, state, theta)
        theta = optax.apply_updates(theta, updates)
    run_s = time.perf_counter() - t0

    grid = jnp.logspace(-1, 2, 13)
    sweep = jax.jit(jax.vmap(lambda k: objective({**pack(p0), "log_kappa": jnp.log(k)})))(grid)

    out = Path(args.out)
    result = {"history": history, "kappa_grid": np.asarray(grid).tolist(),
              "objective_on_grid": np.asarray(sweep).tolist(), "compile_s": compile_s,
              "run_s": run_s, "steps": args.steps, "dt": config.dt,
              "weights": np.asarray(weights).tolist()}

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(1, 2, figsize=(10, 3.6))
    ax[0].plot([h["objective"] for h in history], "o-")
    ax[0].set_xlabel("Adam iteration")
    ax[0].set_ylabel("sum_i w_i J_i(x(T))")
    ax[0].set_title("gradient descent on log kappa and the goals")
    ax[1].semilogx(np.asarray(grid), np.asarray(sweep), "s-", label="grid (initial goals)")
    ax[1].axvline(history[0]["kappa"], color="k", ls=":", label="start")
    ax[1].set_xlabel("kappa")
    ax[1].legend()
    fig.tight_layout()
    with output_set() as outs:  # both files, or neither (a previous pair is kept)
        outs.write_text(out / "tune_kappa.json", json.dumps(result, indent=1))
        fig.savefig(outs.path(out / "tune_kappa.png"), dpi=120)
    print(f"objective {history[0]['objective']:.5f} -> {history[-1]['objective']:.5f} in "
          f"{args.iters} iterations (compile {compile_s:.1f} s, run {run_s:.1f} s); "
          f"wrote {out / 'tune_kappa.json'}, {out / 'tune_kappa.png'}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
