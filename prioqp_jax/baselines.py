"""Two classical alternatives to the paper's K-matrix prioritization, in the same API.

Both take the same tasks, the same rows and bounds (`controller.build_qp`: task rows from
autodiff, hard safety rows, the speed limit as bounds) and the same priority stacks (levels
of task indices, highest first) as `controller.prioritized_control`; only the way priorities
are enforced differs. With z = [u (m,), delta (M,)] and task rows a_i u - delta_i <= b_i:

Strict lexicographic (hierarchical) control, one QP per level k = 1..L in sequence,

    level k:  minimize    ||delta_{L_k}||^2 + rho ||u||^2
              subject to  a_i u - delta_i <= b_i                         for i in L_k
                          a_i u <= b_i + delta_i^* + tol (1 + |delta_i^*|)  for i in L_1 .. L_{k-1}
                          hard rows (safety), bounds (speed limits)

(delta_i^* the optimum found at task i's own level; rho a small regularization that keeps
the Hessian positive definite; lower levels' rows are left out), then one last QP
minimizing ||u||^2 with every level held, so u is the min-norm input among the
lexicographic optima. A
lower level can never degrade a higher one (beyond tol): the classical null-space-projection
hierarchy written as a cascade of QPs (Kanoun et al., Escande et al.).

Weighted sum, one QP,

    minimize    ||u||^2 + kappa sum_i w_i delta_i^2,   w_i = (1/l)^(L - 1 - level(i))
    subject to  all task rows and hard rows,

so the lowest level keeps the paper's weight kappa and each level above weighs 1/l times
more: priorities are soft, a high task gives way when the trade is cheap enough.

Stacks are `LevelSchedule` data: level memberships (S, L, M) padded with empty levels to a
fixed L, so switching a stack never recompiles. Tasks in no level of a stack are put in one
extra lowest level (they are executed, below every prioritized task).
"""

from __future__ import annotations

from collections.abc import Sequence
from functools import partial
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from prioqp_jax.controller import ControllerConfig, build_qp
from prioqp_jax.priority import Levels, check_l, check_levels
from prioqp_jax.qp import QPSolution, QPStatus, cold_start, solve_qp
from prioqp_jax.simulate import SimConfig, StepRecord, Trajectory, recorded_rollout
from prioqp_jax.tasks import Task

Array = jnp.ndarray

SCHEMES = ("k-matrix", "lexicographic", "weighted")


# --------------------------------------------------------------------------- level schedules


@struct.dataclass
class LevelSchedule:
    """Piecewise-constant priority stacks as level memberships (all traced).

    Attributes:
        start_times: (S,) increasing start times.
        levels: (S, L, M) levels[s, k, i] = 1 when task i is in level k (0 = top) of stack s;
            stacks with fewer levels are padded with empty (all-zero) levels at the bottom.
        task_mask: (S, M) 1 where a task is active in stack s.
        l: scalar slack ratio (used by the weighted scheme's weights).
    """

    start_times: Array
    levels: Array
    task_mask: Array
    l: Array

    @property
    def num_levels(self) -> int:
        return self.levels.shape[-2]

    def at(self, t: Array) -> tuple[Array, Array]:
        """(levels (L, M), task_mask (M,)) in force at time t."""
        s = jnp.clip(jnp.searchsorted(self.start_times, t, side="right") - 1, 0,
                     self.start_times.shape[-1] - 1)
        return self.levels[s], self.task_mask[s]


def level_matrix(levels: Levels, num_tasks: int, num_levels: int | None = None) -> np.ndarray:
    """(L, M) 0/1 membership of a stack's levels; tasks in no level form a last level.

    Args:
        levels: groups of task indices, highest priority first.
        num_tasks: M.
        num_levels: pad with empty levels to this count (default: just the stack's).
    Raises:
        ValueError: malformed levels, or more levels than `num_levels`.
    """
    levels = check_levels(levels, num_tasks)
    rest = sorted(set(range(num_tasks)) - {i for lv in levels for i in lv})
    if rest:
        levels = levels + [rest]
    L = len(levels) if num_levels is None else int(num_levels)
    if L < len(levels):
        raise ValueError(
            f"num_levels={num_levels} is smaller than the stack's {len(levels)} levels"
        )
    out = np.zeros((L, num_tasks))
    for k, lv in enumerate(levels):
        out[k, lv] = 1.0
    return out


def make_level_schedule(
    stacks: Sequence[tuple[float, Levels]],
    num_tasks: int,
    l: float,
    *,
    num_levels: int | None = None,
    task_masks=None,
    dtype=jnp.float32,
) -> LevelSchedule:
    """A `LevelSchedule` from [(start_time, levels), ...], the `make_schedule` input."""
    l = check_l(l)
    if isinstance(stacks, (str, bytes)) or not isinstance(stacks, Sequence) or not stacks:
        raise ValueError("stacks must be a non-empty sequence of (start_time, levels) pairs")
    times, mats = [], []
    for s, entry in enumerate(stacks):
        try:
            t, levels = entry
            t = float(t)
        except (TypeError, ValueError):
            raise ValueError(f"stacks[{s}] must be a (start_time, levels) pair") from None
        if not np.isfinite(t) or (times and t <= times[-1]):
            raise ValueError(f"stacks[{s}] start time {t} must be finite and after the previous")
        times.append(t)
        mats.append(level_matrix(levels, num_tasks))
    L = max(m.shape[0] for m in mats) if num_levels is None else int(num_levels)
    if L < max(m.shape[0] for m in mats):
        raise ValueError(f"num_levels={num_levels} is smaller than the deepest stack")
    mats = [np.concatenate([m, np.zeros((L - m.shape[0], num_tasks))]) for m in mats]
    masks = np.ones((len(stacks), num_tasks)) if task_masks is None else np.asarray(task_masks)
    if masks.shape != (len(stacks), num_tasks):
        raise ValueError(f"task_masks must have shape ({len(stacks)}, {num_tasks})")
    return LevelSchedule(
        start_times=jnp.asarray(times, dtype),
        levels=jnp.asarray(np.stack(mats), dtype),
        task_mask=jnp.asarray(masks, dtype),
        l=jnp.asarray(l, dtype),
    )


# --------------------------------------------------------------------------- controllers


class BaselineOutput(NamedTuple):
    """Result of one baseline control step.

    Attributes:
        u: (m,) control input.
        delta: (M,) task slacks of the final QP.
        values: (M,) J_i(x).
        status: int32, the worst `QPStatus` over the QPs solved.
        iterations: int32, QP iterations summed over the QPs solved.
        qp: `QPSolution` to warm-start the next step: one solution for the weighted scheme,
            solutions stacked over the L + 1 QPs (leading axis) for the lexicographic one.
    """

    u: Array
    delta: Array
    values: Array
    status: Array
    iterations: Array
    qp: QPSolution


def _base_qp(config, x, tasks, kappa, task_mask):
    """The paper's QP with no priority rows (one zero row as the K padding)."""
    M = len(tasks)
    return build_qp(config, x, tasks, jnp.zeros((1, M), x.dtype), kappa, task_mask)


def _solve(config, qp_P, qp, G, h, init):
    return solve_qp(qp_P, qp.q, G, h, lb=qp.lb, ub=qp.ub, method=config.solver_method,
                    init=init, **dict(config.solver_options))


def weighted_control(
    config: ControllerConfig,
    x: Array,
    tasks: Sequence[Task],
    levels: Array,
    l: Array,
    kappa: Array,
    task_mask: Array | None = None,
    init: QPSolution | None = None,
) -> BaselineOutput:
    """Weighted-sum prioritization: one QP, slack of level k weighted kappa (1/l)^(L-1-k).

    Args:
        config: controller structure (same as the paper's controller).
        x: (n,) state.
        tasks: M tasks.
        levels: (L, M) 0/1 level membership, top level first (empty levels allowed).
        l: slack ratio in (0, 1); the weight ratio between adjacent levels is 1/l.
        kappa: weight of the lowest level's slacks.
        task_mask: optional (M,) 0/1 active tasks.
        init: previous step's `BaselineOutput.qp` for a warm start.
    """
    qp, rows = _base_qp(config, x, tasks, kappa, task_mask)
    dtype = x.dtype
    levels = jnp.asarray(levels, dtype)
    L = levels.shape[0]
    m = config.dynamics.control_dim
    level_of = jnp.arange(L, dtype=dtype) @ levels  # (M,) level index of each task
    deepest = jnp.max(jnp.where(jnp.any(levels > 0, axis=1), jnp.arange(L, dtype=dtype), 0.0))
    l = jnp.asarray(l, dtype)
    w = l ** -(deepest - level_of)  # lowest level 1, each level above 1/l more
    P = jnp.concatenate([qp.P[:m], qp.P[m:] * w])
    sol = _solve(config, P, qp, qp.G, qp.h, init)
    return BaselineOutput(u=sol.z[:m], delta=sol.z[m:], values=rows.values, status=sol.status,
                          iterations=sol.iterations, qp=sol)


def lexicographic_control(
    config: ControllerConfig,
    x: Array,
    tasks: Sequence[Task],
    levels: Array,
    task_mask: Array | None = None,
    init: QPSolution | None = None,
    *,
    reg: float = 1e-6,
    tol: float = 1e-5,
) -> BaselineOutput:
    """Strict lexicographic prioritization: L + 1 QPs in sequence (module docstring).

    Args:
        config: controller structure (same as the paper's controller).
        x: (n,) state.
        tasks: M tasks.
        levels: (L, M) 0/1 level membership, top level first (empty levels allowed: their
            QP is solved but changes nothing). L is static.
        task_mask: optional (M,) 0/1 active tasks.
        init: previous step's `BaselineOutput.qp` (stacked over L + 1) for warm starts.
        reg: rho, weight of the regularization terms (static).
        tol: relative tolerance on the held slacks delta_i <= delta_i^* + tol (1 + |delta_i^*|).

    Returns:
        `BaselineOutput`; u comes from the final min-norm QP, delta holds each task's slack
        delta_i^* found at its own level.
    """
    qp, rows = _base_qp(config, x, tasks, 1.0, task_mask)
    dtype = x.dtype
    levels = jnp.asarray(levels, dtype)
    L, M = levels.shape
    m = config.dynamics.control_dim
    # stage k < L: level k's slacks; stage L: the input (all levels held)
    stage_obj = jnp.concatenate([levels, jnp.zeros((1, M), dtype)])  # (L+1, M)
    held_before = jnp.cumsum(jnp.concatenate([jnp.zeros((1, M), dtype), levels]), axis=0)
    held_before = jnp.minimum(held_before, 1.0)  # (L+1, M): levels above stage k
    u_weight = jnp.concatenate([jnp.full((L,), reg, dtype), jnp.ones((1,), dtype)])
    G_task, h_task = qp.G[:M], qp.h[:M]  # [a, -I], b
    G_rest, h_rest = qp.G[M:], qp.h[M:]  # zero K row, hard safety rows (bounds stay bounds)
    a = G_task[:, :m]
    eye = jnp.eye(M, dtype=dtype)

    def stage(dstar, inputs):
        cur, held, uw, warm = inputs
        below = jnp.clip(1.0 - cur - held, 0.0, 1.0)
        # A held task's slack is eliminated: its row a_i u <= b_i + delta_i^* + tol acts on u
        # alone (keeping a slack variable with a tiny weight makes the dual ill-conditioned).
        # Rows of lower levels are dropped (0 <= 1): their slacks are free at this stage.
        # Every slack then carries weight 1: the current level's are the objective, the
        # others are unconstrained and sit at 0.
        bound = dstar + tol * (1.0 + jnp.abs(dstar))
        G_t = jnp.concatenate([a * (cur + held)[:, None], -eye * cur[None, :]], axis=1)
        h_t = jnp.where(below > 0, 1.0, h_task + held * bound)
        G = jnp.concatenate([G_t, G_rest])
        h = jnp.concatenate([h_t, h_rest])
        P = 2.0 * jnp.concatenate([jnp.broadcast_to(uw, (m,)), jnp.ones((M,), dtype)])
        sol = solve_qp(P, jnp.zeros_like(P), G, h, lb=qp.lb, ub=qp.ub,
                       method=config.solver_method, init=warm, **dict(config.solver_options))
        dstar = jnp.where(cur > 0, sol.z[m:], dstar)
        return dstar, sol

    dstar0 = jnp.zeros((M,), dtype)
    if init is None:
        # cold: unroll (L is static and small) so every stage may start from nothing
        sols, dstar = [], dstar0
        for k in range(L + 1):
            dstar, sol = stage(dstar, (stage_obj[k], held_before[k], u_weight[k], None))
            sols.append(sol)
        sol_all = jax.tree_util.tree_map(lambda *a: jnp.stack(a), *sols)
    else:
        dstar, sol_all = jax.lax.scan(stage, dstar0, (stage_obj, held_before, u_weight, init))
    z = sol_all.z[-1]
    return BaselineOutput(
        u=z[:m],
        delta=dstar,
        values=rows.values,
        status=jnp.max(sol_all.status).astype(jnp.int32),
        iterations=jnp.sum(sol_all.iterations).astype(jnp.int32),
        qp=sol_all,
    )


def scheme_control(scheme, config, x, tasks, levels, l, kappa, task_mask=None, init=None,
                   **kwargs) -> BaselineOutput:
    """Dispatch to `lexicographic_control` or `weighted_control` by name (static)."""
    if scheme == "lexicographic":
        return lexicographic_control(config, x, tasks, levels, task_mask, init, **kwargs)
    if scheme == "weighted":
        return weighted_control(config, x, tasks, levels, l, kappa, task_mask, init)
    raise ValueError(f"scheme must be 'lexicographic' or 'weighted', got {scheme!r}")


# --------------------------------------------------------------------------- closed loop


@struct.dataclass
class BaselineScenario:
    """One team for a baseline rollout (all traced): like `simulate.Scenario`.

    Attributes:
        x0: (n,) initial state.
        tasks: tuple of M tasks.
        schedule: `LevelSchedule`.
        kappa: scalar slack weight (weighted scheme).
    """

    x0: Array
    tasks: tuple
    schedule: LevelSchedule
    kappa: Array


def _control(scheme, config: SimConfig, sc: BaselineScenario, x, t, init):
    levels, mask = sc.schedule.at(t)
    return scheme_control(scheme, config.controller, x, sc.tasks, levels, sc.schedule.l,
                          sc.kappa, mask, init)


def _cold_start(scheme, config: SimConfig, sc: BaselineScenario) -> QPSolution:
    """The first warm start of a baseline rollout: all-zero solutions (exactly cold starts)
    shaped like `scheme_control`'s QPs, without solving or tracing one. Every QP of either
    scheme has the base QP's shape; the lexicographic scheme's L + 1 are stacked."""
    levels, mask = sc.schedule.at(jnp.zeros((), sc.x0.dtype))
    qp = jax.eval_shape(lambda: _base_qp(config.controller, sc.x0, sc.tasks, sc.kappa, mask)[0])
    one = cold_start(qp.q.shape[0], qp.h.shape[0], 0, qp.q.dtype)
    if scheme != "lexicographic":
        return one
    return jax.tree_util.tree_map(lambda a: jnp.broadcast_to(a, (levels.shape[0] + 1,) + a.shape),
                                  one)


@partial(jax.jit, static_argnames=("scheme", "config"))
def simulate_baseline(scenario: BaselineScenario, config: SimConfig, scheme: str) -> Trajectory:
    """Closed-loop rollout under a baseline scheme; same recording as `simulate.simulate`.

    Args:
        scenario: the team.
        config: static rollout settings (its controller gives rows, bounds and safety).
        scheme: "lexicographic" or "weighted" (static).

    Returns:
        `simulate.Trajectory` with config.num_frames frames.
    """
    x0 = scenario.x0
    dyn = config.controller.dynamics
    qp0 = _cold_start(scheme, config, scenario)

    def step(carry, k):
        x, prev = carry
        out = _control(scheme, config, scenario, x, k.astype(x.dtype) * config.dt, prev)
        x_next = dyn.step(x, out.u, config.dt)
        bad = (out.status != QPStatus.SOLVED) | ~jnp.all(jnp.isfinite(x_next))
        return (x_next, out.qp), StepRecord(out.u, out.delta, out.values, out.status,
                                            out.iterations, bad)

    return recorded_rollout(step, (x0, qp0), config)
