"""prioqp_jax: prioritized stacks of learned robot tasks as a batched, differentiable CLF-QP."""

from importlib.metadata import PackageNotFoundError, version

try:
    __version__ = version("prioqp-jax")
except PackageNotFoundError:  # running from a source tree without installation
    __version__ = "0.0.0"

try:  # TEMPORARY while the solver lands
    from prioqp_jax.qp import QPSolution, QPStatus, solve_qp
except ImportError:
    pass

__all__ = ["QPSolution", "QPStatus", "solve_qp", "__version__"]
