"""Closed-loop throughput: team-steps per second of the hexagon scenario (learned tasks).

One team-step = one control step of one 6-robot team: 4 learned value networks (value and
gradient), the QP rows, one prioritized QP (16 variables, 7 rows and 12 speed-limit
bounds), one Euler step.

Measured, side by side in the same run (same machine load):
    ours          `vmap(rollout)` with the default active-set solver (`solve_qp`)
    rows-only     the same rollout with the QP replaced by a clipped linear map of its rows
                  (networks, gradients, assembly, integration): the QP's share of a step
    ours+osqp     the same pipeline with `solver_method="osqp"` (jaxopt's OSQP)
    ours+qpax     the same rows and rollout, each QP solved by `qpax.solve_qp` (interior point)
    numpy+osqp    a conventional loop: per step, rows from a jitted JAX function, then the
                  `osqp` package (warm-started, matrices updated in place), one team
over batch sizes and float32/float64, compile time apart; scaling in N robots and M tasks
(M learned go-to-goal tasks on N robots); the achieved FLOP/s (XLA cost analysis of the
compiled rollout) next to a matrix multiply measured in the same run.

Before timing, every peer's final states are checked against ours (OSQP and qpax to their
accuracy). Writes OUT/closed_loop.json and OUT/closed_loop.png.

    python benchmarks/closed_loop.py [--quick] [--host-devices N] [--out results/benchmarks]

The teams are split over one forced CPU device per core (`prioqp_jax.distributed`: each
device rolls out its slice as its own program; a batch that is not a multiple of the
device count, such as 1, runs on one device); ``--host-devices 1`` runs one device with
XLA's intra-op threads on all cores instead. On 2 cores one device per core ran our
rollout 1.03x-2.9x as fast as one device (two alternating rounds, batches 4,096 and
65,536, float32 and float64) and the rows-only rollout at the same rate
(`benchmarks/RESULTS_closed_loop.md`).
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import time
from dataclasses import replace
from pathlib import Path


def _host_devices(argv) -> int:
    """``--host-devices N`` from the command line, by default one per core (read before
    jax is imported: XLA takes the number of CPU devices from XLA_FLAGS at start-up)."""
    for i, a in enumerate(argv):
        if a.startswith("--host-devices"):
            value = a.split("=", 1)[1] if "=" in a else (argv[i + 1] if i + 1 < len(argv) else "")
            try:
                return max(1, int(value))
            except ValueError:
                raise SystemExit(f"closed_loop.py: error: --host-devices must be an integer, "
                                 f"got {value!r}") from None
    from prioqp_jax.distributed import available_cores  # (jax's CPU devices not made yet)

    return available_cores()


HOST_DEVICES = _host_devices(sys.argv[1:]) if __name__ == "__main__" else 1
if HOST_DEVICES > 1 and "xla_force_host_platform_device_count" not in os.environ.get(
        "XLA_FLAGS", ""):
    os.environ["XLA_FLAGS"] = (os.environ.get("XLA_FLAGS", "") + " --xla_force_host_platform_"
                               f"device_count={HOST_DEVICES}").strip()

import jax  # noqa: E402

jax.config.update("jax_enable_x64", True)  # scripts may; float32 runs cast their arrays

import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

from prioqp_jax.controller import ControllerConfig, build_qp  # noqa: E402
from prioqp_jax.distributed import shard_teams, sharded_simulator, team_mesh  # noqa: E402
from prioqp_jax.dynamics import single_integrator_team  # noqa: E402
from prioqp_jax.paper.hexagon import HexagonSettings, hexagon_problem  # noqa: E402
from prioqp_jax.priority import constant_schedule  # noqa: E402
from prioqp_jax.simulate import (  # noqa: E402
    Scenario,
    SimConfig,
    rollout,
    share_common_leaves,
    team_view,
)

DT = 0.01


def cast(tree, dtype):
    return jax.tree_util.tree_map(
        lambda a: a.astype(dtype) if jnp.issubdtype(jnp.asarray(a).dtype, jnp.floating) else a,
        tree)


def hexagon_batch(B: int, dtype, key) -> tuple[Scenario, Scenario, ControllerConfig]:
    """B hexagon teams (perturbed starts), networks stored once: (batch, in_axes, controller)."""
    scenario, config = hexagon_problem(HexagonSettings(value_functions="learned"))
    scenario = cast(scenario, dtype)
    batch = jax.tree_util.tree_map(lambda a: jnp.broadcast_to(a, (B,) + a.shape), scenario)
    x0 = scenario.x0 + 0.3 * jax.random.normal(key, (B, scenario.x0.shape[0]), dtype)
    # the networks (the same for every team) are stored once: see share_common_leaves
    return (*share_common_leaves(batch.replace(x0=x0)), config.controller)


def scaling_batch(N: int, M: int, B: int, dtype, key):
    """M learned go-to-goal tasks (task j drives robot j mod N) on N robots."""
    from prioqp_jax.learning import learned_go_to_goal_task

    k1, k2 = jax.random.split(key)
    goals = jax.random.uniform(k1, (M, 2), jnp.float64, -2, 2)
    tasks = tuple(learned_go_to_goal_task(j % N, goals[j], N) for j in range(M))
    half = M // 2
    schedule = constant_schedule((tuple(range(half)), tuple(range(half, M))), M, 0.05)
    x0 = jax.random.uniform(k2, (2 * N,), jnp.float64, -2, 2)
    scen = cast(Scenario(x0=x0, tasks=tasks, schedule=schedule, kappa=jnp.asarray(10.0)), dtype)
    batch = jax.tree_util.tree_map(lambda a: jnp.broadcast_to(a, (B,) + a.shape), scen)
    ctrl = ControllerConfig(dynamics=single_integrator_team(N), speed_limit=0.5, rate_limit=0.5)
    return (*share_common_leaves(batch), ctrl)


def devices_for(batch: int) -> int:
    """The devices a batch of ours or rows-only is split over: all of them, or one where
    the batch is not a multiple of their count (a single team)."""
    n = len(jax.devices())
    return n if batch % n == 0 else 1


def rollout_fn(controller: ControllerConfig, steps: int, solver: str, in_axes, batch: int):
    """A jitted batched rollout of ``batch`` teams returning final states and the
    failed-step count (``in_axes``: which scenario leaves are batched, from
    `share_common_leaves`)."""
    if solver == "ours" and devices_for(batch) > 1:
        # teams split over the devices (`prioqp_jax.distributed`), networks replicated
        cfg = SimConfig(controller=controller, dt=DT, num_steps=steps, record_every=steps)
        mesh = team_mesh()
        sim = sharded_simulator(cfg, mesh, in_axes)

        def run(s):
            tr = sim(s)
            return tr.x[:, -1], jnp.sum(tr.failed_steps)

        return jax.jit(run), lambda s: shard_teams(s, mesh, in_axes)
    if solver in ("ours", "ours+osqp"):
        ctrl = controller if solver == "ours" else replace(controller, solver_method="osqp")
        cfg = SimConfig(controller=ctrl, dt=DT, num_steps=steps, record_every=steps)

        def run(s):
            tr = jax.vmap(lambda one: rollout(one, cfg), in_axes=(in_axes,))(s)
            return tr.x[:, -1], jnp.sum(tr.failed_steps)

        return jax.jit(run), None
    if solver == "rows-only":
        # The same rollout with the QP replaced by a clipped linear map of its rows: the
        # networks, their gradients, the row assembly and the integration, nothing else.
        m = controller.dynamics.control_dim
        vmax = controller.speed_limit

        def one(s):
            def step(x, k):
                K, mask = s.schedule.at(k * DT)
                qp, _ = build_qp(controller, x, s.tasks, K, s.kappa, mask)
                u = jnp.clip(-0.01 * (qp.G[:, :m].T @ jnp.where(jnp.isfinite(qp.h), qp.h, 0.0)),
                             -vmax, vmax)
                return controller.dynamics.step(x, u, DT), None
            return jax.lax.scan(step, s.x0, jnp.arange(steps))[0]

        def run(s):
            x = jax.vmap(one, in_axes=(in_axes,))(s)
            return x, jnp.zeros((), jnp.int32)

        if devices_for(batch) > 1:
            mesh = team_mesh()
            split = jax.sharding.NamedSharding(mesh, jax.sharding.PartitionSpec("teams"))
            return jax.jit(run, out_shardings=(split, None)), lambda s: shard_teams(s, mesh,
                                                                                    in_axes)
        return jax.jit(run), None
    if solver == "ours+qpax":
        import qpax

        def one(s):
            def step(x, k):
                K, mask = s.schedule.at(k * DT)
                qp, _ = build_qp(controller, x, s.tasks, K, s.kappa, mask)
                n = qp.q.shape[0]
                G, h = bounds_as_rows(qp, controller)  # qpax has no bounds
                z, *_rest, converged, _ = qpax.solve_qp(
                    jnp.diag(qp.P), qp.q, jnp.zeros((0, n), x.dtype), jnp.zeros((0,), x.dtype),
                    G, h)
                u = z[: controller.dynamics.control_dim]
                return controller.dynamics.step(x, u, DT), ~jnp.asarray(converged).astype(bool)
            x, bad = jax.lax.scan(step, s.x0, jnp.arange(steps))
            return x, jnp.sum(bad)

        def run(s):
            x, bad = jax.vmap(one, in_axes=(in_axes,))(s)
            return x, jnp.sum(bad)

        return jax.jit(run), None
    raise ValueError(solver)


def bounds_as_rows(qp, controller: ControllerConfig):
    """``(G, h)`` with the input bounds ``lb <= u <= ub`` (the first ``m`` variables) appended
    as rows, for solvers without bounds."""
    if qp.lb is None:
        return qp.G, qp.h
    m = controller.dynamics.control_dim
    E = jnp.eye(m, qp.q.shape[0], dtype=qp.G.dtype)
    return (jnp.concatenate([qp.G, E, -E]),
            jnp.concatenate([qp.h, qp.ub[:m], -qp.lb[:m]]))


def numpy_osqp_loop(scenario1: Scenario, controller: ControllerConfig, steps: int):
    """The conventional per-step loop for one team: jitted rows, then the osqp package."""
    import osqp
    import scipy.sparse as sp

    K, mask = scenario1.schedule.at(jnp.zeros((), scenario1.x0.dtype))  # one stack
    rows = jax.jit(lambda x: build_qp(controller, x, scenario1.tasks, K, scenario1.kappa,
                                      mask)[0])
    x = np.asarray(scenario1.x0, np.float64)
    qp = rows(jnp.asarray(x, scenario1.x0.dtype))
    k, n = qp.G.shape

    def constraints(qp):
        """OSQP's ``l <= A z <= u``: the rows, then every variable's bounds (+-inf: none)."""
        lb = np.full(n, -np.inf) if qp.lb is None else np.asarray(qp.lb, np.float64)
        ub = np.full(n, np.inf) if qp.ub is None else np.asarray(qp.ub, np.float64)
        A = np.vstack([np.asarray(qp.G, np.float64), np.eye(n)])
        return A, np.concatenate([np.full(k, -np.inf), lb]), np.concatenate(
            [np.asarray(qp.h, np.float64), ub])

    A, lo, hi = constraints(qp)
    pattern = sp.csc_matrix(np.ones_like(A))  # dense pattern: values change every step
    solver = osqp.OSQP()
    solver.setup(P=sp.diags(np.asarray(qp.P, np.float64)).tocsc(), q=np.asarray(qp.q, float),
                 A=pattern, l=lo, u=hi, verbose=False, eps_abs=1e-6, eps_rel=1e-6, polish=True)
    m = controller.dynamics.control_dim
    t0 = time.perf_counter()
    for _ in range(steps):
        qp = rows(jnp.asarray(x, scenario1.x0.dtype))
        A, lo, hi = constraints(qp)
        solver.update(Ax=A.T.reshape(-1), l=lo, u=hi)  # CSC column order
        res = solver.solve()
        x = x + DT * res.x[:m]
    return x, time.perf_counter() - t0


def time_call(fn_place, arg, reps: int):
    """Compile ``fn`` apart, one warm-up call, then the best of ``reps`` timed calls (``place``
    puts the argument on the devices first, outside the timing)."""
    fn, place = fn_place
    if place is not None:
        arg = jax.block_until_ready(place(arg))
    t0 = time.perf_counter()
    compiled = fn.lower(arg).compile()
    compile_s = time.perf_counter() - t0
    out = jax.block_until_ready(compiled(arg))  # warm-up
    best = np.inf
    for _ in range(reps):
        t0 = time.perf_counter()
        jax.block_until_ready(compiled(arg))
        best = min(best, time.perf_counter() - t0)
    flops = None
    try:
        ca = compiled.cost_analysis()
        ca = ca[0] if isinstance(ca, list) else ca
        # (the cost of one device's program: a sharded rollout runs one per device)
        flops = float(ca.get("flops", 0.0)) * (1 if place is None else len(jax.devices()))
        flops = flops or None
    except Exception:  # cost analysis is best-effort, backend dependent
        pass
    return out, compile_s, best, flops


def matmul_gflops(n: int = 1024, dtype=jnp.float32) -> float:
    a = jnp.ones((n, n), dtype)
    f = jax.jit(lambda a: a @ a)
    jax.block_until_ready(f(a))
    best = np.inf
    for _ in range(5):
        t0 = time.perf_counter()
        jax.block_until_ready(f(a))
        best = min(best, time.perf_counter() - t0)
    return 2 * n**3 / best / 1e9


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", default="results/benchmarks")
    ap.add_argument("--quick", action="store_true", help="small batches, few steps")
    ap.add_argument("--steps", type=int, default=None)
    ap.add_argument("--batches", type=str, default=None, help="comma list, e.g. 1,64,1024")
    ap.add_argument("--solvers", type=str,
                    default="ours,rows-only,ours+osqp,ours+qpax,numpy+osqp")
    ap.add_argument("--host-devices", type=int, default=HOST_DEVICES,
                    help="split the teams over N forced CPU devices (default: one per "
                         "core; 1: one device with XLA's intra-op threads on all cores)")
    ap.add_argument("--dtypes", type=str, default="float32,float64")
    ap.add_argument("--scaling-n", type=str, default=None, help="comma list of robot counts")
    ap.add_argument("--scaling-m", type=str, default=None, help="comma list of task counts")
    ap.add_argument("--scaling-batch", type=int, default=None,
                    help="teams per scaling point (default 64 with --quick, else 1024)")
    args = ap.parse_args(argv)
    quick = args.quick
    steps = args.steps or (10 if quick else 50)
    batches = [1, 64, 1024] if quick else [1, 16, 256, 4096, 65536]
    if args.batches:
        batches = [int(v) for v in args.batches.split(",")]
    solvers = args.solvers.split(",")
    dtypes = args.dtypes.split(",")
    ns = (6, 24, 96) if quick else (6, 12, 24, 48, 96)
    ms = (4, 16) if quick else (4, 8, 16)
    if args.scaling_n is not None:
        ns = tuple(int(v) for v in args.scaling_n.split(",") if v)
    if args.scaling_m is not None:
        ms = tuple(int(v) for v in args.scaling_m.split(",") if v)
    peer_batches = [1, 64] if quick else [1, 256]
    reps = 2 if quick else 3
    key = jax.random.PRNGKey(0)
    info = {"machine": platform.machine(), "processor": platform.processor(),
            "cpus": os.cpu_count(), "python": platform.python_version(),
            "jax": jax.__version__, "backend": jax.default_backend(),
            "devices": len(jax.devices()), "loadavg_start": os.getloadavg(),
            "parallelism": (f"teams split over {len(jax.devices())} forced CPU devices "
                            "(XLA_FLAGS=--xla_force_host_platform_device_count)"
                            if len(jax.devices()) > 1 else
                            "one CPU device; XLA's intra-op threads on all cores"),
            "steps_per_rollout": steps, "dt": DT, "quick": quick}
    print(json.dumps(info))
    results = {"info": info, "runs": [], "scaling": [], "agreement": {}}

    # -- agreement before timing (float64, batch 4, and the numpy loop on team 0)
    scen, axes, ctrl = hexagon_batch(4, jnp.float64, key)
    def call(fn_place, arg):
        fn, place = fn_place
        return fn(arg if place is None else place(arg))

    ref, bad = call(rollout_fn(ctrl, steps, "ours", axes, 4), scen)
    assert int(bad) == 0, "our pipeline reported failed steps"
    for peer in [p for p in ("ours+osqp", "ours+qpax") if p in solvers]:
        x, pbad = call(rollout_fn(ctrl, steps, peer, axes, 4), scen)
        diff = float(jnp.max(jnp.abs(x - ref)))
        results["agreement"][peer] = {"max_abs_state_diff": diff, "failed_steps": int(pbad),
                                      "agrees": diff < 1e-3}
    x_np, _ = numpy_osqp_loop(team_view(scen, axes), ctrl, steps)
    diff = float(np.max(np.abs(x_np - np.asarray(ref[0]))))
    results["agreement"]["numpy+osqp"] = {"max_abs_state_diff": diff, "agrees": diff < 1e-3}
    # A peer that disagrees (or reports failed steps) is still timed, but flagged here and
    # in the JSON: its throughput is then not a like-for-like number.
    print("agreement:", json.dumps(results["agreement"]))

    results["matmul_gflops"] = {"float32": matmul_gflops(1024, jnp.float32),
                                "float64": matmul_gflops(1024, jnp.float64)}
    print("matmul GFLOP/s:", results["matmul_gflops"])

    def record(solver, dtype, B, compile_s, run_s, flops, failed):
        row = {"solver": solver, "dtype": dtype, "batch": B,
               "devices": devices_for(B) if solver in ("ours", "rows-only") else 1,
               "compile_s": compile_s,
               "run_s": run_s, "team_steps_per_s": B * steps / run_s, "failed": failed,
               "flops_per_team_step": None if flops is None else flops / (B * steps),
               "gflops": None if flops is None else flops / run_s / 1e9}
        results["runs"].append(row)
        print(f"{solver:11s} {dtype:8s} B={B:6d}  compile {compile_s:6.1f} s  "
              f"{row['team_steps_per_s']:12.0f} team-steps/s  failed {failed}"
              + ("" if row["gflops"] is None else
                 f"  {row['gflops']:.2f} GFLOP/s ({row['flops_per_team_step']:.0f} "
                 f"FLOP/team-step, XLA cost analysis)"), flush=True)

    for dname, dtype in [d for d in (("float32", jnp.float32), ("float64", jnp.float64))
                         if d[0] in dtypes]:
        for B in batches:
            scen, axes, ctrl = hexagon_batch(B, dtype, key)
            for solver in [v for v in ("ours", "rows-only", "ours+osqp", "ours+qpax")
                           if v in solvers]:
                if solver not in ("ours", "rows-only") and B not in peer_batches:
                    continue
                try:
                    (x, bad), c, r, fl = time_call(rollout_fn(ctrl, steps, solver, axes, B),
                                                   scen, reps)
                except Exception as e:  # a peer that cannot run this case: say why, go on
                    msg = f"{type(e).__name__}: {str(e).splitlines()[0][:300]}"
                    results["runs"].append({"solver": solver, "dtype": dname, "batch": B,
                                            "error": msg})
                    print(f"{solver:11s} {dname:8s} B={B:6d}  FAILED: {msg}", flush=True)
                    continue
                record(solver, dname, B, c, r, fl, int(bad))
        if "numpy+osqp" in solvers:
            scen, axes, ctrl = hexagon_batch(1, dtype, key)
            _, wall = numpy_osqp_loop(team_view(scen, axes), ctrl, steps)
            record("numpy+osqp", dname, 1, 0.0, wall, None, 0)

    Bs = args.scaling_batch or (64 if quick else 1024)
    for N in ns:
        for M in ms:
            scen, axes, ctrl = scaling_batch(N, M, Bs, jnp.float32, key)
            (x, bad), c, r, fl = time_call(rollout_fn(ctrl, steps, "ours", axes, Bs), scen,
                                          reps)
            row = {"N": N, "M": M, "batch": Bs, "devices": devices_for(Bs),
                   "compile_s": c, "team_steps_per_s":
                   Bs * steps / r, "failed": int(bad)}
            results["scaling"].append(row)
            print(f"scaling N={N:3d} M={M:2d}: {row['team_steps_per_s']:10.0f} team-steps/s "
                  f"(compile {c:.1f} s, failed {row['failed']})", flush=True)
    info["loadavg_end"] = os.getloadavg()

    def best(solver, dtype):
        rows = [r for r in results["runs"] if r["solver"] == solver and r["dtype"] == dtype
                and "error" not in r]
        return max(rows, key=lambda r: r["team_steps_per_s"]) if rows else None

    ratios = {}
    for dname in ("float32", "float64"):
        ours = best("ours", dname)
        if ours is None:
            continue
        for peer in ("ours+osqp", "ours+qpax", "numpy+osqp"):
            p = best(peer, dname)
            if p is None:
                continue
            # Ratios at the same batch for the JAX peers, best-vs-loop for the numpy loop.
            same = [r for r in results["runs"] if r["solver"] == "ours" and r["dtype"] == dname
                    and r["batch"] == p["batch"] and "error" not in r]
            if not same:
                continue
            ratios[f"{dname} ours/{peer} (batch {p['batch']})"] = (
                same[0]["team_steps_per_s"] / p["team_steps_per_s"])
        loop = best("numpy+osqp", dname)
        if loop is not None:
            ratios[f"{dname} ours best (batch {ours['batch']}) / numpy+osqp"] = (
                ours["team_steps_per_s"] / loop["team_steps_per_s"])
    # the QP's share of a team-step: 1 - (rows-only time) / (full time), same dtype and batch
    for dname in ("float32", "float64"):
        for r in [r for r in results["runs"] if r["solver"] == "ours" and r["dtype"] == dname
                  and "error" not in r]:
            rows = [q for q in results["runs"] if q["solver"] == "rows-only"
                    and q["dtype"] == dname and q["batch"] == r["batch"] and "error" not in q]
            if rows:
                share = 1 - rows[0]["team_steps_per_s"] ** -1 / r["team_steps_per_s"] ** -1
                r["qp_share"] = share
                ratios[f"{dname} QP share of a team-step (batch {r['batch']})"] = share
    results["ratios"] = ratios
    for k, v in ratios.items():
        print(f"ratio {k}: {v:.3g}")

    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    (out / "closed_loop.json").write_text(json.dumps(results, indent=1))
    plot(results, out / "closed_loop.png")
    print(f"wrote {out / 'closed_loop.json'}, {out / 'closed_loop.png'}")
    return 0


def plot(results, path):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(1, 2, figsize=(11, 4))
    for (solver, dtype), style in zip(
            [(s, d) for s in ("ours", "ours+osqp", "ours+qpax", "numpy+osqp")
             for d in ("float32", "float64")], ["o-", "o--", "s-", "s--", "^-", "^--", "x", "+"],
            strict=True):
        rows = [r for r in results["runs"] if r["solver"] == solver and r["dtype"] == dtype
                and "error" not in r]
        if rows:
            ax[0].loglog([r["batch"] for r in rows], [r["team_steps_per_s"] for r in rows],
                         style, label=f"{solver} {dtype}")
    ax[0].set_xlabel("teams in the batch")
    ax[0].set_ylabel("team-steps / s")
    ax[0].set_title("hexagon, learned tasks")
    ax[0].legend(fontsize=7)
    for M in (4, 8, 16):
        rows = [r for r in results["scaling"] if r["M"] == M]
        ax[1].loglog([r["N"] for r in rows], [r["team_steps_per_s"] for r in rows], "o-",
                     label=f"M = {M} tasks")
    ax[1].set_xlabel("robots N")
    ax[1].set_ylabel("team-steps / s (float32)")
    ax[1].legend()
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


if __name__ == "__main__":
    raise SystemExit(main())
