"""Training the paper's value functions: `prioqp train`, with each network's evaluation.

`train_task(name, out_dir)` trains one of the paper's tasks (`learning_problems`) by fitted
value iteration, evaluates it against its oracle, and writes ``{name}.msgpack``
(checkpoint), ``{name}.json`` (header: config + metrics) and ``{name}_training.png`` (loss
and Bellman residual). Appendix A's experiment is `prioqp_jax.paper.double_integrator`.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from prioqp_jax.learning.checkpoint import save_checkpoint
from prioqp_jax.learning.fvi import FVIResult, train
from prioqp_jax.limits import BASE_BYTES, check_memory, check_seed
from prioqp_jax.outputs import output_set
from prioqp_jax.paper.learning_problems import (
    TASK_NAMES,
    LearningSetup,
    go_to_goal_exact_value,
    setup_for,
)
from prioqp_jax.paper.lqr import double_integrator_lqr

Array = jnp.ndarray


def float_dtype():
    """float64 when JAX runs with x64 enabled (the CLI does), else float32."""
    return jnp.float64 if jax.config.jax_enable_x64 else jnp.float32


# --------------------------------------------------------------------------- evaluation


def evaluate_double_integrator(net, params, box: float = 2.0, ball: float = 0.1, num=81):
    """Learned J vs x'Px on a grid of [-box, box]^2 minus the ball ||x|| < ball.

    Returns {"median_rel_error", "max_rel_error", "min_grad_cosine", "median_grad_cosine"}.
    """
    P = double_integrator_lqr().P
    g = np.linspace(-box, box, num)
    X = np.stack(np.meshgrid(g, g), -1).reshape(-1, 2)
    X = X[np.linalg.norm(X, axis=1) >= ball]
    Xj = jnp.asarray(X, float_dtype())
    J = np.asarray(jax.vmap(lambda x: net(params, x))(Xj), float)
    G = np.asarray(jax.vmap(jax.grad(lambda x: net(params, x)))(Xj), float)
    Jt = np.einsum("bi,ij,bj->b", X, P, X)
    Gt = 2 * X @ P
    rel = np.abs(J - Jt) / Jt
    cos = np.sum(G * Gt, 1) / (np.linalg.norm(G, axis=1) * np.linalg.norm(Gt, axis=1))
    return {
        "median_rel_error": float(np.median(rel)),
        "max_rel_error": float(np.max(rel)),
        "min_grad_cosine": float(np.min(cos)),
        "median_grad_cosine": float(np.median(cos)),
        "region": f"[-{box}, {box}]^2 minus ||x|| < {ball}, {num}x{num} grid",
    }


def evaluate_go_to_goal(net, params, cost: dict, radius: float = 8.0, num=4000, seed=1):
    """Learned J vs the exact eikonal value on offsets 0.05 <= ||e|| <= radius."""
    rng = np.random.default_rng(seed)
    r = np.linspace(0.05, radius, num)
    th = rng.uniform(0, 2 * np.pi, num)
    E = np.stack([r * np.cos(th), r * np.sin(th)], -1)
    Ej = jnp.asarray(E, float_dtype())
    J = np.asarray(jax.vmap(lambda e: net(params, e))(Ej), float)
    G = np.asarray(jax.vmap(jax.grad(lambda e: net(params, e)))(Ej), float)
    Jt = go_to_goal_exact_value(E, cost["c"], cost["state_weight"])
    rel = np.abs(J - Jt) / Jt
    cos = np.sum(G * E, 1) / (np.linalg.norm(G, axis=1) * r)
    return {
        "median_rel_error": float(np.median(rel)),
        "max_rel_error": float(np.max(rel)),
        "min_grad_cosine": float(np.min(cos)),
        "region": f"0.05 <= ||e|| <= {radius}",
    }


def evaluate_formation(setup: LearningSetup, params, num=64, seed=3, horizon=15.0):
    """CLF check of the learned formation J (for the graph W of `setup.cost`).

    J on rotated/translated/reflected copies of the formation's shape (should be ~0), min
    J on random team states (should be > 0), and the min-norm CLF controller
    u = -sqrt(q) grad J / ||grad J|| (what the CLF-QP does for this task alone), clipped to
    the 0.5 speed limit, from `num` random starts in [-4, 4]^2: fraction whose worst edge
    error is < 0.05 after `horizon` s.
    """
    from prioqp_jax.tasks import worst_edge_error

    dt = 0.01
    fl = float_dtype()
    W = np.asarray(setup.cost["W"], float)
    n = W.shape[0]
    tp = {"net": params, "W": jnp.asarray(W, fl)}
    net, q = setup.net, setup.problem.state_cost

    def J(x):
        return net(tp, x)

    H = np.asarray(setup.problem.sampler.shape, float)
    on = []
    for th, flip, shift in [(0.0, 1, (0, 0)), (0.7, 1, (2.0, -1.0)), (2.0, -1, (-3.0, 2.5))]:
        R = np.array([[np.cos(th), -np.sin(th)], [np.sin(th), np.cos(th)]])
        X = (H * np.array([1, flip])) @ R.T + np.array(shift)
        on.append(float(J(jnp.asarray(X.reshape(-1), fl))))

    def policy(x):
        g = jax.grad(J)(x)
        u = -jnp.sqrt(q(x)) * g / (jnp.linalg.norm(g) + 1e-12)
        return jnp.clip(u, -0.5, 0.5)

    def run(x0):
        def body(x, _):
            return x + dt * policy(x), None

        return jax.lax.scan(body, x0, None, length=int(horizon / dt))[0]

    X0 = jax.random.uniform(jax.random.PRNGKey(seed), (num, 2 * n), fl, -4.0, 4.0)
    XT = np.asarray(jax.jit(jax.vmap(run))(X0))
    err = worst_edge_error(XT.reshape(-1, n, 2), W)
    J0 = np.asarray(jax.vmap(J)(X0))
    return {
        "J_on_formation": on,
        "min_J_random_states": float(J0.min()),
        "converged_fraction": float(np.mean(err < 0.05)),
        "median_final_worst_edge_error": float(np.median(err)),
        "region": f"{num} uniform starts in [-4, 4]^2, min-norm CLF controller, {horizon} s",
    }


def evaluate(setup: LearningSetup, params) -> dict:
    """Oracle comparison of a trained task (see the evaluate_* functions)."""
    if setup.name == "double-integrator":
        return evaluate_double_integrator(setup.net, params, box=setup.cost["box"])
    if setup.name == "go-to-goal":
        return evaluate_go_to_goal(setup.net, params, setup.cost)
    return evaluate_formation(setup, params)


# --------------------------------------------------------------------------- training


def plot_training(history: dict, path, title: str):
    """Loss and Bellman residual per iteration (log scale), saved as PNG."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    it = np.arange(1, len(history["loss"]) + 1)
    fig, ax = plt.subplots(figsize=(6, 3.5))
    ax.semilogy(it, history["loss"], label="fit loss (relative MSE)")
    ax.semilogy(it, history["residual"], label="median relative Bellman residual")
    ax.set_xlabel("iteration (epoch)")
    ax.set_title(title)
    ax.grid(True, which="both", alpha=0.3)
    ax.legend()
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def configure(name: str, seed: int | None = None, iterations: int | None = None,
              setup: LearningSetup | None = None, **fvi_kw):
    """The default LearningSetup of `name` (or `setup`, e.g. `formation_setup(W=...)` for
    another graph) with seed/iterations/FVI fields overridden."""
    if name not in TASK_NAMES:
        raise ValueError(f"unknown task {name!r}; expected one of {TASK_NAMES}")
    su = setup_for(name) if setup is None else setup
    kw = dict(fvi_kw)
    if seed is not None:
        kw["seed"] = check_seed(seed)
    if iterations is not None:
        if int(iterations) < 1:
            raise ValueError(f"--epochs must be >= 1, got {iterations}")
        kw["iterations"] = int(iterations)
    return dataclasses.replace(su, fvi=dataclasses.replace(su.fvi, **kw)) if kw else su


def training_memory_bytes(su: LearningSetup) -> int:
    """Estimated peak memory of training `su` (bytes), from its sizes alone.

    8 KiB per state of the FVI batch (XLA's memory analysis of one iteration: 0.5, 1.1 and
    3.8 KiB per state for the double integrator, go-to-goal and the formation at batch
    8,192), 1 KiB per iteration (the history and its JSON), plus the runtime.
    """
    return BASE_BYTES + 8192 * int(su.fvi.batch_size) + 1024 * int(su.fvi.iterations)


def check_training_memory(su: LearningSetup, what: str | None = None) -> None:
    """ValueError (with the estimate) if training `su` cannot fit in this machine's memory."""
    what = what or f"batch_size={su.fvi.batch_size} with iterations={su.fvi.iterations}"
    check_memory(training_memory_bytes(su), what)


def train_setup(su: LearningSetup, progress=True, snapshot_at=()) -> FVIResult:
    """Train `su` with its own seed."""
    return train(
        su.net,
        su.problem,
        su.fvi,
        key=jax.random.PRNGKey(su.fvi.seed),
        snapshot_at=snapshot_at,
        progress=progress,
        desc=su.name,
    )


def input_dim(su: LearningSetup) -> int:
    """The length of the network's input (its features) for ``su``'s problem."""
    x = su.problem.sampler(jax.random.PRNGKey(0), 1)[0]
    return int(su.net.features(su.problem.task_params, x).shape[-1])


def train_task(
    name: str,
    out_dir,
    seed: int | None = None,
    iterations: int | None = None,
    progress: bool = True,
    outputs=None,
    setup: LearningSetup | None = None,
    **fvi_kw,
) -> dict:
    """Train one paper task, evaluate it, and write checkpoint + header JSON + plot.

    The three files are written all or nothing (`prioqp_jax.outputs`); pass `outputs` (an
    `OutputSet`) to make them part of a larger result set that its owner commits. `setup`
    replaces the task's default problem (e.g. a formation for another graph).

    Returns:
        summary dict: task, files, wall_time_s, final_bellman_residual, evaluation.
    """
    su = configure(name, seed, iterations, setup=setup, **fvi_kw)
    check_training_memory(su)
    out = Path(out_dir)
    res = train_setup(su, progress=progress)
    evaluation = evaluate(su, res.params)
    metrics = {
        "wall_time_s": res.wall_time,
        "final_bellman_residual": res.final_residual,
        "final_loss": res.history["loss"][-1],
        "evaluation": evaluation,
        "history": {k: v for k, v in res.history.items()},
    }
    with output_set(outputs) as outs:
        ckpt = save_checkpoint(
            out / f"{name}.msgpack",
            su.net,
            res.params,
            task=name,
            input_dim=input_dim(su),
            fvi=su.fvi.to_dict(),
            cost=su.cost,
            metrics=metrics,
            outputs=outs,
        )
        plot_training(res.history, outs.path(out / f"{name}_training.png"), f"FVI: {name}")
    return {
        "task": name,
        "checkpoint": str(ckpt),
        "wall_time_s": res.wall_time,
        "final_bellman_residual": res.final_residual,
        "evaluation": evaluation,
    }
