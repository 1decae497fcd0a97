"""The paper's hexagon experiment (Section 4, Fig. 2): the shipped scenario file
`hexagon.toml`, its command-line knobs (`HexagonSettings`) and `run_hexagon`.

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

import operator
from dataclasses import dataclass, replace
from importlib import resources
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from prioqp_jax.limits import BASE_BYTES, MAX_STEPS, check_memory
from prioqp_jax.priority import make_schedule
from prioqp_jax.safety import min_pair_distance
from prioqp_jax.scenario import TeamValues, build, load_scenario, run_scenario
from prioqp_jax.scenario.build import build_tasks
from prioqp_jax.scenario.run import rollout_record_every, task_errors
from prioqp_jax.scenario.spec import ScenarioSpec
from prioqp_jax.simulate import Scenario, SimConfig
from prioqp_jax.tasks import formation_task, go_to_goal_task, hexagon_weights

#: The experiment as a scenario file (shipped with the package; `prioqp run` takes it too).
HEXAGON_FILE = Path(str(resources.files("prioqp_jax.paper") / "hexagon.toml"))
#: The file, checked. The constants below are read from it.
HEXAGON_SPEC: ScenarioSpec = load_scenario(HEXAGON_FILE)

NUM_ROBOTS = HEXAGON_SPEC.robots.count
TASK_NAMES = tuple(t.label for t in HEXAGON_SPEC.tasks)
#: Initial robot positions (6, 2): a scattered team, not in formation.
HEXAGON_X0 = np.asarray(HEXAGON_SPEC.robots.positions)
#: Goals of robots 1, 2, 3 (3, 2). Pairwise goal distances 3.9, 4.5, 3.2 differ from the
#: hexagon's W_12 = 1, W_13 = sqrt(3), W_23 = 1, so the formation conflicts with any two.
HEXAGON_GOALS = np.stack([t.goal for t in HEXAGON_SPEC.tasks[1:]])
#: (start time, levels) of the three stacks; levels are 0-based task indices.
HEXAGON_STACKS = tuple((p.t, p.stack) for p in HEXAGON_SPEC.schedule)
HEXAGON_DURATION = HEXAGON_SPEC.simulation.horizon
#: Times (s) at which the phases end: the switches and the end of the run.
PHASE_ENDS = HEXAGON_SPEC.phase_ends
#: Initial headings of the unicycle robots (rad): varied, none facing its first motion.
HEXAGON_THETA0 = np.asarray(HEXAGON_SPEC.robots.headings)
ROBOTS = ("single-integrator", "unicycle")
VALUE_FUNCTIONS = ("analytic", "learned")


def check_value_functions(value_functions: str) -> str:
    """"analytic", "learned", or a directory of `prioqp train` checkpoints (checked)."""
    if value_functions in VALUE_FUNCTIONS:
        return value_functions
    if isinstance(value_functions, (str, Path)) and Path(value_functions).is_dir():
        return str(value_functions)
    raise ValueError(
        f"value_functions must be 'analytic', 'learned' or a directory of checkpoints "
        f"written by `prioqp train`, got {value_functions!r}"
    )


@dataclass(frozen=True)
class HexagonSettings:
    """Knobs of the hexagon experiment (defaults are the reference run's).

    Attributes:
        value_functions: "analytic" (E(x), ||x_j - g||^2), "learned" (shipped networks), or
            a directory of networks written by `prioqp train` (formation.msgpack,
            go-to-goal.msgpack).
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
        check_value_functions(self.value_functions)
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
    def switch_record_every(self) -> int:
        """The largest divisor of `record_every` that divides every phase end step, so
        that the state at each switch step is a frame (`record_every` itself whenever it
        already divides them): `ScenarioSpec.switch_record_every`."""
        return self.spec().switch_record_every

    @property
    def rollout_record_every(self) -> int:
        """Steps between the frames `run_hexagon`'s rollout keeps: `switch_record_every`,
        or 1 with a safety radius (`prioqp_jax.scenario.run.rollout_record_every`)."""
        return rollout_record_every(self.spec())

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
    def checkpoint_dir(self) -> Path | None:
        """The directory of trained networks, when `value_functions` names one."""
        return None if self.value_functions in VALUE_FUNCTIONS else Path(self.value_functions)

    def spec(self) -> ScenarioSpec:
        """The shipped hexagon file with these settings, in JAX's current precision."""
        learned = "analytic" if self.value_functions == "analytic" else "learned"
        tasks = tuple(replace(t, value_function=learned) for t in HEXAGON_SPEC.tasks)
        dtype = "float64" if jax.config.jax_enable_x64 else "float32"
        return HEXAGON_SPEC.with_changes(
            robots={"model": self.robot, "speed_limit": self.speed_limit, "ell": self.ell,
                    "omega_max": self.omega_max},
            tasks=tasks,
            controller={"kappa": self.kappa, "l": self.l,
                        "safety_radius": self.safety_radius,
                        "safety_gamma": self.safety_gamma},
            simulation={"dt": self.dt, "record_every": self.record_every, "dtype": dtype},
        )


def hexagon_values(settings: HexagonSettings, x0=HEXAGON_X0, goals=HEXAGON_GOALS
                   ) -> TeamValues:
    """The team's numbers: positions `x0` (6, 2) (unicycles: their virtual points), the
    headings HEXAGON_THETA0, the goals (3, 2) of T2-T4, kappa, l and the three stacks."""
    goals = np.asarray(goals, float).reshape(3, 2)
    return TeamValues(
        positions=np.asarray(x0, float).reshape(NUM_ROBOTS, 2),
        headings=HEXAGON_THETA0,
        goals=np.concatenate([np.full((1, 2), np.nan), goals]),
        kappa=float(settings.kappa),
        l=float(settings.l),
        stacks=tuple(levels for _, levels in HEXAGON_STACKS),
    )


def hexagon_task_errors(positions, goals=HEXAGON_GOALS) -> np.ndarray:
    """(..., 4) errors [T1 worst edge error, T2-T4 goal distances] for positions
    (..., 6, 2) and goals (3, 2) or (..., 3, 2) (`prioqp_jax.scenario.run.task_errors`)."""
    goals = np.asarray(goals, float)
    padded = np.concatenate([np.full(goals.shape[:-2] + (1, 2), np.nan), goals], axis=-2)
    return task_errors(HEXAGON_SPEC, positions, padded)


def hexagon_tasks(goals=HEXAGON_GOALS, value_functions: str = "analytic") -> tuple:
    """The four tasks (T1 formation, T2-T4 robots 1-3 to `goals`) for a 6-robot team."""
    settings = HexagonSettings(value_functions=value_functions)
    return build_tasks(settings.spec(), hexagon_values(settings, goals=goals),
                       settings.checkpoint_dir)


def hexagon_problem(
    settings: HexagonSettings = HexagonSettings(), x0=HEXAGON_X0, goals=HEXAGON_GOALS
) -> tuple[Scenario, SimConfig]:
    """The hexagon experiment as a (Scenario, SimConfig) pair ready for `simulate`."""
    return build(settings.spec(), hexagon_values(settings, x0, goals), settings.checkpoint_dir)


def run_hexagon(settings: HexagonSettings = HexagonSettings()) -> dict:
    """Run the hexagon experiment (the shipped scenario file with `settings`) and return a
    JSON-ready result: `prioqp_jax.scenario.run_scenario`'s, with `phases` holding each
    phase's worst formation edge error and the three goal distances at the exact step
    where its stack ends.

    Raises:
        ValueError: the run needs more memory than the machine has (`memory_bytes`).
    """
    check_memory(settings.memory_bytes(),
                 f"dt={settings.dt} with record_every={settings.record_every}")
    result = run_scenario(settings.spec(), hexagon_values(settings), settings.checkpoint_dir)
    result["settings"]["value_functions"] = settings.value_functions
    return result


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
