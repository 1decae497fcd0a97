"""`prioqp compare`: the hexagon experiment under three prioritization schemes, side by side.

Schemes (same tasks, rows, bounds, safety rows and priority stacks; `prioqp_jax.baselines`):
    k-matrix       the paper's single QP with K delta >= 0 (`controller.prioritized_control`)
    lexicographic  one QP per level, each optimal keeping the levels above at their optimum
    weighted       one QP, slacks weighted kappa (1/l)^(levels below the top)

Table, per phase and scheme: every task's error at the end of the phase (formation: worst
edge error | ||x_i - x_j|| - W_ij |; goal tasks: distance to the goal), taken from the
state at the exact step where the phase's stack ends, its time to converge (from the phase
start until the error is <= `tol` at every later frame of the phase; "-" when it is not
within tol at the phase end), and the QP time per control step. The rollouts keep a frame
every `HexagonSettings.switch_record_every` steps (a divisor of `record_every` that makes
every switch step a frame; `record_every` itself when it divides them); the JSON's `t` and
`errors` keep one frame in `record_every`.

QP time per step: the jitted single-state controller (rows + every QP it solves, cold
start) mapped sequentially (`lax.map`) over states recorded in that phase, with that phase's
stack; warm-up call first, `block_until_ready`, best of `repeats`, divided by the number of
states. Lexicographic timing uses exactly the phase's level count (the rollout pads to the
deepest stack). Rollout wall times (whole 45 s closed loop, warm-started) are reported apart.
"""

from __future__ import annotations

import platform
import time

import jax
import jax.numpy as jnp
import numpy as np

from prioqp_jax.baselines import (
    SCHEMES,
    BaselineScenario,
    level_matrix,
    lexicographic_control,
    make_level_schedule,
    simulate_baseline,
    weighted_control,
)
from prioqp_jax.controller import prioritized_control
from prioqp_jax.limits import BASE_BYTES, check_memory
from prioqp_jax.paper.hexagon import (
    HEXAGON_DURATION,
    HEXAGON_GOALS,
    HEXAGON_STACKS,
    NUM_ROBOTS,
    TASK_NAMES,
    HexagonSettings,
    hexagon_problem,
    hexagon_task_errors,
)
from prioqp_jax.priority import priority_matrix
from prioqp_jax.safety import min_pair_distance
from prioqp_jax.scenario.run import frame_index
from prioqp_jax.simulate import SimConfig, simulate


def task_errors(x: np.ndarray, goals=HEXAGON_GOALS) -> np.ndarray:
    """(T, 4) errors [worst edge error, goal distances of robots 1..3] from states (T, n)
    (`prioqp_jax.paper.hexagon.hexagon_task_errors`)."""
    return hexagon_task_errors(np.asarray(x)[:, : 2 * NUM_ROBOTS].reshape(len(x), -1, 2),
                               goals)


def convergence_time(t: np.ndarray, err: np.ndarray, t0: float, t1: float, tol: float):
    """Seconds from t0 until err <= tol for good within [t0, t1]; None if not at t1."""
    sel = (t >= t0 - 1e-9) & (t <= t1 + 1e-9)
    ts, es = t[sel], err[sel]
    if es[-1] > tol:
        return None
    bad = np.flatnonzero(es > tol)
    k = 0 if bad.size == 0 else bad[-1] + 1
    return float(ts[k] - t0)


def _phase_bounds():
    starts = [s for s, _ in HEXAGON_STACKS]
    return list(zip(starts, starts[1:] + [HEXAGON_DURATION], strict=True))


def _time_fn(fn, xs, repeats):
    jax.block_until_ready(fn(xs))  # warm-up (compile)
    best = np.inf
    for _ in range(repeats):
        t0 = time.perf_counter()
        jax.block_until_ready(fn(xs))
        best = min(best, time.perf_counter() - t0)
    return best / xs.shape[0]


def qp_step_times(scenario, config, states_by_phase, repeats: int = 3) -> dict:
    """Seconds per control step for each scheme and phase (module docstring)."""
    ctrl = config.controller
    tasks, kappa = scenario.tasks, scenario.kappa
    l = float(scenario.schedule.l)
    M = len(tasks)
    out = {s: [] for s in SCHEMES}
    for (_, levels), xs in zip(HEXAGON_STACKS, states_by_phase, strict=True):
        K = jnp.asarray(priority_matrix(levels, M, l), xs.dtype)
        lev = jnp.asarray(level_matrix(levels, M), xs.dtype)
        fns = {
            "k-matrix": lambda x, K=K: prioritized_control(ctrl, x, tasks, K, kappa).u,
            "lexicographic": lambda x, lev=lev: lexicographic_control(ctrl, x, tasks, lev).u,
            "weighted": lambda x, lev=lev: weighted_control(ctrl, x, tasks, lev, l, kappa).u,
        }
        for s in SCHEMES:
            f = fns[s]
            out[s].append(_time_fn(jax.jit(lambda X, f=f: jax.lax.map(f, X)), xs, repeats))
    return out


def compare_memory_bytes(settings: HexagonSettings) -> int:
    """Estimated peak memory of `run_compare` (bytes): 8 KiB per rollout frame (three
    schemes' trajectories, errors and JSON lists: 3.7 KiB measured) plus the runtime."""
    frames = settings.num_steps // settings.switch_record_every + 1
    return BASE_BYTES + 8192 * frames


def run_compare(
    settings: HexagonSettings | None = None,
    tol: float = 0.05,
    timing_states: int = 32,
    repeats: int = 3,
) -> dict:
    """Run the three schemes on the hexagon experiment; JSON-ready result (see module doc).

    Args:
        settings: hexagon settings (default `HexagonSettings()`).
        tol: error threshold of the time to converge.
        timing_states: states per phase timed for the QP time per step.
        repeats: timing repeats (best kept).

    Raises:
        ValueError: the run needs more memory than the machine has.
    """
    settings = HexagonSettings() if settings is None else settings
    for name, v in (("timing_states", timing_states), ("repeats", repeats)):
        if isinstance(v, bool) or not isinstance(v, int) or v < 1:
            raise ValueError(f"{name} must be an integer >= 1, got {v!r}")
    if not 0 < tol < np.inf:
        raise ValueError(f"tol must be a positive finite number, got {tol!r}")
    check_memory(compare_memory_bytes(settings),
                 f"dt={settings.dt} with record_every={settings.record_every}")
    scenario, config = hexagon_problem(settings)
    every = settings.switch_record_every
    if every != config.record_every:  # every switch step a frame (module docstring)
        config = SimConfig(config.controller, config.dt, config.num_steps, record_every=every)
    keep = slice(None, None, settings.record_every // every)
    dtype = scenario.x0.dtype
    base = BaselineScenario(
        x0=scenario.x0,
        tasks=scenario.tasks,
        schedule=make_level_schedule(HEXAGON_STACKS, len(scenario.tasks), settings.l,
                                     dtype=dtype),
        kappa=scenario.kappa,
    )
    runs = {}
    for s in SCHEMES:
        t0 = time.perf_counter()
        if s == "k-matrix":
            fn = jax.jit(simulate, static_argnames="config").lower(scenario, config).compile()
            args = (scenario,)
        else:
            fn = simulate_baseline.lower(base, config, s).compile()
            args = (base,)
        compile_s = time.perf_counter() - t0
        t0 = time.perf_counter()
        traj = jax.block_until_ready(fn(*args))
        runs[s] = (traj, compile_s, time.perf_counter() - t0)

    t = np.asarray(runs["k-matrix"][0].t)
    phases = _phase_bounds()
    # timing states: evenly spread over each phase of the k-matrix run (same for all schemes)
    x_k = runs["k-matrix"][0].x
    states = []
    for a, b in phases:
        idx = np.flatnonzero((t >= a) & (t < b))
        pick = idx[np.linspace(0, len(idx) - 1, min(timing_states, len(idx))).astype(int)]
        states.append(x_k[pick])
    step_s = qp_step_times(scenario, config, states, repeats)

    result = {"schemes": {}, "tol": tol, "task_names": list(TASK_NAMES),
              "phases": [{"phase": k + 1, "start": a, "end": b,
                          "levels": [list(v) for v in HEXAGON_STACKS[k][1]]}
                         for k, (a, b) in enumerate(phases)]}
    for s in SCHEMES:
        traj, compile_s, wall_s = runs[s]
        x = np.asarray(traj.x)
        err = task_errors(x)
        per_phase = []
        for k, (a, b) in enumerate(phases):
            i_end = frame_index(t, b)
            per_phase.append({
                "phase": k + 1,
                "final_error": err[i_end].tolist(),
                "time_to_converge": [convergence_time(t, err[:, i], a, b, tol)
                                     for i in range(err.shape[1])],
                "qp_time_per_step_us": 1e6 * step_s[s][k],
            })
        pos = x[:, : 2 * NUM_ROBOTS].reshape(len(x), NUM_ROBOTS, 2)
        result["schemes"][s] = {
            "phases": per_phase,
            "t": t[keep].tolist(),
            "errors": err[keep].tolist(),
            "failed_steps": int(traj.failed_steps),
            "max_qp_iterations": int(traj.max_iterations),
            "min_pair_distance_frames": float(min_pair_distance(pos).min()),
            "compile_s": compile_s,
            "rollout_wall_s": wall_s,
        }
    result["settings"] = {
        "value_functions": settings.value_functions, "l": settings.l, "kappa": settings.kappa,
        "dt": settings.dt, "speed_limit": settings.speed_limit,
        "record_every": settings.record_every, "rollout_record_every": every,
        "safety_radius": settings.safety_radius,
        "robot": settings.robot, "num_steps": settings.num_steps,
        "timing_states_per_phase": timing_states, "repeats": repeats, "dtype": str(dtype),
    }
    result["machine"] = {
        "platform": platform.platform(), "processor": platform.processor(),
        "jax": jax.__version__, "devices": [str(d) for d in jax.devices()],
    }
    return result


def _fmt_err(e, tc):
    conv = "-" if tc is None else f"{tc:.1f}"
    return f"{e:.3f} ({conv})"


def markdown_table(result: dict) -> str:
    """The comparison as Markdown: per phase and scheme, error (time to converge) per task."""
    names = ["T1 formation", "T2 goal 1", "T3 goal 2", "T4 goal 3"]
    lines = [
        f"Final error at the end of each phase, with the time to converge in s in parentheses "
        f"(error <= {result['tol']} for the rest of the phase; '-' = not converged). "
        "Formation error: worst edge error; goal tasks: distance to the goal.",
        "",
        "| phase | stack | scheme | " + " | ".join(names) + " | QP time / step (us) |",
        "|---|---|---|" + "---|" * len(names) + "---|",
    ]
    for k, ph in enumerate(result["phases"]):
        stack = " > ".join(",".join(f"T{i + 1}" for i in lv) for lv in ph["levels"])
        for s, r in result["schemes"].items():
            p = r["phases"][k]
            cells = [_fmt_err(e, tc) for e, tc in
                     zip(p["final_error"], p["time_to_converge"], strict=True)]
            lines.append(f"| {ph['phase']} | {stack} | {s} | " + " | ".join(cells)
                         + f" | {p['qp_time_per_step_us']:.0f} |")
    lines += ["", "| scheme | failed QP steps | max QP iterations | rollout wall (s) | "
              "compile (s) |", "|---|---|---|---|---|"]
    for s, r in result["schemes"].items():
        lines.append(f"| {s} | {r['failed_steps']} | {r['max_qp_iterations']} | "
                     f"{r['rollout_wall_s']:.1f} | {r['compile_s']:.1f} |")
    return "\n".join(lines) + "\n"
