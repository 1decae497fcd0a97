"""Where the Monte-Carlo's closed loop spends its time: the rate at several phases of the rollout.

The rate of ``prioqp montecarlo`` changes along the horizon (moving teams change faces at
every step, teams at rest keep or alternate between faces), so one rollout's average hides
where the time goes. This script rolls out ``--teams`` teams of the study (seed 0, the
default settings) once, recording their states every ``--every`` steps; then, from each
recorded state, it times ``--steps`` steps of a batch of ``--batch`` teams (those teams
repeated, so the batch has the study's chunk width) in ``--rounds`` rounds, one compiled
program for all phases. Answers first: the failed QP steps of every timed rollout (must be
0). Writes ``montecarlo_phases.json``.

    python tools/montecarlo_phases.py --teams 300 --every 600 --batch 2000 --steps 200
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import time

import jax

jax.config.update("jax_enable_x64", True)

import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

from prioqp_jax.outputs import check_output_dir, output_set  # noqa: E402
from prioqp_jax.paper.montecarlo import (  # noqa: E402
    DEFAULT_STEPS,
    MonteCarloSettings,
    build_shared_scenarios,
    draw_teams,
)
from prioqp_jax.simulate import simulate_batch  # noqa: E402


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--teams", type=int, default=300, help="teams rolled out (distinct)")
    ap.add_argument("--every", type=int, default=600, help="steps between recorded phases")
    ap.add_argument("--horizon", type=int, default=DEFAULT_STEPS, help="steps of the rollout")
    ap.add_argument("--batch", type=int, default=2000, help="teams per timed batch")
    ap.add_argument("--steps", type=int, default=200, help="steps timed from each phase")
    ap.add_argument("--rounds", type=int, default=2)
    ap.add_argument("--out", default="results/benchmarks/")
    args = ap.parse_args()
    if min(args.teams, args.every, args.batch, args.steps, args.rounds) < 1 \
            or args.horizon % args.every:
        raise SystemExit("sizes must be positive and --every must divide --horizon")
    try:
        out_dir = check_output_dir(args.out)
    except ValueError as err:
        raise SystemExit(str(err)) from None

    st = MonteCarloSettings(teams=args.teams, num_steps=args.horizon, chunk=args.teams)
    draw = draw_teams(st, jax.random.PRNGKey(0))
    scen, axes = build_shared_scenarios(draw, st, np.arange(args.teams))
    config = dataclasses.replace(st.sim_config(), record_every=args.every)
    frames = np.asarray(simulate_batch(scen, config, in_axes=axes).x)  # (teams, F, 12)

    idx = np.arange(args.batch) % args.teams
    batch, axes = build_shared_scenarios(draw, st, idx)
    short = dataclasses.replace(st.sim_config(), num_steps=args.steps,
                                record_every=args.steps)
    run = lambda sc: simulate_batch(sc, short, in_axes=axes)  # noqa: E731 (compiled once)
    phases = []
    for f in range(frames.shape[1] - 1):  # (the last frame ends the horizon)
        sc = batch.replace(x0=jnp.asarray(frames[idx, f]))
        failed = int(np.sum(np.asarray(jax.block_until_ready(run(sc)).failed_steps)))
        times = []
        for _ in range(args.rounds):
            t = time.perf_counter()
            jax.block_until_ready(run(sc))
            times.append(time.perf_counter() - t)
        rate = args.batch * args.steps / min(times)
        phases.append(dict(step=f * args.every, failed_steps=failed, seconds=times,
                           team_steps_per_s=rate))
        print(f"from step {f * args.every:5d}: {rate:9,.0f} team-steps/s, "
              f"failed steps {failed}", flush=True)
    res = dict(teams=args.teams, batch=args.batch, steps=args.steps, every=args.every,
               dt=st.dt, devices=[str(d) for d in jax.devices()], load_avg=os.getloadavg(),
               phases=phases)
    with output_set() as outs:
        path = outs.write_json(out_dir / "montecarlo_phases.json", res, indent=1)
    print("wrote", path)


if __name__ == "__main__":
    main()
