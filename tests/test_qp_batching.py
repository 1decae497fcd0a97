"""``run_if`` under ``vmap``: the rare branch stays inside its loop, so a batch whose lanes
do not need it skips it (XLA's loop-invariant code motion would otherwise compute it before
the loop, for every batch), and the values are those of the branch or the default."""

import re

import jax
import jax.numpy as jnp
import numpy as np

from prioqp_jax.qp.batching import run_if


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
