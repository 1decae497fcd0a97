"""Paper Fig. 2: the hexagon experiment. Same as `prioqp hexagon --out results/hexagon`.

    python experiments/hexagon.py [--out DIR] [prioqp hexagon options]
"""

import sys

from prioqp_jax.cli import main

if __name__ == "__main__":
    args = sys.argv[1:]
    if "--out" not in args:
        args += ["--out", "results/hexagon"]
    sys.exit(main(["hexagon", *args]))
