"""Shard a batch of teams over all devices with `jax.sharding`.

Teams are independent, so the batch axis is split over a 1-D device mesh (axis name
``"teams"``) and every device runs `jax.vmap(rollout)` on its slice: no communication
inside the rollout, and the result is identical to a single-device run (same per-lane
program, same arithmetic). The batch must be a multiple of the device count;
`pad_to_multiple` pads it by repeating the first team, and the caller drops the padding.

Single host, several devices (GPUs, or CPU with
``XLA_FLAGS=--xla_force_host_platform_device_count=2``)::

    from prioqp_jax.distributed import simulate_sharded
    traj = simulate_sharded(scenarios, config)          # uses jax.devices()

Several processes (hosts, or processes on one machine): call `initialize` (a thin wrapper
of ``jax.distributed.initialize``) in every process first, with the same coordinator address
and process count and each its own id; then ``jax.devices()`` lists every process's devices,
the mesh spans them, every process passes the same global batch (built from the same seed),
and `to_host` gathers a sharded result onto every process. CPU processes exchange the
gathered results through gloo (JAX's default CPU collectives). `prioqp montecarlo
--coordinator HOST:PORT --num-processes N --process-id I` does all of it, one command per
process, and process 0 writes the files.
"""

from __future__ import annotations

import functools
import os

import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec

from prioqp_jax.simulate import (
    Scenario,
    SimConfig,
    Trajectory,
    batch_size,
    map_leaves,
    rollout,
)

AXIS = "teams"


def available_cores() -> int:
    """The CPU cores this process may run on (its affinity mask where the platform has one):
    the number of forced CPU devices that gives each core its own program."""
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:  # (not on every platform)
        return os.cpu_count() or 1


def initialize(coordinator: str, num_processes: int, process_id: int) -> None:
    """Join a multi-process run (``jax.distributed.initialize``), before any JAX computation.

    Args:
        coordinator: ``HOST:PORT`` of process 0 (it serves the coordinator there).
        num_processes: how many processes take part.
        process_id: this process, ``0 <= process_id < num_processes``.

    Raises:
        ValueError: malformed arguments (before anything connects).
    """
    host, sep, port = str(coordinator).rpartition(":")
    if not sep or not host or not port.isdigit() or not 0 < int(port) < 65536:
        raise ValueError(f"coordinator must be HOST:PORT, got {coordinator!r}")
    if isinstance(num_processes, bool) or int(num_processes) < 1:
        raise ValueError(f"num_processes must be a positive integer, got {num_processes!r}")
    if not 0 <= int(process_id) < int(num_processes):
        raise ValueError(f"process_id must be in [0, {num_processes}), got {process_id!r}")
    jax.distributed.initialize(coordinator_address=str(coordinator),
                               num_processes=int(num_processes), process_id=int(process_id))


def to_host(x) -> np.ndarray:
    """A (possibly sharded over several processes) array as a NumPy array on this process:
    the whole array, gathered from every process when some of it lives elsewhere."""
    if isinstance(x, jax.Array) and not x.is_fully_addressable:
        from jax.experimental import multihost_utils

        return np.asarray(multihost_utils.process_allgather(x, tiled=True))
    return np.asarray(x)


def team_mesh(devices=None) -> Mesh:
    """A 1-D mesh over `devices` (default: all of `jax.devices()`) with axis ``"teams"``."""
    devices = jax.devices() if devices is None else list(devices)
    if not devices:
        raise ValueError("devices must hold at least one device")
    return Mesh(np.asarray(devices), (AXIS,))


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

    return map_leaves(tree, in_axes, grow), B


def _shardings(mesh: Mesh):
    """``(split, replicated)`` shardings on `mesh`, for batched and shared leaves."""
    return NamedSharding(mesh, PartitionSpec(AXIS)), NamedSharding(mesh, PartitionSpec())


def shard_teams(tree, mesh: Mesh, in_axes=0):
    """Place `tree` (leading axis = teams) on `mesh`, split along the teams axis; leaves
    that `in_axes` marks shared are replicated."""
    split, whole = _shardings(mesh)
    return jax.device_put(tree, map_leaves(tree, in_axes, lambda _: split, lambda _: whole))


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
    # the in_axes tree is not hashable; its flattening (None leaves kept) is
    leaves, treedef = jax.tree_util.tree_flatten(in_axes, is_leaf=lambda a: a is None)
    return _sharded_simulator(config, mesh, tuple(leaves), treedef)


@functools.lru_cache(maxsize=32)
def _sharded_simulator(config: SimConfig, mesh: Mesh, axes_leaves: tuple, axes_def):
    in_axes = axes_def.unflatten(axes_leaves)
    in_specs = jax.tree_util.tree_map(lambda a: PartitionSpec() if a is None
                                      else PartitionSpec(AXIS), in_axes,
                                      is_leaf=lambda a: a is None)
    in_shardings = jax.tree_util.tree_map(lambda spec: NamedSharding(mesh, spec), in_specs,
                                          is_leaf=lambda a: isinstance(a, PartitionSpec))
    # Every device rolls out its own slice of teams as one local program (shard_map): the
    # solver's data-dependent loops ("is any lane of the batch still busy", gathered lanes)
    # then stay on the device instead of being partitioned with a collective per iteration.
    local = jax.shard_map(
        lambda s: jax.vmap(lambda one: rollout(one, config), in_axes=(in_axes,))(s),
        mesh=mesh, in_specs=(in_specs,), out_specs=PartitionSpec(AXIS), check_vma=False)
    return jax.jit(local, in_shardings=(in_shardings,),
                   out_shardings=NamedSharding(mesh, PartitionSpec(AXIS)))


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
