"""Appendix A experiment and the CLI subcommands: min-norm vs LQR (Riccati oracle), the
greedy policy approaching LQR with epochs, JSON outputs, argument errors."""

import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from prioqp_jax.cli.parser import build_parser
from prioqp_jax.dynamics import double_integrator
from prioqp_jax.learning import load_checkpoint
from prioqp_jax.learning.learned_tasks import (
    learned_double_integrator_task,
    learned_go_to_goal_task,
)
from prioqp_jax.paper.double_integrator import min_norm_input, run_double_integrator
from prioqp_jax.paper.lqr import double_integrator_lqr


def test_min_norm_with_riccati_value_is_lqr():
    sol = double_integrator_lqr()
    P = jnp.asarray(sol.P)
    sys_ = double_integrator()
    xs = jax.random.uniform(jax.random.PRNGKey(0), (100, 2), minval=-3, maxval=3)
    u = jax.vmap(lambda x: min_norm_input(lambda y: y @ P @ y, lambda y: y @ y, sys_, x))(xs)
    np.testing.assert_allclose(np.asarray(u)[:, 0], -np.asarray(xs) @ sol.K[0], atol=1e-12)


def test_closed_form_matches_solve_qp():
    from prioqp_jax.qp import solve_qp

    task = learned_double_integrator_task()
    sys_ = double_integrator()
    for x in (jnp.array([1.0, -0.5]), jnp.array([-0.3, 1.7])):
        u = min_norm_input(task.value, task.state_cost, sys_, x)
        g = jax.grad(task.value)(x)
        a, b = g @ sys_.drift(x), g @ sys_.input_matrix(x)
        sigma = jnp.sqrt(a**2 + task.state_cost(x) * b @ b)
        sol = solve_qp(jnp.array([2.0]), jnp.zeros(1), b[None, :], jnp.array([-a - sigma]))
        np.testing.assert_allclose(sol.z, u, atol=1e-8)


@pytest.mark.slow
def test_double_integrator_experiment(tmp_path):
    r = run_double_integrator(
        tmp_path,
        iterations=10,
        record_epochs=(1, 4, 10),
        duration=6.0,
        progress=False,
        batch_size=512,
    )
    data = json.loads((tmp_path / "double_integrator.json").read_text())
    assert (tmp_path / "double_integrator.png").is_file()
    for k in ("t", "lqr", "min_norm_exact", "min_norm_learned", "rl_policy"):
        assert k in data
    assert len(data["lqr"]["x"]) == len(data["t"]) == len(data["lqr"]["u"])
    m = r["metrics"]
    assert m["min_norm_exact_u_error_abs"] < 1e-6
    assert m["min_norm_learned_u_error_rel"] < 0.05
    errs = [e["u_error_rel"] for e in data["rl_policy"]]
    assert [e["epochs"] for e in data["rl_policy"]] == [1, 4, 10]
    assert errs[0] > errs[1] > errs[2]


def _parser():
    return build_parser()


@pytest.mark.slow
def test_cli_train_writes_a_loadable_checkpoint(tmp_path, capsys):
    args = _parser().parse_args(
        [
            "train",
            "go-to-goal",
            "--out",
            str(tmp_path),
            "--epochs",
            "3",
            "--batch-size",
            "128",
            "--quiet",
        ]
    )
    assert args.func(args) == 0
    assert "final Bellman residual" in capsys.readouterr().out
    ck = load_checkpoint(tmp_path / "go-to-goal.msgpack", expect_task="go-to-goal")
    assert ck.header["fvi"]["iterations"] == 3
    assert (tmp_path / "go-to-goal_training.png").is_file()
    task = learned_go_to_goal_task(0, jnp.zeros(2), 2, params=ck)
    assert float(task.value(jnp.array([0.0, 0.0, 5.0, 5.0]))) == 0.0


def test_cli_bad_arguments(tmp_path, capsys):
    p = _parser()
    with pytest.raises(SystemExit) as e:
        p.parse_args(["train", "walking", "--out", str(tmp_path)])
    assert e.value.code != 0
    with pytest.raises(SystemExit) as e:
        p.parse_args(["double-integrator", "--out", str(tmp_path), "--epochs", "-3"])
    assert e.value.code != 0
    f = tmp_path / "file"
    f.write_text("x")
    with pytest.raises(SystemExit) as e:
        p.parse_args(["double-integrator", "--out", str(f)])
    assert e.value.code == 2
    assert "not a directory" in capsys.readouterr().err
