"""Where a warm-started closed-loop step's QP time goes, stage by stage.

``prioqp montecarlo``'s teams (seed 0, default settings) are rolled out to ``--step``; the
QP of that step is then solved warm-started from the two previous steps' solutions, as the
closed loop does (``solve_qp_batch(..., init=(newest, older))``), and its stages
(:mod:`prioqp_jax.qp.stages`) are run one by one on the lanes that reach them: the newest
face on every lane, its active-set steps on the lanes it did not finish, the older face
and its steps on the lanes still unfinished, then the fast path, the QR face stage and
the safeguarded stage, each on its lanes in the driver's chunk width
(:mod:`prioqp_jax.qp.driver`), one call per stage. Answers first: the warm-started solve's
statuses, its largest distance to a cold solve, and the stage-by-stage point's distance to
the solve's. Then, per stage, the lanes it gets and
finishes, its seconds and their share of the whole warm-started solve's (best of
``--rounds`` each; the driver's gathers and the solution's assembly are the rest). Writes
``closed_loop_stages.json``.

    python tools/closed_loop_stages.py --teams 4096 --step 1500

With ``--thunks`` it also counts, per stage and for the whole solve, the XLA thunks (the
CPU runtime's kernel launches, loop iterations included) that one call executes, from a
``jax.profiler`` trace: a measure of a stage's structure that, unlike its seconds, does
not move with the machine's load. The programs are then compiled with XLA's trace annotations
(``--xla_cpu_enable_xprof_traceme=true``), which make them slightly slower.
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import tempfile
import time
from pathlib import Path

import jax

jax.config.update("jax_enable_x64", True)

import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

from prioqp_jax.controller import build_qp, prioritized_control  # noqa: E402
from prioqp_jax.outputs import check_output_dir, output_set  # noqa: E402
from prioqp_jax.paper.montecarlo import (  # noqa: E402
    MonteCarloSettings,
    build_shared_scenarios,
    draw_teams,
)
from prioqp_jax.qp import QPStatus, solve_qp_batch, solve_settings  # noqa: E402
from prioqp_jax.qp.batching import chunked  # noqa: E402
from prioqp_jax.qp.driver import QR_CHUNK, SAFEGUARD_CHUNK, WARM_FACE_STEPS  # noqa: E402
from prioqp_jax.qp.stages import (  # noqa: E402
    LaneData,
    Stage,
    empty_result,
    face_of,
    fast_stage,
    qr_stage,
    safeguard_stage,
    warm_stage,
)
from prioqp_jax.simulate import simulate_batch  # noqa: E402


def best_time(fn, *args, rounds):
    jax.block_until_ready(fn(*args))
    times = []
    for _ in range(rounds):
        t = time.perf_counter()
        jax.block_until_ready(fn(*args))
        times.append(time.perf_counter() - t)
    return min(times)


#: Profiler events on XLA's threads that are not thunks of the program: the executor's
#: own spans, its thread-pool bookkeeping, and the completion markers of thunks that ran
#: asynchronously (``end: <thunk>``, besides the thunk's own event).
_NOT_THUNKS = ("ThunkExecutor::", "ThreadpoolListener::", "end: ")


def thunk_count(fn, *args) -> int:
    """The XLA thunks one call ``fn(*args)`` executes, counted in a ``jax.profiler`` trace
    on the threads of XLA's CPU client (``fn`` already compiled: its callers time it
    first)."""
    with tempfile.TemporaryDirectory() as folder:
        with jax.profiler.trace(folder):
            jax.block_until_ready(fn(*args))
        trace = next(Path(folder).rglob("*.xplane.pb"))
        data = jax.profiler.ProfileData.from_file(str(trace))
    count = sum(1 for plane in data.planes for line in plane.lines
                if line.name.startswith("tf_XLA") for ev in line.events
                if not ev.name.startswith(_NOT_THUNKS))
    if not count:
        raise SystemExit("--thunks: the trace holds no XLA thunks (was the CPU backend started "
                         "before --xla_cpu_enable_xprof_traceme=true was set?)")
    return count


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--teams", type=int, default=4096, help="teams (one batch)")
    ap.add_argument("--step", type=int, default=1500, help="the closed-loop step examined")
    ap.add_argument("--rounds", type=int, default=5, help="timed calls (best is kept)")
    ap.add_argument("--out", default="results/benchmarks/")
    ap.add_argument("--thunks", action="store_true",
                    help="also count the XLA thunks each stage executes (module docstring)")
    args = ap.parse_args()
    if args.thunks:  # (read when the CPU backend starts, at the first computation below)
        os.environ["XLA_FLAGS"] = (f"{os.environ.get('XLA_FLAGS', '')} "
                                   "--xla_cpu_enable_xprof_traceme=true").strip()
    if min(args.teams, args.rounds) < 1 or args.step < 3:
        raise SystemExit("--teams and --rounds must be positive, --step at least 3")
    try:
        out_dir = check_output_dir(args.out)
    except ValueError as err:
        raise SystemExit(str(err)) from None

    B = args.teams
    st = MonteCarloSettings(teams=B, chunk=B)
    if args.step >= st.num_steps:
        raise SystemExit(f"--step must be below the study's {st.num_steps} steps")
    draw = draw_teams(st, jax.random.PRNGKey(0))
    scen, axes = build_shared_scenarios(draw, st, np.arange(B))
    sim = st.sim_config()
    ctrl = sim.controller
    first = args.step - 2
    x = simulate_batch(scen, dataclasses.replace(sim, num_steps=first, record_every=first),
                       in_axes=axes).x[:, -1]

    def control(sc, x, k, init):
        K, mask = sc.schedule.at(k * sim.dt)
        return prioritized_control(ctrl, x, sc.tasks, K, sc.kappa, mask, init=init)

    def qp_at(sc, x, k):
        K, mask = sc.schedule.at(k * sim.dt)
        return build_qp(ctrl, x, sc.tasks, K, sc.kappa, mask)[0]

    move = jax.jit(jax.vmap(lambda x, u: ctrl.dynamics.step(x, u, sim.dt)))
    cold_control = jax.jit(jax.vmap(lambda sc, x, k: control(sc, x, k, None),
                                    in_axes=(axes, 0, None)))
    warm_control = jax.jit(jax.vmap(control, in_axes=(axes, 0, None, 0)))
    older = cold_control(scen, x, first)
    x = move(x, older.u)
    newest = warm_control(scen, x, first + 1, (older.qp, older.qp))
    x = move(x, newest.u)
    qp = jax.jit(jax.vmap(qp_at, in_axes=(axes, 0, None)))(scen, x, args.step)
    init = (newest.qp, older.qp)

    def solve(qp, init):
        return solve_qp_batch(qp.P, qp.q, qp.G, qp.h, lb=qp.lb, ub=qp.ub, init=init)

    whole = jax.jit(solve)
    cold = jax.jit(lambda qp: solve_qp_batch(qp.P, qp.q, qp.G, qp.h, lb=qp.lb, ub=qp.ub))
    sol, ref = whole(qp, init), cold(qp)
    unsolved = int(jnp.sum(sol.status != QPStatus.SOLVED))
    dz = float(jnp.max(jnp.abs(sol.z - ref.z)))
    print(f"answers: {unsolved} of {B} not SOLVED, max |z - z_cold| {dz:.2e}")

    n, m = qp.q.shape[1], qp.G.shape[1]
    settings = solve_settings(qp.q.dtype, m, 0, n, True, False)
    cfg = settings.stages
    data = LaneData(qp.P, qp.q, qp.G, qp.h, jnp.zeros((B, 0, n)), jnp.zeros((B, 0)),
                    qp.lb, qp.ub)
    center = jnp.zeros((B, n))
    blank = jax.vmap(lambda s: empty_result(n, m, qp.q.dtype, s))(
        jnp.full((B,), Stage.FAST, jnp.int32))

    def start(c):
        return blank._replace(z=c.z, y=c.y_ineq, y_lb=c.y_lb, y_ub=c.y_ub)

    def thunks(fn, *a):
        """:func:`thunk_count` of ``fn(*a)`` with ``--thunks``, else None."""
        return thunk_count(fn, *a) if args.thunks else None

    def measured(f, sub):
        """``f(*sub)``, its best seconds and its thunks (None without ``--thunks``)."""
        return f(*sub), best_time(f, *sub, rounds=args.rounds), thunks(f, *sub)

    def run(fn, lanes, prev, width):
        """``fn`` from ``prev`` on ``lanes`` (indices), in chunks of ``width`` as the driver
        runs it (``lax.map`` over the chunks, one call): the results, the seconds and the
        thunks (None without ``--thunks``)."""
        one = jax.vmap(lambda d, c, p: fn(d, c, p, cfg=cfg))
        f = jax.jit(lambda *a: chunked(one, a, width))
        sub = jax.tree_util.tree_map(lambda a: a[lanes], (data, center, prev))
        return measured(f, sub)

    def run_warm(lanes, face, kept):
        """The warm stage from ``face`` on ``lanes``, keeping ``kept`` where it fails, in the
        driver's chunks (the stage takes a chunk itself: it sizes the chunk's face
        systems): its :class:`WarmOutcome`, the seconds and the thunks."""
        f = jax.jit(lambda *a: chunked(
            lambda d, c, p, k: warm_stage(d, c, p, cfg=cfg, kept=k), a, chunk))
        sub = jax.tree_util.tree_map(lambda a: a[lanes], (data, center, face, kept))
        return measured(f, sub)

    def scatter(lanes, idx, out):
        return jax.tree_util.tree_map(lambda a, b: a.at[idx].set(b), lanes, out)

    every = np.arange(B)
    chunk = min(settings.chunk, B)
    rows = []
    t_whole = best_time(whole, qp, init, rounds=args.rounds)
    thunks_whole = thunks(whole, qp, init)

    def record(name, lanes, out, seconds, width, count):
        done = int(np.sum(np.asarray(out.stage) == Stage.DONE))
        rows.append(dict(stage=name, lanes=int(len(lanes)), finished=done, chunk=width,
                         seconds=seconds, share=seconds / t_whole, thunks=count))
        line = (f"{name:>20}: {len(lanes):6d} lanes, {done:6d} finished, chunks of {width:2d}: "
                f"{seconds * 1e3:7.2f} ms, {100 * seconds / t_whole:5.1f} % of the whole solve")
        if count is not None:
            line += f", {count:7d} thunks ({count / len(lanes):6.1f} a lane)"
        print(line)

    # the driver's warm attempts: each face, then its active-set steps on the lanes it did
    # not finish (a lane that no face finishes goes on from the newest warm start)
    lanes = start(init[0])
    moved = np.zeros(B, bool)
    for i, name in enumerate(("newest face", "older face")):
        face = face_of(start(init[i]))
        for step in range(1 + WARM_FACE_STEPS):
            unfinished = np.asarray(lanes.stage) != Stage.DONE
            todo = every if i == step == 0 else every[unfinished & ((step == 0) | moved)]
            if not todo.size:
                continue
            out, s, count = run_warm(todo, face, lanes)
            record(name if step == 0 else f"{name}, step {step}", todo, out.result, s, chunk,
                   count)
            lanes = scatter(lanes, todo, out.result)
            face = scatter(face, todo, out.next_face)
            moved[todo] = np.asarray(out.moved)
    for name, fn, code, width in (("fast path", fast_stage, Stage.FAST, chunk),
                                  ("QR face stage", qr_stage, Stage.QR, min(chunk, QR_CHUNK)),
                                  ("safeguarded", safeguard_stage, Stage.SAFEGUARD,
                                   min(chunk, SAFEGUARD_CHUNK))):
        todo = every[np.asarray(lanes.stage) == code]
        if todo.size:
            out, s, count = run(fn, todo, lanes, width)
            record(name, todo, out, s, width, count)
            lanes = scatter(lanes, todo, out)
    staged_dz = float(jnp.max(jnp.abs(lanes.z - sol.z)))
    print(f"stage by stage: {int(np.sum(np.asarray(lanes.stage) != Stage.DONE))} lanes "
          f"unfinished, max |z - z_whole| {staged_dz:.2e}")
    print(f"whole warm-started solve: {t_whole * 1e3:.2f} ms, "
          f"{t_whole * 1e6 / B:.2f} us per team-step"
          + ("" if thunks_whole is None else f", {thunks_whole} thunks"))
    res = dict(teams=B, step=args.step, dt=st.dt, unsolved=unsolved, max_abs_dz_cold=dz,
               max_abs_dz_staged=staged_dz, whole_seconds=t_whole, whole_thunks=thunks_whole,
               traceme=args.thunks, stages=rows, devices=[str(d) for d in jax.devices()],
               load_avg=os.getloadavg())
    with output_set() as outs:
        path = outs.write_json(out_dir / "closed_loop_stages.json", res, indent=1)
    print("wrote", path)


if __name__ == "__main__":
    main()
