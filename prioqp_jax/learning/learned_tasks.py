"""Learned `Task` constructors: the shipped (or your own) value networks as CLF-QP tasks.

Each constructor returns a `prioqp_jax.tasks.Task` that the controller takes exactly as it
takes the analytic ones: J from the network, q from the running cost the network was
trained with (the CLF-QP's sigma_i needs the *state* part of the cost), lambda = 1.

    learned_go_to_goal_task(robot, goal, N)   J = net(x_j - goal), q = a ||x_j - goal||^2
    learned_formation_task(W)                 J = net(edge features of x), q = a E(x; W)
    learned_double_integrator_task()          J = net(x), q = x'x

With ``params=None`` the networks shipped in ``prioqp_jax/pretrained/`` are used (reproduce
them with ``prioqp train {double-integrator,go-to-goal,formation}``). ``params`` may also
be a `Checkpoint` (e.g. from `load_checkpoint`) or bare flax parameters of the shipped
architecture.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass
from importlib import resources
from pathlib import Path

import jax.numpy as jnp
import numpy as np

from prioqp_jax.learning.checkpoint import Checkpoint, check_params, load_checkpoint
from prioqp_jax.tasks import Task, formation_energy, go_to_goal_task, hexagon_weights

PRETRAINED = ("double-integrator", "go-to-goal", "formation")


def pretrained_path(name: str) -> Path:
    """Path of the shipped checkpoint of task `name` (may not exist in a bare checkout)."""
    if name not in PRETRAINED:
        raise ValueError(f"unknown pretrained task {name!r}; expected one of {PRETRAINED}")
    return Path(str(resources.files("prioqp_jax") / "pretrained" / f"{name}.msgpack"))


def pretrained_available(names=("go-to-goal", "formation")) -> bool:
    """True when the shipped checkpoints of `names` exist (the hexagon needs these two)."""
    return all(pretrained_path(n).is_file() for n in names)


@functools.cache
def load_pretrained(name: str) -> Checkpoint:
    """The shipped checkpoint of `name`, validated (cached: loaded once per process)."""
    path = pretrained_path(name)
    if not path.is_file():
        raise ValueError(
            f"no pretrained {name!r} network at {path}; run `prioqp train {name} --out DIR` "
            f"and pass the checkpoint, or use the analytic tasks"
        )
    return load_checkpoint(path, expect_task=name)


def _resolve(name: str, params, input_dim: int):
    """(net, flax params, cost) from None / Checkpoint / bare params."""
    if isinstance(params, Checkpoint):
        if params.task != name:
            raise ValueError(f"checkpoint holds task {params.task!r}, expected {name!r}")
        return params.net, params.params, params.cost
    ckpt = load_pretrained(name)
    if params is None:
        return ckpt.net, ckpt.params, ckpt.cost
    check_params(ckpt.net, params, input_dim, what=f"{name} params")
    return ckpt.net, params, ckpt.cost


# --------------------------------------------------------------------------- state costs


@dataclass(frozen=True)
class WeightedSquaredNorm:
    """q(e) = weight ||e||^2 as a single-robot state cost (net_params, e) -> scalar."""

    weight: float = 1.0

    def __call__(self, params, e):
        del params
        return self.weight * jnp.sum(e * e)


@dataclass(frozen=True)
class FormationStateCost:
    """q(x) = weight E(x; params["W"])."""

    weight: float = 0.1
    robot_dim: int = 2

    def __call__(self, params, x):
        return self.weight * formation_energy(x, params["W"], self.robot_dim)


@dataclass(frozen=True)
class QuadraticStateCost:
    """q(x) = x'Qx, Q a nested tuple."""

    Q: tuple = ((1.0, 0.0), (0.0, 1.0))

    def __call__(self, params, x):
        del params
        return x @ jnp.asarray(self.Q, x.dtype) @ x


# --------------------------------------------------------------------------- tasks


def learned_go_to_goal_task(robot: int, goal, num_robots: int, params=None, name=None) -> Task:
    """Go-to-goal for robot `robot` (0-based) with the learned single-robot value network.

    J(x) = net(x_j - goal) (one network for every robot and goal; the goal stays traced,
    so moving it never recompiles), q(x) = a ||x_j - goal||^2 with the trained cost's a.

    Args:
        robot: index j, 0 <= j < num_robots.
        goal: (2,) goal position.
        num_robots: N.
        params: None (shipped network), a Checkpoint, or flax params of the shipped net.
        name: label (default "goal{j+1}").
    """
    net, flax_params, cost = _resolve("go-to-goal", params, 1)
    return go_to_goal_task(
        robot,
        goal,
        num_robots,
        robot_dim=2,
        value_fn=net,
        net_params=flax_params,
        state_cost_fn=WeightedSquaredNorm(float(cost.get("state_weight", 1.0))),
        name=name,
    )


def learned_formation_task(W=None, params=None, name: str = "formation") -> Task:
    """A formation task with a learned value network (default: the shipped hexagon's).

    J(x) = net(s(x)) with s the edge features (||x_i - x_j||^2 - W_ij^2) / scale: zero on
    every rotated/translated/reflected hexagon, positive elsewhere, invariant to rigid
    motions. q(x) = a E(x; W) with the trained cost's a.

    Args:
        W: (N, N) desired distances; must be the matrix the network was trained for
            (default: the checkpoint's, the paper's hexagon for the shipped network).
        params: None (shipped network), a Checkpoint, or flax params of the shipped net.
    Raises:
        ValueError: W differs from the training W, or params do not fit the network.
    """
    net, flax_params, cost = _resolve("formation", params, len(hexagon_edges()))
    W_trained = np.asarray(cost.get("W", hexagon_weights()), dtype=float)
    W = W_trained if W is None else np.asarray(W, dtype=float)
    if W.shape != W_trained.shape or not np.allclose(W, W_trained):
        what = (f"{W_trained.shape[0]} robots" if W.shape != W_trained.shape
                else "another graph")
        raise ValueError(
            f"the formation network was trained for {what} (W {W_trained.shape[0]}x"
            f"{W_trained.shape[0]}), not this formation (W {W.shape[0]}x{W.shape[0]}); "
            f"train a network for this W or use tasks.formation_task"
        )
    return Task(
        value_fn=net,
        state_cost_fn=FormationStateCost(float(cost.get("state_weight", 0.1))),
        params={"net": flax_params, "W": jnp.asarray(W)},
        name=name,
    )


def learned_double_integrator_task(params=None, name: str = "double-integrator") -> Task:
    """Appendix A's task: J = the learned value of q = x'x, R = 1; q(x) = x'x."""
    net, flax_params, cost = _resolve("double-integrator", params, 2)
    Q = tuple(map(tuple, np.asarray(cost.get("Q", np.eye(2)), float).tolist()))
    return Task(value_fn=net, state_cost_fn=QuadraticStateCost(Q), params=flax_params, name=name)


def hexagon_edges() -> tuple:
    """Edges of the paper's hexagon W."""
    from prioqp_jax.learning.networks import edges_of

    return edges_of(hexagon_weights())
