"""Teams sharded over two (forced) CPU devices give the single-device result.

The device count must be set before jax is imported, and conftest has already imported
jax in this process, so the check runs in a subprocess with
XLA_FLAGS=--xla_force_host_platform_device_count=2.
"""

import json
import os
import subprocess
import sys
import textwrap

import jax
import numpy as np
import pytest

from prioqp_jax.distributed import pad_to_multiple

SCRIPT = textwrap.dedent(
    """
    import json
    import jax
    jax.config.update("jax_enable_x64", True)
    import numpy as np
    from prioqp_jax.distributed import simulate_sharded
    from prioqp_jax.paper.montecarlo import (MonteCarloSettings, build_scenarios,
                                       build_shared_scenarios, draw_teams)

    assert len(jax.devices()) == 2, jax.devices()
    s = MonteCarloSettings(teams=5, value_functions="analytic", dt=0.05, num_steps=20)
    draw = draw_teams(s, jax.random.PRNGKey(1))
    scen = build_scenarios(draw, s, np.arange(5))   # odd batch: exercises the padding
    two = simulate_sharded(scen, s.sim_config())
    one = simulate_sharded(scen, s.sim_config(), devices=jax.devices()[:1])
    # networks stored once (replicated), the rest split: same teams, rounding apart
    shared, in_axes = build_shared_scenarios(draw, s, np.arange(5))
    two_shared = simulate_sharded(shared, s.sim_config(), in_axes=in_axes)
    print(json.dumps({
        "devices_two": len(two.x.sharding.device_set),
        "devices_one": len(one.x.sharding.device_set),
        "shape": list(two.x.shape),
        "max_abs_diff": float(np.max(np.abs(np.asarray(two.x) - np.asarray(one.x)))),
        "max_abs_diff_values": float(np.max(np.abs(np.asarray(two.values)
                                                   - np.asarray(one.values)))),
        "max_abs_diff_shared": float(np.max(np.abs(np.asarray(two_shared.x)
                                                   - np.asarray(one.x)))),
        "failed": int(np.asarray(two.failed_steps).sum()),
        "moved": float(np.max(np.abs(np.asarray(two.x[:, -1]) - np.asarray(two.x[:, 0])))),
    }))
    """
)


@pytest.mark.slow
def test_sharded_equals_single_device():
    env = dict(os.environ, JAX_PLATFORMS="cpu",
               XLA_FLAGS=os.environ.get("XLA_FLAGS", "")
               + " --xla_force_host_platform_device_count=2")
    out = subprocess.run([sys.executable, "-c", SCRIPT], env=env, capture_output=True,
                         text=True, timeout=300)
    assert out.returncode == 0, out.stderr[-2000:]
    r = json.loads(out.stdout.strip().splitlines()[-1])
    assert r["devices_two"] == 2 and r["devices_one"] == 1
    assert r["shape"] == [5, 2, 12]
    assert r["failed"] == 0
    assert r["moved"] > 0.1  # the teams really moved, so agreement is not trivial
    assert r["max_abs_diff"] <= 1e-12 and r["max_abs_diff_values"] <= 1e-10
    assert r["max_abs_diff_shared"] <= 1e-10


def test_pad_to_multiple():
    tree = {"a": np.arange(5.0), "b": np.ones((5, 2))}
    padded, B = pad_to_multiple(tree, 4)
    assert B == 5 and padded["a"].shape == (8,) and padded["b"].shape == (8, 2)
    np.testing.assert_array_equal(np.asarray(padded["a"]), [0, 1, 2, 3, 4, 0, 0, 0])
    same, B = pad_to_multiple(tree, 5)
    assert B == 5 and same["a"].shape == (5,)


LAPACK_SCRIPT = textwrap.dedent(
    """
    import jax
    import jax.numpy as jnp
    from prioqp_jax.qp.linalg import cho_solve, cholesky

    M = jnp.eye(64)
    print(jax.device_count(), jax.jit(lambda M: cho_solve(cholesky(M), M[0]))
          .lower(M).as_text().count("lapack_"))
    """
)


@pytest.mark.parametrize("devices", [1, 2])
def test_several_cpu_devices_use_no_lapack_kernels(devices):
    """Two CPU devices' programs in batched LAPACK calls at once can deadlock in XLA's CPU
    runtime (the closed-loop benchmark's 6 robots and 16 tasks on 2 forced host devices
    hung in its first rollout): with several CPU devices the face factorizations are the
    loops at every size, with one device LAPACK's from 24 and 48 rows."""
    env = dict(os.environ, JAX_PLATFORMS="cpu",
               XLA_FLAGS=os.environ.get("XLA_FLAGS", "")
               + f" --xla_force_host_platform_device_count={devices}")
    out = subprocess.run([sys.executable, "-c", LAPACK_SCRIPT], env=env, capture_output=True,
                         text=True, timeout=120)
    assert out.returncode == 0, out.stderr[-2000:]
    count, lapack_calls = map(int, out.stdout.split())
    assert count == devices
    assert (lapack_calls > 0) == (devices == 1)


def _free_port() -> int:
    import socket

    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.mark.slow
def test_two_processes_return_what_one_process_returns(tmp_path):
    """`prioqp montecarlo` as two processes on this machine (jax.distributed with a local
    coordinator, the teams sharded over both processes' devices, results gathered through
    CPU collectives): team by team the same study as one process."""
    from prioqp_jax.paper.montecarlo import MonteCarloSettings, run_montecarlo

    base = [sys.executable, "-m", "prioqp_jax.cli", "montecarlo", "--teams", "6", "--steps",
            "10", "--dt", "0.05", "--value-functions", "analytic", "--chunk", "6",
            "--no-progress"]
    # one device per process (the console script would give each process one per core),
    # compiled as this process compiles
    env = dict(os.environ)
    env["XLA_FLAGS"] = (env.get("XLA_FLAGS", "")
                        + " --xla_force_host_platform_device_count=1").strip()
    port = _free_port()
    procs = [subprocess.Popen(
        base + ["--out", str(tmp_path / f"p{i}"), "--coordinator", f"127.0.0.1:{port}",
                "--num-processes", "2", "--process-id", str(i)],
        env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        for i in range(2)]
    outs = [p.communicate(timeout=600) for p in procs]
    for p, (_, err) in zip(procs, outs, strict=True):
        assert p.returncode == 0, err
    assert not (tmp_path / "p1").exists() or not any((tmp_path / "p1").iterdir())
    # the same study in this one process (on one device), as the command would run it
    a = run_montecarlo(MonteCarloSettings(teams=6, num_steps=10, dt=0.05, chunk=6,
                                          value_functions="analytic"), progress=False,
                       devices=jax.devices()[:1])
    b = json.loads((tmp_path / "p0" / "montecarlo.json").read_text())
    assert a["settings"]["num_processes"] == 1 and b["settings"]["num_processes"] == 2
    assert b["settings"]["num_devices"] == 2
    for key in ("initial_KJ_norm", "final_KJ_norm", "KJ_ratio", "top_level_error"):
        np.testing.assert_allclose(b[key], a[key], rtol=1e-12, atol=1e-14, err_msg=key)
    assert a["failed_steps"] == b["failed_steps"] == 0
