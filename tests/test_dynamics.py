import jax.numpy as jnp
import numpy as np
import pytest

from prioqp_jax.dynamics import LinearSystem, double_integrator, single_integrator_team


def test_single_integrator_team_is_identity_input():
    dyn = single_integrator_team(3)
    x = jnp.arange(6.0)
    u = jnp.linspace(-1, 1, 6)
    assert dyn.state_dim == dyn.control_dim == 6
    np.testing.assert_allclose(dyn.drift(x), 0.0)
    np.testing.assert_allclose(dyn.input_matrix(x), np.eye(6))
    np.testing.assert_allclose(dyn.velocity(x, u), u)
    np.testing.assert_allclose(dyn.step(x, u, 0.1), x + 0.1 * u)
    assert dyn.positions(x).shape == (3, 2)
    assert dyn.driftless


def test_double_integrator_matches_state_space_form():
    dyn = double_integrator()
    x = jnp.array([0.3, -1.2])
    u = jnp.array([0.7])
    A = np.array([[0.0, 1.0], [0.0, 0.0]])
    B = np.array([[0.0], [1.0]])
    np.testing.assert_allclose(dyn.velocity(x, u), A @ np.asarray(x) + B @ np.asarray(u))
    assert not dyn.driftless


def test_systems_are_hashable_static_structure():
    assert hash(single_integrator_team(6)) == hash(single_integrator_team(6))
    assert double_integrator() == double_integrator()


@pytest.mark.parametrize(
    "make, match",
    [
        (lambda: single_integrator_team(0), "num_robots"),
        (lambda: LinearSystem(np.ones((2, 3)), np.ones((2, 1))), "A must be square"),
        (lambda: LinearSystem(np.eye(2), np.ones((3, 1))), "B must be"),
    ],
)
def test_bad_dimensions_raise(make, match):
    with pytest.raises(ValueError, match=match):
        make()
