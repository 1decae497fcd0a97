"""Closed-loop simulation: the controller inside `jax.lax.scan`, vmapped over teams.

One rollout integrates x_{k+1} = x_k + dt (f0(x_k) + f1(x_k) u_k) with u_k from the
prioritized QP at x_k (explicit Euler, fixed dt), each QP warm-started from the previous
two steps' solutions: the last step's face first, then the one before. (A team at rest
whose saturated inputs chatter about a goal alternates between two faces from one step to
the next; with both faces at hand its QP is one factorization instead of a full solve.)
Everything that varies between teams (initial state, task parameters such as goals, the
priority schedule, kappa) lives in a `Scenario` pytree; everything that fixes shapes or code
(dynamics, dt, step count, solver options) lives in the hashable `SimConfig`.
`simulate_batch` is `jax.vmap(simulate)` over a batch of scenarios: no Python loop over
teams or steps.

Recording: the state is kept every `record_every` steps (and at the end), so long runs at a
small dt return T = num_steps // record_every + 1 frames rather than every step.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import partial
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from prioqp_jax.controller import (
    ControllerConfig,
    check_tasks_at,
    control_cold_start,
    prioritized_control,
)
from prioqp_jax.priority import PrioritySchedule
from prioqp_jax.qp import QPStatus

Array = jnp.ndarray


@dataclass(frozen=True)
class SimConfig:
    """Static settings of a rollout (hashable; a change recompiles).

    Attributes:
        controller: the controller's static structure (dynamics, speed limit, solver).
        dt: integration step in seconds.
        num_steps: number of control steps; the horizon is num_steps * dt.
        record_every: keep one frame every this many steps (num_steps must be a multiple).
    """

    controller: ControllerConfig
    dt: float
    num_steps: int
    record_every: int = 1

    def __post_init__(self):
        if not self.dt > 0:
            raise ValueError(f"dt must be positive, got {self.dt}")
        if int(self.num_steps) < 1:
            raise ValueError(f"num_steps must be >= 1, got {self.num_steps}")
        if int(self.record_every) < 1 or self.num_steps % self.record_every:
            raise ValueError(
                f"record_every ({self.record_every}) must be >= 1 and divide "
                f"num_steps ({self.num_steps})"
            )

    @property
    def num_frames(self) -> int:
        return self.num_steps // self.record_every + 1


@struct.dataclass
class Scenario:
    """Everything about one team that is data, not structure (all traced).

    Attributes:
        x0: (n,) initial state.
        tasks: tuple of M `Task`s (their params, e.g. goals, are traced).
        schedule: `PrioritySchedule` (K and task masks over time).
        kappa: scalar slack weight.
    """

    x0: Array
    tasks: tuple
    schedule: PrioritySchedule
    kappa: Array


class Trajectory(NamedTuple):
    """A recorded rollout; under `simulate_batch` every field gains a leading team axis.

    Attributes:
        t: (T,) times of the frames.
        x: (T, n) states.
        u: (T, m) controls computed at those states.
        delta: (T, M) slacks.
        values: (T, M) J_i(x) of every task.
        status: (T,) worst QP status code over the steps since the previous frame.
        failed_steps: scalar int32, steps whose QP status was not SOLVED or whose state or
            control was non-finite, over the whole rollout.
        max_iterations: scalar int32, the most QP iterations any step used.
    """

    t: Array
    x: Array
    u: Array
    delta: Array
    values: Array
    status: Array
    failed_steps: Array
    max_iterations: Array


class StepRecord(NamedTuple):
    """What one control step of one team reports to :func:`recorded_rollout`: the input
    ``u``, the slacks ``delta``, the task ``values``, the QP's ``status`` and
    ``iterations``, and ``bad`` (the step failed: not ``SOLVED``, or a non-finite state)."""

    u: Array
    delta: Array
    values: Array
    status: Array
    iterations: Array
    bad: Array


def _control(config: SimConfig, scenario: Scenario, x: Array, t: Array, init=None):
    K, mask = scenario.schedule.at(t)
    return prioritized_control(
        config.controller, x, scenario.tasks, K, scenario.kappa, mask, init=init
    )


def _step(config: SimConfig, scenario: Scenario, carry, k):
    x, (qp_prev, qp_before) = carry
    out = _control(config, scenario, x, k.astype(x.dtype) * config.dt, (qp_prev, qp_before))
    x_next = config.controller.dynamics.step(x, out.u, config.dt)
    bad = (out.status != QPStatus.SOLVED) | ~jnp.all(jnp.isfinite(x_next))
    record = StepRecord(out.u, out.delta, out.values, out.status, out.qp.iterations, bad)
    return (x_next, (out.qp, qp_prev)), record


def _check_scenario_data(one: Scenario, dtype) -> None:
    """dtype of x0, the tasks against the state, the schedule's shapes (one team)."""
    if not jnp.issubdtype(dtype, jnp.floating):
        raise ValueError(
            f"scenario.x0 must be a floating-point state (the controller differentiates the "
            f"tasks at it), got dtype {dtype}; pass e.g. x0.astype(float)"
        )
    M = len(one.tasks)
    if M < 1:
        raise ValueError("scenario.tasks must hold at least one Task")
    if not isinstance(one.schedule, PrioritySchedule):
        raise ValueError(f"scenario.schedule must be a PrioritySchedule, got "
                         f"{type(one.schedule).__name__}")
    sch = one.schedule
    if sch.num_tasks != M:
        raise ValueError(
            f"scenario.schedule is built for {sch.num_tasks} tasks, "
            f"but scenario.tasks holds {M}"
        )
    S, R = jnp.shape(sch.start_times)[-1:] or (0,), sch.num_rows
    shapes = {"start_times": (jnp.shape(sch.start_times), (*S,)),
              "upper": (jnp.shape(sch.upper), (*S, R, M)),
              "lower": (jnp.shape(sch.lower), (*S, R, M)),
              "task_mask": (jnp.shape(sch.task_mask), (*S, M)),
              "l": (jnp.shape(sch.l), ())}
    for field, (got, want) in shapes.items():
        if got != want:
            raise ValueError(f"scenario.schedule.{field} must have shape {want}, got {got}")
    check_tasks_at(one.tasks, jax.ShapeDtypeStruct(jnp.shape(one.x0), dtype))


def check_scenario(scenario: Scenario, config: SimConfig, in_axes=None) -> None:
    """Raise `ValueError` naming the field if a scenario does not fit the config.

    Checks shapes and dtypes always (x0 floating-point, the schedule's arrays, every task
    evaluable at x0: `controller.check_tasks_at`) and values (kappa > 0, finite x0, every
    team) where they are concrete, so a bad argument fails before anything is traced.

    Args:
        scenario: one team, or a batch of teams when `in_axes` is given.
        config: static rollout settings.
        in_axes: None (one team), or 0 / the tree from `share_common_leaves` (a batch).
    """
    if not isinstance(scenario, Scenario):
        raise ValueError(f"scenario must be a Scenario, got {type(scenario).__name__}")
    if not isinstance(config, SimConfig):
        raise ValueError(f"config must be a SimConfig, got {type(config).__name__}")
    n = config.controller.dynamics.state_dim
    x0 = jnp.asarray(scenario.x0)
    one = scenario
    if in_axes is not None:
        if x0.ndim != 2 or x0.shape[1] != n:
            raise ValueError(f"scenario.x0 must have shape (B, n) with n = {n}, got {x0.shape}")
        if batch_size(scenario, in_axes) < 1:
            raise ValueError("scenario must hold at least one team (B >= 1)")
        one = team_view(scenario, in_axes)
    elif x0.ndim != 1 or x0.shape[0] != n:
        raise ValueError(f"scenario.x0 must have shape (n,) with n = {n}, got {x0.shape}")
    _check_scenario_data(one, x0.dtype)
    if jnp.ndim(one.kappa) != 0:
        raise ValueError(f"scenario.kappa must be a scalar per team, got shape "
                         f"{jnp.shape(scenario.kappa)}")
    kappa = jnp.asarray(scenario.kappa)
    if not isinstance(kappa, jax.core.Tracer) and not bool(jnp.all(kappa > 0)):
        raise ValueError("scenario.kappa must be positive")
    if not isinstance(x0, jax.core.Tracer) and not bool(jnp.all(jnp.isfinite(x0))):
        raise ValueError("scenario.x0 must be finite")


def simulate(scenario: Scenario, config: SimConfig) -> Trajectory:
    """Roll one team out for `config.num_steps` steps (jit-compiled on first call).

    Args:
        scenario: initial state, tasks, schedule and kappa of the team.
        config: static rollout settings.

    Returns:
        `Trajectory` with T = config.num_frames frames.

    Raises:
        ValueError: if the scenario does not fit the config (see `check_scenario`).
    """
    check_scenario(scenario, config)
    return _simulate_jit(scenario, config)


def rollout(scenario: Scenario, config: SimConfig) -> Trajectory:
    """The closed loop of :func:`simulate` as a traceable function (no checks, no jit): for
    use inside your own ``jit``, ``vmap``, ``grad`` or sharded program. Same arguments and
    result as :func:`simulate`; call :func:`check_scenario` first outside jit."""
    x0 = scenario.x0
    # the first warm start: all-zero solutions (exactly a cold start), no QP solved at t = 0
    K, mask = scenario.schedule.at(jnp.zeros((), x0.dtype))
    qp0 = control_cold_start(config.controller, x0, scenario.tasks, K, scenario.kappa, mask)
    return recorded_rollout(partial(_step, config, scenario), (x0, (qp0, qp0)), config)


def recorded_rollout(step, carry, config: SimConfig) -> Trajectory:
    """The loop of a closed-loop rollout and its recording, for any control step.

    Args:
        step: ``step(carry, k) -> (carry, StepRecord)``, one control step at step index
            ``k`` (time ``k * dt``), ``carry[0]`` the state ``x_k``.
        carry: the initial carry (``carry[0] = x_0``).
        config: ``num_steps``, ``record_every`` and ``dt``.

    Returns:
        :class:`Trajectory`: one frame every ``record_every`` steps and one at the end.
        A frame's ``u``, ``delta`` and ``values`` are the control at its state, and its
        ``status`` the worst over the steps it begins (the last frame's: its own control).
        ``failed_steps`` and ``max_iterations`` count steps ``0 .. num_steps - 1``.

    The control at the final state is the step ``k = num_steps`` of the same loop (its
    integration is dropped), so the compiled rollout holds one copy of the controller
    and its QP solver: a blocked scan over ``num_steps // record_every + 1`` blocks whose
    last block runs only its first step (the other slots are a ``lax.cond``'s empty branch;
    ``k`` is not batched, so under ``vmap`` the branch is still skipped).
    """
    N, E = config.num_steps, config.record_every
    x0 = carry[0]
    k_shape = jax.ShapeDtypeStruct((), jnp.arange(1).dtype)
    # (the empty slots' record: zeros, so their status is SOLVED, the least of all)
    empty = jax.tree_util.tree_map(jnp.zeros_like, jax.eval_shape(step, carry, k_shape)[1])

    def some_step(carry, k):
        return jax.lax.cond(k <= N, step, lambda c, _: (c, empty), carry, k)

    def block(carry, b):
        ks = b * E + jnp.arange(E)
        x_begin = carry[0]
        carry, rec = jax.lax.scan(some_step, carry, ks)
        counted = ks < N  # (the last block's first step is the final control only)
        frame = (x_begin, rec.u[0], rec.delta[0], rec.values[0])
        summary = (jnp.max(rec.status), jnp.sum(rec.bad & counted),
                   jnp.max(jnp.where(counted, rec.iterations, 0)))
        return carry, (frame, summary)

    _, (frames, summaries) = jax.lax.scan(block, carry, jnp.arange(N // E + 1))
    xs, us, deltas, values = frames
    status, bad, iters = summaries
    return Trajectory(
        t=jnp.arange(config.num_frames, dtype=x0.dtype) * (E * config.dt),
        x=xs, u=us, delta=deltas, values=values, status=status,
        failed_steps=jnp.sum(bad).astype(jnp.int32),
        max_iterations=jnp.max(iters).astype(jnp.int32),
    )


_simulate_jit = jax.jit(rollout, static_argnames="config")


def batched_leaves(tree, in_axes=0) -> list:
    """Per leaf of `tree` (in `jax.tree_util.tree_leaves` order): does it carry the team axis?

    Args:
        tree: a batched pytree (e.g. a `Scenario`).
        in_axes: 0 (every leaf batched) or a pytree of `tree`'s structure with 0 or None
            leaves, as returned by `share_common_leaves` (None: one copy for all teams).
    """
    treedef = jax.tree_util.tree_structure(tree)
    if isinstance(in_axes, int) and in_axes == 0:
        return [True] * treedef.num_leaves
    try:
        axes = treedef.flatten_up_to(in_axes)
    except (ValueError, TypeError):
        axes = [1]  # not of the tree's structure
    if any(a not in (0, None) or a is False for a in axes):
        raise ValueError("in_axes must be 0 or a pytree like the scenarios with 0 / None "
                         "leaves (see share_common_leaves)")
    return [a == 0 for a in axes]


def map_leaves(tree, in_axes, batched, shared=lambda a: a):
    """``batched(leaf)`` on the leaves `in_axes` marks batched, ``shared(leaf)`` on the others.

    E.g. ``map_leaves(tree, in_axes, lambda a: a[0])`` is the first team; replacing leaves by
    shardings or by vmap axes gives the matching in_shardings / in_axes trees.
    """
    leaves, treedef = jax.tree_util.tree_flatten(tree)
    flags = batched_leaves(tree, in_axes)
    return treedef.unflatten([batched(a) if b else shared(a)
                              for a, b in zip(leaves, flags, strict=True)])


def batch_size(tree, in_axes=0) -> int:
    """The leading (team) axis length shared by every batched leaf of `tree`.

    Raises:
        ValueError: if the batched leaves do not share one leading axis.
    """
    flags = batched_leaves(tree, in_axes)
    sizes = {jnp.shape(a)[0] if jnp.ndim(a) else None
             for a, b in zip(jax.tree_util.tree_leaves(tree), flags, strict=True) if b}
    if len(sizes) != 1 or None in sizes:
        raise ValueError(f"every batched leaf must share one leading batch axis, got sizes "
                         f"{sizes} (shared leaves need the in_axes of share_common_leaves)")
    return sizes.pop()


def share_common_leaves(scenarios: Scenario) -> tuple[Scenario, Scenario]:
    """Keep one copy of every leaf that is the same for all teams.

    A batch built by broadcasting one template (the Monte-Carlo study's teams, the
    closed-loop benchmark's) carries a copy of every value network per team; under `vmap`
    each network layer then becomes a batched matrix-vector product that reads its weights
    once per team (memory-bound) instead of one matrix-matrix product. With the shared
    leaves unbatched, `simulate_batch(..., in_axes=in_axes)` computes the same rollout (up
    to rounding: the products are grouped differently) faster: 1.5-1.8x for the hexagon
    scenario with learned networks at batch 4,096 (`benchmarks/closed_loop.py`).

    Args:
        scenarios: a batched `Scenario` with concrete (not traced) leaves.

    Returns:
        ``(scenarios, in_axes)``: the scenarios with every team-invariant leaf replaced by
        its first team's value, and the matching `vmap` in_axes tree (0 or None per leaf).
        ``x0`` always stays batched.
    """
    leaves, treedef = jax.tree_util.tree_flatten(scenarios)
    if any(isinstance(a, jax.core.Tracer) for a in leaves):
        raise ValueError("share_common_leaves needs concrete scenarios (call it outside jit)")
    x0_leaf = jax.tree_util.tree_leaves(scenarios.x0)[0]
    out, axes = [], []
    for a in leaves:
        arr = np.asarray(a)
        same = (a is not x0_leaf and arr.ndim >= 1 and arr.shape[0] >= 1
                and bool(np.all(arr == arr[:1])))
        out.append(jnp.asarray(a)[0] if same else a)
        axes.append(None if same else 0)
    return treedef.unflatten(out), treedef.unflatten(axes)


def team_view(scenarios: Scenario, in_axes=0) -> Scenario:
    """The first team of a batch (batched leaves indexed at 0, shared leaves as they are)."""
    return map_leaves(scenarios, in_axes, lambda a: a[0])


def simulate_batch(scenarios: Scenario, config: SimConfig, in_axes=0) -> Trajectory:
    """`simulate` vmapped over a batch of scenarios.

    Args:
        scenarios: a `Scenario` whose leaves carry a leading batch axis B (stack single
            scenarios with `stack_scenarios`), except those that `in_axes` marks shared.
        config: static rollout settings, shared by the batch.
        in_axes: 0 (every leaf batched) or the tree from `share_common_leaves`.

    Returns:
        `Trajectory` with a leading axis B on every field.

    Raises:
        ValueError: if the scenarios do not fit the config (see `check_scenario`), or the
            batched leaves do not share one batch size.
    """
    check_scenario(scenarios, config, in_axes)
    return _simulate_batch_jit(scenarios, config, tuple(batched_leaves(scenarios, in_axes)))


@partial(jax.jit, static_argnames=("config", "batched"))
def _simulate_batch_jit(scenarios: Scenario, config: SimConfig, batched: tuple) -> Trajectory:
    treedef = jax.tree_util.tree_structure(scenarios)
    # (the in_axes tree travels as a tuple of per-leaf flags: hashable, so jit can key on it)
    in_axes = treedef.unflatten([0 if b else None for b in batched])
    return jax.vmap(lambda s: rollout(s, config), in_axes=(in_axes,))(scenarios)


def stack_scenarios(scenarios) -> Scenario:
    """Stack a list of same-structure `Scenario`s into one batched `Scenario`."""
    return jax.tree_util.tree_map(lambda *a: jnp.stack(a), *scenarios)
