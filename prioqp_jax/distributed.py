"""Shard a batch of teams over all devices with `jax.sharding`.

Teams are independent, so the batch axis is split over a 1-D device mesh (axis name
``"teams"``) and every device runs `jax.vmap(_simulate)` on its slice: no communication
inside the rollout, and the result is identical to a single-device run (same per-lane
program, same arithmetic). The batch must be a multiple of the device count;
`pad_to_multiple` pads it by repeating the first team, and the caller drops the padding.

Single host, several devices (GPUs, or CPU with
``XLA_FLAGS=--xla_force_host_platform_device_count=2``)::

    from prioqp_jax.distributed import simulate_sharded
    traj = simulate_sharded(scenarios, config)          # uses jax.devices()

Several hosts: call ``jax.distributed.initialize()`` on every host first (coordinator
address, process count and id come from the cluster environment or arguments); then
``jax.devices()`` lists every host's devices, the mesh spans them, and each host passes the
same global batch (or builds it with `jax.make_array_from_process_local_data`).
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec

from prioqp_jax.simulate import Scenario, SimConfig, Trajectory, _simulate, batched_leaves

AXIS = "teams"


def team_mesh(devices=None) -> Mesh:
    """A 1-D mesh over `devices` (default: all of `jax.devices()`) with axis ``"teams"``."""
    devices = jax.devices() if devices is None else list(devices)
    if not devices:
        raise ValueError("devices must hold at least one device")
    return Mesh(np.asarray(devices), (AXIS,))


def batch_size(tree, in_axes=0) -> int:
    """The leading (team) axis length shared by every batched leaf of `tree`.

    Args:
        tree: a batched pytree. in_axes: 0 or the tree from
            `prioqp_jax.simulate.share_common_leaves` (None leaves are shared, not batched).
    """
    flags = batched_leaves(tree, in_axes)
    sizes = {np.shape(a)[0] if np.ndim(a) else None
             for a, b in zip(jax.tree_util.tree_leaves(tree), flags, strict=True) if b}
    if len(sizes) != 1 or None in sizes:
        raise ValueError(f"every batched leaf must share one leading batch axis, got sizes {sizes}")
    return sizes.pop()


def _map_batched(fn, tree, in_axes):
    """``fn`` on every batched leaf of `tree`; shared leaves pass through."""
    leaves, treedef = jax.tree_util.tree_flatten(tree)
    flags = batched_leaves(tree, in_axes)
    return treedef.unflatten([fn(a) if b else a for a, b in zip(leaves, flags, strict=True)])


def pad_to_multiple(tree, multiple: int, in_axes=0):
    """Pad the leading axis of every batched leaf to a multiple of `multiple` (repeat entry 0).

    Returns:
        (padded tree, original batch size B).
    """
    B = batch_size(tree, in_axes)
    pad = -B % int(multiple)
    if pad == 0:
        return tree, B

    def grow(a):
        a = jnp.asarray(a)
        return jnp.concatenate([a, jnp.broadcast_to(a[:1], (pad,) + a.shape[1:])], axis=0)

    return _map_batched(grow, tree, in_axes), B


def _shardings(tree, mesh: Mesh, in_axes):
    """Per leaf: split along the teams axis (batched) or replicated on every device (shared)."""
    split = NamedSharding(mesh, PartitionSpec(AXIS))
    whole = NamedSharding(mesh, PartitionSpec())
    treedef = jax.tree_util.tree_structure(tree)
    return treedef.unflatten([split if b else whole for b in batched_leaves(tree, in_axes)])


def shard_teams(tree, mesh: Mesh, in_axes=0):
    """Place `tree` (leading axis = teams) on `mesh`, split along the teams axis; leaves
    that `in_axes` marks shared are replicated."""
    return jax.device_put(tree, _shardings(tree, mesh, in_axes))


def sharded_simulator(config: SimConfig, mesh: Mesh, in_axes=0):
    """A jitted `scenarios -> Trajectory` with teams sharded over `mesh` (in and out).

    Args:
        config: static rollout settings.
        mesh: a mesh from `team_mesh`.
        in_axes: 0, or the tree from `prioqp_jax.simulate.share_common_leaves` (shared
            leaves are replicated on every device, batched ones split).

    Cached on (config, mesh, in_axes), so repeated calls reuse one compiled program.

    Returns:
        A function taking a batched `Scenario` whose batch is a multiple of the mesh size;
        lower it once (``.lower(s).compile()``) to time compilation apart.
    """
    if isinstance(in_axes, int) and in_axes == 0:
        return _sharded_simulator(config, mesh, None, None)
    leaves, treedef = jax.tree_util.tree_flatten(in_axes, is_leaf=lambda a: a is None)
    return _sharded_simulator(config, mesh, tuple(a == 0 for a in leaves), treedef)


@functools.lru_cache(maxsize=32)
def _sharded_simulator(config: SimConfig, mesh: Mesh, batched, axes_def):
    split = NamedSharding(mesh, PartitionSpec(AXIS))
    if batched is None:
        in_axes, in_shardings = 0, split
    else:
        whole = NamedSharding(mesh, PartitionSpec())
        in_axes = axes_def.unflatten([0 if b else None for b in batched])
        in_shardings = axes_def.unflatten([split if b else whole for b in batched])
    return jax.jit(
        lambda s: jax.vmap(lambda one: _simulate(one, config), in_axes=(in_axes,))(s),
        in_shardings=(in_shardings,),
        out_shardings=split,
    )


def simulate_sharded(scenarios: Scenario, config: SimConfig, devices=None,
                     in_axes=0) -> Trajectory:
    """`simulate_batch` with the teams split over `devices` (default: all devices).

    Args:
        scenarios: batched `Scenario` (leading axis B on every batched leaf; any B: it is
            padded to a multiple of the device count and the padding is dropped from the
            result).
        config: static rollout settings.
        devices: optional list of devices.
        in_axes: 0 or the tree from `prioqp_jax.simulate.share_common_leaves`.

    Returns:
        `Trajectory` with leading axis B, sharded over the devices.
    """
    mesh = team_mesh(devices)
    padded, B = pad_to_multiple(scenarios, mesh.size, in_axes)
    traj = sharded_simulator(config, mesh, in_axes)(shard_teams(padded, mesh, in_axes))
    if batch_size(traj) != B:
        traj = jax.tree_util.tree_map(lambda a: a[:B], traj)
    return traj
