"""Appendix A (Fig. 3): LQR, the min-norm CLF controller and the greedy policy of a learned J.

`run_double_integrator(out_dir)` trains the double integrator's value (q = x'x, R = 1) by
fitted value iteration and compares, from x0 = (1, 1): the LQR input, the min-norm CLF
controller with V = x'Px (Riccati) and with V = the learned J, and the greedy ("RL") policy
of J at increasing training epochs; it writes ``double_integrator.json`` and
``double_integrator.png``.

The min-norm controller (paper eq. (minnorm)) has one constraint, so it is closed form:

    u = -max(0, L_f0 V + sigma) (L_f1 V)' / ||L_f1 V||^2,
    sigma = sqrt((L_f0 V)^2 + q ||L_f1 V||^2)

(0 where L_f1 V = 0); with V = J* this is exactly the LQR input (the HJB equation makes
sigma = ||L_f1 J||^2 / 2 - L_f0 J).
"""

from __future__ import annotations

from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from prioqp_jax.learning.fvi import greedy_input
from prioqp_jax.outputs import output_set
from prioqp_jax.paper import training
from prioqp_jax.paper.lqr import double_integrator_lqr

Array = jnp.ndarray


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
    fl = training.float_dtype()
    su = training.configure("double-integrator", seed, iterations, **fvi_kw)
    training.check_training_memory(su)
    epochs = sorted({int(e) for e in record_epochs if 1 <= int(e) <= su.fvi.iterations})
    if su.fvi.iterations not in epochs:
        epochs.append(su.fvi.iterations)
    res = training.train_setup(su, progress=progress, snapshot_at=tuple(epochs))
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
            "value_fit": training.evaluate_double_integrator(net, learned, box=su.cost["box"]),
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
            training.plot_training(res.history,
                                   outs.path(out / "double_integrator_training.png"),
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
