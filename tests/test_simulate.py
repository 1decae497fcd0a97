"""The closed loop: scan rollouts, vmapped teams, and no recompilation on data changes."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from compiles import compiles

from prioqp_jax.controller import ControllerConfig, control_cold_start, prioritized_control
from prioqp_jax.dynamics import single_integrator_team
from prioqp_jax.priority import make_schedule
from prioqp_jax.simulate import (
    Scenario,
    SimConfig,
    StepRecord,
    batched_leaves,
    recorded_rollout,
    share_common_leaves,
    simulate,
    simulate_batch,
    stack_scenarios,
    team_view,
)
from prioqp_jax.tasks import formation_task, go_to_goal_task, hexagon_weights

STACKS = [(0.0, [[1, 2, 3], [0]]), (0.05, [[0], [1, 2, 3]]), (0.1, [[0], [1], [2, 3]])]


def scenario(seed=0, goals=None, stacks=STACKS, kappa=10.0):
    rng = np.random.default_rng(seed)
    goals = rng.uniform(-2, 2, (3, 2)) if goals is None else goals
    tasks = (formation_task(hexagon_weights()),) + tuple(
        go_to_goal_task(j, jnp.asarray(goals[j]), 6) for j in range(3)
    )
    return Scenario(
        x0=jnp.asarray(rng.uniform(-2, 2, 12)),
        tasks=tasks,
        schedule=make_schedule(stacks, 4, 1e-3, num_rows=3, dtype=jnp.float64),
        kappa=jnp.asarray(kappa),
    )


CONFIG = SimConfig(
    controller=ControllerConfig(single_integrator_team(6), speed_limit=0.5, rate_limit=0.5),
    dt=0.01,
    num_steps=15,
    record_every=5,
)


def python_loop(sc, config):
    """The same closed loop written as a plain Python loop over steps (the first step
    warm-started from an exact cold start, so that every step runs one compiled program)."""
    control = jax.jit(prioritized_control, static_argnums=0)
    x = sc.x0
    K, mask = sc.schedule.at(jnp.asarray(0.0))
    qp = control_cold_start(config.controller, x, sc.tasks, K, sc.kappa, mask)
    xs = [x]
    for k in range(config.num_steps):
        K, mask = sc.schedule.at(jnp.asarray(k * config.dt))
        out = control(config.controller, x, sc.tasks, K, sc.kappa, mask, qp)
        qp = out.qp
        x = x + config.dt * out.u
        xs.append(x)
    return np.stack(xs)


@pytest.mark.slow
def test_scan_matches_a_python_loop_and_records_frames():
    sc = scenario()
    traj = simulate(sc, CONFIG)
    ref = python_loop(sc, CONFIG)
    assert traj.x.shape == (4, 12) and traj.values.shape == (4, 4)
    np.testing.assert_allclose(traj.t, [0.0, 0.05, 0.1, 0.15], atol=1e-12)
    np.testing.assert_allclose(traj.x, ref[::5], atol=1e-8)
    assert int(traj.failed_steps) == 0
    np.testing.assert_allclose(traj.values[0], [t.value(sc.x0) for t in sc.tasks], rtol=1e-10)


@pytest.mark.slow
def test_vmap_over_teams_matches_single_rollouts_and_does_not_recompile():
    scs = [scenario(seed=s, kappa=k) for s, k in [(1, 1.0), (2, 10.0), (3, 100.0)]]
    batch = simulate_batch(stack_scenarios(scs), CONFIG)
    compiled = compiles("_simulate_batch_jit")  # other tests may have compiled others
    assert batch.x.shape == (3, 4, 12)
    for b, sc in enumerate(scs):
        single = simulate(sc, CONFIG)
        np.testing.assert_allclose(batch.x[b], single.x, atol=1e-8)
    swapped = [(0.0, [[0], [1, 2, 3]]), (0.02, [[2], [0, 1, 3]]), (0.07, [[1, 2, 3], [0]])]
    other = [scenario(seed=s, stacks=swapped) for s in (4, 5, 6)]
    simulate_batch(stack_scenarios(other), CONFIG)
    assert compiles("_simulate_batch_jit") == compiled


def test_switching_the_stack_or_moving_a_goal_does_not_recompile():
    config = dataclasses.replace(CONFIG, num_steps=10, record_every=10)
    before = compiles("rollout")
    a = simulate(scenario(0), config)
    b = simulate(scenario(0, goals=np.array([[3.0, 3.0], [-3.0, 3.0], [0.0, -3.0]])), config)
    swapped = [(0.0, [[0], [1], [2, 3]]), (0.02, [[2], [0, 1, 3]]), (0.04, [[3], [2]])]
    c = simulate(scenario(0, stacks=swapped), config)
    assert compiles("rollout") == before + 1
    assert not np.allclose(a.x, b.x) and not np.allclose(a.x, c.x)


def test_bad_scenarios_raise_before_tracing():
    sc = scenario()
    before = compiles("rollout")
    with pytest.raises(ValueError, match="x0"):
        simulate(sc.replace(x0=jnp.zeros(10)), CONFIG)
    with pytest.raises(ValueError, match="kappa"):
        simulate(sc.replace(kappa=jnp.asarray(-1.0)), CONFIG)
    with pytest.raises(ValueError, match="schedule"):
        simulate(sc.replace(tasks=sc.tasks[:3]), CONFIG)
    with pytest.raises(ValueError, match="x0"):
        simulate(sc.replace(x0=jnp.full(12, jnp.nan)), CONFIG)
    with pytest.raises(ValueError, match=r"\(B, n\)"):
        simulate_batch(sc, CONFIG)
    with pytest.raises(ValueError, match="record_every"):
        SimConfig(controller=CONFIG.controller, dt=0.01, num_steps=10, record_every=3)
    assert compiles("rollout") == before


@pytest.mark.slow
def test_shared_leaves_give_the_broadcast_batch_result():
    """Team-invariant leaves (here the formation's W and the stack schedule) stored once:
    same trajectories as the fully batched batch, and the in_axes tree says which."""
    scs = [scenario(seed=s, kappa=k) for s, k in [(1, 1.0), (2, 10.0), (3, 100.0)]]
    full = stack_scenarios(scs)
    shared, in_axes = share_common_leaves(full)
    flags = batched_leaves(shared, in_axes)
    assert in_axes.x0 == 0 and in_axes.kappa == 0  # they differ between teams
    assert in_axes.tasks[0].params["W"] is None  # one formation for everyone
    assert not all(flags) and any(flags)
    assert jnp.shape(shared.tasks[0].params["W"]) == (6, 6)
    a = simulate_batch(full, CONFIG)
    b = simulate_batch(shared, CONFIG, in_axes=in_axes)
    np.testing.assert_allclose(b.x, a.x, atol=1e-12)
    np.testing.assert_allclose(b.values, a.values, atol=1e-10)
    assert team_view(shared, in_axes).x0.shape == (12,)
    with pytest.raises(ValueError, match="in_axes"):
        simulate_batch(shared, CONFIG, in_axes=(0, None))
    with pytest.raises(ValueError, match="batch axis"):
        simulate_batch(shared, CONFIG)  # shared leaves but no in_axes
    # values are checked on every team, not only on the first
    with pytest.raises(ValueError, match="kappa"):
        simulate_batch(full.replace(kappa=full.kappa.at[2].set(-1.0)), CONFIG)
    with pytest.raises(ValueError, match="x0"):
        simulate_batch(shared.replace(x0=shared.x0.at[1, 0].set(jnp.nan)), CONFIG,
                       in_axes=in_axes)
    with pytest.raises(ValueError, match="concrete"):
        jax.jit(lambda s: share_common_leaves(s)[0])(full)


@pytest.mark.parametrize("change, match", [
    (lambda sc: sc.replace(x0=jnp.arange(12)), "scenario.x0 must be a floating-point state"),
    (lambda sc: sc.replace(tasks=(formation_task(np.ones((5, 5)) - np.eye(5)),)
                           + sc.tasks[1:]), r"tasks\[0\] \('formation'\) cannot be evaluated"),
    (lambda sc: sc.replace(tasks=sc.tasks[:3] + (go_to_goal_task(6, [0.0, 0.0], 8),)),
     r"tasks\[3\] \('goal7'\) cannot be evaluated"),
    (lambda sc: sc.replace(schedule=sc.schedule.replace(task_mask=jnp.ones((3, 5)))),
     r"scenario.schedule.task_mask must have shape \(3, 4\)"),
])
def test_integer_states_and_tasks_for_another_team_raise_before_tracing(change, match):
    """Before: a TypeError from jax.grad (integer x0) or from broadcasting inside the trace."""
    sc = scenario()
    before = compiles("rollout")
    with pytest.raises(ValueError, match=match):
        simulate(change(sc), CONFIG)
    assert compiles("rollout") == before


def test_recorded_rollout_frames_and_counts():
    """The recording contract on a step with known records (no QP): a frame every E steps
    and one at the end, the last frame from the control at the final state (step N, whose
    own step is not counted), each status the worst of its block."""
    N, E = 12, 4
    config = dataclasses.replace(CONFIG, num_steps=N, record_every=E)

    def step(carry, k):
        x, calls = carry
        kf = k.astype(jnp.float64)
        rec = StepRecord(u=jnp.full((2,), kf), delta=jnp.full((1,), -kf), values=kf[None],
                         status=(k % 3).astype(jnp.int32), iterations=k.astype(jnp.int32),
                         bad=(k == 2) | (k == N))
        return (x + 1.0, calls + 1), rec

    traj = jax.jit(lambda c: recorded_rollout(step, c, config))(
        (jnp.zeros((1,)), jnp.zeros((), jnp.int32)))
    frames = np.arange(0, N + 1, E)  # steps 0, 4, 8, 12
    np.testing.assert_array_equal(traj.x[:, 0], frames)
    np.testing.assert_array_equal(traj.u[:, 0], frames)
    np.testing.assert_array_equal(traj.delta[:, 0], -frames)
    np.testing.assert_array_equal(traj.values[:, 0], frames)
    np.testing.assert_allclose(traj.t, frames * CONFIG.dt, rtol=1e-15)
    # worst status of steps 0-3, 4-7, 8-11 (k % 3 reaches 2 in each), then step 12's own
    np.testing.assert_array_equal(traj.status, [2, 2, 2, N % 3])
    assert int(traj.failed_steps) == 1  # step 2; step N is the final control only
    assert int(traj.max_iterations) == N - 1
