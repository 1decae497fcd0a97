"""Monte-Carlo study of Proposition 1 over random teams (`prioqp montecarlo`).

Each team is the paper's 6-robot, 4-task problem (T1 hexagon formation, T2-T4 robots 1-3
to goals) with random initial positions, goals, priority stack over the 4 tasks (one of
the 74 ordered partitions into >= 2 levels), kappa and l. All teams run in one jitted,
vmapped rollout, in chunks (one compile, a progress bar over chunks), sharded over every
device (`prioqp_jax.distributed`).

Proposition 1 says that with f0 = 0 and all constraints active, J(x(t)) -> N(K), i.e.
||K J(x(t))|| -> 0. We record ||K J(x(0))|| and ||K J(x(T))|| per team.

Two modes:

``realizable``  the goals of robots 1-3 are the vertices of a randomly placed (rotated,
    reflected, translated) hexagon, so all four tasks can be met at once: J = 0 lies in
    the reachable set and every stack is realizable.
``unrealizable``  the goals are drawn independently, so no hexagon meets two of them
    (paper, remark after Proposition 1): the stack's relative values generally cannot be
    achieved. The QP stays feasible (the slacks absorb the conflict); we report how far
    the top-priority tasks end from their goals, compared with the realizable mode.

Convergence criterion: ||K J(T)|| <= tol * ||K J(0)|| (relative, default tol = 1e-2). A
relative test because J's scale differs by orders of magnitude between teams (a quartic
formation energy of a scattered team is ~1e2-1e3, a goal distance ~1); 1e-2 because the
rate limit (which keeps the QP well scaled) and the speed limit make the decay slow far
from the goal, and the explicit step leaves an O(dt |u|^2) drift of the top task when
lower tasks move along its level set, so K J settles near, not exactly at, 0.
"""

from __future__ import annotations

import itertools
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from prioqp_jax.controller import ControllerConfig
from prioqp_jax.dynamics import single_integrator_team
from prioqp_jax.limits import BASE_BYTES, MAX_STEPS, check_memory, check_seed
from prioqp_jax.paper.hexagon import (
    NUM_ROBOTS,
    check_value_functions,
    hexagon_task_errors,
    hexagon_tasks,
)
from prioqp_jax.priority import PrioritySchedule, priority_selectors
from prioqp_jax.scenario.build import cast_floats, with_batched_goals
from prioqp_jax.simulate import Scenario, SimConfig, map_leaves
from prioqp_jax.tasks import hexagon_positions

NUM_TASKS = 4
MODES = ("realizable", "unrealizable")

#: The default step, chosen by convergence: the converged fraction must change by less than
#: one percentage point when dt is halved. Measured on 256 realizable teams (seed 0, learned
#: networks, T = 30 s, float64; `prioqp montecarlo --teams 256 --seed 0 --dt DT --steps S`).
DT_CONVERGENCE = {"teams": 256, "seed": 0, "horizon_s": 30.0,
                  "dt": [0.02, 0.01, 0.005], "converged_fraction": [0.9219, 0.9688, 0.9766],
                  "failed_steps": [5, 0, 0]}
DEFAULT_DT = 0.01  # 0.01 -> 0.005 changes the fraction by 0.78 points; 0.02 -> 0.01 by 4.7
DEFAULT_STEPS = 3000  # T = 30 s
#: Teams per compiled call. A step's few teams whose warm face fails cost the fallback
#: stages about the same at any batch width, so wider chunks amortize them (float64, 300
#: steps: 47k team-steps/s at 500, 77k at 1,000, 73k-80k at 2,000-4,000); 2,000 teams
#: keep the rollout's buffers near 128 MiB.
DEFAULT_CHUNK = 2000


def ordered_partitions(num_tasks: int = NUM_TASKS, min_levels: int = 2) -> list:
    """Every stack over `num_tasks` tasks: ordered set partitions with >= min_levels levels.

    74 for 4 tasks and 2 levels (75 ordered partitions minus the single level, which has
    no priority rows and so nothing for Proposition 1 to say).
    """
    out = []
    for labels in itertools.product(range(num_tasks), repeat=num_tasks):
        used = sorted(set(labels))
        if used != list(range(len(used))) or len(used) < min_levels:
            continue  # each level label 0..L-1 must be used: one stack, counted once
        out.append(tuple(tuple(i for i in range(num_tasks) if labels[i] == lv)
                         for lv in range(len(used))))
    return out


def stack_tables(stacks, num_tasks: int = NUM_TASKS):
    """Selectors of all `stacks`, padded to one row count R: (S, R, M) upper and lower."""
    sels = [priority_selectors(lv, num_tasks) for lv in stacks]
    R = max(u.shape[0] for u, _ in sels)

    def pad(a):
        return np.concatenate([a, np.zeros((R - a.shape[0], num_tasks))], axis=0)

    return (np.stack([pad(u) for u, _ in sels]), np.stack([pad(w) for _, w in sels]))


@dataclass(frozen=True)
class MonteCarloSettings:
    """Knobs of the study.

    Attributes:
        teams: number of random teams N.
        mode: "realizable" or "unrealizable" (see the module docstring).
        value_functions: "learned" (shipped networks), "analytic", or a directory of
            networks written by `prioqp train`.
        dt, num_steps: integration step and number of steps (horizon dt * num_steps).
        chunk: teams per compiled call (progress-bar granularity; a multiple of the
            device count is used).
        box: initial positions and goal-hexagon centres are uniform in [-box, box]^2.
        kappa_range, l_range: log-uniform ranges of kappa and l.
        speed_limit: per-component speed bound (the rate limit is set equal to it).
        tolerance: relative convergence tolerance on ||K J(T)|| / ||K J(0)||.
        qp_tol: what a QP step's SOLVED promises (``solve_qp(tol=...)``: the largest
            relative KKT violation of its point). None: the solver's default
            (``prioqp_jax.qp.default_tol``: 1e-9 in float64, 1e-4 in float32).
        seed: PRNG seed (the same seed gives the same teams in both modes, except goals).
        dtype: "float32" or "float64".
    """

    teams: int = 10_000
    mode: str = "realizable"
    value_functions: str = "learned"
    dt: float = DEFAULT_DT
    num_steps: int = DEFAULT_STEPS
    chunk: int = DEFAULT_CHUNK
    box: float = 2.0
    kappa_range: tuple = (1.0, 100.0)
    l_range: tuple = (1e-2, 1e-1)
    speed_limit: float = 0.5
    tolerance: float = 1e-2
    qp_tol: float | None = None
    seed: int = 0
    dtype: str = "float64"

    def __post_init__(self):
        if int(self.teams) < 1:
            raise ValueError(f"teams must be >= 1, got {self.teams}")
        if self.mode not in MODES:
            raise ValueError(f"mode must be one of {MODES}, got {self.mode!r}")
        check_value_functions(self.value_functions)
        if not 0 < self.dt <= 0.1:
            raise ValueError(f"dt must be in (0, 0.1], got {self.dt}")
        if not 1 <= int(self.num_steps) <= MAX_STEPS:
            raise ValueError(f"num_steps must be in [1, {MAX_STEPS}], got {self.num_steps}")
        if int(self.chunk) < 1:
            raise ValueError(f"chunk must be >= 1, got {self.chunk}")
        if not self.box > 0:
            raise ValueError(f"box must be positive, got {self.box}")
        lo, hi = self.kappa_range
        if not 0 < lo <= hi:
            raise ValueError(f"kappa_range must satisfy 0 < lo <= hi, got {self.kappa_range}")
        lo, hi = self.l_range
        if not 0 < lo <= hi < 1:
            raise ValueError(f"l_range must satisfy 0 < lo <= hi < 1, got {self.l_range}")
        if not self.speed_limit > 0:
            raise ValueError(f"speed_limit must be positive, got {self.speed_limit}")
        if not 0 < self.tolerance < 1:
            raise ValueError(f"tolerance must be in (0, 1), got {self.tolerance}")
        if self.qp_tol is not None:
            from prioqp_jax.qp.validate import validate_tol

            try:
                validate_tol(self.qp_tol, jnp.dtype(self.dtype))
            except ValueError as e:
                raise ValueError(f"qp_tol: {e}") from None
        check_seed(self.seed)
        if self.dtype not in ("float32", "float64"):
            raise ValueError(f"dtype must be 'float32' or 'float64', got {self.dtype!r}")
        if self.dtype == "float64" and not jax.config.jax_enable_x64:
            raise ValueError("dtype='float64' needs jax_enable_x64 (the prioqp CLI sets it)")

    def memory_bytes(self, num_devices: int = 1) -> int:
        """Estimated peak memory of `run_montecarlo` (bytes), from the sizes alone.

        Per team ~4 KiB for its draw, final state, per-team results and their JSON (about
        1.6 KiB measured); per team of a chunk 64 KiB for the compiled rollout's buffers
        (XLA's memory analysis: 19 KiB per team at chunk 512, 58 KiB at chunk 64 with the
        fixed part); plus the runtime (`prioqp_jax.limits.BASE_BYTES`).
        """
        teams = int(self.teams)
        chunk = min(int(self.chunk), teams)
        chunk += -chunk % max(int(num_devices), 1)
        return BASE_BYTES + 4096 * teams + 65536 * chunk

    @property
    def solver_tol(self) -> float | None:
        """The QP tolerance used (None: the solver's default)."""
        return None if self.qp_tol is None else float(self.qp_tol)

    def sim_config(self) -> SimConfig:
        controller = ControllerConfig(
            dynamics=single_integrator_team(NUM_ROBOTS),
            speed_limit=self.speed_limit,
            rate_limit=self.speed_limit,
            solver_options=(("tol", self.solver_tol),) if self.solver_tol else (),
        )
        # record_every = num_steps: two frames (x(0), x(T)), so memory stays O(teams).
        return SimConfig(controller=controller, dt=self.dt, num_steps=int(self.num_steps),
                         record_every=int(self.num_steps))


class TeamDraw(dict):
    """NumPy arrays describing N random teams (a dict: x0, goals, stack, kappa, l)."""


def draw_teams(settings: MonteCarloSettings, key: jax.Array) -> TeamDraw:
    """Sample every team's data with one explicit key.

    Args:
        settings: the study's settings.
        key: PRNG key.

    Returns:
        `TeamDraw` with x0 (N, 12), goals (N, 3, 2), stack (N,) index into
        `ordered_partitions()`, kappa (N,), l (N,), all float64 / int NumPy.
    """
    N, b = int(settings.teams), float(settings.box)
    k_x, k_c, k_r, k_f, k_g, k_s, k_k, k_l = jax.random.split(key, 8)
    # Draw in float64 when available so a seed gives the same teams in either run dtype.
    f64 = jnp.float64 if jax.config.jax_enable_x64 else jnp.float32
    x0 = jax.random.uniform(k_x, (N, NUM_ROBOTS * 2), f64, -b, b)
    if settings.mode == "realizable":
        centre = jax.random.uniform(k_c, (N, 1, 2), f64, -b, b)
        th = jax.random.uniform(k_r, (N,), f64, 0.0, 2 * np.pi)
        flip = jnp.where(jax.random.bernoulli(k_f, 0.5, (N,)), -1.0, 1.0)
        rot = jnp.stack([jnp.stack([jnp.cos(th), -jnp.sin(th) * flip], -1),
                         jnp.stack([jnp.sin(th), jnp.cos(th) * flip], -1)], -2)
        verts = jnp.asarray(hexagon_positions()[:3], f64)
        goals = centre + jnp.einsum("nij,vj->nvi", rot, verts)
    else:
        goals = jax.random.uniform(k_g, (N, 3, 2), f64, -b, b)
    S = len(ordered_partitions())
    stack = jax.random.randint(k_s, (N,), 0, S)

    def log_uniform(k, lo, hi):
        return jnp.exp(jax.random.uniform(k, (N,), f64, np.log(lo), np.log(hi)))

    kappa = log_uniform(k_k, *settings.kappa_range)
    l = log_uniform(k_l, *settings.l_range)
    return TeamDraw(x0=np.asarray(x0), goals=np.asarray(goals), stack=np.asarray(stack),
                    kappa=np.asarray(kappa), l=np.asarray(l))


def build_shared_scenarios(draw: TeamDraw, settings: MonteCarloSettings,
                           idx: np.ndarray) -> tuple[Scenario, Scenario]:
    """The teams `idx` of `draw` as a batch whose task networks are stored once.

    Returns:
        ``(scenarios, in_axes)`` in `settings.dtype`: x0, goals, schedule and kappa carry a
        leading axis ``len(idx)``; everything else in the tasks (network weights, the
        formation's W) is the same for every team, stored once and marked None in
        ``in_axes`` (for `simulate_batch` / `prioqp_jax.distributed`; see
        `prioqp_jax.simulate.share_common_leaves` for why).
    """
    dtype = jnp.dtype(settings.dtype)
    upper, lower = stack_tables(ordered_partitions())
    template = cast_floats(hexagon_tasks(draw["goals"][0], settings.value_functions), dtype)
    B = len(idx)
    goals = jnp.asarray(draw["goals"][idx], dtype)
    tasks, task_axes = with_batched_goals(template, {1 + j: goals[:, j] for j in range(3)})
    s = draw["stack"][idx]
    schedule = PrioritySchedule(
        start_times=jnp.zeros((B, 1), dtype),
        upper=jnp.asarray(upper[s][:, None], dtype),
        lower=jnp.asarray(lower[s][:, None], dtype),
        task_mask=jnp.ones((B, 1, NUM_TASKS), dtype),
        l=jnp.asarray(draw["l"][idx], dtype),
    )
    scen = Scenario(x0=jnp.asarray(draw["x0"][idx], dtype), tasks=tasks, schedule=schedule,
                    kappa=jnp.asarray(draw["kappa"][idx], dtype))
    in_axes = Scenario(x0=0, tasks=task_axes, schedule=jax.tree_util.tree_map(lambda _: 0,
                                                                              schedule),
                       kappa=0)
    return scen, in_axes


def build_scenarios(draw: TeamDraw, settings: MonteCarloSettings, idx: np.ndarray) -> Scenario:
    """A batched `Scenario` of the teams `idx` of `draw`, in `settings.dtype` (every leaf
    with a leading axis ``len(idx)``; `build_shared_scenarios` stores the networks once)."""
    scen, in_axes = build_shared_scenarios(draw, settings, idx)
    B = len(idx)
    return map_leaves(scen, in_axes, lambda a: a,
                      lambda a: jnp.broadcast_to(a, (B,) + jnp.shape(a)))


#: A team whose fastest input component at T exceeds this (units/s) is still moving.
MOVING_SPEED = 1e-3
#: A task row whose slack at T exceeds this, relative to the row's scale, is inactive.
INACTIVE_SLACK = 1e-6
#: What a team that did not converge is classified as (see `classify_teams`).
NOT_CONVERGED_KINDS = ("a task constraint inactive at T", "still moving at T",
                       "at rest away from N(K)")


def _final_row_slacks(config: SimConfig, in_axes):
    """A jitted ``(scenarios, x (B, n), u (B, m), delta (B, M)) -> (B, M)`` of the task rows'
    relative slacks ``(b_i - a_i u + delta_i) / (|b_i| + |a_i||u| + |delta_i|)`` at the
    final state and stack (0: the row is active, as Proposition 1 assumes)."""
    from prioqp_jax.controller import task_rows

    t_end = config.dt * config.num_steps

    def one(scen, x, u, delta):
        _, mask = scen.schedule.at(jnp.asarray(t_end, x.dtype))
        rows = task_rows(config.controller, x, scen.tasks, mask)
        slack = rows.b - rows.a @ u + delta
        scale = jnp.abs(rows.b) + jnp.abs(rows.a) @ jnp.abs(u) + jnp.abs(delta)
        return jnp.where(mask > 0, slack / jnp.maximum(scale, jnp.finfo(x.dtype).tiny), 0.0)

    return jax.jit(jax.vmap(one, in_axes=(in_axes, 0, 0, 0)))


def classify_teams(converged, moving, inactive) -> dict:
    """Why teams did not converge: the first of a task constraint inactive at T
    (Proposition 1's assumption fails), still moving at T (horizon too short), or at rest
    away from N(K); and the converged fraction among teams that satisfy the assumption.

    Args: bool arrays (N,): converged, still moving at T, some task row inactive at T.
    """
    converged, moving, inactive = (np.asarray(a, bool) for a in (converged, moving, inactive))
    kind = np.where(inactive, 0, np.where(moving, 1, 2))
    counts = {name: int(np.sum(~converged & (kind == i)))
              for i, name in enumerate(NOT_CONVERGED_KINDS)}
    assumed = ~inactive
    return {
        "not_converged": counts,
        "teams_with_all_task_rows_active": int(assumed.sum()),
        "converged_fraction_with_all_task_rows_active": (
            float(converged[assumed].mean()) if assumed.any() else None),
        "moving_speed": MOVING_SPEED,
        "inactive_slack": INACTIVE_SLACK,
    }


def _run_chunks(fn, first, make_chunk, num_teams: int, chunk: int, mesh, in_axes,
                config: SimConfig, progress: bool, desc: str) -> dict:
    """Compile `fn` on `first`, run every chunk of teams, and gather per-team arrays.

    Args:
        fn: the sharded simulator (`prioqp_jax.distributed.sharded_simulator`).
        first: the first chunk's batched scenarios (compiled on).
        make_chunk: ``idx (chunk,) -> scenarios`` for team indices idx (padded with 0).

    Returns:
        dict of J0, JT (N, M), xT (N, n), speed (N,) (fastest input component at T),
        inactive (N,) (some task row inactive at T), failed, iters, status, compile_s,
        wall_s.
    """
    from prioqp_jax.distributed import shard_teams, to_host

    t0 = time.perf_counter()
    compiled = fn.lower(shard_teams(first, mesh, in_axes)).compile()
    compile_s = time.perf_counter() - t0
    starts = range(0, num_teams, chunk)
    if progress:
        from tqdm import tqdm

        starts = tqdm(starts, desc=desc, unit="chunk")
    slacks_fn = _final_row_slacks(config, in_axes)
    J0, JT, xT, speed, inactive, failed, iters, status = [], [], [], [], [], 0, 0, 0
    wall_s = 0.0
    for start in starts:
        idx = np.arange(start, start + chunk)
        real = idx < num_teams
        idx = np.where(real, idx, 0)  # pad the last chunk with team 0, dropped below
        scen = shard_teams(make_chunk(idx), mesh, in_axes)
        t0 = time.perf_counter()
        traj = jax.block_until_ready(compiled(scen))
        wall_s += time.perf_counter() - t0
        vals = to_host(traj.values).astype(np.float64)[real]
        J0.append(vals[:, 0])
        JT.append(vals[:, -1])
        xT.append(to_host(traj.x).astype(np.float64)[real][:, -1])
        uT = traj.u[:, -1]
        speed.append(np.max(np.abs(to_host(uT).astype(np.float64)), axis=1)[real])
        sl = slacks_fn(scen, traj.x[:, -1], uT, traj.delta[:, -1])
        inactive.append(np.any(to_host(sl).astype(np.float64) > INACTIVE_SLACK, axis=1)[real])
        failed += int(to_host(traj.failed_steps)[real].sum())
        iters = max(iters, int(to_host(traj.max_iterations)[real].max()))
        status = max(status, int(to_host(traj.status)[real].max()))
    return {"J0": np.concatenate(J0), "JT": np.concatenate(JT), "xT": np.concatenate(xT),
            "speed": np.concatenate(speed), "inactive": np.concatenate(inactive),
            "failed": failed, "iters": iters, "status": status, "compile_s": compile_s,
            "wall_s": wall_s}


def _report(runs: dict, K: np.ndarray, errors: np.ndarray, top: np.ndarray, tolerance: float,
            num_steps: int) -> dict:
    """The study's report from `_run_chunks`'s arrays, the final K (N, R, M) of each team,
    its task errors at T (N, M) and its top-level error (N,)."""
    N = len(top)
    kj0 = np.linalg.norm(np.einsum("nrm,nm->nr", K, runs["J0"]), axis=1)
    kjT = np.linalg.norm(np.einsum("nrm,nm->nr", K, runs["JT"]), axis=1)
    ratio = kjT / np.maximum(kj0, np.finfo(float).tiny)
    converged = ratio <= tolerance
    wall_s = runs["wall_s"]

    def q(a):
        return {p: float(np.quantile(a, p / 100)) for p in (50, 90, 99, 100)}

    return {
        "initial_KJ_norm": kj0.tolist(),
        "final_KJ_norm": kjT.tolist(),
        "KJ_ratio": ratio.tolist(),
        "converged": converged.tolist(),
        "converged_fraction": float(converged.mean()),
        "tolerance": tolerance,
        "tolerance_kind": "relative: ||K J(T)|| <= tolerance * ||K J(0)||",
        "converged_fraction_at": {str(t): float((ratio <= t).mean())
                                  for t in (1e-1, 1e-2, 1e-3, 1e-4)},
        "KJ_ratio_quantiles": q(ratio),
        "top_level_error": top.tolist(),
        "top_level_error_quantiles": q(top),
        "top_level_error_meaning": ("max over the stack's top-level tasks of the worst "
                                    "formation edge error or goal distance at T"),
        "final_task_errors_median": np.median(errors, axis=0).tolist(),
        "final_speed": runs["speed"].tolist(),
        "task_row_inactive_at_T": runs["inactive"].tolist(),
        **classify_teams(converged, runs["speed"] > MOVING_SPEED, runs["inactive"]),
        "failed_steps": runs["failed"],
        "worst_status": runs["status"],
        "max_qp_iterations": runs["iters"],
        "compile_s": runs["compile_s"],
        "wall_s": wall_s,
        "team_steps_per_s": N * int(num_steps) / wall_s if wall_s > 0 else None,
        "backend": jax.default_backend(),
        "jax_version": jax.__version__,
    }


def _chunk_size(requested: int, teams: int, mesh) -> int:
    chunk = min(int(requested), int(teams))
    return chunk + (-chunk % mesh.size)


def run_montecarlo(settings: MonteCarloSettings, key: jax.Array | None = None,
                   progress: bool = True, devices=None) -> dict:
    """Run the study and return a JSON-ready dict (see `prioqp montecarlo --help`).

    Args:
        settings: the study's settings.
        key: PRNG key (default `jax.random.PRNGKey(settings.seed)`).
        progress: show a tqdm bar over chunks.
        devices: devices to shard the teams over (default all).

    Raises:
        ValueError: the sizes need more memory than the machine has (`memory_bytes`).

    Returns:
        dict with per-team initial_KJ_norm, final_KJ_norm, top_level_error, stack, kappa,
        l, and the summary keys converged_fraction, tolerance, failed_steps, wall_s,
        compile_s, and more (see `_report`).
    """
    from prioqp_jax.distributed import sharded_simulator, team_mesh

    mesh = team_mesh(devices)
    check_memory(settings.memory_bytes(mesh.size),
                 f"teams={settings.teams} with chunk={settings.chunk}")
    key = jax.random.PRNGKey(settings.seed) if key is None else key
    draw = draw_teams(settings, key)
    config = settings.sim_config()
    N = int(settings.teams)
    chunk = _chunk_size(settings.chunk, N, mesh)
    first, in_axes = build_shared_scenarios(draw, settings, np.arange(chunk) % N)
    runs = _run_chunks(sharded_simulator(config, mesh, in_axes), first,
                       lambda idx: build_shared_scenarios(draw, settings, idx)[0], N, chunk,
                       mesh, in_axes, config, progress, f"montecarlo ({settings.mode})")

    upper, lower = stack_tables(ordered_partitions())
    s = draw["stack"]
    K = draw["l"][:, None, None] * lower[s] - upper[s]
    stacks = ordered_partitions()
    errors = hexagon_task_errors(runs["xT"].reshape(N, NUM_ROBOTS, 2), draw["goals"])
    top = np.array([errors[n, list(stacks[s[n]][0])].max() for n in range(N)])
    return {
        "settings": {**asdict(settings), "num_devices": mesh.size,
                     "num_processes": jax.process_count(),
                     "qp_tol_used": settings.solver_tol,
                     "dt_convergence_check": DT_CONVERGENCE,
                     "horizon_s": settings.dt * settings.num_steps},
        "stack": [[list(lv) for lv in stacks[i]] for i in s],
        "kappa": draw["kappa"].tolist(),
        "l": draw["l"].tolist(),
        **_report(runs, K, errors, top, settings.tolerance, settings.num_steps),
    }


def scenario_memory_bytes(spec, teams: int, chunk: int, num_devices: int = 1) -> int:
    """Estimated peak memory of `run_scenario_montecarlo` (bytes): per team its draw and
    results (4 KiB per 6 robots), per team of a chunk the rollout's buffers (64 KiB per 6
    robots, as `MonteCarloSettings.memory_bytes` measures for the hexagon)."""
    per6 = max(1.0, spec.robots.count / 6)
    chunk = min(int(chunk), int(teams))
    chunk += -chunk % max(int(num_devices), 1)
    return int(BASE_BYTES + per6 * (4096 * int(teams) + 65536 * chunk))


def run_scenario_montecarlo(spec, teams: int, seed: int = 0, chunk: int = DEFAULT_CHUNK,
                            tolerance: float = 1e-2, value_functions=None,
                            progress: bool = True, devices=None) -> dict:
    """The study over N teams drawn from a scenario file (`prioqp montecarlo --scenario`).

    Team n draws what the file marks random (positions, goals, kappa, l, stacks) from
    ``numpy.random.default_rng([seed, n])``, so a team does not depend on the chunking or
    the team count. Each team runs the file's schedule over its horizon; the report is the
    hexagon study's, with K the team's final stack.

    Raises:
        ValueError: the sizes need more memory than the machine has; a learned network
            does not fit its task.
    """
    from prioqp_jax.distributed import sharded_simulator, team_mesh
    from prioqp_jax.priority import priority_selectors
    from prioqp_jax.scenario.build import build_batch, draw_team, num_rows
    from prioqp_jax.scenario.run import task_errors

    if int(teams) < 1:
        raise ValueError(f"teams must be >= 1, got {teams}")
    if not 0 < tolerance < 1:
        raise ValueError(f"tolerance must be in (0, 1), got {tolerance}")
    check_seed(seed)
    mesh = team_mesh(devices)
    check_memory(scenario_memory_bytes(spec, teams, chunk, mesh.size),
                 f"teams={teams} with chunk={chunk}")
    N = int(teams)
    values = [draw_team(spec, np.random.default_rng([int(seed), n])) for n in range(N)]
    steps = spec.simulation.num_steps
    chunk = _chunk_size(chunk, N, mesh)

    def make_chunk(idx):
        return build_batch(spec, [values[i] for i in idx], value_functions,
                           record_every=steps)[0]

    first, in_axes, config = build_batch(spec, [values[i % N] for i in range(chunk)],
                                         value_functions, record_every=steps)
    runs = _run_chunks(sharded_simulator(config, mesh, in_axes), first, make_chunk, N, chunk,
                       mesh, in_axes, config, progress, f"montecarlo ({spec.name})")
    M, R = len(spec.tasks), num_rows(spec)
    K = np.zeros((N, R, M))
    for n, v in enumerate(values):
        upper, lower = priority_selectors(v.stacks[-1], M)
        K[n, : len(upper)] = v.l * lower - upper
    pos = runs["xT"][:, : 2 * spec.robots.count].reshape(N, -1, 2)
    errors = task_errors(spec, pos, np.stack([v.goals for v in values]))
    top = np.array([errors[n, list(values[n].stacks[-1][0])].max() for n in range(N)])
    names = spec.task_names
    return {
        "settings": {"scenario": spec.origin, "teams": N, "seed": int(seed),
                     "chunk": chunk, "tolerance": tolerance, "dt": spec.simulation.dt,
                     "num_steps": steps, "horizon_s": spec.simulation.horizon,
                     "dtype": spec.simulation.dtype, "qp_tol_used": spec.controller.qp_tol,
                     "value_functions": None if value_functions is None
                     else str(value_functions),
                     "mode": spec.name, "num_devices": mesh.size,
                     "num_processes": jax.process_count()},
        "task_names": list(names),
        "stack": [[[names[i] for i in lv] for lv in v.stacks[-1]] for v in values],
        "kappa": [v.kappa for v in values],
        "l": [v.l for v in values],
        **_report(runs, K, errors, top, tolerance, steps),
    }


def histogram_figure(result: dict, path) -> None:
    """Histograms of log10 ||K J(T)|| / ||K J(0)|| and of the top-level error."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    ratio = np.maximum(np.asarray(result["KJ_ratio"]), 1e-12)
    top = np.maximum(np.asarray(result["top_level_error"]), 1e-8)
    fig, ax = plt.subplots(1, 2, figsize=(10, 3.6))
    ax[0].hist(np.log10(ratio), bins=60, color="C0")
    ax[0].axvline(np.log10(result["tolerance"]), color="k", ls="--",
                  label=f"tolerance {result['tolerance']:g}")
    ax[0].set_xlabel("log10 ||K J(T)|| / ||K J(0)||")
    ax[0].set_ylabel("teams")
    ax[0].legend()
    ax[0].set_title(f"{result['settings']['mode']}: {100 * result['converged_fraction']:.1f}% "
                    f"converged, {result['failed_steps']} failed steps")
    ax[1].hist(np.log10(top), bins=60, color="C1")
    ax[1].set_xlabel("log10 top-level task error at T (distance units)")
    ax[1].set_title(f"N = {len(ratio)} teams, T = {result['settings']['horizon_s']:g} s")
    fig.tight_layout()
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=120)
    plt.close(fig)


def summary_lines(result: dict) -> list[str]:
    """A few human-readable lines about a result."""
    q = result["KJ_ratio_quantiles"]
    t = result["top_level_error_quantiles"]
    return [
        f"{len(result['final_KJ_norm'])} teams ({result['settings']['mode']}): compiled in "
        f"{result['compile_s']:.1f} s, ran in {result['wall_s']:.1f} s "
        f"({result['team_steps_per_s']:.0f} team-steps/s); failed steps: "
        f"{result['failed_steps']}",
        f"converged fraction {result['converged_fraction']:.4f} at relative tolerance "
        f"{result['tolerance']:g} (||KJ(T)||/||KJ(0)|| median {q[50]:.2e}, p90 {q[90]:.2e}, "
        f"max {q[100]:.2e})",
        f"top-level task error at T: median {t[50]:.3g}, p90 {t[90]:.3g}, max {t[100]:.3g}",
        "not converged: " + ", ".join(f"{v} {k}" for k, v in result["not_converged"].items()),
        f"converged fraction among the {result['teams_with_all_task_rows_active']} teams "
        "whose task rows are all active at T (Proposition 1's assumption): "
        + ("n/a" if result["converged_fraction_with_all_task_rows_active"] is None else
           f"{result['converged_fraction_with_all_task_rows_active']:.4f}"),
    ]
