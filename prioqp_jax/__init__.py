"""prioqp_jax: prioritized stacks of learned robot tasks as a batched, differentiable CLF-QP.

The public API, re-exported here:

    QP solver        solve_qp, solve_qp_batch, QPSolution, QPStatus
    dynamics         ControlAffine, single_integrator_team, double_integrator, LinearSystem
    tasks            Task, formation_task, go_to_goal_task, hexagon_weights
    priorities       priority_matrix, make_schedule, constant_schedule, PrioritySchedule
    controller       ControllerConfig, prioritized_control, build_qp, task_rows, ControlOutput
    simulation       Scenario, SimConfig, Trajectory, simulate, simulate_batch, stack_scenarios,
                     share_common_leaves
    learned tasks    learned_go_to_goal_task, learned_formation_task, pretrained_available
"""

from importlib.metadata import PackageNotFoundError, version

try:
    __version__ = version("prioqp-jax")
except PackageNotFoundError:  # running from a source tree without installation
    __version__ = "0.0.0"

from prioqp_jax.controller import (
    ControllerConfig,
    ControlOutput,
    build_qp,
    prioritized_control,
    task_rows,
)
from prioqp_jax.dynamics import (
    ControlAffine,
    LinearSystem,
    double_integrator,
    single_integrator_team,
)
from prioqp_jax.learning import (
    learned_formation_task,
    learned_go_to_goal_task,
    pretrained_available,
)
from prioqp_jax.priority import (
    PrioritySchedule,
    constant_schedule,
    make_schedule,
    priority_matrix,
)
from prioqp_jax.qp import QPSolution, QPStatus, solve_qp, solve_qp_batch
from prioqp_jax.simulate import (
    Scenario,
    SimConfig,
    Trajectory,
    share_common_leaves,
    simulate,
    simulate_batch,
    stack_scenarios,
)
from prioqp_jax.tasks import Task, formation_task, go_to_goal_task, hexagon_weights

__all__ = [
    "ControlAffine",
    "ControlOutput",
    "ControllerConfig",
    "LinearSystem",
    "PrioritySchedule",
    "QPSolution",
    "QPStatus",
    "Scenario",
    "SimConfig",
    "Task",
    "Trajectory",
    "__version__",
    "build_qp",
    "constant_schedule",
    "double_integrator",
    "formation_task",
    "go_to_goal_task",
    "hexagon_weights",
    "learned_formation_task",
    "learned_go_to_goal_task",
    "make_schedule",
    "pretrained_available",
    "prioritized_control",
    "priority_matrix",
    "share_common_leaves",
    "simulate",
    "simulate_batch",
    "single_integrator_team",
    "solve_qp",
    "solve_qp_batch",
    "stack_scenarios",
    "task_rows",
]
