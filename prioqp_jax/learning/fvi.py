"""Fitted value iteration for control-affine systems (continuous FVI, Lutter et al. 2021).

Problem. For x' = f0(x) + f1(x) u and the running cost

    g(x, u) = c + q(x) + u'Ru          (c >= 0 constant, q >= 0 the state term, R > 0)

we learn J*(x) = min int_0^T g dt, where T is the first time x reaches the goal set
{q(x) <= goal_tol} (the cost-free termination state of the paper's shortest-path form;
with c = 0 and goal_tol = 0 this is the usual infinite-horizon problem, e.g. LQR).

Greedy input in closed form. For control-affine dynamics the minimiser of the
Hamiltonian  g(x, u) + grad J(x) (f0 + f1 u)  is

    u(x) = -1/2 R^-1 f1(x)' grad J(x)                (paper eq. (optimal policy), R = I),

so no inner optimisation is needed: the min over u in the Bellman target is exact.

Bellman target. The plain one-step target J_{k+1}(x) = min_u {g dt + J_k(x + f dt)} has an
O(dt) discretisation bias of its own (a quick trial stalled at ~10 % error at dt = 0.1 and
~1 % at dt = 0.01). We use the H-step version of the same backup and integrate it better:

    y(x0) = int_0^{H dt} g(x, u_k(x)) dt  +  J_k(x(H dt)),      x' = f0 + f1 u_k(x),

with u_k the greedy input of the *target* network J_k applied continuously, and the
closed-loop ODE for [x, accumulated cost] integrated by classical RK4 (or Euler, for
comparison). H steps propagate information H dt per iteration; RK4 makes the
discretisation error O(dt^4), far below the approximation error. Once a rollout enters the
goal set it is frozen: no more cost accrues and the bootstrap is J_k at the frozen state,
which is ~0 because J(goal) = 0 by construction -- this is what keeps the constant c from
accumulating forever while a discrete rollout chatters around the goal.

Fitting. Each iteration draws a fresh batch of states from the problem's sampler, computes
the targets with the frozen target parameters, takes `fit_steps` Adam steps on the relative
squared error  ((J(x) - y) / (|y| + floor))^2  (the targets span orders of magnitude;
relative accuracy is what the gradient directions need), then moves the target network
towards the online one (Polyak, `target_update` = 1 is a hard copy).

All randomness flows from explicit PRNG keys.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import optax

from prioqp_jax.dynamics import ControlAffine
from prioqp_jax.learning.networks import ValueNetwork

Array = jnp.ndarray


# --------------------------------------------------------------------------- problem


@dataclass(frozen=True)
class ControlProblem:
    """A (shortest-path) optimal control problem with cost g = c + q(x) + u'Ru.

    Attributes:
        dynamics: control-affine system (static).
        state_cost: static (x (n,)) -> q(x) >= 0, zero on the goal.
        constant_cost: c >= 0.
        input_weight: R as a nested tuple (m, m), symmetric positive definite.
        goal_tol: the goal set is {q(x) <= goal_tol}; 0 disables termination.
        sampler: static (key, num) -> (num, n) training states.
        task_params: fixed data the features/state cost need (e.g. {"W": ...}), or None.
    """

    dynamics: ControlAffine
    state_cost: Callable
    constant_cost: float
    input_weight: tuple
    goal_tol: float
    sampler: Callable
    task_params: Any = field(default=None, compare=False, hash=False)

    def R(self, dtype) -> Array:
        return jnp.asarray(self.input_weight, dtype=dtype)

    def R_inv(self, dtype) -> Array:
        # R is static: invert once in NumPy (no LU inside the traced rollout).
        return jnp.asarray(np.linalg.inv(np.asarray(self.input_weight)), dtype=dtype)

    def running_cost(self, x: Array, u: Array) -> Array:
        """g(x, u) = c + q(x) + u'Ru, scalar."""
        R = self.R(x.dtype)
        return self.constant_cost + self.state_cost(x) + u @ R @ u


def input_matrix_tuple(R, m: int) -> tuple:
    """Normalise R (scalar, (m,) diagonal or (m, m)) to a nested tuple; validates SPD."""
    R = np.asarray(R, dtype=float)
    if R.ndim == 0:
        R = R * np.eye(m)
    elif R.ndim == 1:
        R = np.diag(R)
    if R.shape != (m, m):
        raise ValueError(f"input weight R must be scalar, ({m},) or ({m}, {m}), got {R.shape}")
    if not np.allclose(R, R.T) or np.min(np.linalg.eigvalsh(R)) <= 0:
        raise ValueError("input weight R must be symmetric positive definite")
    return tuple(map(tuple, R.tolist()))


def greedy_input(net: ValueNetwork, params, problem: ControlProblem, x: Array) -> Array:
    """u(x) = -1/2 R^-1 f1(x)' grad J(x): the exact minimiser of the Hamiltonian. (m,)."""
    grad = jax.grad(lambda y: net(params, y))(x)
    f1 = problem.dynamics.input_matrix(x)
    return -0.5 * problem.R_inv(x.dtype) @ (f1.T @ grad)


# --------------------------------------------------------------------------- config


@dataclass(frozen=True)
class FVIConfig:
    """Hyper-parameters of fitted value iteration (static, JSON-serialisable).

    Attributes:
        iterations: outer iterations ("epochs": one fresh batch + targets + fit each).
        batch_size: states per iteration.
        horizon: H, integration steps per Bellman target.
        dt: integration step of the targets' rollouts.
        integrator: "rk4" or "euler".
        fit_steps: Adam steps per iteration on that iteration's targets.
        learning_rate: peak Adam step (cosine-decayed to `final_lr_fraction` of it).
        final_lr_fraction: end of the cosine schedule, relative.
        target_update: Polyak factor for the target network (1 = hard copy).
        rel_floor: `floor` in the relative loss ((J - y) / (|y| + floor))^2.
        max_step: if set, each integration step is shortened so that the state moves at
            most this far (Euclidean norm; the step's duration shrinks with it, so the
            cost integral stays exact). Keeps explicit rollouts stable where the greedy
            speed sqrt(c + q) is large (broken formations); None: fixed dt.
        seed: PRNG seed of initialisation and sampling.
        dtype: "float32" or "float64" for parameters and training arithmetic.
    """

    iterations: int = 50
    batch_size: int = 1024
    horizon: int = 20
    dt: float = 0.01
    integrator: str = "rk4"
    fit_steps: int = 30
    learning_rate: float = 3e-3
    final_lr_fraction: float = 0.03
    target_update: float = 1.0
    rel_floor: float = 1e-2
    max_step: float | None = None
    seed: int = 0
    dtype: str = "float32"

    def __post_init__(self):
        if self.integrator not in ("rk4", "euler"):
            raise ValueError(f"integrator must be 'rk4' or 'euler', got {self.integrator!r}")
        if self.dtype not in ("float32", "float64"):
            raise ValueError(f"dtype must be 'float32' or 'float64', got {self.dtype!r}")
        for name in ("iterations", "batch_size", "horizon", "fit_steps"):
            if int(getattr(self, name)) < 1:
                raise ValueError(f"{name} must be >= 1, got {getattr(self, name)}")
        if not self.dt > 0:
            raise ValueError(f"dt must be > 0, got {self.dt}")
        if not 0 < self.target_update <= 1:
            raise ValueError(f"target_update must be in (0, 1], got {self.target_update}")
        if not (self.learning_rate > 0 and self.rel_floor > 0):
            raise ValueError("learning_rate and rel_floor must be > 0")
        if self.max_step is not None and not self.max_step > 0:
            raise ValueError(f"max_step must be > 0 or None, got {self.max_step}")

    def to_dict(self) -> dict:
        return asdict(self)

    @classmethod
    def from_dict(cls, d: dict) -> FVIConfig:
        return cls(**d)


# --------------------------------------------------------------------------- targets


class TargetInfo(NamedTuple):
    """Bellman targets of one batch.

    Attributes:
        target: (B,) y(x0).
        terminated: (B,) bool, the rollout reached the goal set.
    """

    target: Array
    terminated: Array


def bellman_target(
    net: ValueNetwork, params, problem: ControlProblem, cfg: FVIConfig, x0: Array
) -> TargetInfo:
    """H-step greedy Bellman target of one state x0 (n,) under the value `params`.

    y = sum_k alive_k * int_{t_k}^{t_k+dt} g dt + J(x_H), with the closed loop of the greedy
    input of J integrated by RK4/Euler and the rollout frozen once q(x) <= goal_tol.
    """
    dt = jnp.asarray(cfg.dt, x0.dtype)

    def rhs(x):
        u = greedy_input(net, params, problem, x)
        return problem.dynamics.velocity(x, u), problem.running_cost(x, u)

    def flow(x):
        k1, c1 = rhs(x)
        h = dt
        if cfg.max_step is not None:
            speed = jnp.linalg.norm(k1)
            h = jnp.minimum(dt, cfg.max_step / jnp.maximum(speed, 1e-30))
        if cfg.integrator == "euler":
            return x + h * k1, h * c1
        k2, c2 = rhs(x + 0.5 * h * k1)
        k3, c3 = rhs(x + 0.5 * h * k2)
        k4, c4 = rhs(x + h * k3)
        return (
            x + h / 6 * (k1 + 2 * k2 + 2 * k3 + k4),
            h / 6 * (c1 + 2 * c2 + 2 * c3 + c4),
        )

    def in_goal(x):
        return problem.state_cost(x) <= problem.goal_tol

    def body(carry, _):
        x, cost, alive = carry
        x_new, dc = flow(x)
        x = jnp.where(alive, x_new, x)
        cost = cost + jnp.where(alive, dc, 0.0)
        alive = alive & ~in_goal(x)
        return (x, cost, alive), None

    alive0 = ~in_goal(x0)
    (xh, cost, alive), _ = jax.lax.scan(
        body, (x0, jnp.zeros((), x0.dtype), alive0), None, length=cfg.horizon
    )
    return TargetInfo(target=cost + net(params, xh), terminated=~alive)


# --------------------------------------------------------------------------- training


class FVIState(NamedTuple):
    """Training state (a pytree).

    Attributes:
        params: online flax parameters.
        target_params: target-network parameters (used for rollouts and bootstraps).
        opt_state: optax state.
        step: () int, outer iterations done.
    """

    params: Any
    target_params: Any
    opt_state: Any
    step: Array


class IterationMetrics(NamedTuple):
    """Per-iteration scalars (host floats once fetched).

    Attributes:
        loss: relative fit loss after this iteration's fit steps.
        residual: median |J(x) - y| / (|y| + floor) *before* fitting, i.e. the relative
            Bellman residual of the previous network (targets from the target network).
        terminated: fraction of rollouts that reached the goal set.
        nonfinite: fraction of targets that were not finite (dropped from the fit).
    """

    loss: Array
    residual: Array
    terminated: Array
    nonfinite: Array


class FVIResult(NamedTuple):
    """Outcome of `train`.

    Attributes:
        params: final flax parameters.
        history: dict of per-iteration lists: "loss", "residual", "terminated", "time".
        snapshots: {iteration: params} at the requested iterations (0 = initialisation).
        wall_time: seconds, including compilation.
        final_residual: relative Bellman residual statistics of the final network on a
            fresh batch ({"median", "mean", "rms"}).
    """

    params: Any
    history: dict
    snapshots: dict
    wall_time: float
    final_residual: dict


def _dtype(cfg: FVIConfig):
    return jnp.float64 if cfg.dtype == "float64" else jnp.float32


def make_optimizer(cfg: FVIConfig) -> optax.GradientTransformation:
    """Adam with a cosine-decayed step over all fit steps, gradients clipped (targets of a
    young network can be wild)."""
    total = cfg.iterations * cfg.fit_steps
    sched = optax.cosine_decay_schedule(cfg.learning_rate, total, alpha=cfg.final_lr_fraction)
    return optax.chain(optax.clip_by_global_norm(10.0), optax.adam(sched))


def _net_params(problem: ControlProblem, flax_params):
    """The params pytree the ValueNetwork sees: flax params, wrapped with task data."""
    if problem.task_params is None:
        return flax_params
    return {"net": flax_params, **problem.task_params}


def make_iteration(net: ValueNetwork, problem: ControlProblem, cfg: FVIConfig, opt):
    """Build the jitted outer iteration (state, key) -> (state, IterationMetrics)."""
    dtype = _dtype(cfg)
    floor = jnp.asarray(cfg.rel_floor, dtype)

    def value(flax_params, x):
        return net(_net_params(problem, flax_params), x)

    def rel_err(flax_params, xs, ys):
        j = jax.vmap(value, in_axes=(None, 0))(flax_params, xs)
        return (j - ys) / (jnp.abs(ys) + floor)

    def loss_fn(flax_params, xs, ys, ok):
        # Non-finite targets (a diverged rollout) are dropped, never fitted.
        r = jnp.where(ok, rel_err(flax_params, xs, jnp.where(ok, ys, 0.0)), 0.0)
        return jnp.sum(r**2) / jnp.maximum(jnp.sum(ok), 1)

    def iteration(state: FVIState, key):
        xs = problem.sampler(key, cfg.batch_size).astype(dtype)
        tgt_params = _net_params(problem, state.target_params)
        info = jax.vmap(lambda x: bellman_target(net, tgt_params, problem, cfg, x))(xs)
        ys = jax.lax.stop_gradient(info.target)
        ok = jnp.isfinite(ys)
        ys = jnp.where(ok, ys, 0.0)
        residual = jnp.median(jnp.where(ok, jnp.abs(rel_err(state.params, xs, ys)), jnp.inf))

        def fit(carry, _):
            params, opt_state = carry
            loss, grads = jax.value_and_grad(loss_fn)(params, xs, ys, ok)
            updates, opt_state = opt.update(grads, opt_state, params)
            return (optax.apply_updates(params, updates), opt_state), loss

        (params, opt_state), _ = jax.lax.scan(
            fit, (state.params, state.opt_state), None, length=cfg.fit_steps
        )
        tau = cfg.target_update
        target = jax.tree_util.tree_map(
            lambda t, p: (1 - tau) * t + tau * p, state.target_params, params
        )
        metrics = IterationMetrics(
            loss=loss_fn(params, xs, ys, ok),
            residual=residual,
            terminated=jnp.mean(info.terminated.astype(dtype)),
            nonfinite=jnp.mean((~ok).astype(dtype)),
        )
        return FVIState(params, target, opt_state, state.step + 1), metrics

    return jax.jit(iteration)


def bellman_residual(
    net: ValueNetwork,
    flax_params,
    problem: ControlProblem,
    cfg: FVIConfig,
    key: Array,
    num: int = 2048,
) -> dict:
    """Relative Bellman residual |J(x) - T J(x)| / (|T J(x)| + floor) of `flax_params`
    against its own H-step target (target network = itself), on `num` fresh samples.

    Returns:
        {"median", "mean", "rms"} as Python floats.
    """
    dtype = _dtype(cfg)
    params = _net_params(problem, flax_params)
    xs = problem.sampler(key, num).astype(dtype)
    ys = jax.vmap(lambda x: bellman_target(net, params, problem, cfg, x).target)(xs)
    js = jax.vmap(lambda x: net(params, x))(xs)
    r = np.abs(np.asarray(js - ys)) / (np.abs(np.asarray(ys)) + cfg.rel_floor)
    return {
        "median": float(np.median(r)),
        "mean": float(np.mean(r)),
        "rms": float(np.sqrt(np.mean(r**2))),
    }


def init_params(net: ValueNetwork, problem: ControlProblem, cfg: FVIConfig, key: Array):
    """Initial flax parameters, sized from the features of one sampled state."""
    dtype = _dtype(cfg)
    x = problem.sampler(key, 1)[0].astype(dtype)
    s = net.features(problem.task_params, x)
    return net.init(key, int(s.shape[-1]), dtype)


def train(
    net: ValueNetwork,
    problem: ControlProblem,
    cfg: FVIConfig,
    key: Array | None = None,
    init: Any = None,
    snapshot_at: tuple = (),
    progress: bool = True,
    desc: str = "fvi",
    callback: Callable[[int, dict], None] | None = None,
) -> FVIResult:
    """Fitted value iteration.

    Args:
        net: the value network (static).
        problem: the optimal control problem.
        cfg: hyper-parameters (cfg.seed is used when `key` is None).
        key: PRNG key for initialisation and sampling (explicit; default from cfg.seed).
        init: optional initial flax parameters (warm start).
        snapshot_at: iterations after which to keep a copy of the parameters (0 = init).
        progress: show a tqdm bar with the loss and residual.
        desc: progress-bar label.
        callback: called as callback(iteration, metrics_dict) after each iteration.

    Returns:
        FVIResult.
    """
    from tqdm.auto import tqdm

    t0 = time.perf_counter()
    if key is None:
        key = jax.random.PRNGKey(cfg.seed)
    k_init, k_loop, k_eval = jax.random.split(key, 3)
    params = init if init is not None else init_params(net, problem, cfg, k_init)
    opt = make_optimizer(cfg)
    state = FVIState(params, params, opt.init(params), jnp.zeros((), jnp.int32))
    iteration = make_iteration(net, problem, cfg, opt)

    history = {k: [] for k in IterationMetrics._fields}
    history["time"] = []
    snapshots = {}
    if 0 in snapshot_at:
        snapshots[0] = jax.device_get(params)
    keys = jax.random.split(k_loop, cfg.iterations)
    bar = tqdm(range(1, cfg.iterations + 1), desc=desc, disable=not progress, leave=False)
    for it in bar:
        state, m = iteration(state, keys[it - 1])
        m = {k: float(v) for k, v in m._asdict().items()}
        for k, v in m.items():
            history[k].append(v)
        history["time"].append(time.perf_counter() - t0)
        bar.set_postfix(loss=f"{m['loss']:.2e}", residual=f"{m['residual']:.2e}")
        if it in snapshot_at:
            snapshots[it] = jax.device_get(state.params)
        if callback is not None:
            callback(it, m)
    bar.close()
    params = jax.device_get(state.params)
    final = bellman_residual(net, params, problem, cfg, k_eval)
    return FVIResult(
        params=params,
        history=history,
        snapshots=snapshots,
        wall_time=time.perf_counter() - t0,
        final_residual=final,
    )
