"""Run one scenario: the compiled rollout, per-phase outcomes, a JSON-ready result.

    result = run_scenario(load_scenario("experiments/scenarios/line.toml"))

The rollout keeps a frame every `rollout_record_every(spec)` steps, a divisor of the file's
`record_every` at which every switch is a frame, so each phase's outcome is the state at
the exact step where its stack ends; with a safety radius it keeps every step, so that the
distance check sees every state. The result keeps one frame in `record_every`.
"""

from __future__ import annotations

import time

import jax
import jax.numpy as jnp
import numpy as np

from prioqp_jax.limits import BASE_BYTES, check_memory
from prioqp_jax.safety import min_pair_distance
from prioqp_jax.scenario.build import TeamValues, build, draw_team
from prioqp_jax.scenario.spec import ScenarioSpec
from prioqp_jax.simulate import Trajectory, simulate
from prioqp_jax.tasks import worst_edge_error


def rollout_record_every(spec: ScenarioSpec) -> int:
    """Steps between the rollout's frames (see the module docstring)."""
    return 1 if spec.controller.safety_radius is not None else spec.switch_record_every


def memory_bytes(spec: ScenarioSpec) -> int:
    """Estimated peak memory of `run_scenario` (bytes): per rollout frame the state, input,
    slacks and values (8 bytes each, twice: device and NumPy) plus 1 KiB, and per kept
    frame 3 KiB for the result's lists and JSON text per 6 robots."""
    steps = spec.simulation.num_steps
    n, m = spec.robots.count, len(spec.tasks)
    per_frame = 16 * (4 * n + 2 * n + 2 * m) + 1024
    kept = steps // spec.simulation.record_every + 1
    return (BASE_BYTES + per_frame * (steps // rollout_record_every(spec) + 1)
            + 3072 * max(1, n // 6) * kept)


def task_errors(spec: ScenarioSpec, positions: np.ndarray, goals: np.ndarray) -> np.ndarray:
    """(..., M) error of every task: a formation's worst edge error
    | ||p_i - p_j|| - W_ij |, a goal task's distance to its goal.

    Args:
        positions: (..., N, 2) robot positions (frames, teams, or one state).
        goals: (M, 2) or (..., M, 2) goals in task order (rows of other tasks unused).
    """
    positions, goals = np.asarray(positions), np.asarray(goals)
    return np.stack([worst_edge_error(positions, t.W) if t.type == "formation" else
                     np.linalg.norm(positions[..., t.robot, :] - goals[..., k, :], axis=-1)
                     for k, t in enumerate(spec.tasks)], axis=-1)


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


def phase_outcomes(spec: ScenarioSpec, traj: Trajectory, values: TeamValues) -> list[dict]:
    """At the end of each phase (the exact step where its stack ends, a frame of `traj`):
    every task's error (`task_errors`) and value, and the summary the paper reports: the
    worst edge error over the formations in the phase's stack and each goal task's
    distance.

    Raises:
        ValueError: `traj` has no frame at a phase end.
    """
    t = np.asarray(traj.t)
    n = spec.robots.count
    pos = np.asarray(traj.x)[:, : 2 * n].reshape(len(t), n, 2)  # positions come first
    J = np.asarray(traj.values)
    formations = [k for k, s in enumerate(spec.tasks) if s.type == "formation"]
    goal_tasks = [k for k, s in enumerate(spec.tasks) if s.type == "go-to-goal"]
    out = []
    for k, t_end in enumerate(spec.phase_ends):
        i = frame_index(t, t_end)
        err = task_errors(spec, pos[i], values.goals)
        phase = {
            "phase": k + 1,
            "t": float(t_end),
            "task_errors": {s.name: float(e) for s, e in zip(spec.tasks, err, strict=True)},
            "J": {s.name: float(v) for s, v in zip(spec.tasks, J[i], strict=True)},
        }
        active = {i for lv in values.stacks[k] for i in lv}
        on = [f for f in formations if f in active]
        if on:
            phase["worst_edge_error"] = float(max(err[f] for f in on))
        if goal_tasks:
            phase["goal_distance"] = [float(err[g]) for g in goal_tasks]
        out.append(phase)
    return out


def run_scenario(spec: ScenarioSpec, values: TeamValues | None = None,
                 value_functions=None) -> dict:
    """Run one team of `spec` and return a JSON-ready result.

    Args:
        spec: the checked scenario (`load_scenario`).
        values: the team's numbers (default: `draw_team(spec)`, the file's seed).
        value_functions: directory of `prioqp train` checkpoints for the learned tasks.

    Returns:
        dict with t [T], positions [T][N][2], J [T][M], delta [T][M], goals [G][2] and
        goal_robots [G] (the go-to-goal tasks in file order), W [N][N] (every formation's
        edges, the largest length where two formations share one), formations {name: W},
        edges [[i, j]] (the formations' outlines, drawn in figures),
        switch_times, stacks [{start, levels (indices), names}], task_names (labels),
        tasks (name, type, value function), phases (`phase_outcomes`), settings,
        failed_steps, max_qp_iterations, compile_s, wall_s, min_pair_distance,
        steps_checked; unicycles add headings [T][N], centers [T][N][2] and
        min_center_distance.

    Raises:
        ValueError: the run needs more memory than the machine has; a learned network
            does not fit its task.
    """
    check_memory(memory_bytes(spec), f"{spec.origin}: dt={spec.simulation.dt} with "
                                     f"record_every={spec.simulation.record_every}")
    values = draw_team(spec) if values is None else values
    every = rollout_record_every(spec)
    scenario, config = build(spec, values, value_functions, record_every=every)
    t0 = time.perf_counter()
    compiled = jax.jit(simulate, static_argnames="config").lower(scenario, config).compile()
    compile_s = time.perf_counter() - t0
    t0 = time.perf_counter()
    traj = jax.block_until_ready(compiled(scenario))
    wall_s = time.perf_counter() - t0

    n = spec.robots.count
    unicycle = spec.robots.model == "unicycle"
    x_all = np.asarray(traj.x)
    extra = {"min_pair_distance": float(min_pair_distance(
        x_all[:, : 2 * n].reshape(-1, n, 2)).min()) if n > 1 else None,
        "steps_checked": int(x_all.shape[0])}
    if unicycle and n > 1:
        centers_all = np.asarray(config.controller.dynamics.centers(jnp.asarray(x_all)))
        extra["min_center_distance"] = float(min_pair_distance(centers_all).min())
    phases = phase_outcomes(spec, traj, values)
    if every != spec.simulation.record_every:
        keep = slice(None, None, spec.simulation.record_every // every)
        traj = jax.tree_util.tree_map(lambda a: a[keep] if getattr(a, "ndim", 0) >= 1 else a,
                                      traj)
    x = np.asarray(traj.x)
    T = x.shape[0]
    if unicycle:
        extra["headings"] = x[:, 2 * n:].tolist()
        extra["centers"] = np.asarray(config.controller.dynamics.centers(jnp.asarray(x))
                                      ).tolist()
    goal_tasks = [k for k, s in enumerate(spec.tasks) if s.type == "go-to-goal"]
    formations = {s.name: s.W for s in spec.tasks if s.type == "formation"}
    W = np.max(np.stack(list(formations.values())), axis=0) if formations else np.zeros((n, n))
    names = spec.task_names
    return {
        "name": spec.name,
        "t": np.asarray(traj.t).tolist(),
        "positions": x[:, : 2 * n].reshape(T, n, 2).tolist(),
        "goals": values.goals[goal_tasks].tolist(),
        "goal_robots": [spec.tasks[k].robot + 1 for k in goal_tasks],
        "J": np.asarray(traj.values).tolist(),
        "delta": np.asarray(traj.delta).tolist(),
        "W": W.tolist(),
        "formations": {k: v.tolist() for k, v in formations.items()},
        "edges": sorted({e for s in spec.tasks for e in s.edges}),
        "switch_times": list(spec.switch_times),
        "stacks": [{"start": p.t, "levels": [list(lv) for lv in st],
                    "names": [[names[i] for i in lv] for lv in st]}
                   for p, st in zip(spec.schedule, values.stacks, strict=True)],
        "task_names": [s.label for s in spec.tasks],
        "tasks": [{"name": s.name, "type": s.type, "value_function": str(s.value_function)}
                  for s in spec.tasks],
        "phases": phases,
        "settings": {
            "scenario": spec.origin,
            "robots": spec.robots.count,
            "robot": spec.robots.model,
            "kappa": values.kappa,
            "l": values.l,
            "dt": spec.simulation.dt,
            "horizon": spec.simulation.horizon,
            "num_steps": spec.simulation.num_steps,
            "record_every": spec.simulation.record_every,
            "rollout_record_every": every,
            "speed_limit": spec.robots.speed_limit,
            "safety_radius": spec.controller.safety_radius,
            "safety_gamma": spec.controller.safety_gamma,
            "qp_tol": spec.controller.qp_tol,
            "ell": spec.robots.ell if unicycle else None,
            "omega_max": spec.robots.turn_rate_limit if unicycle else None,
            "value_functions": None if value_functions is None else str(value_functions),
            "dtype": str(traj.x.dtype),
        },
        "failed_steps": int(traj.failed_steps),
        "max_qp_iterations": int(traj.max_iterations),
        "compile_s": compile_s,
        "wall_s": wall_s,
        **extra,
    }
