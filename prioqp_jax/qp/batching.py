"""Batches in pieces: chunks of a few lanes (``lax.map`` over a ``vmap``), gathered rounds.

Also the two ways the solver runs a stage on some lanes only: :func:`run_if` (a one-trip
while loop that a batch skips when no lane needs it) and :func:`for_lanes` (the lanes that
need it, gathered chunk by chunk).

On a CPU a vmapped ``while_loop`` runs every lane as long as the slowest one, and a big
batch's loop state falls out of cache; chunks of ``DEFAULT_CHUNK`` problems keep a rare long
pivot sequence from holding up more than its own chunk and stay in cache (on the paper
family 64 was faster than 32, 48, 96 and 128). Used by the forward
(``solve_qp_batch`` and the ``vmap`` rule of ``solve_qp``) and by the backward pass.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from jax import lax, tree_util
from jax.core import ShapedArray
from jax.extend import core
from jax.interpreters import batching as jax_batching
from jax.interpreters import mlir

__all__ = ["DEFAULT_CHUNK", "chunked", "chunked_vmap", "for_lanes", "run_if", "with_batch_rule"]

DEFAULT_CHUNK = 64


def chunked(batched_fn, args, chunk):
    """``batched_fn(*args)`` (a function of a leading batch axis) in chunks of ``chunk``.

    Args:
        batched_fn: maps arrays with a leading batch axis (e.g. ``jax.vmap(f)``).
        args: pytree of arrays, all with the same leading batch size ``B``.
        chunk: lanes per chunk (static); the last chunk is padded by repeating the last
            problem, and the padding is dropped from the result.
    """
    B = jax.tree_util.tree_leaves(args)[0].shape[0]
    chunk = max(1, min(int(chunk), B))
    nch = -(-B // chunk)
    pad = nch * chunk - B

    def split(x):
        if pad:
            x = jnp.concatenate([x, jnp.repeat(x[-1:], pad, axis=0)])
        return x.reshape((nch, chunk) + x.shape[1:])

    out = lax.map(lambda a: batched_fn(*a), jax.tree_util.tree_map(split, tuple(args)))
    return jax.tree_util.tree_map(lambda x: x.reshape((nch * chunk,) + x.shape[2:])[:B], out)


def with_batch_rule(fn, batched_fn, out_shape):
    """``fn`` (one problem) whose ``vmap`` calls ``batched_fn`` instead.

    Under ``vmap`` unbatched arguments are broadcast to the batch, ``batched_fn`` maps the
    leading batch axis of every argument, and every output is batched. ``fn`` itself is
    traced only where the call is lowered unbatched, so a vmapped solver is traced once, at
    the batch's shapes (``jax.custom_batching.custom_vmap`` traces ``fn`` at every call,
    vmapped or not: under ``vmap(solve_qp)`` a second trace of the whole solver, on a batch
    of one). It is a primitive whose abstract evaluation is ``out_shape``:
    a function of the arguments that returns the output pytree of
    ``jax.ShapeDtypeStruct`` (checked against ``fn``'s outputs where ``fn`` is traced).
    Reverse-mode differentiation through the result is not supported (it is used where a
    ``custom_vjp`` defines the derivative).
    """
    def call(*args):
        flat, in_tree = tree_util.tree_flatten(args)
        out_avals, out_tree = tree_util.tree_flatten(out_shape(*args))
        avals = tuple(ShapedArray(a.shape, a.dtype) for a in out_avals)
        outs = _batch_rule_p.bind(*flat, fn=fn, batched_fn=batched_fn, in_tree=in_tree,
                                  out_tree=out_tree, out_avals=avals)
        return tree_util.tree_unflatten(out_tree, outs)

    return call


def _flat_call(fn, flat, in_tree, out_tree, out_avals):
    """``fn`` on flat arguments, its outputs flattened and checked against ``out_avals``."""
    leaves, tree = tree_util.tree_flatten(fn(*tree_util.tree_unflatten(in_tree, flat)))
    got = tuple((jnp.shape(x), jnp.result_type(x)) for x in leaves)
    if tree != out_tree or got != tuple((a.shape, a.dtype) for a in out_avals):
        raise TypeError(f"with_batch_rule: {fn} returned {tree} {got}, its out_shape "
                        f"declared {out_tree} {[(a.shape, a.dtype) for a in out_avals]}")
    return leaves


def _impl(*flat, fn, batched_fn, in_tree, out_tree, out_avals):
    del batched_fn
    return _flat_call(fn, flat, in_tree, out_tree, out_avals)


def _batch(flat, dims, *, fn, batched_fn, in_tree, out_tree, out_avals):
    del fn
    size = next(x.shape[d] for x, d in zip(flat, dims, strict=True) if d is not None)
    flat = [jnp.broadcast_to(x, (size,) + x.shape) if d is None else jnp.moveaxis(x, d, 0)
            for x, d in zip(flat, dims, strict=True)]
    batched_avals = tuple(ShapedArray((size,) + a.shape, a.dtype) for a in out_avals)
    outs = _flat_call(batched_fn, flat, in_tree, out_tree, batched_avals)
    return outs, [0] * len(outs)


_batch_rule_p = core.Primitive("with_batch_rule")
_batch_rule_p.multiple_results = True
_batch_rule_p.def_impl(_impl)
_batch_rule_p.def_abstract_eval(lambda *avals, out_avals, **params: out_avals)
jax_batching.primitive_batchers[_batch_rule_p] = _batch
mlir.register_lowering(
    _batch_rule_p, mlir.lower_fun(_impl, multiple_results=True))


def chunked_vmap(fn, out_shape, chunk: int = DEFAULT_CHUNK):
    """``fn`` (one problem) whose ``vmap`` runs in chunks of ``chunk`` lanes (:func:`chunked`);
    ``out_shape`` as in :func:`with_batch_rule`."""
    return with_batch_rule(fn, lambda *args: chunked(jax.vmap(fn), args, chunk), out_shape)


def run_if(pred, fn, default):
    """``fn()`` if ``pred`` else ``default``, as a while loop of at most one trip.

    Unlike ``lax.cond`` (which ``vmap`` turns into running both branches for every lane),
    a batched while loop runs its body only if some lane needs it, and keeps ``default`` on
    the others: a rare stage costs nothing on batches that do not need it.

    ``fn``'s body does not depend on the loop's state, so XLA's loop-invariant code motion
    would compute it before the loop, for every batch (the safeguarded stage's QR face
    solve, say, on every chunk). The values ``fn`` closes over therefore enter the body
    through an optimization barrier together with the loop's predicate, which makes
    everything computed from them depend on the loop.
    """
    body_fn, operands = jax.closure_convert(fn)

    def body(carry):
        pred, _ = carry
        args, _ = lax.optimization_barrier((operands, pred))
        return jnp.zeros_like(pred), body_fn(*args)

    return lax.while_loop(lambda carry: carry[0], body, (pred, default))[1]


def for_lanes(solve, args, out, todo, chunk):
    """``solve`` on the lanes where ``todo`` holds, ``chunk`` lanes at a time, writing the
    results into ``out``: the cost is that of ``ceil(count / chunk)`` chunks, however the
    lanes are spread over the batch, and one hard lane does not make the whole batch take
    a slow stage.

    The lanes are gathered (their indices compacted by ``jnp.nonzero`` with a static size);
    when every lane is to be solved they are sliced instead, chunk by chunk, which spares
    the gathers of the throughput path.

    Args:
        solve: maps a pytree of ``chunk`` lanes of ``args`` to a pytree like ``out`` (each
            leaf with a leading axis ``chunk``); a padding slot holds a copy of a real lane.
        args: pytree of ``(B, ...)`` arrays.
        out: pytree of ``(B, ...)`` results, overwritten on the solved lanes.
        todo: bool ``(B,)``.
        chunk: lanes per call (static, at most ``B``).
    """
    B = todo.shape[0]
    chunk = max(1, min(int(chunk), B))
    count = jnp.sum(todo.astype(jnp.int32))
    every = count == B
    idx = jnp.nonzero(todo, size=B, fill_value=B)[0]
    # (pad the index list to whole chunks; padding slots point past the batch)
    nch = -(-B // chunk)
    idx = jnp.concatenate([idx, jnp.full((nch * chunk - B,), B, idx.dtype)])
    tree = jax.tree_util

    def body(carry):
        i, out = carry
        start = i * chunk
        sel = lax.dynamic_slice(idx, (start,), (chunk,))
        # every lane: a contiguous slice (the last chunk may be clamped back, overlapping
        # the previous one, which recomputes a few lanes identically)
        first = jnp.minimum(start, B - chunk)
        sel = jnp.where(every, first + jnp.arange(chunk), sel)
        safe = jnp.minimum(sel, B - 1)
        sub = lax.cond(every,
                       lambda: tree.tree_map(lambda x: lax.dynamic_slice_in_dim(x, first, chunk),
                                             args),
                       lambda: tree.tree_map(lambda x: x[safe], args))
        res = solve(sub)
        out = lax.cond(every,
                       lambda: tree.tree_map(
                           lambda a, s: lax.dynamic_update_slice_in_dim(a, s, first, 0), out, res),
                       lambda: tree.tree_map(lambda a, s: a.at[sel].set(s, mode="drop"), out, res))
        return i + 1, out

    n_todo = -(-count // chunk)
    return lax.while_loop(lambda c: c[0] < n_todo, body, (jnp.zeros((), count.dtype), out))[1]
