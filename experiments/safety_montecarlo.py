"""Issue 6: zero safety violations over a Monte-Carlo batch of random teams.

Random 6-robot teams (positions at least 1.5 r apart, random goals, one of the three hexagon
stacks each) run with pairwise CBF rows (radius r) and an arena box as hard QP rows; the
distance of every pair is checked at every step (record_every = 1). The same batch without
the safety rows is run for contrast.

    python experiments/safety_montecarlo.py [--teams 1000] [--steps 300] [--radius 0.3]
        [--chunk 250] [--out results/safety_montecarlo.json]
"""

import argparse
import json
import time
from pathlib import Path

import jax

jax.config.update("jax_enable_x64", True)  # entry point: allowed to set global config

import numpy as np  # noqa: E402

from prioqp_jax.controller import ControllerConfig  # noqa: E402
from prioqp_jax.dynamics import single_integrator_team  # noqa: E402
from prioqp_jax.outputs import output_set  # noqa: E402
from prioqp_jax.paper.hexagon import random_hexagon_teams  # noqa: E402
from prioqp_jax.safety import min_pair_distance, safety_constraints  # noqa: E402
from prioqp_jax.simulate import SimConfig, simulate_batch  # noqa: E402

ARENA = ((-2.5, -2.5), (2.5, 2.5))


def run(teams, steps, radius, chunk, safe, seed=0):
    safety = (safety_constraints(6, radius=radius, arena=ARENA, gamma=5.0) if safe else None)
    cfg = SimConfig(ControllerConfig(single_integrator_team(6), speed_limit=0.5,
                                     rate_limit=0.5, safety=safety),
                    dt=0.01, num_steps=steps, record_every=1)
    dmin, box, failed = [], [], 0
    t0 = time.perf_counter()
    for c in range(0, teams, chunk):
        batch = random_hexagon_teams(chunk, seed=seed + c, min_separation=1.5 * radius)
        traj = jax.block_until_ready(simulate_batch(batch, cfg))
        pos = np.asarray(traj.x).reshape(chunk, steps + 1, 6, 2)
        dmin.append(min_pair_distance(pos).min(axis=1))  # per team, over every step
        box.append(np.abs(pos).max(axis=(1, 2, 3)))
        failed += int(np.sum(traj.failed_steps))
    dmin, box = np.concatenate(dmin)[:teams], np.concatenate(box)[:teams]
    return {
        "safety_rows": safe, "teams": teams, "steps": steps, "dt": 0.01, "radius": radius,
        "states_checked": teams * (steps + 1),
        "min_pair_distance": float(dmin.min()),
        "teams_violating": int(np.sum(dmin < radius - 1e-9)),
        "teams_within_5pct_of_radius": int(np.sum(dmin < 1.05 * radius)),
        "max_abs_coordinate": float(box.max()),
        "failed_qp_steps": failed, "wall_s": time.perf_counter() - t0,
    }


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--teams", type=int, default=1000)
    ap.add_argument("--steps", type=int, default=300)
    ap.add_argument("--radius", type=float, default=0.3)
    ap.add_argument("--chunk", type=int, default=250)
    ap.add_argument("--out", default="results/safety_montecarlo.json")
    a = ap.parse_args()
    if a.teams % a.chunk:
        raise SystemExit("--teams must be a multiple of --chunk")
    res = {"with_safety": run(a.teams, a.steps, a.radius, a.chunk, True),
           "without_safety": run(a.teams, a.steps, a.radius, a.chunk, False),
           "arena": ARENA, "jax": jax.__version__, "devices": [str(d) for d in jax.devices()]}
    with output_set() as outs:  # replaces a previous result whole or not at all
        outs.write_text(Path(a.out), json.dumps(res, indent=1))
    print(json.dumps(res, indent=1))


if __name__ == "__main__":
    main()
