"""Implicit-differentiation VJP of solve_qp against central finite differences (float64)."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from prioqp_jax import QPStatus, solve_qp


def _problem(seed, n=6, m=8, p=0, dense=False):
    rng = np.random.default_rng(seed)
    if dense:
        X = rng.normal(size=(n, n))
        P = X @ X.T / n + 0.5 * np.eye(n)
    else:
        P = np.exp(rng.uniform(-1, 1, n))
    q = rng.normal(size=n)
    G = rng.normal(size=(m, n))
    z0 = rng.normal(size=n)
    # about half the rows active at the solution, with clear margins (away from changes)
    h = G @ z0 + np.where(rng.random(m) < 0.5, 0.0, 2.0)
    A = rng.normal(size=(p, n))
    b = A @ z0
    return [jnp.asarray(x) for x in (P, q, G, h, A, b)]


def _loss_factory(w_z, w_y):
    def loss(P, q, G, h, A, b):
        sol = solve_qp(P, q, G, h, A, b)
        return jnp.dot(w_z, sol.z) + jnp.dot(w_y, sol.y_ineq) + jnp.sum(sol.y_eq)
    return loss


def _fd(loss, args, i, eps=1e-6, symmetric=False):
    """Central differences of ``loss`` in each entry of ``args[i]``; ``symmetric``: a dense
    P, moved in entries (j, k) and (k, j) together (solve_qp refuses an asymmetric P), which
    gives the symmetric part of the gradient."""
    x = np.asarray(args[i])
    g = np.zeros_like(x)
    for idx in np.ndindex(x.shape):
        if symmetric and idx[0] > idx[1]:
            continue  # (the mirror of an entry above the diagonal, filled in below)
        both = symmetric and idx[0] != idx[1]
        xp, xm = x.copy(), x.copy()
        for at in ([idx, idx[::-1]] if both else [idx]):
            xp[at] += eps
            xm[at] -= eps
        ap = list(args)
        am = list(args)
        ap[i] = jnp.asarray(xp)
        am[i] = jnp.asarray(xm)
        g[idx] = (float(loss(*ap)) - float(loss(*am))) / (2 * eps) / (2 if both else 1)
        if both:
            g[idx[::-1]] = g[idx]
    return g


@pytest.mark.parametrize("dense,p", [(False, 2), (True, 1)])
def test_vjp_matches_finite_differences(dense, p):
    args = _problem(3 + p + 10 * dense, p=p, dense=dense)
    sol = solve_qp(*args)
    assert int(sol.status) == QPStatus.SOLVED
    y = np.asarray(sol.y_ineq)
    slack = np.asarray(args[3] - args[2] @ sol.z)
    # strict complementarity: every row clearly active or clearly inactive
    assert np.all((y > 1e-3) | (slack > 1e-3))
    assert 0 < np.sum(y > 0) < len(y)
    rng = np.random.default_rng(0)
    w_z = jnp.asarray(rng.normal(size=args[1].shape))
    w_y = jnp.asarray(rng.normal(size=args[3].shape))
    # (not jitted: its solve_qp calls run the program compiled for `sol` above)
    loss = _loss_factory(w_z, w_y)
    grads = jax.jit(jax.grad(_loss_factory(w_z, w_y), argnums=(0, 1, 2, 3, 4, 5)))(*args)
    for i, name in enumerate("PqGhAb"):
        if args[i].size == 0:
            continue
        # (only the symmetric part of a dense P is meaningful)
        fd = _fd(loss, args, i, symmetric=name == "P" and dense)
        g = np.asarray(grads[i])
        np.testing.assert_allclose(g, fd, rtol=1e-5, atol=1e-6, err_msg=f"d loss / d {name}")


# (the full suite; in the edit loop test_qp_honest differentiates a vmapped solve)
@pytest.mark.slow
def test_grad_of_controller_like_problem_under_vmap():
    # gradient of the first input of u wrt h (the task right-hand sides), batched
    from prioqp_jax.qp.problems import controller_family

    rng = np.random.default_rng(1)
    batch = controller_family(rng, 8, 3, 3, l_range=(0.05, 0.5), kappa_range=(1.0, 100.0))
    P, q, G, h, A, b = map(jnp.asarray, batch)

    def f(h):
        return jnp.sum(jax.vmap(solve_qp)(P, q, G, h, A, b).z[:, 0])

    g = jax.jit(jax.grad(f))(h)
    assert g.shape == h.shape and np.all(np.isfinite(np.asarray(g)))
    k = 0
    e = 1e-6
    fk = jax.jit(lambda hk: solve_qp(P[k], q[k], G[k], hk, A[k], b[k]).z[0])
    for i in range(3):  # task rows
        hp = h[k].at[i].add(e)
        hm = h[k].at[i].add(-e)
        fd = (float(fk(hp)) - float(fk(hm))) / (2 * e)
        np.testing.assert_allclose(float(g[k, i]), fd, rtol=1e-4, atol=1e-7)


@pytest.mark.slow
def test_warm_start_gets_no_gradient_and_same_value():
    args = _problem(5)
    sol = solve_qp(*args)

    def f(q, init):
        return jnp.sum(solve_qp(args[0], q, args[2], args[3], init=init).z)

    g_cold = jax.grad(lambda q: jnp.sum(solve_qp(args[0], q, args[2], args[3]).z))(args[1])
    g_warm = jax.grad(f)(args[1], sol)
    np.testing.assert_allclose(g_warm, g_cold, rtol=1e-10, atol=1e-12)


@pytest.mark.slow
def test_vmapped_gradient_in_chunks_does_not_depend_on_the_chunking():
    # DEFAULT_CHUNK + 13 problems: the backward under vmap runs in chunks of DEFAULT_CHUNK
    # (the second one padded by repeating the last problem). Each lane's gradient must not
    # depend on its chunk-mates or the padding: the same batch rotated by 13 lanes puts
    # every lane among other chunk-mates (the last 13 in a full first chunk, 13 others in
    # the padded one, padded with another problem) and must give each lane's gradient
    # again. Chain stacks without repeated pairs: with dependent active rows the
    # multipliers (and so dG) are not unique.
    from prioqp_jax.qp.batching import DEFAULT_CHUNK
    from prioqp_jax.qp.problems import controller_family

    n = DEFAULT_CHUNK + 13
    rng = np.random.default_rng(7)
    batch = controller_family(rng, n, 3, 3, l_range=(0.05, 0.5), kappa_range=(1.0, 100.0),
                              repeat=0, form="chain")
    P, q, G, h, A, b = map(jnp.asarray, batch)

    def loss(q, G, h, P, A, b):
        z = jax.vmap(solve_qp)(P, q, G, h, A, b).z
        return jnp.sum(z * jnp.arange(1.0, z.shape[1] + 1.0))

    grad = jax.jit(jax.grad(loss, argnums=(0, 1, 2)))  # one program for both orders
    full = grad(q, G, h, P, A, b)
    rotated = grad(*(jnp.roll(x, 13, axis=0) for x in (q, G, h, P, A, b)))
    for gf, gr in zip(full, rotated, strict=True):
        assert gf.shape[0] == n and np.all(np.isfinite(np.asarray(gf)))
        np.testing.assert_allclose(np.asarray(gf), np.roll(np.asarray(gr), -13, axis=0),
                                   rtol=1e-12, atol=1e-14)
    assert float(jnp.max(jnp.abs(full[2]))) > 0  # some constraint is active: h matters
