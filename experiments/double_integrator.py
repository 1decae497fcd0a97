"""Appendix A / Fig. 3: LQR vs min-norm CLF controller (V = x'Px and V = learned J) vs RL policy.

    python experiments/double_integrator.py --out results/double_integrator

Same as `prioqp double-integrator --out DIR`. Writes DIR/double_integrator.json and
DIR/double_integrator.png.
"""

import argparse
import sys

import jax


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", default="results/double_integrator", help="output directory")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--epochs", type=int, default=None)
    args = ap.parse_args(argv)
    jax.config.update("jax_enable_x64", True)  # entry point: float64 as the CLI does
    from prioqp_jax.paper.double_integrator import run_double_integrator

    r = run_double_integrator(args.out, seed=args.seed, iterations=args.epochs)
    m = r["metrics"]
    print(f"min-norm(x'Px) vs LQR: {m['min_norm_exact_u_error_abs']:.2e} (abs)")
    print(f"min-norm(learned J) vs LQR: {m['min_norm_learned_u_error_rel']:.4f} (rel)")
    print(f"greedy policy vs LQR by epoch: {m['rl_policy_u_error_rel']}")
    print(f"value fit: {m['value_fit']}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
