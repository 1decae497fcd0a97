"""What each `prioqp` subcommand does: ``func(args) -> int`` for the parsed arguments.

Each function checks what needs several options together (the memory a run needs, the
output directory) before it computes, raising ValueError with a one-line message that
`prioqp_jax.cli.main` turns into ``prioqp: error: ...`` and exit status 2; its result files
are written all or nothing through `prioqp_jax.outputs`. The paper's experiments are
imported inside each function, so that ``prioqp --help`` starts fast.
"""

from __future__ import annotations

from prioqp_jax.outputs import check_output_dir, output_set


def hexagon(args) -> int:
    """`prioqp hexagon`: see `prioqp hexagon --help`."""
    from prioqp_jax.limits import check_memory
    from prioqp_jax.paper import figures
    from prioqp_jax.paper.hexagon import HexagonSettings, run_hexagon

    settings = HexagonSettings(
        value_functions=args.value_functions,
        l=args.l,
        kappa=args.kappa,
        dt=args.dt,
        speed_limit=args.speed_limit,
        record_every=args.record_every,
        safety_radius=args.safety_radius,
        robot=args.robot,
    )
    check_memory(settings.memory_bytes(),
                 f"--dt {args.dt} with --record-every {args.record_every}"
                 + (" and --safety-radius" if settings.safety_radius is not None else ""))
    out = check_output_dir(args.out)
    extras = "" if settings.safety_radius is None else f", safety radius {settings.safety_radius}"
    print(f"hexagon: {settings.num_steps} steps of dt={settings.dt} s "
          f"({settings.value_functions} value functions, {settings.robot} robots{extras}) ...",
          flush=True)
    result = run_hexagon(settings)
    with output_set() as outs:
        outs.write_json(out / "hexagon.json", result)
        figures.hexagon_snapshots(result, outs.path(out / "hexagon_snapshots.png"))
        figures.value_curves(result, outs.path(out / "hexagon_values.png"))
        if args.animate:
            figures.animate(result, outs.path(out / "hexagon.gif"), fps=args.fps)
    print(f"compiled in {result['compile_s']:.1f} s, simulated in {result['wall_s']:.1f} s; "
          f"failed QP steps: {result['failed_steps']}")
    for ph in result["phases"]:
        d = ", ".join(f"{v:.3f}" for v in ph["goal_distance"])
        print(f"  end of phase {ph['phase']} (t={ph['t']:.0f} s): worst edge error "
              f"{ph['worst_edge_error']:.3f}, goal distances [{d}]")
    every = settings.rollout_record_every
    what = "every step" if every == 1 else f"every {every} steps"
    print(f"closest pair of robots over {what}: {result['min_pair_distance']:.4f}"
          + (f" (axle centres: {result['min_center_distance']:.4f})"
             if "min_center_distance" in result else ""))
    print("wrote " + ", ".join(str(p) for p in outs.targets))
    return 0


def _with_value_functions(spec, choice):
    """(spec, checkpoint directory) for `--value-functions`: "learned" or "analytic" sets
    every task's value function; a directory serves the tasks the file marks learned."""
    from dataclasses import replace

    if choice in ("learned", "analytic"):
        return spec.with_changes(tasks=tuple(replace(t, value_function=choice)
                                             for t in spec.tasks)), None
    return spec, choice


def run(args) -> int:
    """`prioqp run`: see `prioqp run --help`."""
    import numpy as np

    from prioqp_jax.limits import check_memory
    from prioqp_jax.scenario import build, draw_team, figures, load_scenario, run_scenario
    from prioqp_jax.scenario.run import memory_bytes

    spec = load_scenario(args.scenario)
    spec, checkpoints = _with_value_functions(spec, args.value_functions)
    check_memory(memory_bytes(spec), f"{args.scenario}: its dt and record_every")
    out = check_output_dir(args.out)
    seed = spec.seed if args.seed is None else args.seed
    values = draw_team(spec, np.random.default_rng(seed))
    build(spec, values, checkpoints)  # every task and network checked before the rollout
    print(f"{spec.name}: {spec.robots.count} {spec.robots.model} robots, "
          f"{len(spec.tasks)} tasks, {len(spec.schedule)} stacks, "
          f"{spec.simulation.num_steps} steps of dt={spec.simulation.dt} s ...", flush=True)
    result = run_scenario(spec, values, checkpoints)
    result["settings"]["seed"] = seed
    name = spec.name
    with output_set() as outs:
        outs.write_json(out / f"{name}.json", result)
        figures.snapshots(result, outs.path(out / f"{name}_snapshots.png"))
        figures.value_curves(result, outs.path(out / f"{name}_values.png"))
        if args.animate:
            figures.animate(result, outs.path(out / f"{name}.gif"), fps=args.fps)
    print(f"compiled in {result['compile_s']:.1f} s, simulated in {result['wall_s']:.1f} s; "
          f"failed QP steps: {result['failed_steps']}")
    for ph in result["phases"]:
        errs = ", ".join(f"{k} {v:.3f}" for k, v in ph["task_errors"].items())
        print(f"  end of phase {ph['phase']} (t={ph['t']:g} s): task errors {errs}")
    if result["min_pair_distance"] is not None:
        print(f"closest pair of robots: {result['min_pair_distance']:.4f}"
              + (f" (axle centres: {result['min_center_distance']:.4f})"
                 if "min_center_distance" in result else ""))
    print("wrote " + ", ".join(str(p) for p in outs.targets))
    return 0


def compare(args) -> int:
    """`prioqp compare`: see `prioqp compare --help`."""
    from prioqp_jax.limits import check_memory
    from prioqp_jax.paper import figures
    from prioqp_jax.paper.compare import (
        SCHEMES,
        compare_memory_bytes,
        markdown_table,
        run_compare,
    )
    from prioqp_jax.paper.hexagon import HexagonSettings

    settings = HexagonSettings(
        value_functions=args.value_functions, l=args.l, kappa=args.kappa, dt=args.dt,
        speed_limit=args.speed_limit, record_every=args.record_every,
        safety_radius=args.safety_radius, robot=args.robot,
    )
    check_memory(compare_memory_bytes(settings),
                 f"--dt {args.dt} with --record-every {args.record_every}")
    out = check_output_dir(args.out)
    print(f"compare: hexagon ({settings.num_steps} steps, {settings.robot}) under "
          f"{', '.join(SCHEMES)} ...", flush=True)
    result = run_compare(settings, timing_states=args.timing_states, repeats=args.repeats)
    table = markdown_table(result)
    with output_set() as outs:
        outs.write_json(out / "compare.json", result)
        outs.write_text(out / "compare.md", table)
        figures.compare_errors(result, outs.path(out / "compare.png"))
    print(table)
    print(f"wrote {out / 'compare.json'}, {out / 'compare.md'}, {out / 'compare.png'}")
    return 0


def _scenario_studies(args) -> list:
    """`--scenario FILE`: [(file name, study(progress) -> result)], checked first."""
    import jax

    from prioqp_jax.limits import check_memory
    from prioqp_jax.paper.montecarlo import run_scenario_montecarlo, scenario_memory_bytes
    from prioqp_jax.scenario import build, draw_team, load_scenario

    for opt, value in (("--mode", args.mode), ("--dt", args.dt), ("--steps", args.steps),
                       ("--dtype", args.dtype), ("--qp-tol", args.qp_tol)):
        if value is not None:
            raise ValueError(f"{opt} does not go with --scenario (the file sets it)")
    spec = load_scenario(args.scenario)
    spec, checkpoints = _with_value_functions(spec, args.value_functions)
    check_memory(scenario_memory_bytes(spec, args.teams, args.chunk, jax.device_count()),
                 f"--teams {args.teams} with --chunk {args.chunk}")
    build(spec, draw_team(spec), checkpoints)  # every task and network checked first

    def study(progress):
        return run_scenario_montecarlo(spec, args.teams, seed=args.seed, chunk=args.chunk,
                                       tolerance=args.tolerance, value_functions=checkpoints,
                                       progress=progress)

    return [(f"{spec.name}_montecarlo.json", study)]


def _hexagon_studies(args) -> list:
    """The hexagon study, one per `--mode`: [(file name, study(progress) -> result)],
    every mode's settings checked before anything runs."""
    import jax

    from prioqp_jax.limits import check_memory
    from prioqp_jax.paper.montecarlo import MODES, MonteCarloSettings, run_montecarlo

    modes = MODES if args.mode == "both" else (args.mode or MODES[0],)
    given = {"dt": args.dt, "num_steps": args.steps, "dtype": args.dtype}
    runs = [MonteCarloSettings(
        teams=args.teams, mode=mode, value_functions=args.value_functions or "learned",
        chunk=args.chunk, tolerance=args.tolerance, seed=args.seed, qp_tol=args.qp_tol,
        **{k: v for k, v in given.items() if v is not None},
    ) for mode in modes]
    check_memory(runs[0].memory_bytes(jax.device_count()),
                 f"--teams {args.teams} with --chunk {args.chunk}")
    return [("montecarlo.json" if s.mode == "realizable" else "montecarlo_unrealizable.json",
             lambda progress, s=s: run_montecarlo(s, progress=progress)) for s in runs]


def montecarlo(args) -> int:
    """`prioqp montecarlo`: see `prioqp montecarlo --help`."""
    from prioqp_jax.paper.montecarlo import histogram_figure, summary_lines

    multi = args.coordinator is not None
    if multi != (args.num_processes is not None) or multi != (args.process_id is not None):
        raise ValueError("--coordinator, --num-processes and --process-id go together")
    if multi:  # before anything touches a device
        from prioqp_jax.distributed import initialize

        initialize(args.coordinator, args.num_processes, args.process_id)
    studies = _scenario_studies(args) if args.scenario is not None else _hexagon_studies(args)
    if multi and args.process_id != 0:  # another process: compute, process 0 writes
        for _, study in studies:
            study(False)
        return 0
    out = check_output_dir(args.out)
    with output_set() as outs:  # with --mode both: both studies' files, or none
        for name, study in studies:
            result = study(not args.no_progress)
            outs.write_json(out / name, result)
            histogram_figure(result, outs.path(out / name.replace(".json", "_hist.png")))
            for line in summary_lines(result):
                print(line, flush=True)
    print("wrote " + ", ".join(str(p) for p in outs.targets))
    return 0


def _scenario_formation_setup(args):
    """With --scenario: the formation problem of the file's formation task, else None."""
    if args.scenario is None:
        if args.task_name is not None:
            raise ValueError("--task-name goes with --scenario")
        return None
    if args.task != "formation":
        raise ValueError(f"--scenario trains a formation network: use `prioqp train "
                         f"formation --scenario {args.scenario}` (got task {args.task!r})")
    from prioqp_jax.paper.learning_problems import formation_setup
    from prioqp_jax.scenario import load_scenario

    spec = load_scenario(args.scenario)
    formations = [t for t in spec.tasks if t.type == "formation"]
    if args.task_name is not None:
        formations = [t for t in formations if t.name == args.task_name]
        if not formations:
            raise ValueError(f"{args.scenario}: no formation task named {args.task_name!r}")
    if len(formations) != 1:
        raise ValueError(f"{args.scenario}: {len(formations)} formation tasks; name one "
                         f"with --task-name" if formations else
                         f"{args.scenario}: the file has no formation task")
    t = formations[0]
    return formation_setup(W=t.W, shape=t.shape)


def train(args) -> int:
    """`prioqp train`: see `prioqp train --help`."""
    from prioqp_jax.paper.learning_problems import TASK_NAMES
    from prioqp_jax.paper.training import check_training_memory, configure, train_task

    names = TASK_NAMES if args.task == "all" else (args.task,)
    fvi_kw = {"batch_size": args.batch_size} if args.batch_size else {}
    setup = _scenario_formation_setup(args)
    for name in names:  # every task's settings checked before the first one trains
        su = configure(name, args.seed, args.epochs, setup=setup, **fvi_kw)
        check_training_memory(su, f"--batch-size {su.fvi.batch_size} with --epochs "
                                  f"{su.fvi.iterations} ({name})")
    out = check_output_dir(args.out)
    summaries = {}
    # one result set: with `train all`, the files of every task (and the summary) are
    # written together at the end, or none is
    with output_set() as outs:
        for name in names:
            s = train_task(name, out, seed=args.seed, iterations=args.epochs,
                           progress=not args.quiet, outputs=outs, setup=setup, **fvi_kw)
            summaries[name] = s
            ev = s["evaluation"]
            extra = ", ".join(f"{k}={v:.4g}" for k, v in ev.items() if isinstance(v, float))
            print(
                f"{name}: {s['wall_time_s']:.1f} s, final Bellman residual (median rel) "
                f"{s['final_bellman_residual']['median']:.3g}; {extra} -> {s['checkpoint']}",
                flush=True,
            )
        if len(names) > 1:
            total = sum(s["wall_time_s"] for s in summaries.values())
            print(f"total training time: {total:.1f} s", flush=True)
        outs.write_json(out / "train_summary.json", summaries, indent=1)
    return 0


def double_integrator(args) -> int:
    """`prioqp double-integrator`: see `prioqp double-integrator --help`."""
    from prioqp_jax.paper.double_integrator import run_double_integrator
    from prioqp_jax.paper.training import check_training_memory, configure

    su = configure("double-integrator", args.seed, args.epochs)
    check_training_memory(su, f"--epochs {su.fvi.iterations}")
    out = check_output_dir(args.out)
    r = run_double_integrator(out, seed=args.seed, iterations=args.epochs, progress=not args.quiet)
    m = r["metrics"]
    rl = ", ".join(f"{k}: {v:.3g}" for k, v in m["rl_policy_u_error_rel"].items() if v is not None)
    print(
        f"min-norm (V = x'Px) vs LQR: max |du| = {m['min_norm_exact_u_error_abs']:.2e}\n"
        f"min-norm (V = learned J) vs LQR: {100 * m['min_norm_learned_u_error_rel']:.2f} % "
        f"of max |u_LQR|\n"
        f"greedy policy vs LQR by epochs: {rl}\n"
        f"learned J vs x'Px: median rel error {m['value_fit']['median_rel_error']:.2e}, "
        f"min gradient cosine {m['value_fit']['min_grad_cosine']:.5f}; "
        f"training {m['training_wall_time_s']:.1f} s\n"
        f"wrote {out / 'double_integrator.json'} and {out / 'double_integrator.png'}",
        flush=True,
    )
    return 0
