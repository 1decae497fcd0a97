"""Monte-Carlo study of Proposition 1: realizable and unrealizable stacks.

A thin wrapper around `prioqp montecarlo` (see `prioqp_jax.paper.montecarlo`):

    python experiments/montecarlo.py --out results/montecarlo [--teams 10000] [--quick]

writes OUT/montecarlo.json + OUT/montecarlo_hist.png (realizable: goals on a random
hexagon) and OUT/montecarlo_unrealizable.json + its histogram (independent goals).
"""

from __future__ import annotations

import argparse
import sys

from prioqp_jax import cli


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", default="results/montecarlo")
    ap.add_argument("--teams", default="10000")
    ap.add_argument("--quick", action="store_true", help="200 teams")
    args, rest = ap.parse_known_args(argv)
    teams = "200" if args.quick else args.teams
    return cli.main(["montecarlo", "--teams", teams, "--mode", "both", "--out", args.out,
                     *rest])


if __name__ == "__main__":
    sys.exit(main())
