"""The prioritized CLF-QP controller at one state (paper eq. (10), with Sontag's sigma).

For tasks i = 1..M with value functions J_i and the dynamics x' = f0(x) + f1(x) u, the
control step solves, over z = [u (m,), delta (M,)],

    minimize    ||u||^2 + kappa ||delta||^2
    subject to  (1/lambda_i) (L_f0 J_i + L_f1 J_i u + sigma_i) <= delta_i    (task rows)
                K delta >= 0                                                  (priorities)
                -v_max <= u_k <= v_max          (optional; bounds, not rows, in the QP)
                a_s u <= b_s          (optional hard rows, `safety`: CBFs, input bounds)

with L_f0 J_i = dJ_i/dx f0(x), L_f1 J_i = dJ_i/dx f1(x) (jax autodiff) and the modified
Sontag term sigma_i = sqrt((L_f0 J_i)^2 + q_i(x) ||L_f1 J_i||^2).

Row scaling. lambda_i(x) > 0 rescales task i's constraint; with delta_i = 0 the feasible
set is unchanged, but the slack delta_i, which K compares between tasks, is measured in
the row's units. The default `normalize_rows=True` takes lambda_i = task.lam(x) *
||L_f1 J_i(x)||: every row then reads "the velocity along -grad J_i is at least sigma_i /
||L_f1 J_i|| (= sqrt(q_i) when f0 = 0), up to delta_i", so slacks of a quartic formation
energy and a quadratic goal distance are comparable and the priorities in K mean what they
say. With `normalize_rows=False`, lambda_i = task.lam(x) (1 by default: V = J, raw rows).
We divide sigma_i by lambda_i together with the Lie derivatives, i.e. we scale the whole
inequality; for lambda_i = 1 this is exactly the paper's row.

Rate limit. Sontag's term asks for a decrease rate sigma_i / lambda_i (= sqrt(q_i) for a
driftless system with normalized rows) that grows without bound away from the goal, while
real robots have a speed limit. A row that no admissible input can meet forces a slack on a
*top-priority* task, and K then forces every lower task's slack up by 1/l per level: the
QP's numbers span l^-levels (1e7 for the paper's stacks) and the winners lose their rate.
`rate_limit = r` saturates the demanded rate smoothly, sigma_i / lambda_i ->
r tanh(sigma_i / (lambda_i r)): unchanged near the goal (so the CLF's local rate and the
equivalence with the optimal controller hold there), bounded by r far from it. With
normalized rows and r at most the speed limit, every task alone is feasible, and slacks
appear only where tasks truly conflict, which is what the priorities arbitrate.
"""

from __future__ import annotations

import functools
from collections.abc import Sequence
from dataclasses import dataclass
from typing import NamedTuple

import jax
import jax.numpy as jnp

from prioqp_jax.dynamics import ControlAffine
from prioqp_jax.qp import QPSolution, cold_start, solve_qp
from prioqp_jax.safety import intersect_boxes
from prioqp_jax.tasks import Task

Array = jnp.ndarray


@dataclass(frozen=True)
class ControllerConfig:
    """Static structure of the controller (hashable; a change recompiles).

    Attributes:
        dynamics: the control-affine system.
        speed_limit: v_max bound on every input component |u_k| <= v_max (a bound of the
            QP's variables, not a row), or None for unbounded inputs.
        normalize_rows: scale each task row by ||L_f1 J_i|| (see the module docstring).
        row_eps: floor on the row norm used in that scaling, so a task sitting exactly at
            its goal (grad J = 0) gives the harmless row 0 <= delta_i.
        rate_limit: saturate the demanded decrease rate at this value (see the module
            docstring), or None for the paper's unbounded sigma_i / lambda_i.
        solver_method: passed to `solve_qp` as `method`.
        solver_options: extra keyword arguments for `solve_qp`, as a tuple of pairs.
        safety: optional hashable object with ``rows(dynamics, x) -> (a (S, m), b (S,))``
            (e.g. `prioqp_jax.safety.HardConstraints`): rows a u <= b that enter the QP
            with no slack, above every task, so no priority stack can trade them away;
            and optionally ``input_bounds(dynamics, x) -> (lo (m,), hi (m,))`` (or
            ``(None, None)``), bounds on u kept as bounds. None (default) adds nothing.
    """

    dynamics: ControlAffine
    speed_limit: float | None = None
    normalize_rows: bool = True
    row_eps: float = 1e-9
    rate_limit: float | None = None
    solver_method: str = "active_set"
    solver_options: tuple = ()
    safety: object | None = None

    def __post_init__(self):
        if not isinstance(self.dynamics, ControlAffine):
            raise ValueError(f"dynamics must be a ControlAffine system, got {self.dynamics!r}")
        if self.speed_limit is not None and not float(self.speed_limit) > 0:
            raise ValueError(f"speed_limit must be positive or None, got {self.speed_limit}")
        if self.rate_limit is not None and not float(self.rate_limit) > 0:
            raise ValueError(f"rate_limit must be positive or None, got {self.rate_limit}")
        if not self.row_eps > 0:
            raise ValueError(f"row_eps must be positive, got {self.row_eps}")
        if self.safety is not None and not callable(getattr(self.safety, "rows", None)):
            raise ValueError(
                f"safety must have a rows(dynamics, x) method (or be None), got {self.safety!r}"
            )


class TaskRows(NamedTuple):
    """The task constraints of the QP, before the slack columns are attached.

    Attributes:
        a: (M, m) row i is L_f1 J_i / lambda_i.
        b: (M,) b_i = -(L_f0 J_i + sigma_i) / lambda_i, so the row reads a_i u - delta_i <= b_i.
        values: (M,) J_i(x).
        grads: (M, n) dJ_i/dx.
        sigma: (M,) sigma_i (unscaled).
        lam: (M,) lambda_i used.
    """

    a: Array
    b: Array
    values: Array
    grads: Array
    sigma: Array
    lam: Array


class QPProblem(NamedTuple):
    """One controller QP in `solve_qp` form: min 1/2 z'Pz + q'z s.t. G z <= h,
    lb <= z <= ub.

    Attributes:
        P: (m + M,) diagonal Hessian 2 [1 .. 1, kappa .. kappa].
        q: (m + M,) zeros.
        G: (M + R + S*[safety rows], m + M) stacked rows: tasks, priorities, hard rows.
        h: matching right-hand side.
        lb, ub: (m + M,) bounds (the speed limit and any input box on u; -inf / +inf on
            the slacks), or None when the controller bounds nothing.
    """

    P: Array
    q: Array
    G: Array
    h: Array
    lb: Array | None = None
    ub: Array | None = None


class ControlOutput(NamedTuple):
    """Result of one control step.

    Attributes:
        u: (m,) control input.
        delta: (M,) task slacks.
        values: (M,) J_i(x).
        status: int32 QP status (`prioqp_jax.QPStatus`; 0 = SOLVED).
        qp: the full `QPSolution` (pass it back as `init` to warm-start the next step).
    """

    u: Array
    delta: Array
    values: Array
    status: Array
    qp: QPSolution


def _safe_sqrt(s: Array) -> Array:
    """sqrt with a finite derivative at 0 (the double-where trick)."""
    pos = s > 0
    return jnp.where(pos, jnp.sqrt(jnp.where(pos, s, 1.0)), 0.0)


def _struct(a):
    return jax.ShapeDtypeStruct(jnp.shape(a), jnp.result_type(a))


@functools.lru_cache(maxsize=256)
def _task_fault(task_key, params_key, x_struct) -> str | None:
    """Why a task's functions cannot be evaluated at a state `x_struct`, or None (cached:
    the key holds the task's static functions and the shapes/dtypes of its params)."""
    fns, _ = task_key
    treedef, leaf_structs = params_key
    params = jax.tree_util.tree_unflatten(treedef, list(leaf_structs))
    for what, fn in zip(("value", "state cost", "lambda"), fns, strict=True):
        if fn is None:
            continue
        try:
            out = jax.eval_shape(fn, params, x_struct)
        except Exception as err:  # the task's own code: any failure means it does not fit
            first = (str(err).strip().splitlines() or [type(err).__name__])[0]
            return f"its {what} fails at a state of shape {x_struct.shape}: {first}"
        if jnp.shape(out) != ():
            return f"its {what} returns shape {jnp.shape(out)} at a state, not a scalar"
    return None


def check_tasks_at(tasks, x) -> None:
    """Raise ValueError naming the task unless every task evaluates to a scalar at `x`.

    Catches, before anything is traced, tasks built for another team than `x` describes:
    a formation W of the wrong size, a go-to-goal robot index beyond the team. Shapes
    only (`jax.eval_shape`), cached per task structure.
    """
    x_struct = _struct(x)
    for i, task in enumerate(tasks):
        leaves, treedef = jax.tree_util.tree_flatten(task.params)
        fns = (task.value_fn, task.state_cost_fn, task.lam_fn)
        key = ((fns, task.name), (treedef, tuple(_struct(a) for a in leaves)))
        try:
            hash(key)
        except TypeError:  # unhashable task functions: check without the cache
            fault = _task_fault.__wrapped__(key[0], key[1], x_struct)
        else:
            fault = _task_fault(key[0], key[1], x_struct)
        if fault:
            raise ValueError(
                f"tasks[{i}] ({task.name!r}) cannot be evaluated at the state: {fault} (a "
                f"formation W or a robot index for another team size?)"
            )


def check_control_args(config, x, tasks, K=None, kappa=None, task_mask=None) -> None:
    """Raise ValueError naming the argument unless the controller's inputs fit together.

    Shapes and dtypes always (also under jit / vmap, where they are static); the tasks'
    own evaluation at x (`check_tasks_at`) when x is concrete, i.e. before any tracing.

    Args:
        config: must be a `ControllerConfig`.
        x: (n,) floating-point state, n = config.dynamics.state_dim.
        tasks: a non-empty sequence of M `Task`s.
        K: optional (R, M) prioritization matrix.
        kappa: optional scalar.
        task_mask: optional (M,).
    """
    if not isinstance(config, ControllerConfig):
        raise ValueError(f"config must be a ControllerConfig, got {type(config).__name__}")
    n = config.dynamics.state_dim
    try:
        shape, dtype = jnp.shape(x), jnp.result_type(x)
    except TypeError:
        raise ValueError(f"x must be an (n,) array with n = {n}, got {type(x).__name__}") \
            from None
    if shape != (n,):
        raise ValueError(f"x must have shape (n,) = ({n},) for these dynamics, got {shape}")
    if not jnp.issubdtype(dtype, jnp.floating):
        raise ValueError(
            f"x must be a floating-point state (the rows differentiate J at x), got dtype "
            f"{dtype}; pass e.g. x.astype(float)"
        )
    if isinstance(tasks, (Task, str, bytes)) or not isinstance(tasks, Sequence) or not tasks:
        raise ValueError("tasks must be a non-empty sequence of Task")
    for i, t in enumerate(tasks):
        if not isinstance(t, Task):
            raise ValueError(f"tasks[{i}] must be a Task, got {type(t).__name__}")
    M = len(tasks)
    if K is not None and (jnp.ndim(K) != 2 or jnp.shape(K)[1] != M):
        raise ValueError(f"K must have shape (R, M) with M = {M} tasks, got {jnp.shape(K)}")
    if kappa is not None and jnp.ndim(kappa) != 0:
        raise ValueError(f"kappa must be a scalar, got shape {jnp.shape(kappa)}")
    if task_mask is not None and jnp.shape(task_mask) != (M,):
        raise ValueError(f"task_mask must have shape (M,) = ({M},), got {jnp.shape(task_mask)}")
    if not isinstance(x, jax.core.Tracer):
        check_tasks_at(tasks, x)


def task_rows(
    config: ControllerConfig, x: Array, tasks: Sequence[Task], task_mask: Array | None = None
) -> TaskRows:
    """Task constraint rows at state x from autodiff of each J_i.

    Args:
        config: controller structure.
        x: (n,) state.
        tasks: M tasks.
        task_mask: optional (M,) 0/1; a removed task's row becomes 0 <= delta_i.

    Raises:
        ValueError: naming the argument whose shape or dtype does not fit
            (`check_control_args`).
    """
    check_control_args(config, x, tasks, task_mask=task_mask)
    dyn = config.dynamics
    f0 = dyn.drift(x)
    f1 = dyn.input_matrix(x)
    vals, grads, qs, lams = [], [], [], []
    for task in tasks:  # M is small and static; each task may be a different network
        v, g = jax.value_and_grad(task.value)(x)
        vals.append(v)
        grads.append(g)
        qs.append(task.state_cost(x))
        lams.append(task.lam(x))
    values, grads = jnp.stack(vals), jnp.stack(grads)
    q, lam = jnp.stack(qs), jnp.stack(lams)
    lf0 = grads @ f0
    lf1 = grads @ f1
    lf1_sq = jnp.sum(lf1 * lf1, axis=-1)
    sigma = _safe_sqrt(lf0 * lf0 + jnp.maximum(q, 0.0) * lf1_sq)
    if config.normalize_rows:
        lam = lam * jnp.sqrt(lf1_sq + config.row_eps**2)
    a = lf1 / lam[:, None]
    rate = sigma / lam
    if config.rate_limit is not None:
        rate = config.rate_limit * jnp.tanh(rate / config.rate_limit)
    b = -lf0 / lam - rate
    if task_mask is not None:
        task_mask = jnp.asarray(task_mask, dtype=x.dtype)
        a = a * task_mask[:, None]
        b = b * task_mask
    return TaskRows(a=a, b=b, values=values, grads=grads, sigma=sigma, lam=lam)


def build_qp(
    config: ControllerConfig,
    x: Array,
    tasks: Sequence[Task],
    K: Array,
    kappa: Array,
    task_mask: Array | None = None,
) -> tuple[QPProblem, TaskRows]:
    """Assemble the controller QP at x.

    Args:
        config: controller structure.
        x: (n,) state.
        tasks: M tasks.
        K: (R, M) prioritization matrix (zero rows allowed as padding).
        kappa: scalar > 0, the slack weight.
        task_mask: optional (M,) 0/1 active tasks.

    Returns:
        (the QP, the task rows it was built from).

    Raises:
        ValueError: naming the argument whose shape or dtype does not fit
            (`check_control_args`).
    """
    check_control_args(config, x, tasks, K, kappa, task_mask)
    rows = task_rows(config, x, tasks, task_mask)
    M, m = rows.a.shape
    dtype = rows.a.dtype
    K = jnp.asarray(K, dtype=dtype)
    R = K.shape[0]
    kappa = jnp.asarray(kappa, dtype=dtype)
    P = 2.0 * jnp.concatenate([jnp.ones(m, dtype), jnp.broadcast_to(kappa, (M,))])
    blocks = [
        jnp.concatenate([rows.a, -jnp.eye(M, dtype=dtype)], axis=1),
        jnp.concatenate([jnp.zeros((R, m), dtype), -K], axis=1),
    ]
    rhs = [rows.b, jnp.zeros(R, dtype)]
    if config.safety is not None:
        hard = config.safety.rows(config.dynamics, x)
        a_s = jnp.asarray(hard.a, dtype)
        # zero slack columns: a hard row cannot be relaxed by any task's delta
        blocks += [jnp.concatenate([a_s, jnp.zeros((a_s.shape[0], M), dtype)], axis=1)]
        rhs += [jnp.asarray(hard.b, dtype)]
    G = jnp.concatenate(blocks, axis=0)
    h = jnp.concatenate(rhs)
    lb, ub = input_bounds(config, x)
    if lb is not None:  # bounds on u as bounds (no dual rows); the slacks are free
        free = jnp.full((M,), jnp.inf, dtype)
        lb = jnp.concatenate([lb.astype(dtype), -free])
        ub = jnp.concatenate([ub.astype(dtype), free])
    return QPProblem(P=P, q=jnp.zeros(m + M, dtype), G=G, h=h, lb=lb, ub=ub), rows


def input_bounds(config: ControllerConfig, x: Array):
    """``(lo (m,), hi (m,))`` bounds on the input from the speed limit and any input box of
    ``config.safety`` (the tighter of them), or ``(None, None)`` when there are none."""
    boxes = []
    if config.speed_limit is not None:
        hi = jnp.full((config.dynamics.control_dim,), config.speed_limit, x.dtype)
        boxes.append((-hi, hi))
    box = getattr(config.safety, "input_bounds", None)
    if box is not None:
        boxes.append(box(config.dynamics, x))
    return intersect_boxes(boxes)


def control_cold_start(
    config: ControllerConfig,
    x: Array,
    tasks: Sequence[Task],
    K: Array,
    kappa: Array,
    task_mask: Array | None = None,
) -> QPSolution:
    """An all-zero `QPSolution` shaped like `prioritized_control`'s QP at these arguments:
    as `init` it is exactly a cold start (`prioqp_jax.qp.cold_start`), e.g. the first carry
    of a closed loop that warm-starts each step from the last. Only the QP's assembly is
    traced (for its shape), not its solver."""
    qp = jax.eval_shape(lambda: build_qp(config, x, tasks, K, kappa, task_mask)[0])
    return cold_start(qp.q.shape[0], qp.h.shape[0], 0, qp.q.dtype)


def prioritized_control(
    config: ControllerConfig,
    x: Array,
    tasks: Sequence[Task],
    K: Array,
    kappa: Array,
    task_mask: Array | None = None,
    init: QPSolution | tuple[QPSolution, ...] | None = None,
) -> ControlOutput:
    """Solve the prioritized CLF-QP at state x and return the control.

    A single-instance kernel: `jax.vmap` it over states, tasks' params, K and kappa.

    Args:
        config: controller structure (static).
        x: (n,) state.
        tasks: sequence of M `Task`s (their params are traced).
        K: (R, M) prioritization matrix, K delta >= 0.
        kappa: scalar slack weight > 0.
        task_mask: optional (M,) 0/1 active tasks.
        init: optional previous `QPSolution` of the same shape, to warm-start, or a tuple
            of them, newest first (`solve_qp`: each face tried in turn).

    Returns:
        `ControlOutput` with u (m,), delta (M,), values (M,), status and the QP solution.

    Raises:
        ValueError: naming the argument whose shape or dtype does not fit
            (`check_control_args`), before anything is traced.
    """
    check_control_args(config, x, tasks, K, kappa, task_mask)
    qp, rows = build_qp(config, x, tasks, K, kappa, task_mask)
    sol = solve_qp(qp.P, qp.q, qp.G, qp.h, lb=qp.lb, ub=qp.ub, method=config.solver_method,
                   init=init, **dict(config.solver_options))
    m = config.dynamics.control_dim
    return ControlOutput(
        u=sol.z[:m], delta=sol.z[m:], values=rows.values, status=sol.status, qp=sol
    )
