"""``python -m prioqp_jax.cli``: the `prioqp` console script."""

from prioqp_jax.cli import console_main

console_main()
