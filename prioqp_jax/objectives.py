"""A differentiable control layer: closed-loop objectives and their gradients.

The rollout `prioqp_jax.simulate.rollout` is a `lax.scan` of control steps; each step's
QP is differentiated implicitly through its KKT conditions (`prioqp_jax.qp.diff`), and the
warm start it receives from the previous step is a `stop_gradient` inside `solve_qp` (the
solution does not depend on the starting guess, so that is exact). Reverse mode through
the scan then gives exact gradients of any function of the trajectory with respect to
everything that is traced in the `Scenario`:

    kappa                       scenario.kappa
    l                           scenario.schedule.l
    goal positions              scenario.tasks[i].params["goal"]
    value-network parameters    scenario.tasks[i].params["net"]

`ClosedLoopParams` collects those leaves so that ``jax.grad`` (or an optax optimizer) can
act on them as one pytree; `with_params` writes them back into a scenario.

The objective is piecewise smooth: it has kinks where a QP's active set changes (e.g. a
speed bound starts or stops binding) somewhere along the trajectory. Between such events
the gradient is the derivative of the objective, which is what the finite-difference tests
check.
"""

from __future__ import annotations

from typing import Any, NamedTuple

import jax.numpy as jnp

from prioqp_jax.simulate import Scenario, SimConfig, rollout

Array = jnp.ndarray


class ClosedLoopParams(NamedTuple):
    """The differentiable knobs of a scenario.

    Attributes:
        kappa: scalar slack weight.
        l: scalar priority slack ratio.
        goals: tuple, one (d,) goal per task that has params["goal"] (None elsewhere).
        nets: tuple, each task's params["net"] pytree (None where the task has none).
    """

    kappa: Array
    l: Array
    goals: tuple
    nets: tuple


def _param(task, name):
    p = task.params
    return p.get(name) if isinstance(p, dict) else None


def params_of(scenario: Scenario) -> ClosedLoopParams:
    """Extract the differentiable knobs of `scenario`."""
    return ClosedLoopParams(
        kappa=scenario.kappa,
        l=scenario.schedule.l,
        goals=tuple(_param(t, "goal") for t in scenario.tasks),
        nets=tuple(_param(t, "net") for t in scenario.tasks),
    )


def with_params(scenario: Scenario, params: ClosedLoopParams) -> Scenario:
    """`scenario` with its knobs replaced by `params` (tasks without a goal/net untouched)."""
    tasks = []
    for task, goal, net in zip(scenario.tasks, params.goals, params.nets, strict=True):
        if isinstance(task.params, dict):
            new = dict(task.params)
            if goal is not None:
                new["goal"] = goal
            if net is not None:
                new["net"] = net
            task = task.replace(params=new)
        tasks.append(task)
    return scenario.replace(
        kappa=params.kappa,
        schedule=scenario.schedule.replace(l=params.l),
        tasks=tuple(tasks),
    )


def final_values(scenario: Scenario, config: SimConfig) -> Array:
    """(M,) the task values J_i(x(T)) at the end of the rollout."""
    return rollout(scenario, config).values[-1]


def final_task_loss(
    params: ClosedLoopParams,
    scenario: Scenario,
    config: SimConfig,
    weights: Any = None,
) -> Array:
    """Closed-loop objective sum_i w_i J_i(x(T)) as a function of the knobs.

    Args:
        params: the knobs (differentiate with respect to this argument).
        scenario: the rest of the scenario (x0, task structure, schedule selectors).
        config: static rollout settings.
        weights: optional (M,) task weights (default all ones).

    Returns:
        scalar loss.
    """
    values = final_values(with_params(scenario, params), config)
    w = jnp.ones_like(values) if weights is None else jnp.asarray(weights, values.dtype)
    return jnp.sum(w * values)


def final_goal_error(
    params: ClosedLoopParams,
    scenario: Scenario,
    config: SimConfig,
    targets: Array,
    robots: tuple,
    robot_dim: int = 2,
) -> Array:
    """Closed-loop objective sum_k ||x_{robot_k}(T) - target_k||^2.

    Useful to tune goals (or kappa) so that where the robots *end up*, under the priority
    conflict, is where one wants them, rather than where the goals are.

    Args:
        params: the knobs.
        scenario: the rest of the scenario.
        config: static rollout settings.
        targets: (K, d) desired final positions of `robots`.
        robots: K robot indices (static).
        robot_dim: d.
    """
    traj = rollout(with_params(scenario, params), config)
    xT = traj.x[-1].reshape(-1, robot_dim)
    diff = xT[jnp.asarray(robots)] - jnp.asarray(targets, xT.dtype)
    return jnp.sum(diff * diff)
