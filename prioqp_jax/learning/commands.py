"""`prioqp train ...` and `prioqp double-integrator ...` subcommands (hooked in by cli.py).

Each subcommand's ``func(args) -> int`` raises ValueError with a one-line message on bad
arguments; cli.main turns that into ``prioqp: error: ...`` and exit status 2.
"""

from __future__ import annotations

from prioqp_jax.argtypes import output_dir as _output_dir
from prioqp_jax.argtypes import positive_int as _positive_int
from prioqp_jax.argtypes import seed as _seed
from prioqp_jax.learning.problems import TASK_NAMES
from prioqp_jax.outputs import check_output_dir, output_set


def _cmd_train(args) -> int:
    from prioqp_jax.learning.experiments import check_training_memory, configure, train_task

    names = TASK_NAMES if args.task == "all" else (args.task,)
    fvi_kw = {"batch_size": args.batch_size} if args.batch_size else {}
    for name in names:  # every task's settings checked before the first one trains
        su = configure(name, args.seed, args.epochs, **fvi_kw)
        check_training_memory(su, f"--batch-size {su.fvi.batch_size} with --epochs "
                                  f"{su.fvi.iterations} ({name})")
    out = check_output_dir(args.out)
    summaries = {}
    # one result set: with `train all`, the files of every task (and the summary) are
    # written together at the end, or none is
    with output_set() as outs:
        for name in names:
            s = train_task(name, out, seed=args.seed, iterations=args.epochs,
                           progress=not args.quiet, outputs=outs, **fvi_kw)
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


def _cmd_double_integrator(args) -> int:
    from prioqp_jax.learning.experiments import (
        check_training_memory,
        configure,
        run_double_integrator,
    )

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


def add_subcommands(subparsers) -> None:
    """Add `train` and `double-integrator` to an argparse subparsers object."""
    tr = subparsers.add_parser(
        "train",
        help="train a paper task's value network by fitted value iteration",
        description=(
            "Train a value network by fitted value iteration and write DIR/TASK.msgpack "
            "(checkpoint: parameters + JSON header with the configuration and format "
            "version), DIR/TASK.json (the header, readable) and DIR/TASK_training.png "
            "(loss and Bellman residual). The shipped networks in prioqp_jax/pretrained/ "
            "were made with `prioqp train all --out prioqp_jax/pretrained`."
        ),
    )
    tr.add_argument("task", choices=(*TASK_NAMES, "all"), help="which task to train")
    tr.add_argument("--out", required=True, metavar="DIR", type=_output_dir,
                    help="output directory (created if missing)")
    tr.add_argument("--seed", type=_seed, default=0, help="PRNG seed (default 0)")
    tr.add_argument(
        "--epochs",
        type=_positive_int,
        default=None,
        help="FVI iterations (default: the task's setting, 40-60)",
    )
    tr.add_argument("--batch-size", type=_positive_int, default=None, help="states per iteration")
    tr.add_argument("--quiet", action="store_true", help="no progress bar")
    tr.set_defaults(func=_cmd_train)

    di = subparsers.add_parser(
        "double-integrator",
        help="Appendix A: LQR vs min-norm CLF controller vs RL policy (Fig. 3)",
        description=(
            "Train the double integrator's value (q = x'x, R = 1) by fitted value "
            "iteration and compare LQR, the min-norm controller with V = x'Px and with "
            "V = the learned J, and the greedy policy of J after increasing epochs. Writes "
            "DIR/double_integrator.json and DIR/double_integrator.png."
        ),
    )
    di.add_argument("--out", required=True, metavar="DIR", type=_output_dir,
                    help="output directory (created if missing)")
    di.add_argument("--seed", type=_seed, default=0, help="PRNG seed (default 0)")
    di.add_argument(
        "--epochs", type=_positive_int, default=None, help="FVI iterations (default 40)"
    )
    di.add_argument("--quiet", action="store_true", help="no progress bar")
    di.set_defaults(func=_cmd_double_integrator)
