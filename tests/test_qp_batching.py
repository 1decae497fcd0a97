"""``run_if`` under ``vmap``: the rare branch stays inside its loop, so a batch whose lanes
do not need it skips it (XLA's loop-invariant code motion would otherwise compute it before
the loop, for every batch), and the values are those of the branch or the default.
``with_batch_rule``: under ``vmap`` only the batched function is traced, and the declared
output shapes are checked."""

import re

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from prioqp_jax.qp.batching import run_if, with_batch_rule


def _reachable(calls, start):
    seen, todo = set(), [start]
    while todo:
        name = todo.pop()
        if name not in seen:
            seen.add(name)
            todo.extend(calls.get(name, ()))
    return seen


def _computations(hlo: str):
    """``{name: text}`` of an optimized HLO module's computations."""
    comps, name = {}, None
    for line in hlo.splitlines():
        head = re.match(r"^(?:ENTRY )?%([\w.\-]+) .*\{$", line)
        if head:
            name = head.group(1)
            comps[name] = []
        elif name is not None:
            comps[name].append(line)
    return {k: "\n".join(v) for k, v in comps.items()}


def _branch(x):
    return jnp.cos(x) * 3.0


def _f(x):
    return run_if(x[0] > 10.0, lambda: _branch(x), x)


def test_the_branch_is_computed_inside_the_loop_only():
    hlo = jax.jit(jax.vmap(_f)).lower(jnp.ones((4, 5))).compile().as_text()
    comps = _computations(hlo)
    calls = {k: re.findall(r"(?:calls|body|condition|to_apply)=%([\w.\-]+)", v)
             for k, v in comps.items()}
    bodies = [b for v in comps.values() for b in re.findall(r"\bbody=%([\w.\-]+)", v)]
    with_cos = [k for k, v in comps.items() if re.search(r"= \S+ cosine\(", v)]
    assert len(bodies) == 1 and with_cos
    inside = _reachable(calls, bodies[0])
    assert all(c in inside for c in with_cos), "the branch was hoisted out of run_if's loop"


def test_values_are_the_branch_or_the_default():
    x = jnp.asarray(np.linspace(-3.0, 14.0, 20).reshape(4, 5))
    out = jax.jit(jax.vmap(_f))(x)
    want = np.where(np.asarray(x[:, :1]) > 10.0, 3.0 * np.cos(np.asarray(x)), np.asarray(x))
    np.testing.assert_allclose(np.asarray(out), want, rtol=0, atol=1e-14)


def _counted_rule():
    """``with_batch_rule(fn, batched_fn, out_shape)`` whose two functions count their traces;
    ``fn`` is ``2 x + 1`` and ``batched_fn`` the same on a batch (as ``vmap`` would be)."""
    calls = {"fn": 0, "batched_fn": 0}

    def fn(x):
        calls["fn"] += 1
        return {"y": 2.0 * x + 1.0}

    def batched_fn(x):
        calls["batched_fn"] += 1
        return {"y": 2.0 * x + 1.0}

    def out_shape(x):
        return {"y": jax.ShapeDtypeStruct(x.shape, x.dtype)}

    return with_batch_rule(fn, batched_fn, out_shape), calls


def test_with_batch_rule_traces_the_single_function_only_where_it_runs_unbatched():
    f, calls = _counted_rule()
    x = jnp.arange(6.0).reshape(3, 2)
    # vmapped (also with an unbatched argument broadcast): the batched function only
    y = jax.jit(jax.vmap(f))(x)["y"]
    np.testing.assert_array_equal(y, 2.0 * x + 1.0)
    assert calls == {"fn": 0, "batched_fn": 1}
    y = jax.jit(jax.vmap(lambda a, b: f(a + b), in_axes=(0, None)))(x, x[0])["y"]
    np.testing.assert_array_equal(y, 2.0 * (x + x[0]) + 1.0)
    assert calls == {"fn": 0, "batched_fn": 2}
    # a batch axis that is not the first one is moved to the front
    y = jax.jit(jax.vmap(f, in_axes=1, out_axes=1))(x)["y"]
    np.testing.assert_array_equal(y, 2.0 * x + 1.0)
    # unbatched: the single function, under jit and eagerly
    np.testing.assert_array_equal(jax.jit(f)(x[0])["y"], 2.0 * x[0] + 1.0)
    np.testing.assert_array_equal(f(x[1])["y"], 2.0 * x[1] + 1.0)
    assert calls["fn"] == 2 and calls["batched_fn"] == 3


def test_with_batch_rule_checks_the_declared_output_shapes():
    bad = with_batch_rule(lambda x: 2.0 * x, lambda x: 2.0 * x,
                          lambda x: jax.ShapeDtypeStruct((7,), x.dtype))
    with pytest.raises(TypeError, match="out_shape"):
        jax.jit(bad)(jnp.ones(2))
    with pytest.raises(TypeError, match="out_shape"):
        jax.vmap(bad)(jnp.ones((3, 2)))
