"""A batch in chunks of a few lanes: ``lax.map`` over a ``vmap``ped single-problem function.

On a CPU a vmapped ``while_loop`` runs every lane as long as the slowest one, and a big
batch's loop state falls out of cache; chunks of ``DEFAULT_CHUNK`` problems keep a rare long
pivot sequence from holding up more than its own chunk and stay in cache (on the paper
family 64 beat 32 by 5-18 % once a pivot step cost fewer kernels; 48, 96 and 128 or more
were slower, see benchmarks/README_qp.md). Used by the forward
(``solve_qp_batch`` and the ``vmap`` rule of ``solve_qp``) and by the backward pass.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from jax import lax

__all__ = ["DEFAULT_CHUNK", "chunked", "chunked_vmap", "with_batch_rule"]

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


def with_batch_rule(fn, batched_fn):
    """``fn`` (one problem) whose ``vmap`` calls ``batched_fn`` instead.

    A ``jax.custom_batching.custom_vmap`` rule: unbatched arguments are broadcast to the
    batch, ``batched_fn`` maps the leading batch axis of every argument, and every output is
    batched. Reverse-mode differentiation through the result is not supported (it is used
    where a ``custom_vjp`` defines the derivative).
    """
    f = jax.custom_batching.custom_vmap(fn)

    @f.def_vmap
    def _rule(axis_size, in_batched, *args):
        args = jax.tree_util.tree_map(
            lambda x, bat: x if bat else jnp.broadcast_to(x, (axis_size,) + jnp.shape(x)),
            args, tuple(in_batched))
        out = batched_fn(*args)
        return out, jax.tree_util.tree_map(lambda _: True, out)

    return f


def chunked_vmap(fn, chunk: int = DEFAULT_CHUNK):
    """``fn`` (one problem) whose ``vmap`` runs in chunks of ``chunk`` lanes (:func:`chunked`)."""
    return with_batch_rule(fn, lambda *args: chunked(jax.vmap(fn), args, chunk))
