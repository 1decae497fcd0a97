"""From a checked `ScenarioSpec` to what `simulate` runs: one team's values, its tasks, the
controller and the rollout settings.

    values = draw_team(spec, rng)                  # the file's numbers, random ones drawn
    scenario, config = build(spec, values)         # (Scenario, SimConfig) for `simulate`

`draw_team` fixes everything the file marks as random (`{random = ...}`) and returns a
`TeamValues`; `build` is deterministic in it. Teams drawn from one file share their
structure (task types, robot model, sizes, the number of priority rows: `num_rows`), so
any number of them batch into one compiled rollout.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from prioqp_jax.controller import ControllerConfig
from prioqp_jax.dynamics import single_integrator_team, unicycle_team
from prioqp_jax.priority import make_schedule, priority_selectors
from prioqp_jax.safety import safety_constraints
from prioqp_jax.scenario.spec import (
    PositionDraw,
    ScenarioError,
    ScenarioSpec,
    StackDraw,
    TaskSpec,
    Uniform,
)
from prioqp_jax.simulate import Scenario, SimConfig
from prioqp_jax.tasks import formation_task, go_to_goal_task, on_positions

#: Checkpoint file names in a `--value-functions DIR` (what `prioqp train` writes).
CHECKPOINT_FILES = {"formation": "formation.msgpack", "go-to-goal": "go-to-goal.msgpack"}


@dataclass(frozen=True)
class TeamValues:
    """One team's numbers (NumPy): positions (N, 2), headings (N,), goals (M, 2) (NaN rows
    for tasks without a goal), kappa, l, and stacks (one per phase, levels of task
    indices)."""

    positions: np.ndarray
    headings: np.ndarray
    goals: np.ndarray
    kappa: float
    l: float
    stacks: tuple

    def state(self, spec: ScenarioSpec) -> np.ndarray:
        """(n,) initial state: positions stacked, plus headings for unicycles."""
        x0 = self.positions.reshape(-1)
        if spec.robots.model == "unicycle":
            x0 = np.concatenate([x0, self.headings])
        return x0


def draw_team(spec: ScenarioSpec, rng: np.random.Generator | None = None) -> TeamValues:
    """The file's values with every random one drawn from `rng` (default: the file's seed)."""
    rng = np.random.default_rng(spec.seed) if rng is None else rng
    r = spec.robots
    positions = r.positions.draw(rng, r.count) if isinstance(r.positions, PositionDraw) \
        else np.asarray(r.positions, float)
    goals = np.full((len(spec.tasks), 2), np.nan)
    for k, t in enumerate(spec.tasks):
        if t.goal is not None:
            goals[k] = t.goal.draw(rng) if isinstance(t.goal, Uniform) else t.goal
    c = spec.controller
    kappa = float(c.kappa.draw(rng)) if isinstance(c.kappa, Uniform) else float(c.kappa)
    l_ = float(c.l.draw(rng)) if isinstance(c.l, Uniform) else float(c.l)
    stacks = tuple(p.stack.draw(rng) if isinstance(p.stack, StackDraw) else p.stack
                   for p in spec.schedule)
    return TeamValues(positions, np.asarray(r.headings, float), goals, kappa, l_, stacks)


def num_rows(spec: ScenarioSpec) -> int:
    """Priority rows every team of `spec` is padded to: the widest stack any draw can give
    (a random stack of k tasks has at most floor(k/2) ceil(k/2) rows)."""
    widest = 1
    for p in spec.schedule:
        if isinstance(p.stack, StackDraw):
            k = len(p.stack.tasks)
            widest = max(widest, (k // 2) * ((k + 1) // 2))
        else:
            widest = max(widest, priority_selectors(p.stack, len(spec.tasks))[0].shape[0])
    return widest


def _checkpoint(task: TaskSpec, kind: str, value_functions: Path | None):
    """The Checkpoint for a learned task, or None for the shipped network."""
    from prioqp_jax.learning.checkpoint import load_checkpoint

    path = task.value_function if isinstance(task.value_function, Path) else None
    if path is None and value_functions is not None:
        path = Path(value_functions) / CHECKPOINT_FILES[kind]
        if not path.is_file():
            raise ScenarioError(f"--value-functions {value_functions}: no {path.name} "
                                f"(write one with `prioqp train {kind} --out "
                                f"{value_functions}`)")
    if path is None:
        return None
    return load_checkpoint(path, expect_task=kind)


def build_tasks(spec: ScenarioSpec, values: TeamValues, value_functions=None) -> tuple:
    """The M tasks of one team (`prioqp_jax.tasks.Task`), in file order.

    Args:
        value_functions: None, or a directory of checkpoints written by `prioqp train`
            used for every task whose file says "learned".
    Raises:
        ScenarioError: a learned network that does not fit the task (another graph or
            robot count, a go-to-goal net for a formation, ...).
    """
    n = spec.robots.count
    out = []
    for k, t in enumerate(spec.tasks):
        learned = t.value_function != "analytic"
        try:
            if t.type == "formation":
                if learned:
                    from prioqp_jax.learning import learned_formation_task

                    task = learned_formation_task(
                        t.W, params=_checkpoint(t, "formation", value_functions), name=t.name)
                else:
                    task = formation_task(t.W)
                    task = task.replace(name=t.name)
            else:
                goal = jnp.asarray(values.goals[k])
                if learned:
                    from prioqp_jax.learning import learned_go_to_goal_task

                    task = learned_go_to_goal_task(
                        t.robot, goal, n, params=_checkpoint(t, "go-to-goal", value_functions),
                        name=t.name)
                else:
                    task = go_to_goal_task(t.robot, goal, n, name=t.name)
        except ScenarioError:
            raise
        except ValueError as e:
            hint = (" (train one for this scenario with `prioqp train formation --scenario "
                    "FILE`)" if t.type == "formation" else "")
            raise ScenarioError(f"{spec.origin}: task '{t.name}': {e}{hint}") from None
        if spec.robots.model == "unicycle":
            task = on_positions(task, 2 * n)
        out.append(task)
    return tuple(out)


def build_controller(spec: ScenarioSpec) -> ControllerConfig:
    """The controller's static structure: dynamics, speed limit or input box, safety rows,
    the QP tolerance. Unicycles are driven through virtual points `ell` ahead of their
    axles; their safety radius is enlarged by 2 ell so the axle centres keep it."""
    r, c = spec.robots, spec.controller
    unicycle = r.model == "unicycle"
    radius = c.safety_radius
    bounds = None
    if unicycle:
        if radius is not None:
            radius = radius + 2 * r.ell
        # |v| <= speed_limit, |omega| <= omega_max; the input's second block is ell omega
        bounds = (r.speed_limit,) * r.count + (r.ell * r.turn_rate_limit,) * r.count
    safety = None
    if radius is not None or bounds is not None:
        safety = safety_constraints(r.count, radius=radius, gamma=c.safety_gamma,
                                    input_bounds=bounds)
    dynamics = unicycle_team(r.count, r.ell) if unicycle else single_integrator_team(r.count)
    return ControllerConfig(
        dynamics=dynamics,
        speed_limit=None if unicycle else r.speed_limit,
        rate_limit=r.speed_limit,
        safety=safety,
        solver_options=(("tol", float(c.qp_tol)),) if c.qp_tol is not None else (),
    )


def sim_config(spec: ScenarioSpec, record_every: int | None = None) -> SimConfig:
    """The rollout's static settings (`record_every` default: the file's)."""
    s = spec.simulation
    return SimConfig(controller=build_controller(spec), dt=s.dt, num_steps=s.num_steps,
                     record_every=s.record_every if record_every is None else record_every)


def dtype_of(spec: ScenarioSpec):
    """The file's dtype; float64 needs JAX's x64 mode (the CLI turns it on)."""
    if spec.simulation.dtype == "float64" and not jax.config.jax_enable_x64:
        raise ScenarioError(f"{spec.origin}: key 'simulation.dtype': float64 needs JAX's x64 "
                            f"mode (`with jax.enable_x64(True):`), or choose float32")
    return jnp.dtype(spec.simulation.dtype)


def task_masks(spec: ScenarioSpec, stacks) -> np.ndarray:
    """(S, M) 0/1: which tasks are on in each phase (those in some level of its stack)."""
    masks = np.zeros((len(stacks), len(spec.tasks)))
    for s, levels in enumerate(stacks):
        for lv in levels:
            masks[s, list(lv)] = 1.0
    return masks


def cast_floats(tree, dtype):
    """`tree` with its floating leaves (goals, W, network weights) in `dtype`."""
    def cast(a):
        a = jnp.asarray(a)
        return a.astype(dtype) if jnp.issubdtype(a.dtype, jnp.floating) else a

    return jax.tree_util.tree_map(cast, tree)


def team_schedule(spec: ScenarioSpec, values: TeamValues, dtype):
    """One team's `PrioritySchedule`: its stacks at the file's times, padded to
    `num_rows(spec)`, with the tasks in no level switched off."""
    return make_schedule([(p.t, lv) for p, lv in zip(spec.schedule, values.stacks,
                                                      strict=True)],
                         len(spec.tasks), values.l, num_rows=num_rows(spec),
                         task_masks=task_masks(spec, values.stacks), dtype=dtype)


def with_batched_goals(tasks: tuple, goals: dict) -> tuple[tuple, tuple]:
    """Template tasks with their goals replaced by batches, everything else shared.

    Args:
        tasks: the M tasks of one team.
        goals: {task index: (B, 2) goals} for the go-to-goal tasks.

    Returns:
        ``(tasks, in_axes)``: the tasks with ``params["goal"]`` of those tasks batched, and
        the vmap in_axes of the tasks (0 for those goals, None for every other leaf: the
        networks and formation graphs stay one copy for the whole batch).
    """
    out, axes = [], []
    for k, t in enumerate(tasks):
        ax = jax.tree_util.tree_map(lambda _: None, t)
        if k in goals:
            t = t.replace(params={**t.params, "goal": goals[k]})
            ax = ax.replace(params={**ax.params, "goal": 0})
        out.append(t)
        axes.append(ax)
    return tuple(out), tuple(axes)


def build(spec: ScenarioSpec, values: TeamValues | None = None, value_functions=None,
          record_every: int | None = None) -> tuple[Scenario, SimConfig]:
    """One team as a (Scenario, SimConfig) pair ready for `simulate`.

    Args:
        spec: the checked scenario.
        values: the team's numbers (default `draw_team(spec)`).
        value_functions: directory of `prioqp train` checkpoints for the learned tasks.
        record_every: steps between recorded frames (default: the file's).
    """
    dtype = dtype_of(spec)
    values = draw_team(spec) if values is None else values
    tasks = cast_floats(build_tasks(spec, values, value_functions), dtype)
    scenario = Scenario(x0=jnp.asarray(values.state(spec), dtype), tasks=tasks,
                        schedule=team_schedule(spec, values, dtype),
                        kappa=jnp.asarray(values.kappa, dtype))
    return scenario, sim_config(spec, record_every)


def build_batch(spec: ScenarioSpec, values, value_functions=None,
                record_every: int | None = None):
    """Teams of one file as one batch for `simulate_batch` / `prioqp_jax.distributed`.

    Every team has the same tasks but its own initial state, goals, kappa, l and stacks;
    the task networks and formation graphs are stored once (in_axes None), so a batch of
    B teams costs one copy of each network, not B.

    Args:
        spec: the checked scenario.
        values: sequence of B `TeamValues` (e.g. `draw_team` with B generators).
        value_functions: directory of `prioqp train` checkpoints for the learned tasks.
        record_every: steps between recorded frames (default: the file's).

    Returns:
        ``(scenarios, in_axes, config)``: the batched `Scenario`, its vmap in_axes tree
        (0 or None per leaf) and the `SimConfig`.
    """
    values = list(values)
    dtype = dtype_of(spec)
    template = cast_floats(build_tasks(spec, values[0], value_functions), dtype)
    tasks, task_axes = with_batched_goals(template, {
        k: jnp.asarray(np.stack([v.goals[k] for v in values]), dtype)
        for k, t in enumerate(spec.tasks) if t.type == "go-to-goal"})
    schedules = [team_schedule(spec, v, dtype) for v in values]
    schedule = jax.tree_util.tree_map(lambda *a: jnp.stack(a), *schedules)
    scenarios = Scenario(x0=jnp.asarray(np.stack([v.state(spec) for v in values]), dtype),
                         tasks=tasks, schedule=schedule,
                         kappa=jnp.asarray([v.kappa for v in values], dtype))
    in_axes = Scenario(x0=0, tasks=task_axes,
                       schedule=jax.tree_util.tree_map(lambda _: 0, schedule), kappa=0)
    return scenarios, in_axes, sim_config(spec, record_every)
