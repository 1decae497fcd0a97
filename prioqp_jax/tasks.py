"""Tasks: a value function J(x), the state term q(x) of its running cost, and lambda(x).

A `Task` is a pytree whose *functions* are static structure and whose `params` are traced
data. That split is what lets a goal move, or a network's weights change, without
recompiling the controller: only `params` flows through `jit`/`vmap`.

    J(x)      = value_fn(params, x)        the task's (learned or analytic) value function
    q(x)      = state_cost_fn(params, x)   state term of the running cost c + q(x) + u'Ru,
                                           used in sigma = sqrt((L_f0 J)^2 + q ||L_f1 J||^2)
    lambda(x) = lam_fn(params, x)          >= 0, the CLF scaling (default 1, i.e. V = J)

The static callables must compare equal across calls for jit caching to hit, so they are
module-level functions or frozen dataclasses (as below), never fresh lambdas.

Analytic tasks (paper Appendix B):
    formation energy  E(x) = sum_i sum_{j in N_i} (||x_i - x_j||^2 - W_ij^2)^2,
                      with an edge wherever W_ij > 0 (each edge counted from both ends);
    go-to-goal        ||x_j - goal||^2 for robot j, lifted to the team state: its gradient
                      is zero in every other robot's block (Appendix B's remark).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

Array = jnp.ndarray


@struct.dataclass
class Task:
    """One task of the stack.

    Attributes:
        value_fn: static, (params, x (n,)) -> J scalar, differentiable in x.
        state_cost_fn: static, (params, x (n,)) -> q scalar >= 0.
        params: traced pytree (goals, formation weights, network parameters, ...).
        lam_fn: static, optional (params, x) -> lambda scalar > 0; None means lambda = 1.
        name: static label used in plots and reports.
    """

    value_fn: Callable[[Any, Array], Array] = struct.field(pytree_node=False)
    state_cost_fn: Callable[[Any, Array], Array] = struct.field(pytree_node=False)
    params: Any = None
    lam_fn: Callable[[Any, Array], Array] | None = struct.field(pytree_node=False, default=None)
    name: str = struct.field(pytree_node=False, default="task")

    def value(self, x: Array) -> Array:
        """J(x), scalar."""
        return self.value_fn(self.params, x)

    def state_cost(self, x: Array) -> Array:
        """q(x), scalar."""
        return self.state_cost_fn(self.params, x)

    def lam(self, x: Array) -> Array:
        """lambda(x), scalar (1 unless the task sets `lam_fn`)."""
        if self.lam_fn is None:
            return jnp.ones((), dtype=x.dtype)
        return self.lam_fn(self.params, x)


# --------------------------------------------------------------------------- formation


def hexagon_weights(side: float = 1.0) -> np.ndarray:
    """The paper's hexagon weight matrix W (Appendix B), (6, 6); W_ij > 0 marks an edge.

    Robots 1..6 sit on a regular hexagon of side `side` in that order; edges are the
    sides 1-2, 2-3, 3-4, 4-5, 5-6, 6-1, the long diagonals 1-4, 2-5, 3-6 (2 side) and
    the short diagonal 1-3 (sqrt(3) side).
    """
    l, s3 = side, np.sqrt(3.0) * side
    return np.array(
        [
            [0, l, s3, 2 * l, 0, l],
            [l, 0, l, 0, 2 * l, 0],
            [s3, l, 0, l, 0, 2 * l],
            [2 * l, 0, l, 0, l, 0],
            [0, 2 * l, 0, l, 0, l],
            [l, 0, 2 * l, 0, l, 0],
        ],
        dtype=float,
    )


def hexagon_positions(side: float = 1.0) -> np.ndarray:
    """(6, 2) robots 1..6 on a regular hexagon of side `side`, in the order of
    `hexagon_weights` (a realisation of its W, centred at the origin)."""
    ang = np.pi / 3 * np.arange(6)
    return side * np.stack([np.cos(ang), np.sin(ang)], -1)


def formation_energy(x: Array, W: Array, robot_dim: int = 2) -> Array:
    """E(x) = sum_i sum_{j: W_ij > 0} (||x_i - x_j||^2 - W_ij^2)^2.

    Args:
        x: (N d,) stacked robot positions.
        W: (N, N) symmetric desired distances, 0 where there is no edge.
        robot_dim: d.
    Returns:
        scalar energy (each edge counted from both of its ends, as in the paper).
    """
    p = x.reshape(-1, robot_dim)
    diff = p[:, None, :] - p[None, :, :]
    sq = jnp.sum(diff * diff, axis=-1)
    W = jnp.asarray(W, dtype=x.dtype)
    edge = W > 0
    return jnp.sum(jnp.where(edge, (sq - W * W) ** 2, 0.0))


def worst_edge_error(positions: np.ndarray, W: np.ndarray) -> np.ndarray:
    """max over edges of | ||x_i - x_j|| - W_ij |, for positions (..., N, d); NumPy."""
    positions = np.asarray(positions)
    d = np.linalg.norm(positions[..., :, None, :] - positions[..., None, :, :], axis=-1)
    err = np.where(np.asarray(W) > 0, np.abs(d - W), 0.0)
    return err.max(axis=(-1, -2))


@dataclass(frozen=True)
class FormationValue:
    """J(x) = E(x) for params {"W": (N, N)}."""

    robot_dim: int = 2

    def __call__(self, params, x):
        return formation_energy(x, params["W"], self.robot_dim)


@dataclass(frozen=True)
class ScaledValue:
    """q(x) = weight * J(x): a running-cost state term proportional to the value."""

    value_fn: Callable
    weight: float = 1.0

    def __call__(self, params, x):
        return self.weight * self.value_fn(params, x)


def _index(value, name: str, lo: int = 0, hi: int | None = None) -> int:
    """`value` as an int, or ValueError naming `name` unless an integer in [lo, hi)."""
    if isinstance(value, bool) or not hasattr(value, "__index__"):
        raise ValueError(f"{name} must be an integer, got {value!r}")
    v = int(value.__index__())
    if v < lo or (hi is not None and v >= hi):
        rng = f"in [{lo}, {hi})" if hi is not None else f">= {lo}"
        raise ValueError(f"{name} must be {rng}, got {v}")
    return v


def formation_task(W, robot_dim: int = 2, state_cost_weight: float = 1.0) -> Task:
    """Analytic formation task: J = E(x), q = state_cost_weight * E(x).

    Appendix B's running cost has the shape c + a E(x) + b ||u||^2; the state term q is
    proportional to E, the weight only setting how fast the formation is demanded.

    Args:
        W: (N, N) symmetric, finite, non-negative desired distances (0 = no edge); the
            team state is then (N robot_dim,).
        robot_dim: d >= 1.
        state_cost_weight: finite, >= 0.

    Raises:
        ValueError: naming the argument (W's shape, symmetry, values; robot_dim; weight).
    """
    robot_dim = _index(robot_dim, "robot_dim", lo=1)
    try:
        W = np.asarray(W, dtype=float)
    except (TypeError, ValueError):
        raise ValueError(f"W must be a numeric (N, N) matrix, got {W!r:.60}") from None
    try:
        weight = float(state_cost_weight)
    except (TypeError, ValueError):
        weight = float("nan")
    if not (np.isfinite(weight) and weight >= 0):
        raise ValueError(f"state_cost_weight must be finite and >= 0, got {state_cost_weight!r}")
    if W.ndim != 2 or W.shape[0] != W.shape[1]:
        raise ValueError(f"W must be a square (N, N) matrix, got shape {W.shape}")
    if not np.allclose(W, W.T):
        raise ValueError("W must be symmetric")
    if np.any(W < 0) or not np.all(np.isfinite(W)):
        raise ValueError("W must be finite and non-negative (0 = no edge)")
    value = FormationValue(robot_dim)
    return Task(
        value_fn=value,
        state_cost_fn=ScaledValue(value, float(state_cost_weight)),
        params={"W": jnp.asarray(W)},
        name="formation",
    )


# --------------------------------------------------------------------------- go-to-goal


def squared_distance(params, e):
    """Single-robot analytic go-to-goal value ||e||^2 of the offset e = x_j - goal."""
    del params
    return jnp.sum(e * e)


@dataclass(frozen=True)
class RobotRelative:
    """Lift a single-robot function of the goal offset to the team state.

    Calls `fn(params["net"], x_j - params["goal"])` where x_j = x[j d:(j+1) d]. The result
    depends on robot j's block only, so its team gradient is zero elsewhere (Appendix B).
    One single-robot function (e.g. one trained network) thus serves every robot and goal.
    """

    fn: Callable
    robot: int
    robot_dim: int = 2

    def __call__(self, params, x):
        xj = x[self.robot * self.robot_dim : (self.robot + 1) * self.robot_dim]
        return self.fn(params.get("net"), xj - params["goal"].astype(x.dtype))


def go_to_goal_task(
    robot: int,
    goal,
    num_robots: int,
    robot_dim: int = 2,
    value_fn: Callable = squared_distance,
    net_params: Any = None,
    state_cost_fn: Callable = squared_distance,
    name: str | None = None,
) -> Task:
    """Go-to-goal for robot `robot` (0-based), lifted to the team state.

    Args:
        robot: index j of the robot, 0 <= j < num_robots.
        goal: (d,) goal position (traced: moving it does not recompile).
        num_robots: N, team size (for checking `robot`).
        robot_dim: d.
        value_fn: single-robot value (net_params, e (d,)) -> J; default ||e||^2 (the exact
            value function of the cost ||e||^2 + ||u||^2 for a single integrator).
        net_params: parameters passed to `value_fn` (e.g. a Flax network's).
        state_cost_fn: single-robot q (net_params, e) -> scalar; default ||e||^2.
        name: label, default "goal{robot+1}".

    Raises:
        ValueError: naming the argument: robot not an integer in [0, num_robots),
            num_robots or robot_dim not an integer >= 1, goal not a numeric (robot_dim,)
            array, or (when concrete) not finite.
    """
    num_robots = _index(num_robots, "num_robots", lo=1)
    robot_dim = _index(robot_dim, "robot_dim", lo=1)
    robot = _index(robot, "robot", lo=0, hi=num_robots)
    try:
        goal = jnp.asarray(goal)
    except TypeError:
        raise ValueError(f"goal must be a numeric ({robot_dim},) array, got {goal!r:.60}") \
            from None
    if goal.shape != (robot_dim,):
        raise ValueError(f"goal must have shape ({robot_dim},), got {goal.shape}")
    if not jnp.issubdtype(goal.dtype, jnp.number):
        raise ValueError(f"goal must be numeric, got dtype {goal.dtype}")
    if not isinstance(goal, jax.core.Tracer) and not bool(jnp.all(jnp.isfinite(goal))):
        raise ValueError(f"goal must be finite, got {np.asarray(goal).tolist()}")
    params = {"goal": goal, "net": net_params}
    return Task(
        value_fn=RobotRelative(value_fn, int(robot), int(robot_dim)),
        state_cost_fn=RobotRelative(state_cost_fn, int(robot), int(robot_dim)),
        params=params,
        name=name or f"goal{int(robot) + 1}",
    )


# --------------------------------------------------------------------------- other robots


@dataclass(frozen=True)
class PositionPart:
    """Evaluate a team function on the first `size` entries of the state: fn(params, x[:size]).

    Robots whose state holds more than their positions (unicycles: [p (2N), theta (N)]) keep
    the positions first, so a task written for stacked single-integrator positions reads
    them here; its gradient is zero in the remaining entries.
    """

    fn: Callable
    size: int

    def __call__(self, params, x):
        return self.fn(params, x[: self.size])


def on_positions(task: Task, size: int) -> Task:
    """The same task evaluated on x[:size] (e.g. size = 2N for a unicycle team's points).

    Args:
        task: a task written for the (size,) stacked positions.
        size: number of leading state entries that hold the positions.
    """
    if int(size) < 1:
        raise ValueError(f"size must be >= 1, got {size}")
    lam = None if task.lam_fn is None else PositionPart(task.lam_fn, int(size))
    return Task(
        value_fn=PositionPart(task.value_fn, int(size)),
        state_cost_fn=PositionPart(task.state_cost_fn, int(size)),
        params=task.params,
        lam_fn=lam,
        name=task.name,
    )
