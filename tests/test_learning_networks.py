"""Value networks: J(goal) = 0, J >= 0, smooth gradients (finite differences), invariances,
loop/vmap/jit agreement, float32 and float64."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from prioqp_jax.learning.networks import (
    EdgeFeatures,
    NetworkConfig,
    RadialFeatures,
    StateFeatures,
    ValueNetwork,
    edges_of,
)
from prioqp_jax.tasks import hexagon_weights

HEADS = ("quadratic", "conic", "mixed")


def _net(head, features=None, d=3):
    net = ValueNetwork(features or StateFeatures(2.0), NetworkConfig((16, 16), 4, head, eps=0.05))
    return net, net.init(jax.random.PRNGKey(1), d, jnp.float64)


@pytest.mark.parametrize("head", HEADS)
def test_zero_at_goal_and_nonnegative(head):
    net, p = _net(head)
    assert float(net(p, jnp.zeros(3))) == 0.0
    xs = jax.random.normal(jax.random.PRNGKey(2), (500, 3)) * 3
    J = jax.vmap(lambda x: net(p, x))(xs)
    assert np.all(np.asarray(J) > 0)


@pytest.mark.parametrize("head", HEADS)
def test_gradient_matches_finite_differences(head):
    net, p = _net(head)
    x = jnp.array([0.7, -0.4, 1.3])
    g = np.asarray(jax.grad(lambda y: net(p, y))(x))
    h = 1e-6
    fd = np.array([(net(p, x + h * e) - net(p, x - h * e)) / (2 * h) for e in np.eye(3)])
    np.testing.assert_allclose(g, fd, rtol=1e-6, atol=1e-8)


def test_loop_vmap_jit_agree_and_float32():
    net, p = _net("mixed")
    xs = jax.random.normal(jax.random.PRNGKey(3), (7, 3))
    loop = np.array([float(net(p, x)) for x in xs])
    vm = np.asarray(jax.vmap(lambda x: net(p, x))(xs))
    jt = np.asarray(jax.jit(jax.vmap(lambda x: net(p, x)))(xs))
    np.testing.assert_allclose(vm, loop, rtol=1e-12)
    np.testing.assert_allclose(jt, loop, rtol=1e-12)
    p32 = jax.tree_util.tree_map(lambda a: a.astype(jnp.float32), p)
    j32 = net(p32, xs[0].astype(jnp.float32))
    assert j32.dtype == jnp.float32 and np.isclose(float(j32), loop[0], rtol=1e-4)


def test_static_handle_hashes_equal():
    a = ValueNetwork(RadialFeatures(4.0, 0.01), NetworkConfig((8,), 2, "mixed"))
    b = ValueNetwork(RadialFeatures(4.0, 0.01), NetworkConfig([8], 2, "mixed"))
    assert a == b and hash(a) == hash(b)


def test_radial_network_gradient_is_radial():
    net, p = _net("mixed", RadialFeatures(4.0, 0.01), d=1)
    for e in ([0.3, -0.2], [-3.0, 5.0]):
        e = jnp.array(e)
        g = np.asarray(jax.grad(lambda y: net(p, y))(e))
        cos = g @ np.asarray(e) / np.linalg.norm(g) / np.linalg.norm(e)
        assert abs(abs(cos) - 1) < 1e-10


def test_edge_features_invariant_to_rigid_motions():
    W = hexagon_weights()
    f = EdgeFeatures(edges_of(W), 2, 4.0)
    assert len(f.edges) == 10
    x = jax.random.normal(jax.random.PRNGKey(4), (6, 2))
    th = 0.9
    R = jnp.array([[np.cos(th), -np.sin(th)], [np.sin(th), np.cos(th)]])
    moved = (x * jnp.array([1.0, -1.0])) @ R.T + jnp.array([3.0, -2.0])
    tp = {"W": jnp.asarray(W)}
    np.testing.assert_allclose(f(tp, x.reshape(-1)), f(tp, moved.reshape(-1)), atol=1e-12)
    ang = np.pi / 3 * np.arange(6)
    hexagon = np.stack([np.cos(ang), np.sin(ang)], -1).reshape(-1)
    np.testing.assert_allclose(f(tp, jnp.asarray(hexagon)), 0.0, atol=1e-12)


def test_bad_config():
    with pytest.raises(ValueError, match="head"):
        NetworkConfig(head="relu")
    with pytest.raises(ValueError):
        NetworkConfig(hidden=(0,))
