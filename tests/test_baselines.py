"""Baselines: lexicographic cascade and weighted sum against quadprog and hand-derived answers."""

import jax.numpy as jnp
import numpy as np
import pytest
import quadprog
from compiles import compiles
from hand_reference import qp_rows_with_bounds

from prioqp_jax.baselines import (
    BaselineScenario,
    level_matrix,
    lexicographic_control,
    make_level_schedule,
    simulate_baseline,
    weighted_control,
)
from prioqp_jax.controller import ControllerConfig, build_qp, prioritized_control, task_rows
from prioqp_jax.dynamics import single_integrator_team
from prioqp_jax.paper.hexagon import hexagon_tasks
from prioqp_jax.priority import priority_matrix
from prioqp_jax.simulate import SimConfig
from prioqp_jax.tasks import go_to_goal_task

CONFIG = ControllerConfig(single_integrator_team(6), speed_limit=0.5, rate_limit=0.5)
STACKS = [[[1, 2, 3], [0]], [[0], [1, 2, 3]], [[0], [1], [2, 3]]]


def qp_min(P, G, h):
    """min 1/2 z'Pz s.t. Gz <= h with quadprog (dense P)."""
    return quadprog.solve_qp(P, np.zeros(len(P)), -G.T, -h, 0)[0]


def cascade_oracle(config, x, tasks, levels, reg=1e-6, tol=1e-5):
    """The lexicographic definition written again in NumPy and solved by quadprog.

    Level k: min ||delta_k||^2 + reg ||u||^2 over (u, delta_k) s.t. level k's task rows,
    a_i u <= b_i + delta_i^* + tol (1 + |delta_i^*|) for the levels above, and the hard rows;
    last: min ||u||^2 with every level held. Returns (u, delta^*).
    """
    rows = task_rows(config, x, tasks)
    a, b = np.asarray(rows.a), np.asarray(rows.b)
    m = config.dynamics.control_dim
    hard_G = np.concatenate([np.eye(m), -np.eye(m)])
    hard_h = np.full(2 * m, config.speed_limit)
    dstar = {}
    for lv in [list(lv) for lv in levels] + [[]]:
        k = len(lv)
        Gs = [np.concatenate([a[lv], -np.eye(k)], 1),
              np.concatenate([hard_G, np.zeros((2 * m, k))], 1)]
        hs = [b[lv], hard_h]
        for i, d in dstar.items():
            Gs.append(np.concatenate([a[i], np.zeros(k)])[None])
            hs.append([b[i] + d + tol * (1 + abs(d))])
        w = np.concatenate([np.full(m, reg if k else 1.0), np.ones(k)])
        z = qp_min(np.diag(2 * w), np.concatenate(Gs), np.concatenate(hs))
        dstar.update({i: z[m + j] for j, i in enumerate(lv)})
    return z[:m], np.array([dstar[i] for i in range(len(tasks))])


def conflict_states(n, seed):
    rng = np.random.default_rng(seed)
    return [jnp.asarray(rng.uniform(-2, 2, 12)) for _ in range(n)]


@pytest.mark.parametrize("levels", STACKS)
def test_lexicographic_matches_a_quadprog_cascade(levels):
    tasks = hexagon_tasks()
    lev = jnp.asarray(level_matrix(levels, 4))
    for x in conflict_states(3, 1):
        out = lexicographic_control(CONFIG, x, tasks, lev)
        u, dstar = cascade_oracle(CONFIG, x, tasks, levels)
        assert int(out.status) == 0
        np.testing.assert_allclose(out.u, u, atol=1e-6)
        np.testing.assert_allclose(out.delta, dstar, atol=1e-6)


def test_lexicographic_hand_solution_two_opposite_goals():
    # one robot between two goals; the top goal's row n'u <= -r holds exactly, so the
    # min-norm input is u = r n towards the top goal (r = the rate, here |e| = 1 < limit 2)
    g = {0: np.array([1.0, 0.0]), 1: np.array([-1.0, 0.0])}
    tasks = (go_to_goal_task(0, g[0], 1), go_to_goal_task(0, g[1], 1))
    config = ControllerConfig(single_integrator_team(1), rate_limit=None)
    for top in (0, 1):
        lev = jnp.asarray(level_matrix([[top], [1 - top]], 2))
        out = lexicographic_control(config, jnp.zeros(2), tasks, lev)
        # held to within tol (1 + |delta^*|) = 1e-5 of the top optimum delta^* ~ rho = 1e-6
        np.testing.assert_allclose(out.u, g[top], atol=3e-5)
        assert abs(float(out.delta[top])) <= 3e-5
        # the lower task's slack is what is left: its row reads -n_top'u <= -1 + delta
        np.testing.assert_allclose(out.delta[1 - top], 2.0, atol=3e-5)


def test_weighted_matches_quadprog_with_hand_weights():
    tasks = hexagon_tasks()
    # levels [[0], [1], [2, 3]], l = 1e-3: weights 1e6, 1e3, 1, 1 (lowest keeps kappa)
    lev = jnp.asarray(level_matrix([[0], [1], [2, 3]], 4))
    w = np.array([1e6, 1e3, 1.0, 1.0])
    kappa = 10.0
    for x in conflict_states(3, 2):
        out = weighted_control(CONFIG, x, tasks, lev, 1e-3, kappa)
        qp, _ = build_qp(CONFIG, x, tasks, jnp.zeros((1, 4)), kappa)
        P = np.concatenate([2 * np.ones(12), 2 * kappa * w])
        z = qp_min(np.diag(P), *qp_rows_with_bounds(qp))
        assert int(out.status) == 0
        np.testing.assert_allclose(np.concatenate([out.u, out.delta]), z, atol=1e-7)


def test_strict_priority_is_never_worse_at_the_top_level():
    """At conflicting states the lexicographic top-level slacks are the smallest possible."""
    tasks = hexagon_tasks()
    levels = [[1, 2, 3], [0]]
    lev = jnp.asarray(level_matrix(levels, 4))
    K = jnp.asarray(priority_matrix(levels, 4, 1e-3))
    fast = ControllerConfig(single_integrator_team(6), speed_limit=0.2, rate_limit=0.5)
    for x in conflict_states(4, 3):
        lex = lexicographic_control(fast, x, tasks, lev)
        km = prioritized_control(fast, x, tasks, K, 10.0)
        wt = weighted_control(fast, x, tasks, lev, 1e-3, 10.0)
        top = np.asarray([1, 2, 3])
        n_lex = np.linalg.norm(np.asarray(lex.delta)[top])
        assert n_lex <= np.linalg.norm(np.asarray(km.delta)[top]) + 1e-5
        assert n_lex <= np.linalg.norm(np.asarray(wt.delta)[top]) + 1e-5


def test_level_matrix_pads_and_collects_unassigned_tasks():
    np.testing.assert_array_equal(
        level_matrix([[2], [0]], 4, num_levels=4),
        [[0, 0, 1, 0], [1, 0, 0, 0], [0, 1, 0, 1], [0, 0, 0, 0]],
    )
    with pytest.raises(ValueError, match="num_levels"):
        level_matrix([[0], [1], [2]], 3, num_levels=2)
    with pytest.raises(ValueError, match="two levels"):
        level_matrix([[0], [0]], 2)
    sch = make_level_schedule([(0.0, [[1, 2, 3], [0]]), (1.0, [[0], [1], [2, 3]])], 4, 1e-3)
    assert sch.levels.shape == (2, 3, 4)
    lev, _ = sch.at(jnp.asarray(1.5))
    np.testing.assert_array_equal(lev, level_matrix([[0], [1], [2, 3]], 4))


@pytest.mark.slow
def test_rollout_matches_loop_and_switching_does_not_recompile():
    tasks = hexagon_tasks()
    x0 = jnp.asarray(np.random.default_rng(7).uniform(-2, 2, 12))
    stacks = [(0.0, STACKS[0]), (0.05, STACKS[2])]
    sim = SimConfig(CONFIG, dt=0.01, num_steps=10, record_every=5)

    def scen(st):
        return BaselineScenario(x0, tasks, make_level_schedule(st, 4, 1e-3, num_levels=3,
                                                               dtype=jnp.float64),
                                jnp.asarray(10.0))

    sc = scen(stacks)
    for scheme in ("lexicographic", "weighted"):
        traj = simulate_baseline(sc, sim, scheme)
        x, xs = x0, [x0]
        for k in range(10):
            lev, mask = sc.schedule.at(jnp.asarray(k * 0.01))
            if scheme == "lexicographic":
                out = lexicographic_control(CONFIG, x, tasks, lev, mask)
            else:
                out = weighted_control(CONFIG, x, tasks, lev, 1e-3, 10.0, mask)
            x = x + 0.01 * out.u
            xs.append(x)
        np.testing.assert_allclose(traj.x, np.stack(xs)[::5], atol=1e-6)
        assert int(traj.failed_steps) == 0
    before = compiles("simulate_baseline")
    simulate_baseline(scen([(0.0, STACKS[1]), (0.02, STACKS[0])]), sim, "weighted")
    assert compiles("simulate_baseline") == before


@pytest.mark.slow
def test_compare_reports_each_phase_at_its_switch_step(monkeypatch):
    """`prioqp compare`'s final errors are the states at the switch steps even when
    record_every (9) does not divide them (150, 300): those of an every-step rollout."""
    from prioqp_jax.paper import compare
    from prioqp_jax.paper.hexagon import HexagonSettings, run_hexagon

    monkeypatch.setattr(compare, "SCHEMES", ("k-matrix",))  # the K-matrix rollout suffices
    monkeypatch.setattr(compare, "qp_step_times", lambda *a, **k: {"k-matrix": [0.0] * 3})
    r = compare.run_compare(HexagonSettings(value_functions="analytic", dt=0.1,
                                            record_every=9))
    exact = run_hexagon(HexagonSettings(value_functions="analytic", dt=0.1, record_every=1))
    for p, q in zip(r["schemes"]["k-matrix"]["phases"], exact["phases"], strict=True):
        np.testing.assert_allclose(p["final_error"],
                                   [q["worst_edge_error"], *q["goal_distance"]], rtol=1e-12)
    assert len(r["schemes"]["k-matrix"]["t"]) == 450 // 9 + 1
