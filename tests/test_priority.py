import jax
import jax.numpy as jnp
import numpy as np
import pytest

from prioqp_jax.priority import constant_schedule, make_schedule, priority_matrix

L = 0.1


def test_paper_stacks_written_out_by_hand():
    # 0-based: T1 = 0 (formation), T2..T4 = 1..3 (goals).
    # T2, T3, T4 above T1: delta_i <= l delta_0 for i = 1, 2, 3.
    K1 = np.array([[L, -1, 0, 0], [L, 0, -1, 0], [L, 0, 0, -1]])
    # T1 above T2, T3, T4: delta_0 <= l delta_j.
    K2 = np.array([[-1, L, 0, 0], [-1, 0, L, 0], [-1, 0, 0, L]])
    # T1 above T2 above T3, T4.
    K3 = np.array([[-1, L, 0, 0], [0, -1, L, 0], [0, -1, 0, L]])
    np.testing.assert_allclose(priority_matrix([[1, 2, 3], [0]], 4, L), K1)
    np.testing.assert_allclose(priority_matrix([[0], [1, 2, 3]], 4, L), K2)
    np.testing.assert_allclose(priority_matrix([[0], [1], [2, 3]], 4, L), K3)


def test_k_delta_nonnegative_means_delta_i_le_l_delta_j():
    K = priority_matrix([[0], [1]], 2, L)
    assert np.all(K @ np.array([0.05, 1.0]) >= 0)  # 0.05 <= 0.1 * 1
    assert np.any(K @ np.array([0.2, 1.0]) < 0)  # 0.2 > 0.1 * 1


def test_single_level_has_no_rows_and_unlisted_tasks_are_free():
    assert priority_matrix([[0, 1]], 3, L).shape == (0, 3)
    K = priority_matrix([[0], [2]], 3, L)
    np.testing.assert_allclose(K[:, 1], 0.0)


@pytest.mark.parametrize(
    "levels, l, match",
    [
        ([[0, 1], [1]], L, "two levels"),
        ([[0], [4]], L, "out of range"),
        ([[0], []], L, "empty"),
        ([[0], [1]], 1.0, r"\(0, 1\)"),
        ([[0], [1]], 0.0, r"\(0, 1\)"),
        ([[0], [1.5]], L, "not a task index"),
        ("01", L, "sequence"),
        ([None], L, r"levels\[0\] must be a task index or a group"),  # was a TypeError
    ],
)
def test_bad_specifications_raise(levels, l, match):
    with pytest.raises(ValueError, match=match):
        priority_matrix(levels, 4, l)


def test_schedule_switches_at_the_start_times():
    stacks = [(0.0, [[1, 2, 3], [0]]), (15.0, [[0], [1, 2, 3]]), (30.0, [[0], [1], [2, 3]])]
    sched = make_schedule(stacks, 4, L, dtype=jnp.float64)
    for t, levels in [(0.0, stacks[0][1]), (14.999, stacks[0][1]), (15.0, stacks[1][1]),
                      (29.9, stacks[1][1]), (30.0, stacks[2][1]), (45.0, stacks[2][1])]:
        K, mask = sched.at(jnp.asarray(t))
        np.testing.assert_allclose(K, priority_matrix(levels, 4, L), err_msg=f"t={t}")
        np.testing.assert_allclose(mask, 1.0)


def test_schedule_pads_to_one_shape_and_lookup_does_not_recompile():
    a = make_schedule([(0.0, [[0], [1, 2]]), (1.0, [[0], [1]])], 3, L, num_rows=4)
    b = make_schedule([(0.0, [[2], [0]]), (5.0, [[0, 1], [2]])], 3, 0.01, num_rows=4)
    assert a.upper.shape == b.upper.shape == (2, 4, 3)
    f = jax.jit(lambda s, t: s.at(t)[0])
    Ka = f(a, 0.5)
    Kb = f(b, 6.0)
    np.testing.assert_allclose(Ka[:2], priority_matrix([[0], [1, 2]], 3, L), rtol=1e-6)
    np.testing.assert_allclose(Ka[2:], 0.0)
    np.testing.assert_allclose(Kb[:2], priority_matrix([[0, 1], [2]], 3, 0.01), rtol=1e-6)
    assert f._cache_size() == 1


def test_task_mask_removes_rows_touching_a_removed_task():
    sched = make_schedule([(0.0, [[0], [1, 2]]), (1.0, [[0], [1, 2]])], 3, L,
                          task_masks=[[1, 1, 1], [1, 0, 1]])
    K0, m0 = sched.at(jnp.asarray(0.5))
    K1, m1 = sched.at(jnp.asarray(1.5))
    np.testing.assert_allclose(m1, [1, 0, 1])
    np.testing.assert_allclose(K1[0], 0.0)  # row T1 > T2 is gone with T2
    np.testing.assert_allclose(K1[1], K0[1])  # row T1 > T3 stays


@pytest.mark.parametrize(
    "kwargs, match",
    [
        (dict(stacks=[(1.0, [[0], [1]]), (1.0, [[1], [0]])]), "after the previous"),
        (dict(stacks=[]), "non-empty"),
        (dict(stacks=[(0.0, [[0], [1, 2]])], num_rows=1), "num_rows"),
        (dict(stacks=[(0.0, [[0], [1]])], task_masks=[[1, 1]]), "task_masks"),
    ],
)
def test_bad_schedules_raise(kwargs, match):
    stacks = kwargs.pop("stacks")
    with pytest.raises(ValueError, match=match):
        make_schedule(stacks, 3, L, **kwargs)


def test_constant_schedule():
    K, _ = constant_schedule([[0], [1]], 2, L).at(jnp.asarray(100.0))
    np.testing.assert_allclose(K, priority_matrix([[0], [1]], 2, L), rtol=1e-6)


def test_num_tasks_must_be_an_integer():
    for bad in (None, 2.5, "4", True):  # None was a TypeError from int()
        with pytest.raises(ValueError, match="num_tasks must be a positive integer"):
            priority_matrix([[0], [1]], bad, 0.1)
    np.testing.assert_array_equal(priority_matrix(np.array([[0], [1]]), 2, 0.1),
                                  priority_matrix([[0], [1]], 2, 0.1))
