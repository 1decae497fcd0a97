"""Training runs and the Appendix A experiment (Fig. 3), as library functions.

* `train_task(name, out_dir)` trains one of the paper's tasks by fitted value iteration,
  evaluates it against its oracle, and writes ``{name}.msgpack`` (checkpoint), ``{name}.json``
  (header: config + metrics) and ``{name}_training.png`` (loss and Bellman residual).
* `run_double_integrator(out_dir)` is Appendix A: LQR, the min-norm CLF controller with
  V = x'Px (Riccati) and with V = the learned J, and the greedy ("RL") policy of J at
  increasing training epochs; writes ``double_integrator.json`` and ``double_integrator.png``.

The min-norm controller (paper eq. (minnorm)) has one constraint, so it is closed form:

    u = -max(0, L_f0 V + sigma) (L_f1 V)' / ||L_f1 V||^2,
    sigma = sqrt((L_f0 V)^2 + q ||L_f1 V||^2)

(0 where L_f1 V = 0); with V = J* this is exactly the LQR input (the HJB equation makes
sigma = ||L_f1 J||^2 / 2 - L_f0 J).
"""

from __future__ import annotations

import dataclasses
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from prioqp_jax.learning.checkpoint import save_checkpoint
from prioqp_jax.learning.fvi import FVIResult, greedy_input, train
from prioqp_jax.learning.problems import (
    TASK_NAMES,
    LearningSetup,
    go_to_goal_exact_value,
    hexagon_shape,
    setup_for,
)
from prioqp_jax.limits import BASE_BYTES, check_memory, check_seed
from prioqp_jax.lqr import double_integrator_lqr
from prioqp_jax.outputs import output_set

Array = jnp.ndarray


def _float():
    return jnp.float64 if jax.config.jax_enable_x64 else jnp.float32


# --------------------------------------------------------------------------- controllers


def min_norm_input(value_fn, state_cost_fn, dynamics, x: Array) -> Array:
    """Pointwise min-norm CLF input for V = value_fn(x) (closed form of the 1-row QP). (m,)."""
    grad = jax.grad(value_fn)(x)
    a = grad @ dynamics.drift(x)
    b = grad @ dynamics.input_matrix(x)
    bb = b @ b
    sigma = jnp.sqrt(a * a + state_cost_fn(x) * bb)
    safe = jnp.where(bb > 0, bb, 1.0)
    return jnp.where(bb > 0, -jnp.maximum(0.0, a + sigma) / safe, 0.0) * b


def rollout(policy, dynamics, x0: Array, dt: float, num_steps: int):
    """RK4 closed loop x' = f0 + f1 policy(x); returns (x (T+1, n), u (T+1, m))."""

    def f(x):
        return dynamics.velocity(x, policy(x))

    def body(x, _):
        k1 = f(x)
        k2 = f(x + 0.5 * dt * k1)
        k3 = f(x + 0.5 * dt * k2)
        k4 = f(x + dt * k3)
        xn = x + dt / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
        return xn, xn

    _, xs = jax.lax.scan(body, x0, None, length=num_steps)
    xs = jnp.concatenate([x0[None], xs], 0)
    return xs, jax.vmap(policy)(xs)


# --------------------------------------------------------------------------- evaluation


def evaluate_double_integrator(net, params, box: float = 2.0, ball: float = 0.1, num=81):
    """Learned J vs x'Px on a grid of [-box, box]^2 minus the ball ||x|| < ball.

    Returns {"median_rel_error", "max_rel_error", "min_grad_cosine", "median_grad_cosine"}.
    """
    P = double_integrator_lqr().P
    g = np.linspace(-box, box, num)
    X = np.stack(np.meshgrid(g, g), -1).reshape(-1, 2)
    X = X[np.linalg.norm(X, axis=1) >= ball]
    Xj = jnp.asarray(X, _float())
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
    Ej = jnp.asarray(E, _float())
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
    """CLF check of the learned formation J.

    J on rotated/translated/reflected hexagons (should be ~0), min J on random team states
    (should be > 0), and the min-norm CLF controller u = -sqrt(q) grad J / ||grad J||
    (what the CLF-QP does for this task alone), clipped to the 0.5 speed limit, from `num`
    random starts in [-4, 4]^2: fraction whose worst edge error is < 0.05 after `horizon` s.
    """
    from prioqp_jax.tasks import hexagon_weights, worst_edge_error

    dt = 0.01
    fl = _float()
    tp = {"net": params, "W": jnp.asarray(hexagon_weights(), fl)}
    net, q = setup.net, setup.problem.state_cost

    def J(x):
        return net(tp, x)

    H = hexagon_shape()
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

    X0 = jax.random.uniform(jax.random.PRNGKey(seed), (num, 12), fl, -4.0, 4.0)
    XT = np.asarray(jax.jit(jax.vmap(run))(X0))
    err = worst_edge_error(XT.reshape(-1, 6, 2), hexagon_weights())
    J0 = np.asarray(jax.vmap(J)(X0))
    return {
        "J_on_hexagons": on,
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


def configure(name: str, seed: int | None = None, iterations: int | None = None, **fvi_kw):
    """The default LearningSetup of `name` with seed/iterations/FVI fields overridden."""
    if name not in TASK_NAMES:
        raise ValueError(f"unknown task {name!r}; expected one of {TASK_NAMES}")
    su = setup_for(name)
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
    **fvi_kw,
) -> dict:
    """Train one paper task, evaluate it, and write checkpoint + header JSON + plot.

    The three files are written all or nothing (`prioqp_jax.outputs`); pass `outputs` (an
    `OutputSet`) to make them part of a larger result set that its owner commits.

    Returns:
        summary dict: task, files, wall_time_s, final_bellman_residual, evaluation.
    """
    su = configure(name, seed, iterations, **fvi_kw)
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


# --------------------------------------------------------------------------- Appendix A


DI_X0 = (1.0, 1.0)
DI_EPOCHS = (1, 4, 10, 40)


def _finite_list(a) -> list:
    a = np.asarray(a, float)
    return np.where(np.isfinite(a), a, np.nan).tolist()


def run_double_integrator(
    out_dir,
    seed: int = 0,
    iterations: int | None = None,
    record_epochs=DI_EPOCHS,
    x0=DI_X0,
    duration: float = 10.0,
    dt: float = 0.01,
    progress: bool = True,
    plot: bool = True,
    outputs=None,
    **fvi_kw,
) -> dict:
    """Appendix A (Fig. 3): LQR vs min-norm (V = x'Px, V = learned J) vs the greedy policy.

    Trains the double-integrator value by FVI (keeping the parameters after each epoch in
    `record_epochs`; `fvi_kw` override FVIConfig fields), simulates every controller
    from x0 with RK4 (step dt), and writes
    ``double_integrator.json`` (keys t, lqr, min_norm_exact, min_norm_learned, rl_policy,
    metrics, ...), ``double_integrator.png`` and ``double_integrator_training.png`` to
    out_dir, all or nothing (`prioqp_jax.outputs`; pass `outputs`, an `OutputSet`, to add
    them to a larger result set that its owner commits).

    Returns:
        the JSON dict.
    """
    fl = _float()
    su = configure("double-integrator", seed, iterations, **fvi_kw)
    check_training_memory(su)
    epochs = sorted({int(e) for e in record_epochs if 1 <= int(e) <= su.fvi.iterations})
    if su.fvi.iterations not in epochs:
        epochs.append(su.fvi.iterations)
    res = train_setup(su, progress=progress, snapshot_at=tuple(epochs))
    sys_, net, prob = su.problem.dynamics, su.net, su.problem
    lqr = double_integrator_lqr()
    P, K = jnp.asarray(lqr.P, fl), jnp.asarray(lqr.K, fl)
    x0 = jnp.asarray(x0, fl)
    steps = int(round(duration / dt))

    def q(x):
        return x @ x

    def cast(p):
        return jax.tree_util.tree_map(lambda a: jnp.asarray(a, fl), p)

    learned = cast(res.params)
    controllers = {
        "lqr": lambda x: -K @ x,
        "min_norm_exact": lambda x: min_norm_input(lambda y: y @ P @ y, q, sys_, x),
        "min_norm_learned": lambda x: min_norm_input(lambda y: net(learned, y), q, sys_, x),
    }
    sim = {}
    for k, pol in controllers.items():
        xs, us = jax.jit(lambda x, pol=pol: rollout(pol, sys_, x, dt, steps))(x0)
        sim[k] = (np.asarray(xs, float), np.asarray(us, float))
    u_lqr = sim["lqr"][1]
    scale = float(np.max(np.abs(u_lqr)))

    def u_err(us):
        return float(np.max(np.abs(us - u_lqr)) / scale)

    # One compiled rollout for every snapshot: the parameters are a traced argument.
    greedy_rollout = jax.jit(
        lambda pe, x: rollout(lambda y: greedy_input(net, pe, prob, y), sys_, x, dt, steps)
    )
    rl = []
    for e in epochs:
        xs, us = greedy_rollout(cast(res.snapshots[e]), x0)
        xs, us = np.asarray(xs, float), np.asarray(us, float)
        rl.append(
            {
                "epochs": e,
                "x": _finite_list(xs),
                "u": _finite_list(us[:, 0]),
                "u_error_rel": u_err(us) if np.all(np.isfinite(us)) else None,
            }
        )
    t = np.arange(steps + 1) * dt
    exact_abs = float(np.max(np.abs(sim["min_norm_exact"][1] - u_lqr)))
    result = {
        "t": t.tolist(),
        "x0": np.asarray(x0, float).tolist(),
        "lqr": {"x": sim["lqr"][0].tolist(), "u": u_lqr[:, 0].tolist()},
        "min_norm_exact": {
            "x": sim["min_norm_exact"][0].tolist(),
            "u": sim["min_norm_exact"][1][:, 0].tolist(),
        },
        "min_norm_learned": {
            "x": sim["min_norm_learned"][0].tolist(),
            "u": sim["min_norm_learned"][1][:, 0].tolist(),
        },
        "rl_policy": rl,
        "riccati_P": lqr.P.tolist(),
        "metrics": {
            "min_norm_exact_u_error_abs": exact_abs,
            "min_norm_exact_u_error_rel": u_err(sim["min_norm_exact"][1]),
            "min_norm_learned_u_error_rel": u_err(sim["min_norm_learned"][1]),
            "rl_policy_u_error_rel": {str(r["epochs"]): r["u_error_rel"] for r in rl},
            "value_fit": evaluate_double_integrator(net, learned, box=su.cost["box"]),
            "final_bellman_residual": res.final_residual,
            "training_wall_time_s": res.wall_time,
            "dtype": str(np.dtype(fl)),
            "error_definition": "max_t |u(t) - u_LQR(t)| / max_t |u_LQR(t)|",
        },
        "fvi": su.fvi.to_dict(),
    }
    out = Path(out_dir)
    with output_set(outputs) as outs:
        outs.write_json(out / "double_integrator.json", result)
        if plot:
            plot_double_integrator(result, outs.path(out / "double_integrator.png"))
            plot_training(res.history, outs.path(out / "double_integrator_training.png"),
                          "FVI: double integrator")
    return result


def plot_double_integrator(result: dict, path):
    """Fig. 3: x1, x2 and u over time for LQR, min-norm (exact, learned), RL policy."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    t = np.asarray(result["t"])
    fig, axes = plt.subplots(1, 3, figsize=(13, 3.8), sharex=True)
    cmap = plt.get_cmap("Greens")
    n = len(result["rl_policy"])
    for k, r in enumerate(result["rl_policy"]):
        x, u = np.asarray(r["x"], float), np.asarray(r["u"], float)
        c = cmap(0.3 + 0.6 * (k + 1) / n)
        for i in range(2):
            axes[i].plot(t, x[:, i], color=c, lw=1)
        axes[2].plot(t, u, color=c, lw=1, label=f"RL policy, {r['epochs']} epochs")
    styles = [
        ("lqr", "optimal (LQR)", dict(color="k", lw=2.5)),
        ("min_norm_exact", "min-norm, V = x'Px", dict(color="tab:blue", lw=1.5, ls="--")),
        ("min_norm_learned", "min-norm, V = learned J", dict(color="tab:red", lw=1.5, ls=":")),
    ]
    for key, label, st in styles:
        x, u = np.asarray(result[key]["x"]), np.asarray(result[key]["u"])
        axes[0].plot(t, x[:, 0], **st)
        axes[1].plot(t, x[:, 1], **st)
        axes[2].plot(t, u, label=label, **st)
    for ax, lab in zip(axes, ("$x_1$", "$x_2$", "$u$"), strict=True):
        ax.set_xlabel("t [s]")
        ax.set_ylabel(lab)
        ax.grid(alpha=0.3)
    finite = np.concatenate([np.asarray(result["lqr"]["u"])])
    axes[2].set_ylim(1.5 * finite.min() - 0.1, 1.5 * max(finite.max(), 0) + 0.1)
    axes[2].legend(fontsize=7)
    fig.suptitle("Double integrator: optimal vs min-norm CLF vs RL policy (Appendix A)")
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
