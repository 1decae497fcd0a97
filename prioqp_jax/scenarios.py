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

Beyond the paper: `safety_radius` adds pairwise collision-avoidance CBF rows (hard,
above every task; `prioqp_jax.safety`), and `robot="unicycle"` runs differential-drive robots
through virtual points `ell` ahead of their axles (`dynamics.UnicycleTeam`). For unicycles
the tasks, the phase outcomes and the recorded `positions` are those of the virtual points
(the controlled outputs); the safety radius is applied to the virtual points enlarged by
2 ell, which guarantees the *axle centres* stay `safety_radius` apart
(||c_i - c_j|| >= ||p_i - p_j|| - 2 ell).
"""

from __future__ import annotations

import math
import operator
import time
from dataclasses import dataclass

import jax
import jax.numpy as jnp
import numpy as np

from prioqp_jax.controller import ControllerConfig
from prioqp_jax.dynamics import single_integrator_team, unicycle_team
from prioqp_jax.limits import BASE_BYTES, MAX_STEPS, check_memory
from prioqp_jax.priority import make_schedule
from prioqp_jax.safety import min_pair_distance, safety_constraints
from prioqp_jax.simulate import Scenario, SimConfig, Trajectory, simulate
from prioqp_jax.tasks import (
    formation_task,
    go_to_goal_task,
    hexagon_weights,
    on_positions,
    worst_edge_error,
)

NUM_ROBOTS = 6
TASK_NAMES = (
    "T1 formation",
    "T2 robot 1 to goal 1",
    "T3 robot 2 to goal 2",
    "T4 robot 3 to goal 3",
)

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
#: Times (s) at which the phases end: the switches and the end of the run.
PHASE_ENDS = tuple(s for s, _ in HEXAGON_STACKS[1:]) + (HEXAGON_DURATION,)
#: Initial headings of the unicycle robots (rad): varied, none facing its first motion.
HEXAGON_THETA0 = np.array([0.0, 2.0, -2.5, 1.0, -1.0, 3.0])
ROBOTS = ("single-integrator", "unicycle")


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
        safety_radius: if set, no two robots may come closer than this (CBF rows kept in
            the QP with no slack, above every task); None for the paper's experiment.
        safety_gamma: CBF gain gamma of dh/dt >= -gamma h (1/s).
        robot: "single-integrator" (the paper's) or "unicycle".
        ell: unicycles' virtual-point offset ahead of the axle.
        omega_max: unicycles' turn-rate bound (rad/s); default speed_limit / ell, so the
            virtual point can move sideways as fast as forwards.
    """

    value_functions: str = "analytic"
    l: float = 1e-3
    kappa: float = 10.0
    dt: float = 1e-3
    speed_limit: float = 0.5
    record_every: int = 50
    safety_radius: float | None = None
    safety_gamma: float = 5.0
    robot: str = "single-integrator"
    ell: float = 0.1
    omega_max: float | None = None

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
        if self.robot not in ROBOTS:
            raise ValueError(f"robot must be one of {ROBOTS}, got {self.robot!r}")
        if self.safety_radius is not None:
            r = float(self.safety_radius)
            if not 0 < r < 1 or r != r:
                raise ValueError(
                    f"safety_radius must be in (0, 1) (the hexagon's side is 1), got {r}"
                )
            x0_gap = float(min_pair_distance(HEXAGON_X0))
            if r >= x0_gap:
                raise ValueError(
                    f"safety_radius={r} must be below the initial closest pair distance "
                    f"{x0_gap:.3f}"
                )
        if not self.safety_gamma > 0 or self.safety_gamma * self.dt > 1:
            raise ValueError(
                f"safety_gamma must be positive with safety_gamma * dt <= 1, got "
                f"{self.safety_gamma}"
            )
        if not self.ell > 0:
            raise ValueError(f"ell must be positive, got {self.ell}")
        if self.omega_max is not None and not self.omega_max > 0:
            raise ValueError(f"omega_max must be positive or None, got {self.omega_max}")
        try:
            positive = not isinstance(self.record_every, bool) and (
                operator.index(self.record_every) >= 1)
        except TypeError:
            positive = False
        if not positive:
            raise ValueError(f"record_every must be an integer >= 1, got {self.record_every!r}")
        for t in PHASE_ENDS:
            # the stack switches at t: it must fall on a step, or the phase outcome is
            # taken from a state on the wrong side of the switch
            if abs(round(t / self.dt) * self.dt - t) > 1e-9:
                raise ValueError(
                    f"dt={self.dt} must divide the switch times and the duration "
                    f"{PHASE_ENDS} s into whole numbers of steps"
                )
        if self.num_steps % self.record_every:
            raise ValueError(
                f"record_every={self.record_every} must divide the number of steps "
                f"{self.num_steps} (45 s / dt)"
            )
        if self.num_steps > MAX_STEPS:
            raise ValueError(
                f"dt={self.dt} makes {self.num_steps} steps; at most {MAX_STEPS} are supported"
            )

    @property
    def num_steps(self) -> int:
        return round(HEXAGON_DURATION / self.dt)

    @property
    def phase_end_steps(self) -> tuple[int, ...]:
        """The step index at which each phase ends (its state is the phase's outcome)."""
        return tuple(round(t / self.dt) for t in PHASE_ENDS)

    @property
    def switch_record_every(self) -> int:
        """The largest divisor of `record_every` that divides every phase end step, so
        that the state at each switch step is a frame (`record_every` itself whenever it
        already divides them)."""
        return math.gcd(self.record_every, *self.phase_end_steps)

    @property
    def rollout_record_every(self) -> int:
        """Steps between the frames `run_hexagon`'s rollout keeps: `switch_record_every`,
        or 1 with a safety radius (the distance check sees every step)."""
        return 1 if self.safety_radius is not None else self.switch_record_every

    def memory_bytes(self) -> int:
        """Estimated peak memory of `run_hexagon` (bytes), from the frame counts alone.

        1 KiB per rollout frame (state, input, slacks, values: 0.26-0.3 KiB of arrays, and
        a NumPy copy) and 6 KiB per kept frame (the result's Python lists and its JSON
        text: 2.3 KiB measured for single integrators, 4.0 KiB for unicycles), plus the
        runtime (`prioqp_jax.limits.BASE_BYTES`).
        """
        rollout = self.num_steps // self.rollout_record_every + 1
        kept = self.num_steps // self.record_every + 1
        return BASE_BYTES + 1024 * rollout + 6144 * kept

    @property
    def turn_rate_limit(self) -> float:
        return self.speed_limit / self.ell if self.omega_max is None else float(self.omega_max)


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


def hexagon_controller(settings: HexagonSettings = HexagonSettings()) -> ControllerConfig:
    """The controller structure of the hexagon experiment for `settings` (robot, safety)."""
    unicycle = settings.robot == "unicycle"
    radius = settings.safety_radius
    if unicycle and radius is not None:
        radius = radius + 2 * settings.ell  # virtual points apart by r + 2 ell: centres by r
    bounds = None
    if unicycle:
        # |v| <= speed_limit, |omega| <= omega_max; the input's second block is ell omega
        side = settings.ell * settings.turn_rate_limit
        bounds = (settings.speed_limit,) * NUM_ROBOTS + (side,) * NUM_ROBOTS
    safety = None
    if radius is not None or bounds is not None:
        safety = safety_constraints(
            NUM_ROBOTS, radius=radius, gamma=settings.safety_gamma, input_bounds=bounds
        )
    dynamics = (
        unicycle_team(NUM_ROBOTS, settings.ell) if unicycle else single_integrator_team(NUM_ROBOTS)
    )
    return ControllerConfig(
        dynamics=dynamics,
        speed_limit=None if unicycle else settings.speed_limit,
        rate_limit=settings.speed_limit,
        safety=safety,
    )


def hexagon_initial_state(settings: HexagonSettings = HexagonSettings(), x0=HEXAGON_X0):
    """(n,) initial state: positions (6, 2) stacked, plus HEXAGON_THETA0 for unicycles.

    For unicycles `x0` are the initial virtual points (the tasks' outputs start where the
    single integrators start).
    """
    x0 = np.asarray(x0, dtype=float).reshape(-1)
    if settings.robot == "unicycle":
        x0 = np.concatenate([x0, HEXAGON_THETA0])
    return x0


def _as_float(a, dtype):
    """Cast floating leaves (goals, W, network weights) to the run's dtype; keep the rest."""
    a = jnp.asarray(a)
    return a.astype(dtype) if jnp.issubdtype(a.dtype, jnp.floating) else a


def hexagon_problem(
    settings: HexagonSettings = HexagonSettings(), x0=HEXAGON_X0, goals=HEXAGON_GOALS
) -> tuple[Scenario, SimConfig]:
    """The hexagon experiment as a (Scenario, SimConfig) pair ready for `simulate`."""
    dtype = jnp.float64 if jax.config.jax_enable_x64 else jnp.float32
    schedule = make_schedule(HEXAGON_STACKS, 4, settings.l, dtype=dtype)
    tasks = hexagon_tasks(goals, settings.value_functions)
    if settings.robot == "unicycle":
        tasks = tuple(on_positions(t, 2 * NUM_ROBOTS) for t in tasks)
    tasks = jax.tree_util.tree_map(lambda a: _as_float(a, dtype), tasks)
    scenario = Scenario(
        x0=jnp.asarray(hexagon_initial_state(settings, x0), dtype),
        tasks=tasks,
        schedule=schedule,
        kappa=jnp.asarray(settings.kappa, dtype),
    )
    controller = hexagon_controller(settings)
    config = SimConfig(
        controller=controller,
        dt=settings.dt,
        num_steps=settings.num_steps,
        record_every=settings.record_every,
    )
    return scenario, config


def frame_index(t, time_s: float) -> int:
    """Index of the frame of `t` (frame times, (T,)) recorded at `time_s`.

    Raises:
        ValueError: no frame sits at `time_s` (within a quarter of the frame spacing).
    """
    t = np.asarray(t)
    i = int(np.argmin(np.abs(t - time_s)))
    spacing = float(np.min(np.diff(t))) if len(t) > 1 else 1.0
    if abs(float(t[i]) - time_s) > 0.25 * spacing:
        raise ValueError(
            f"the trajectory has no frame at t = {time_s} s (frames every {spacing:g} s): "
            f"record at a step count that divides the switch steps"
        )
    return i


def phase_outcomes(traj: Trajectory, goals=HEXAGON_GOALS) -> list[dict]:
    """At the end of each phase: worst formation edge error and goal distances.

    The state is the one at the exact step where the phase's stack ends (15 s, 30 s, 45 s),
    which must be a frame of `traj` (`HexagonSettings.switch_record_every` makes it one).

    Returns one dict per phase with `t` (its end), `worst_edge_error` (max over edges of
    | ||x_i - x_j|| - W_ij |, in units of the side) and `goal_distance` [3].

    Raises:
        ValueError: `traj` has no frame at a phase end.
    """
    W = hexagon_weights()
    t = np.asarray(traj.t)
    # positions come first in the state (single integrators, unicycles' virtual points)
    pos = np.asarray(traj.x)[:, : 2 * NUM_ROBOTS].reshape(len(t), NUM_ROBOTS, 2)
    out = []
    for k, t_end in enumerate(PHASE_ENDS):
        p = pos[frame_index(t, t_end)]
        out.append(
            {
                "phase": k + 1,
                "t": float(t_end),
                "worst_edge_error": float(worst_edge_error(p, W)),
                "goal_distance": [float(np.linalg.norm(p[j] - goals[j])) for j in range(3)],
            }
        )
    return out


def run_hexagon(settings: HexagonSettings = HexagonSettings()) -> dict:
    """Run the hexagon experiment and return a JSON-ready result dict.

    Keys: t [T], positions [T][6][2], goals [3][2], J [T][4], W [6][6], switch_times,
    stacks, task_names, phases (per-phase outcomes), settings, failed_steps, compile_s,
    wall_s, max_qp_iterations, min_pair_distance (closest two robots' positions over the
    rollout's frames, see below; *every* step when `safety_radius` is set). Unicycles
    add headings [T][6], centers [T][6][2] (axle centres) and min_center_distance.

    The rollout keeps a frame every `settings.rollout_record_every` steps: a divisor of
    `record_every` at which every phase end is a frame, so `phases` are the states at the
    exact switch steps whatever `record_every` is; every step with `safety_radius` set (so
    that the safety check sees every state). The result keeps one frame in `record_every`;
    `steps_checked` says how many states the distances were taken over.

    Raises:
        ValueError: the run needs more memory than the machine has (`memory_bytes`).
    """
    check_memory(settings.memory_bytes(),
                 f"dt={settings.dt} with record_every={settings.record_every}")
    scenario, config = hexagon_problem(settings)
    every = settings.rollout_record_every
    if every != config.record_every:
        config = SimConfig(config.controller, config.dt, config.num_steps, record_every=every)
    t0 = time.perf_counter()
    compiled = jax.jit(simulate, static_argnames="config").lower(scenario, config).compile()
    compile_s = time.perf_counter() - t0
    t0 = time.perf_counter()
    traj = jax.block_until_ready(compiled(scenario))
    wall_s = time.perf_counter() - t0
    x_all = np.asarray(traj.x)
    pos_all = x_all[:, : 2 * NUM_ROBOTS].reshape(-1, NUM_ROBOTS, 2)
    extra = {
        "min_pair_distance": float(min_pair_distance(pos_all).min()),
        "steps_checked": int(x_all.shape[0]),
    }
    if settings.robot == "unicycle":
        centers_all = np.asarray(config.controller.dynamics.centers(jnp.asarray(x_all)))
        extra["min_center_distance"] = float(min_pair_distance(centers_all).min())
    phases = phase_outcomes(traj)
    if every != settings.record_every:
        keep = slice(None, None, settings.record_every // every)
        traj = jax.tree_util.tree_map(
            lambda a: a[keep] if getattr(a, "ndim", 0) >= 1 else a, traj
        )
    T = traj.t.shape[0]
    x = np.asarray(traj.x)
    positions = x[:, : 2 * NUM_ROBOTS].reshape(T, NUM_ROBOTS, 2)
    if settings.robot == "unicycle":
        extra["headings"] = x[:, 2 * NUM_ROBOTS :].tolist()
        extra["centers"] = np.asarray(
            config.controller.dynamics.centers(jnp.asarray(x))
        ).tolist()
    return {
        "t": np.asarray(traj.t).tolist(),
        "positions": positions.tolist(),
        "goals": HEXAGON_GOALS.tolist(),
        "J": np.asarray(traj.values).tolist(),
        "delta": np.asarray(traj.delta).tolist(),
        "W": hexagon_weights().tolist(),
        "switch_times": [s for s, _ in HEXAGON_STACKS[1:]],
        "stacks": [{"start": s, "levels": [list(v) for v in lv]} for s, lv in HEXAGON_STACKS],
        "task_names": list(TASK_NAMES),
        "phases": phases,
        "settings": {
            "value_functions": settings.value_functions,
            "l": settings.l,
            "kappa": settings.kappa,
            "dt": settings.dt,
            "speed_limit": settings.speed_limit,
            "num_steps": settings.num_steps,
            "record_every": settings.record_every,
            "rollout_record_every": every,
            "safety_radius": settings.safety_radius,
            "safety_gamma": settings.safety_gamma,
            "robot": settings.robot,
            "ell": settings.ell if settings.robot == "unicycle" else None,
            "omega_max": settings.turn_rate_limit if settings.robot == "unicycle" else None,
            "dtype": str(traj.x.dtype),
        },
        "failed_steps": int(traj.failed_steps),
        "max_qp_iterations": int(traj.max_iterations),
        "compile_s": compile_s,
        "wall_s": wall_s,
        **extra,
    }


def random_hexagon_teams(
    num_teams: int, seed: int = 0, min_separation: float = 0.45, extent: float = 2.0,
    l: float = 1e-3, kappa: float = 10.0,
) -> Scenario:
    """A batch of random 6-robot teams with the hexagon's four tasks, for Monte-Carlo runs.

    Each team gets initial positions uniform in [-extent, extent]^2 (redrawn until every
    pair is at least `min_separation` apart, so a safety radius below it starts safe),
    three goals uniform in the same square, and one of the three hexagon stacks (cycled),
    held for the whole run.

    Returns:
        a `Scenario` whose leaves have a leading axis `num_teams` (for `simulate_batch`).
    """
    from prioqp_jax.simulate import stack_scenarios

    if int(num_teams) < 1:
        raise ValueError(f"num_teams must be >= 1, got {num_teams}")
    dtype = jnp.float64 if jax.config.jax_enable_x64 else jnp.float32
    rng = np.random.default_rng(seed)
    W = hexagon_weights()
    schedules = [make_schedule([(0.0, lv)], 4, l, num_rows=3, dtype=dtype)
                 for _, lv in HEXAGON_STACKS]
    teams = []
    while len(teams) < num_teams:
        p = rng.uniform(-extent, extent, (NUM_ROBOTS, 2))
        if min_pair_distance(p) < min_separation:
            continue
        goals = rng.uniform(-extent, extent, (3, 2))
        tasks = (formation_task(W),) + tuple(
            go_to_goal_task(j, jnp.asarray(goals[j], dtype), NUM_ROBOTS) for j in range(3)
        )
        tasks = jax.tree_util.tree_map(lambda a: jnp.asarray(a, dtype), tasks)
        teams.append(Scenario(x0=jnp.asarray(p.reshape(-1), dtype), tasks=tasks,
                              schedule=schedules[len(teams) % 3],
                              kappa=jnp.asarray(kappa, dtype)))
    return stack_scenarios(teams)
