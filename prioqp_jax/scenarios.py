"""The paper's hexagon experiment (Section 4, Fig. 2) as data plus one function to run it.

Six planar single-integrator robots execute four tasks:
    T1  hexagon formation (Appendix B's W, side 1),
    T2  robot 1 to goal 1,   T3  robot 2 to goal 2,   T4  robot 3 to goal 3,
under the priority stacks (paper eq. (11); 0-based task indices in code)
    0 s  <= t < 15 s :  T2, T3, T4  above  T1
    15 s <= t < 30 s :  T1  above  T2, T3, T4
    30 s <= t <= 45 s:  T1  above  T2  above  T3, T4.

The goals are placed so that the formation conflicts with any two goal tasks (no two goals
sit at the distance the hexagon prescribes between their robots) but not with one: a
hexagon can be placed anywhere, so T1 and T2 together are realizable (phase 3).
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import jax
import jax.numpy as jnp
import numpy as np

from prioqp_jax.controller import ControllerConfig
from prioqp_jax.dynamics import single_integrator_team
from prioqp_jax.priority import make_schedule
from prioqp_jax.simulate import Scenario, SimConfig, Trajectory, simulate
from prioqp_jax.tasks import formation_task, go_to_goal_task, hexagon_weights, worst_edge_error

NUM_ROBOTS = 6
TASK_NAMES = ("T1 formation", "T2 robot 1 to goal 1", "T3 robot 2 to goal 2", "T4 robot 3 to goal 3")

#: Initial robot positions (6, 2): a scattered team, not in formation.
HEXAGON_X0 = np.array(
    [[-1.0, -2.0], [0.5, -2.2], [1.8, -0.5], [1.2, 1.6], [-0.6, 1.9], [-2.0, 0.4]]
)
#: Goals of robots 1, 2, 3 (3, 2). Pairwise goal distances 3.9, 4.5, 3.2 differ from the
#: hexagon's W_12 = 1, W_13 = sqrt(3), W_23 = 1, so the formation conflicts with any two.
HEXAGON_GOALS = np.array([[-2.0, -1.0], [0.5, 2.0], [2.5, -0.5]])
#: (start time, levels) of the three stacks; levels are 0-based task indices.
HEXAGON_STACKS = (
    (0.0, ((1, 2, 3), (0,))),
    (15.0, ((0,), (1, 2, 3))),
    (30.0, ((0,), (1,), (2, 3))),
)
HEXAGON_DURATION = 45.0


@dataclass(frozen=True)
class HexagonSettings:
    """Knobs of the hexagon experiment (defaults are the reference run's).

    Attributes:
        value_functions: "analytic" (E(x), ||x_j - g||^2) or "learned" (shipped networks).
        l: slack ratio of the priority rows. Proposition 1 makes a high-priority task settle
            where J_i = l J_j, so l sets how close the winners get (1e-3 -> ~1e-2 units).
        kappa: slack weight in the objective.
        dt: integration step. The CLF rows are first order: at an explicit step the motion
            commanded by lower tasks along a higher task's level set makes it drift by
            O(dt |u|^2), so dt is kept small.
        speed_limit: per-component speed bound of every robot.
        record_every: steps between recorded frames.
    """

    value_functions: str = "analytic"
    l: float = 1e-3
    kappa: float = 10.0
    dt: float = 1e-3
    speed_limit: float = 0.5
    record_every: int = 50

    def __post_init__(self):
        if self.value_functions not in ("analytic", "learned"):
            raise ValueError(
                f"value_functions must be 'analytic' or 'learned', got {self.value_functions!r}"
            )
        if not 0 < self.l < 1:
            raise ValueError(f"l must be in (0, 1), got {self.l}")
        if not self.kappa > 0:
            raise ValueError(f"kappa must be positive, got {self.kappa}")
        if not 0 < self.dt <= 0.1:
            raise ValueError(f"dt must be in (0, 0.1], got {self.dt}")
        if not self.speed_limit > 0:
            raise ValueError(f"speed_limit must be positive, got {self.speed_limit}")
        steps = round(HEXAGON_DURATION / self.dt)
        if abs(steps * self.dt - HEXAGON_DURATION) > 1e-9 or steps % self.record_every:
            raise ValueError(
                f"dt={self.dt} must divide {HEXAGON_DURATION} s into a number of steps "
                f"that record_every={self.record_every} divides"
            )

    @property
    def num_steps(self) -> int:
        return round(HEXAGON_DURATION / self.dt)


def hexagon_tasks(goals=HEXAGON_GOALS, value_functions: str = "analytic") -> tuple:
    """The four tasks (formation, goal 1, goal 2, goal 3) for a 6-robot team."""
    W = hexagon_weights()
    goals = jnp.asarray(goals)
    if value_functions == "learned":
        from prioqp_jax.learning import learned_formation_task, learned_go_to_goal_task

        formation = learned_formation_task(W)
        goal_tasks = [learned_go_to_goal_task(j, goals[j], NUM_ROBOTS) for j in range(3)]
    else:
        formation = formation_task(W)
        goal_tasks = [go_to_goal_task(j, goals[j], NUM_ROBOTS) for j in range(3)]
    return (formation, *goal_tasks)


def hexagon_problem(
    settings: HexagonSettings = HexagonSettings(), x0=HEXAGON_X0, goals=HEXAGON_GOALS
) -> tuple[Scenario, SimConfig]:
    """The hexagon experiment as a (Scenario, SimConfig) pair ready for `simulate`."""
    dtype = jnp.float64 if jax.config.jax_enable_x64 else jnp.float32
    schedule = make_schedule(HEXAGON_STACKS, 4, settings.l, dtype=dtype)
    tasks = jax.tree_util.tree_map(
        lambda a: jnp.asarray(a, dtype) if jnp.issubdtype(jnp.asarray(a).dtype, jnp.floating) else a,
        hexagon_tasks(goals, settings.value_functions),
    )
    scenario = Scenario(
        x0=jnp.asarray(np.asarray(x0).reshape(-1), dtype),
        tasks=tasks,
        schedule=schedule,
        kappa=jnp.asarray(settings.kappa, dtype),
    )
    controller = ControllerConfig(
        dynamics=single_integrator_team(NUM_ROBOTS),
        speed_limit=settings.speed_limit,
        rate_limit=settings.speed_limit,
    )
    config = SimConfig(
        controller=controller,
        dt=settings.dt,
        num_steps=settings.num_steps,
        record_every=settings.record_every,
    )
    return scenario, config


def phase_outcomes(traj: Trajectory, goals=HEXAGON_GOALS) -> list[dict]:
    """At the end of each phase: worst formation edge error and goal distances.

    Returns one dict per phase with `t`, `worst_edge_error` (max over edges of
    | ||x_i - x_j|| - W_ij |, in units of the side) and `goal_distance` [3].
    """
    W = hexagon_weights()
    t = np.asarray(traj.t)
    pos = np.asarray(traj.x).reshape(len(t), NUM_ROBOTS, 2)
    ends = [s for s, _ in HEXAGON_STACKS[1:]] + [HEXAGON_DURATION]
    out = []
    for k, t_end in enumerate(ends):
        i = int(np.argmin(np.abs(t - t_end)))
        p = pos[i]
        out.append(
            {
                "phase": k + 1,
                "t": float(t[i]),
                "worst_edge_error": float(worst_edge_error(p, W)),
                "goal_distance": [float(np.linalg.norm(p[j] - goals[j])) for j in range(3)],
            }
        )
    return out


def run_hexagon(settings: HexagonSettings = HexagonSettings()) -> dict:
    """Run the hexagon experiment and return a JSON-ready result dict.

    Keys: t [T], positions [T][6][2], goals [3][2], J [T][4], W [6][6], switch_times,
    stacks, task_names, phases (per-phase outcomes), settings, failed_steps, compile_s,
    wall_s, max_qp_iterations.
    """
    scenario, config = hexagon_problem(settings)
    t0 = time.perf_counter()
    compiled = jax.jit(simulate, static_argnames="config").lower(scenario, config).compile()
    compile_s = time.perf_counter() - t0
    t0 = time.perf_counter()
    traj = jax.block_until_ready(compiled(scenario))
    wall_s = time.perf_counter() - t0
    T = traj.t.shape[0]
    return {
        "t": np.asarray(traj.t).tolist(),
        "positions": np.asarray(traj.x).reshape(T, NUM_ROBOTS, 2).tolist(),
        "goals": HEXAGON_GOALS.tolist(),
        "J": np.asarray(traj.values).tolist(),
        "delta": np.asarray(traj.delta).tolist(),
        "W": hexagon_weights().tolist(),
        "switch_times": [s for s, _ in HEXAGON_STACKS[1:]],
        "stacks": [{"start": s, "levels": [list(v) for v in lv]} for s, lv in HEXAGON_STACKS],
        "task_names": list(TASK_NAMES),
        "phases": phase_outcomes(traj),
        "settings": {
            "value_functions": settings.value_functions,
            "l": settings.l,
            "kappa": settings.kappa,
            "dt": settings.dt,
            "speed_limit": settings.speed_limit,
            "num_steps": settings.num_steps,
            "dtype": str(traj.x.dtype),
        },
        "failed_steps": int(traj.failed_steps),
        "max_qp_iterations": int(traj.max_iterations),
        "compile_s": compile_s,
        "wall_s": wall_s,
    }
