"""argparse value types shared by every `prioqp` subcommand (one-line errors on bad input)."""

from __future__ import annotations

import argparse


def positive_float(text: str) -> float:
    """A finite number > 0."""
    try:
        v = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number, got {text!r}") from None
    if not v > 0 or v != v or v == float("inf"):
        raise argparse.ArgumentTypeError(f"expected a positive finite number, got {text!r}")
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


#: Largest PRNG seed: `jax.random.PRNGKey` takes a signed 64-bit integer.
MAX_SEED = 2**63 - 1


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
