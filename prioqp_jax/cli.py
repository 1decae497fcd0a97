"""The `prioqp` console script.

    prioqp hexagon --out DIR          the paper's Fig. 2 experiment (JSON + two PNGs)
    prioqp <command> --help           every command's options

Bad arguments exit with status 2 and a one-line message on stderr, before any work starts.
Result files are written all or nothing (`prioqp_jax.outputs`): a failure while writing
them exits with status 1, Ctrl-C with 130, and either leaves the previous files as they were.
"""

from __future__ import annotations

import argparse
import importlib
import os
import sys

from prioqp_jax.argtypes import output_dir as _output_dir
from prioqp_jax.argtypes import positive_float as _positive_float
from prioqp_jax.argtypes import positive_int as _positive_int
from prioqp_jax.argtypes import slack_ratio as _slack_ratio
from prioqp_jax.argtypes import slack_weight as _slack_weight
from prioqp_jax.argtypes import speed_bound as _speed_bound

#: Modules that add their own subcommands: each defines add_subcommands(subparsers), and
#: each subcommand sets `func(args) -> int` (raising ValueError on bad input).
_COMMAND_MODULES = ("prioqp_jax.learning.commands", "prioqp_jax.compare", "prioqp_jax.montecarlo")


class _Parser(argparse.ArgumentParser):
    """argparse that reports errors as one line (no usage dump) and exits 2."""

    def error(self, message):
        self.exit(2, f"prioqp: error: {message}\n")


def _cmd_hexagon(args) -> int:
    from prioqp_jax import plotting
    from prioqp_jax.limits import check_memory
    from prioqp_jax.outputs import check_output_dir, output_set
    from prioqp_jax.scenarios import HexagonSettings, run_hexagon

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
        plotting.hexagon_snapshots(result, outs.path(out / "hexagon_snapshots.png"))
        plotting.value_curves(result, outs.path(out / "hexagon_values.png"))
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
    print(f"wrote {out / 'hexagon.json'}, {out / 'hexagon_snapshots.png'}, "
          f"{out / 'hexagon_values.png'}")
    return 0


def build_parser() -> argparse.ArgumentParser:
    parser = _Parser(
        prog="prioqp",
        description="Prioritized stacks of learned robot tasks as a batched CLF-QP (JAX).",
    )
    from prioqp_jax import __version__

    parser.add_argument("--version", action="version", version=f"prioqp-jax {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", parser_class=_Parser)

    hx = sub.add_parser(
        "hexagon",
        help="the paper's hexagon experiment (Fig. 2): 6 robots, 4 tasks, 3 priority stacks",
        description=(
            "Run the paper's Section 4 experiment: a hexagon formation (T1) and three "
            "go-to-goal tasks (T2-T4) under the stacks T2,T3,T4 > T1 (0-15 s), "
            "T1 > T2,T3,T4 (15-30 s) and T1 > T2 > T3,T4 (30-45 s). Writes "
            "DIR/hexagon.json, DIR/hexagon_snapshots.png and DIR/hexagon_values.png."
        ),
    )
    hx.add_argument("--out", required=True, type=_output_dir,
                    help="output directory (created if missing)")
    hx.add_argument("--value-functions", choices=("learned", "analytic"), default=None,
                    help="task value functions: the shipped learned networks or the "
                         "analytic E(x), ||x_j - g||^2 (default: learned when shipped)")
    hx.add_argument("--l", type=_slack_ratio, default=1e-3,
                    help="priority slack ratio l in [1e-6, 0.5] (default 1e-3)")
    hx.add_argument("--kappa", type=_slack_weight, default=10.0,
                    help="slack weight kappa in [1e-2, 1e4] (default 10)")
    hx.add_argument("--dt", type=_positive_float, default=1e-3,
                    help="integration step in s, at most 0.1; must divide 15, 30 and 45 s "
                         "(default 1e-3)")
    hx.add_argument("--speed-limit", type=_speed_bound, default=0.5,
                    help="per-component robot speed bound in [1e-3, 1e3] (default 0.5)")
    hx.add_argument("--record-every", type=_positive_int, default=50,
                    help="steps between recorded frames; must divide 45 s / dt (default 50)")
    hx.add_argument("--safety-radius", type=_positive_float, default=None, metavar="R",
                    help="keep every pair of robots at least R apart with control barrier "
                         "function rows kept in the QP above every task (default: off)")
    hx.add_argument("--robot", choices=("single-integrator", "unicycle"),
                    default="single-integrator",
                    help="robot model: the paper's single integrators, or differential-drive "
                         "unicycles through virtual points (default single-integrator)")
    hx.set_defaults(func=_cmd_hexagon)

    for name in _COMMAND_MODULES:
        importlib.import_module(name).add_subcommands(sub)
    return parser


def _default_value_functions() -> str:
    try:
        from prioqp_jax.learning import pretrained_available
    except ImportError:
        return "analytic"
    return "learned" if pretrained_available() else "analytic"


def main(argv=None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if args.command is None:
        parser.print_help()
        return 2
    if getattr(args, "value_functions", "unset") is None:
        args.value_functions = _default_value_functions()

    import jax

    from prioqp_jax.outputs import OutputWriteError

    # The experiments run in float64. A scoped switch, not global config: importing or
    # calling main() leaves the caller's JAX settings as they were.
    try:
        with jax.enable_x64(True):
            return int(args.func(args) or 0)
    except ValueError as e:
        print(f"prioqp: error: {e}", file=sys.stderr)
        return 2
    except OutputWriteError as e:
        # every command writes through prioqp_jax.outputs: the previous files are intact
        print(f"prioqp: error: {e} (no result file was replaced)", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        print("prioqp: interrupted (result files are all new or all as they were)",
              file=sys.stderr)
        return 130


def console_main() -> None:
    """The `prioqp` console script: `main`, then exit with its status.

    After Ctrl-C the process ends at once (`os._exit`, streams flushed) instead of running
    the interpreter's shutdown: an XLA compilation or computation cut short by the
    interrupt can leave threads behind that crash that shutdown (a segmentation fault
    instead of exit status 130). The result files were already dealt with by then.
    """
    try:
        code = main()
    except KeyboardInterrupt:  # before main's own handler was reached (e.g. imports)
        print("prioqp: interrupted (no result file was written)", file=sys.stderr)
        code = 130
    if code == 130:
        sys.stdout.flush()
        sys.stderr.flush()
        os._exit(code)
    sys.exit(code)


if __name__ == "__main__":
    console_main()
