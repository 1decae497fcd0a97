"""Train the paper's value networks (the shipped ones in prioqp_jax/pretrained/).

    python experiments/train.py --out prioqp_jax/pretrained          # all three tasks
    python experiments/train.py --task formation --out /tmp/nets

Same as `prioqp train {double-integrator,go-to-goal,formation,all} --out DIR`; prints the
wall time, the final Bellman residual and the oracle comparison of each task.
"""

import argparse
import json
import sys

import jax


def main(argv=None) -> int:
    from prioqp_jax.paper.learning_problems import TASK_NAMES

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--task", choices=(*TASK_NAMES, "all"), default="all")
    ap.add_argument("--out", required=True)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--epochs", type=int, default=None)
    args = ap.parse_args(argv)
    jax.config.update("jax_enable_x64", True)  # entry point: float64 as the CLI does
    from prioqp_jax.paper.training import train_task

    names = TASK_NAMES if args.task == "all" else (args.task,)
    summary = {n: train_task(n, args.out, seed=args.seed, iterations=args.epochs) for n in names}
    print(json.dumps(summary, indent=1))
    print(f"total training time: {sum(s['wall_time_s'] for s in summary.values()):.1f} s")
    return 0


if __name__ == "__main__":
    sys.exit(main())
