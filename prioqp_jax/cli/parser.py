"""Every `prioqp` subcommand's parser, in one place.

Each subcommand's options are parsed by the value types of `prioqp_jax.cli.argtypes`, so a
bad value stops the command at parse time with a one-line message and exit status 2; each
subcommand's ``func(args) -> int`` is in `prioqp_jax.cli.commands`.
"""

from __future__ import annotations

import argparse

from prioqp_jax.cli import commands
from prioqp_jax.cli.argtypes import frame_rate as _frame_rate
from prioqp_jax.cli.argtypes import nonneg_int as _nonneg_int
from prioqp_jax.cli.argtypes import output_dir as _output_dir
from prioqp_jax.cli.argtypes import positive_float as _positive_float
from prioqp_jax.cli.argtypes import positive_int as _positive_int
from prioqp_jax.cli.argtypes import qp_tolerance as _qp_tolerance
from prioqp_jax.cli.argtypes import repeats as _repeats
from prioqp_jax.cli.argtypes import scenario_file as _scenario_file
from prioqp_jax.cli.argtypes import seed as _seed
from prioqp_jax.cli.argtypes import slack_ratio as _slack_ratio
from prioqp_jax.cli.argtypes import slack_weight as _slack_weight
from prioqp_jax.cli.argtypes import speed_bound as _speed_bound
from prioqp_jax.cli.argtypes import unit_interval as _unit_interval
from prioqp_jax.cli.argtypes import value_functions as _value_functions
from prioqp_jax.paper.learning_problems import TASK_NAMES
from prioqp_jax.paper.montecarlo import DEFAULT_CHUNK, DEFAULT_DT, DEFAULT_STEPS, MODES


class OneLineErrorParser(argparse.ArgumentParser):
    """argparse that reports errors as one line (no usage dump) and exits 2."""

    def error(self, message):
        self.exit(2, f"prioqp: error: {message}\n")


def build_parser() -> argparse.ArgumentParser:
    """The `prioqp` parser: every subcommand, its options and their checks."""
    parser = OneLineErrorParser(
        prog="prioqp",
        description="Prioritized stacks of learned robot tasks as a batched CLF-QP (JAX).",
    )
    from prioqp_jax import __version__

    parser.add_argument("--version", action="version", version=f"prioqp-jax {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", parser_class=OneLineErrorParser)

    for add in (_add_run, _add_hexagon, _add_compare, _add_montecarlo, _add_train,
                _add_double_integrator):
        add(sub)
    return parser


def _add_animation_options(p) -> None:
    p.add_argument("--animate", action="store_true",
                   help="also write DIR/NAME.gif: robots with trails, goals, the formation "
                        "graph, the active stack and the time")
    p.add_argument("--fps", type=_frame_rate, default=20.0,
                   help="frame rate of the animation, in [1, 60] (default 20)")


def _add_run(subparsers) -> None:
    p = subparsers.add_parser(
        "run",
        help="run your own team from a scenario file (TOML)",
        description=(
            "Run the team, tasks and priority schedule a scenario file describes (see the "
            "README's 'Your own scenario' and prioqp_jax/paper/hexagon.toml). Writes "
            "DIR/NAME.json (positions, values, slacks, switch times, per-phase outcomes), "
            "DIR/NAME_snapshots.png and DIR/NAME_values.png, and with --animate DIR/NAME.gif "
            "(NAME: the file's name key). A bad file stops with one line naming the key."
        ),
    )
    p.add_argument("scenario", type=_scenario_file, metavar="SCENARIO",
                   help="the scenario file (.toml)")
    p.add_argument("--out", required=True, type=_output_dir,
                   help="output directory (created if missing)")
    p.add_argument("--value-functions", type=_value_functions, default=None,
                   metavar="{learned,analytic,DIR}",
                   help="override the file's value functions: every task learned (shipped "
                        "networks) or analytic, or a directory of networks written by "
                        "`prioqp train` for the tasks the file marks \"learned\" "
                        "(default: as the file says)")
    p.add_argument("--seed", type=_seed, default=None,
                   help="seed of the file's random draws (default: the file's seed)")
    _add_animation_options(p)
    p.set_defaults(func=commands.run)


def _add_hexagon_options(p) -> None:
    """The hexagon experiment's options (`hexagon` and `compare` run the same settings)."""
    p.add_argument("--out", required=True, type=_output_dir,
                   help="output directory (created if missing)")
    p.add_argument("--value-functions", type=_value_functions, default=None,
                   metavar="{learned,analytic,DIR}",
                   help="task value functions: the shipped learned networks, the "
                        "analytic E(x), ||x_j - g||^2, or a directory of networks written "
                        "by `prioqp train` (default: learned when shipped)")
    p.add_argument("--l", type=_slack_ratio, default=1e-3,
                   help="priority slack ratio l in [1e-6, 0.5] (default 1e-3)")
    p.add_argument("--kappa", type=_slack_weight, default=10.0,
                   help="slack weight kappa in [1e-2, 1e4] (default 10)")
    p.add_argument("--dt", type=_positive_float, default=1e-3,
                   help="integration step in s, at most 0.1; must divide 15, 30 and 45 s "
                        "(default 1e-3)")
    p.add_argument("--speed-limit", type=_speed_bound, default=0.5,
                   help="per-component robot speed bound in [1e-3, 1e3] (default 0.5)")
    p.add_argument("--record-every", type=_positive_int, default=50,
                   help="steps between recorded frames; must divide 45 s / dt (default 50)")
    p.add_argument("--safety-radius", type=_positive_float, default=None, metavar="R",
                   help="keep every pair of robots at least R apart with control barrier "
                        "function rows kept in the QP above every task (default: off)")
    p.add_argument("--robot", choices=("single-integrator", "unicycle"),
                   default="single-integrator",
                   help="robot model: the paper's single integrators, or differential-drive "
                        "unicycles through virtual points (default single-integrator)")


def _add_hexagon(subparsers) -> None:
    hx = subparsers.add_parser(
        "hexagon",
        help="the paper's hexagon experiment (Fig. 2): 6 robots, 4 tasks, 3 priority stacks",
        description=(
            "Run the paper's Section 4 experiment: a hexagon formation (T1) and three "
            "go-to-goal tasks (T2-T4) under the stacks T2,T3,T4 > T1 (0-15 s), "
            "T1 > T2,T3,T4 (15-30 s) and T1 > T2 > T3,T4 (30-45 s). Writes "
            "DIR/hexagon.json, DIR/hexagon_snapshots.png and DIR/hexagon_values.png."
        ),
    )
    _add_hexagon_options(hx)
    _add_animation_options(hx)
    hx.set_defaults(func=commands.hexagon)


def _add_compare(subparsers) -> None:
    p = subparsers.add_parser(
        "compare",
        help="the hexagon experiment under the K-matrix, lexicographic and weighted schemes",
        description=(
            "Run the hexagon experiment with the paper's K-matrix controller, a strict "
            "lexicographic (one QP per level) controller and a weighted-sum controller. "
            "Writes DIR/compare.json, DIR/compare.md (per phase: each task's final error, "
            "time to converge, QP time per step) and DIR/compare.png."
        ),
    )
    _add_hexagon_options(p)
    p.add_argument("--timing-states", type=_positive_int, default=32,
                   help="states per phase timed for the QP time per step (default 32)")
    p.add_argument("--repeats", type=_repeats, default=3,
                   help="timing repeats, best kept, at most 1000 (default 3)")
    p.set_defaults(func=commands.compare)


def _add_montecarlo(subparsers) -> None:
    p = subparsers.add_parser(
        "montecarlo",
        help="Monte-Carlo study of Proposition 1 over N random teams",
        description=(
            "Run N random 6-robot teams (initial positions, goals, priority stacks over the "
            "4 hexagon tasks, kappa, l) in one jitted, vmapped, device-sharded run and write "
            "DIR/montecarlo.json (realizable stacks: goals on a random hexagon) and/or "
            "DIR/montecarlo_unrealizable.json (independent goals), each with a histogram. "
            "On a CPU the `prioqp` script shards the teams over one device per core (unless "
            "XLA_FLAGS sets --xla_force_host_platform_device_count)."
        ),
    )
    p.add_argument("--teams", type=_positive_int, default=10_000,
                   help="number of random teams (default 10000)")
    p.add_argument("--out", required=True, type=_output_dir,
                   help="output directory (created if missing)")
    p.add_argument("--mode", choices=(*MODES, "both"), default=None,
                   help="realizable stacks, unrealizable stacks, or both (default realizable)")
    p.add_argument("--value-functions", type=_value_functions, default=None,
                   metavar="{learned,analytic,DIR}",
                   help="task value functions, or a directory of networks written by "
                        "`prioqp train` (default: the shipped learned networks; with "
                        "--scenario, as the file says)")
    p.add_argument("--scenario", type=_scenario_file, default=None, metavar="FILE",
                   help="draw the teams from a scenario file instead of the hexagon study: "
                        "what the file marks {random = ...} is drawn per team (positions, "
                        "goals, kappa, l, stacks); writes DIR/NAME_montecarlo.json")
    p.add_argument("--dt", type=_positive_float, default=None,
                   help=f"step in s, at most 0.1 (default {DEFAULT_DT}: halving it changes "
                        "the converged fraction by less than one percentage point)")
    p.add_argument("--steps", type=_positive_int, default=None,
                   help=f"number of steps, at most 2**31 - 1 (default {DEFAULT_STEPS}, i.e. "
                        f"{DEFAULT_DT * DEFAULT_STEPS:g} s)")
    p.add_argument("--chunk", type=_positive_int, default=DEFAULT_CHUNK,
                   help=f"teams per compiled call (default {DEFAULT_CHUNK})")
    p.add_argument("--tolerance", type=_unit_interval, default=1e-2,
                   help="relative tolerance on ||KJ(T)||/||KJ(0)|| (default 1e-2)")
    p.add_argument("--qp-tol", type=_qp_tolerance, default=None,
                   help="what a QP step's SOLVED promises: its largest relative KKT "
                        "violation, in [1e-14, 0.1] (default 1e-9 in float64, "
                        "1e-4 in float32)")
    p.add_argument("--seed", type=_seed, default=0,
                   help="PRNG seed in [0, 2**63 - 1] (default 0)")
    p.add_argument("--dtype", choices=("float32", "float64"), default=None,
                   help="arithmetic of the rollout (default float64: float32 cannot resolve "
                        "the slacks of deep stacks and reports INACCURATE steps)")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.add_argument("--coordinator", default=None, metavar="HOST:PORT",
                   help="run as one of several processes (hosts): process 0's address; "
                        "with --num-processes and --process-id, one command per process; "
                        "process 0 writes the files")
    p.add_argument("--num-processes", type=_positive_int, default=None,
                   help="processes of a multi-process run")
    p.add_argument("--process-id", type=_nonneg_int, default=None,
                   help="this process's id in [0, --num-processes)")
    p.set_defaults(func=commands.montecarlo)


def _add_train(subparsers) -> None:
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
    tr.add_argument("--scenario", type=_scenario_file, default=None, metavar="FILE",
                    help="with `formation`: train for the formation graph of this scenario "
                         "file (its one formation task, or the one named by --task-name)")
    tr.add_argument("--task-name", default=None, metavar="NAME",
                    help="with --scenario: which formation task of the file")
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
    tr.set_defaults(func=commands.train)


def _add_double_integrator(subparsers) -> None:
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
    di.set_defaults(func=commands.double_integrator)
