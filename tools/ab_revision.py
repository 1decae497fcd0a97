"""A/B: ``solve_qp_batch`` of a git revision against the working tree, in one process.

On a shared machine the same code runs at rates 1.5x apart from one process to the next,
so a change of a few percent only shows when both versions run in the same process, in
alternating rounds. This script exports ``prioqp_jax`` at ``--rev`` (``git archive``) under
another package name, imports it next to the working tree's package, checks the answers
first (statuses, ``z``, and where ``z`` differs, both against DAQP), then times the two in
``--rounds`` alternating rounds on the paper family (N = 6, M = 4) and reports the ratio of
the working tree's time to the revision's per round (median and range) and of the best
times. Writes ``ab_revision.json``.

    taskset -c 0 python tools/ab_revision.py --rev HEAD~1 --out results/benchmarks

``--workload montecarlo`` times the closed loop instead: the Monte-Carlo study's rollout
(``prioqp montecarlo``'s teams at seed 0, ``--teams`` teams, ``--steps`` steps of ``--dt``)
as each version builds and runs it; its answers are each version's failed steps and the
largest difference of the final states. Writes ``ab_revision_montecarlo.json``.

    python tools/ab_revision.py --rev HEAD~1 --workload montecarlo --teams 300 --steps 3000 \
        --rounds 2

``--workload hexagon`` times the closed-loop benchmark's rollout
(``benchmarks/closed_loop.py``: the hexagon scenario with the learned networks, ``--batch``
teams from perturbed starts, ``--steps`` steps of 10 ms, the teams split over every device),
as each version builds and runs it; answers as for ``montecarlo``. Run it with one CPU
device per core, as the benchmark does. Writes ``ab_revision_hexagon.json``.

    XLA_FLAGS=--xla_force_host_platform_device_count=2 python tools/ab_revision.py \
        --rev HEAD~1 --workload hexagon --batch 65536 --steps 20 --dtype float32 --rounds 10
"""

from __future__ import annotations

import argparse
import importlib
import io
import os
import re
import subprocess
import sys
import tarfile
import tempfile
import time
from pathlib import Path

import jax

jax.config.update("jax_enable_x64", True)

import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

import prioqp_jax  # noqa: E402
from prioqp_jax.outputs import check_output_dir, output_set  # noqa: E402
from prioqp_jax.qp.problems import controller_family, reference_solve, relative_error  # noqa: E402

_REPO = Path(__file__).resolve().parents[1]
_ALIAS = "prioqp_jax_rev"
#: The closed-loop benchmark's time step (``benchmarks/closed_loop.py``'s ``DT``), s.
HEXAGON_DT = 0.01


def import_revision(rev: str, into: str):
    """``prioqp_jax`` as of ``rev``, importable as ``prioqp_jax_rev`` (imports rewritten)."""
    try:
        tar = subprocess.run(["git", "-C", str(_REPO), "archive", rev, "prioqp_jax"],
                             check=True, capture_output=True).stdout
    except subprocess.CalledProcessError as e:
        raise SystemExit(f"--rev {rev!r}: {e.stderr.decode().strip()}") from None
    with tarfile.open(fileobj=io.BytesIO(tar)) as t:
        t.extractall(into, filter="data")
    pkg = Path(into) / _ALIAS
    (Path(into) / "prioqp_jax").rename(pkg)
    for f in pkg.rglob("*.py"):
        f.write_text(re.sub(r"\bprioqp_jax\b", _ALIAS, f.read_text()))
    sys.path.insert(0, into)
    import importlib

    return importlib.import_module(_ALIAS)


def alternating_rounds(fns: dict, rounds: int) -> dict:
    """Seconds of each call of ``fns`` (name -> thunk), in ``rounds`` alternating rounds."""
    times = {k: [] for k in fns}
    for _ in range(rounds):
        for k, f in fns.items():
            t = time.perf_counter()
            jax.block_until_ready(f())
            times[k].append(time.perf_counter() - t)
    return times


def write_json(res: dict, out: Path, name: str) -> None:
    with output_set() as outs:
        path = outs.write_json(out / name, res, indent=1)
    print("wrote", path)


def montecarlo_rollout(pkg, teams: int, steps: int, dt: float, dtype: str):
    """A jitted rollout of the Monte-Carlo study's first ``teams`` teams (seed 0) as the
    package ``pkg`` builds and runs it, and its argument."""
    mc = importlib.import_module(pkg.__name__ + ".paper.montecarlo")
    sim = importlib.import_module(pkg.__name__ + ".simulate")
    st = mc.MonteCarloSettings(teams=teams, num_steps=steps, dt=dt, chunk=teams, dtype=dtype)
    draw = mc.draw_teams(st, jax.random.PRNGKey(0))
    scen, axes = mc.build_shared_scenarios(draw, st, np.arange(teams))
    config = st.sim_config()
    return jax.jit(lambda sc: sim.simulate_batch(sc, config, in_axes=axes)), scen


def hexagon_rollout(pkg, batch: int, steps: int, dt: float, dtype: str):
    """The closed-loop benchmark's jitted rollout (``benchmarks/closed_loop.py``: ``batch``
    hexagon teams from perturbed starts, the networks stored once, the teams split over
    every device) as the package ``pkg`` builds and runs it, and its argument."""
    hexagon = importlib.import_module(pkg.__name__ + ".paper.hexagon")
    sim = importlib.import_module(pkg.__name__ + ".simulate")
    dist = importlib.import_module(pkg.__name__ + ".distributed")
    build = importlib.import_module(pkg.__name__ + ".scenario.build")
    scenario, config = hexagon.hexagon_problem(hexagon.HexagonSettings(value_functions="learned"))
    scenario = build.cast_floats(scenario, dtype)
    teams = jax.tree_util.tree_map(lambda a: jnp.broadcast_to(a, (batch,) + a.shape), scenario)
    x0 = scenario.x0 + 0.3 * jax.random.normal(jax.random.PRNGKey(0),
                                               (batch, scenario.x0.shape[0]), dtype)
    teams, axes = sim.share_common_leaves(teams.replace(x0=x0))
    cfg = sim.SimConfig(controller=config.controller, dt=dt, num_steps=steps,
                        record_every=steps)
    mesh = dist.team_mesh()
    return jax.jit(dist.sharded_simulator(cfg, mesh, axes)), dist.shard_teams(teams, mesh, axes)


def ab_rollouts(old, args) -> dict:
    """Both versions' rollouts of ``args.workload`` (``montecarlo`` or ``hexagon``):
    answers, then alternating timed rounds."""
    if args.workload == "hexagon":
        teams, dt, build = args.batch, HEXAGON_DT, hexagon_rollout
    else:
        teams, dt, build = args.teams, args.dt, montecarlo_rollout
    fns = {}
    for k, pkg in (("rev", old), ("tree", prioqp_jax)):
        f, scen = build(pkg, teams, args.steps, dt, args.dtype)
        fns[k] = (lambda f=f, scen=scen: f(scen))
    out = {k: jax.block_until_ready(f()) for k, f in fns.items()}  # (compiles)
    xT = {k: np.asarray(v.x[:, -1], np.float64) for k, v in out.items()}
    apart = np.max(np.abs(xT["rev"] - xT["tree"]), axis=1)  # per team
    check = dict(failed_steps={k: int(np.sum(np.asarray(v.failed_steps))) for k, v in out.items()},
                 max_abs_dxT=float(np.max(apart)), teams_apart_1e_6=int(np.sum(apart > 1e-6)))
    print("answers:", check)
    times = alternating_rounds(fns, args.rounds)
    ratio = np.array(times["tree"]) / np.array(times["rev"])
    n = teams * args.steps
    res = dict(rev=args.rev, workload=args.workload, teams=teams, steps=args.steps, dt=dt,
               dtype=args.dtype, rounds=args.rounds,
               devices=[str(d) for d in jax.devices()], load_avg=os.getloadavg(),
               answers=check, team_steps_per_s={k: n / min(v) for k, v in times.items()},
               tree_over_rev_time=dict(per_round=ratio.tolist(),
                                       best=min(times["tree"]) / min(times["rev"])))
    print(f"{args.rev}: {res['team_steps_per_s']['rev']:,.0f} team-steps/s, working tree: "
          f"{res['team_steps_per_s']['tree']:,.0f}; working tree / {args.rev} time per round: "
          + ", ".join(f"{r:.3f}" for r in ratio))
    return res


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--rev", default="HEAD", help="git revision to compare against")
    ap.add_argument("--workload", choices=("qp", "montecarlo", "hexagon"), default="qp")
    ap.add_argument("--batch", type=int, default=32768,
                    help="qp: problems per batch; hexagon: teams")
    ap.add_argument("--teams", type=int, default=300, help="montecarlo: teams")
    ap.add_argument("--steps", type=int, default=3000,
                    help="montecarlo, hexagon: steps")
    ap.add_argument("--dt", type=float, default=0.01, help="montecarlo: time step (s)")
    ap.add_argument("--rounds", type=int, default=15)
    ap.add_argument("--dtype", choices=("float64", "float32"), default="float64")
    ap.add_argument("--out", default="results/benchmarks/")
    args = ap.parse_args()
    if min(args.batch, args.rounds, args.teams, args.steps) < 1 or not args.dt > 0:
        raise SystemExit("--batch, --teams, --steps, --rounds and --dt must be positive")
    try:
        out_dir = check_output_dir(args.out)
    except ValueError as err:
        raise SystemExit(str(err)) from None
    if args.workload in ("montecarlo", "hexagon"):
        with tempfile.TemporaryDirectory() as tmp:
            res = ab_rollouts(import_revision(args.rev, tmp), args)
        write_json(res, out_dir, f"ab_revision_{args.workload}.json")
        return
    with tempfile.TemporaryDirectory() as tmp:
        old = import_revision(args.rev, tmp)
        B = args.batch
        fam = controller_family(np.random.default_rng(0), B, 6, 4, repeat=0)
        data = [jnp.asarray(x, args.dtype) for x in fam[:4]]
        fns = {"rev": lambda: old.solve_qp_batch(*data),
               "tree": lambda: prioqp_jax.solve_qp_batch(*data)}
        out = {k: jax.block_until_ready(f()) for k, f in fns.items()}

        # answers first
        z = {k: np.asarray(v.z, np.float64) for k, v in out.items()}
        same_status = bool(np.array_equal(np.asarray(out["rev"].status),
                                          np.asarray(out["tree"].status)))
        changed = np.flatnonzero(np.any(z["rev"] != z["tree"], axis=1))
        check = dict(same_status=same_status, lanes_with_other_z=int(len(changed)),
                     max_abs_dz=float(np.max(np.abs(z["rev"] - z["tree"]))))
        if len(changed):
            sub = changed[:300]
            X = np.array([reference_solve(*(a[k] for a in fam[:4]))[0] for k in sub])
            tol = 1e-8 if args.dtype == "float64" else 1e-4
            for k in fns:
                e = relative_error(z[k][sub], X)
                check[f"{k}_vs_daqp"] = dict(n=int(len(sub)), within_tol=int(np.sum(e <= tol)),
                                             tol=tol, max_rel_err=float(np.max(e)))
        print("answers:", check)

        times = alternating_rounds(fns, args.rounds)
    ratio = np.array(times["tree"]) / np.array(times["rev"])
    res = dict(rev=args.rev, batch=B, dtype=args.dtype, rounds=args.rounds,
               devices=[str(d) for d in jax.devices()], load_avg=os.getloadavg(),
               answers=check,
               qp_per_s={k: B / min(v) for k, v in times.items()},
               tree_over_rev_time=dict(per_round_median=float(np.median(ratio)),
                                       per_round_min=float(ratio.min()),
                                       per_round_max=float(ratio.max()),
                                       best=min(times["tree"]) / min(times["rev"])))
    print(f"{args.rev}: {res['qp_per_s']['rev']:,.0f} QP/s, working tree: "
          f"{res['qp_per_s']['tree']:,.0f} QP/s; working tree / {args.rev} time per round: "
          f"median {np.median(ratio):.3f} (range {ratio.min():.3f}-{ratio.max():.3f})")
    write_json(res, out_dir, "ab_revision.json")


if __name__ == "__main__":
    main()
