"""Issue 6 comparison: the hexagon experiment under the K-matrix, lexicographic and weighted
schemes. Same as `prioqp compare --out results/compare`.

    python experiments/compare.py [--out DIR] [prioqp compare options]
"""

import sys

from prioqp_jax.cli import main

if __name__ == "__main__":
    args = sys.argv[1:]
    if "--out" not in args:
        args += ["--out", "results/compare"]
    sys.exit(main(["compare", *args]))
