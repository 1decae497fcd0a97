"""Learned tasks: Flax value networks trained by fitted value iteration (paper Sec. 2.3).

Public API:
    networks   ValueNetwork, NetworkConfig, StateFeatures, RadialFeatures, EdgeFeatures
    fvi        ControlProblem, FVIConfig, train, bellman_target, greedy_input, FVIResult
    checkpoint save_checkpoint, load_checkpoint, Checkpoint
    learned_tasks  learned_go_to_goal_task, learned_formation_task,
                   learned_double_integrator_task, load_pretrained, pretrained_available
"""

from prioqp_jax.learning.checkpoint import Checkpoint, load_checkpoint, save_checkpoint
from prioqp_jax.learning.fvi import (
    ControlProblem,
    FVIConfig,
    FVIResult,
    bellman_target,
    greedy_input,
    train,
)
from prioqp_jax.learning.learned_tasks import (
    learned_double_integrator_task,
    learned_formation_task,
    learned_go_to_goal_task,
    load_pretrained,
    pretrained_available,
)
from prioqp_jax.learning.networks import (
    EdgeFeatures,
    NetworkConfig,
    RadialFeatures,
    StateFeatures,
    ValueNetwork,
)

__all__ = [
    "Checkpoint",
    "ControlProblem",
    "EdgeFeatures",
    "FVIConfig",
    "FVIResult",
    "NetworkConfig",
    "RadialFeatures",
    "StateFeatures",
    "ValueNetwork",
    "bellman_target",
    "greedy_input",
    "learned_double_integrator_task",
    "learned_formation_task",
    "learned_go_to_goal_task",
    "load_checkpoint",
    "load_pretrained",
    "pretrained_available",
    "save_checkpoint",
    "train",
]
