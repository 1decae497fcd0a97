"""argparse value types shared by every `prioqp` subcommand (one-line errors on bad input).

Every option of every subcommand is parsed by one of these, so that a bad value (negative,
zero, too large, not a number, nan/inf, a seed out of range, a file where a directory is
expected) stops the command at parse time with ``prioqp: error: argument --OPT: ...`` and
exit status 2. Checks that need several options together (e.g. the memory a run needs)
are made by each command before it computes (`prioqp_jax.limits`).
"""

from __future__ import annotations

import argparse
import math

from prioqp_jax.limits import MAX_SEED


def positive_float(text: str) -> float:
    """A finite number > 0."""
    try:
        v = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number, got {text!r}") from None
    if not v > 0 or v != v or v == float("inf"):
        raise argparse.ArgumentTypeError(f"expected a positive finite number, got {text!r}")
    return v


def bounded_float(lo: float, hi: float, why: str = ""):
    """A type accepting a finite number in [lo, hi] (`why`: said when refusing one)."""

    def parse(text: str) -> float:
        v = positive_float(text) if lo > 0 else _finite(text)
        if not lo <= v <= hi:
            extra = f" ({why})" if why else ""
            raise argparse.ArgumentTypeError(f"expected a number in [{lo:g}, {hi:g}]{extra}, "
                                             f"got {text!r}")
        return v

    parse.__name__ = f"number in [{lo:g}, {hi:g}]"
    return parse


def _finite(text: str) -> float:
    try:
        v = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number, got {text!r}") from None
    if not math.isfinite(v):
        raise argparse.ArgumentTypeError(f"expected a finite number, got {text!r}")
    return v


def unit_interval(text: str) -> float:
    """A number in the open interval (0, 1)."""
    v = positive_float(text)
    if not v < 1:
        raise argparse.ArgumentTypeError(f"expected a number in (0, 1), got {text!r}")
    return v


def _int_at_least(text: str, lo: int, not_int: str, too_small: str) -> int:
    try:
        v = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected {not_int}, got {text!r}") from None
    if v < lo:
        raise argparse.ArgumentTypeError(f"expected {too_small}, got {text!r}")
    return v


def positive_int(text: str) -> int:
    """An integer >= 1."""
    return _int_at_least(text, 1, "an integer", "a positive integer")


def nonneg_int(text: str) -> int:
    """An integer >= 0."""
    return _int_at_least(text, 0, "an integer >= 0", "an integer >= 0")


def int_at_most(hi: int):
    """A type accepting an integer in [1, hi]."""

    def parse(text: str) -> int:
        v = positive_int(text)
        if v > hi:
            raise argparse.ArgumentTypeError(f"expected an integer <= {hi}, got {text!r}")
        return v

    parse.__name__ = f"integer in [1, {hi}]"
    return parse


def seed(text: str) -> int:
    """A PRNG seed: an integer in [0, MAX_SEED]."""
    v = _int_at_least(text, 0, "an integer seed", "a seed >= 0")
    if v > MAX_SEED:
        raise argparse.ArgumentTypeError(f"expected a seed <= 2**63 - 1, got {text!r}")
    return v


def output_dir(text: str) -> str:
    """A directory name results can go to: not empty, not a file, not below a file.

    Whether it can be created and written is checked by each command before it computes
    (`prioqp_jax.outputs.check_output_dir`).
    """
    from prioqp_jax.outputs import output_dir_problem

    problem = output_dir_problem(text)
    if problem:
        raise argparse.ArgumentTypeError(problem)
    return text


# Ranges of the experiments' numeric options. l and kappa: the ranges the QP solver's
# accuracy is tested on (README, "The QP solver"); outside them the QP data span more
# orders of magnitude than its checks cover (kappa = 1e-300 or a speed bound of 1e300
# were accepted before and gave motionless robots with every QP reported SOLVED).
slack_ratio = bounded_float(1e-6, 0.5, "the range the QP solver is tested on")
slack_weight = bounded_float(1e-2, 1e4, "the range the QP solver is tested on")
speed_bound = bounded_float(1e-3, 1e3, "units per second")
qp_tolerance = bounded_float(1e-14, 0.1, "a relative KKT tolerance (float32 needs >= 1.2e-6)")
repeats = int_at_most(1000)


def value_functions(text: str) -> str:
    """"learned", "analytic", or a directory of networks written by `prioqp train`."""
    if text in ("learned", "analytic"):
        return text
    from pathlib import Path

    if not Path(text).is_dir():
        raise argparse.ArgumentTypeError(
            f"expected 'learned', 'analytic' or a directory of checkpoints written by "
            f"`prioqp train`, got {text!r} (no such directory)")
    return text


def scenario_file(text: str) -> str:
    """A scenario file that exists (its keys are checked by the command, before it runs)."""
    from pathlib import Path

    if not Path(text).is_file():
        raise argparse.ArgumentTypeError(f"no scenario file {text!r}")
    return text


frame_rate = bounded_float(1, 60, "frames per second")
