"""Checkpoints of trained value networks: msgpack payload + JSON header, validated on load.

File layout (one ``.msgpack`` file, written with flax.serialization):

    {"magic":   "prioqp-value-network",
     "header":  <JSON text: format_version, task, network, features, fvi, cost, metrics,
                 param_dtype, payload_sha256>,
     "payload": <msgpack bytes of the flax parameter state dict>}

Loading checks, in order: the bytes parse as msgpack; the magic string; the header parses
as JSON; the format version is one this code reads; the SHA-256 of the payload matches the
header (bit flips in the weights are caught, not silently used); the payload parses; and
its tree structure, shapes and dtypes equal those of a freshly initialised network built
from the header's configuration. Every failure is a `ValueError` naming the file and what
is wrong. A human-readable copy of the header is also written next to it as ``.json``.
"""

from __future__ import annotations

import hashlib
import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from flax import serialization

from prioqp_jax.learning.networks import (
    EdgeFeatures,
    NetworkConfig,
    RadialFeatures,
    StateFeatures,
    ValueNetwork,
)
from prioqp_jax.outputs import output_set

MAGIC = "prioqp-value-network"
FORMAT_VERSION = 1


@dataclass(frozen=True)
class Checkpoint:
    """A trained value network.

    Attributes:
        net: the static ValueNetwork (features + architecture).
        params: flax parameters (NumPy arrays).
        header: the full header dict (task, cost, fvi, metrics, ...).
    """

    net: ValueNetwork
    params: Any
    header: dict

    @property
    def task(self) -> str:
        return self.header["task"]

    @property
    def cost(self) -> dict:
        return self.header.get("cost", {})


def features_to_dict(f) -> dict:
    """JSON description of a feature map."""
    if isinstance(f, StateFeatures):
        return {"kind": "state", "scale": float(f.scale)}
    if isinstance(f, RadialFeatures):
        return {"kind": "radial", "scale": float(f.scale), "delta": float(f.delta)}
    if isinstance(f, EdgeFeatures):
        return {
            "kind": "edges",
            "edges": [list(map(int, e)) for e in f.edges],
            "robot_dim": int(f.robot_dim),
            "scale": float(f.scale),
        }
    raise ValueError(f"cannot serialise feature map {f!r}")


def features_from_dict(d: dict):
    """Inverse of `features_to_dict`."""
    kind = d.get("kind")
    if kind == "state":
        return StateFeatures(scale=float(d["scale"]))
    if kind == "radial":
        return RadialFeatures(scale=float(d["scale"]), delta=float(d["delta"]))
    if kind == "edges":
        return EdgeFeatures(
            edges=tuple(tuple(int(i) for i in e) for e in d["edges"]),
            robot_dim=int(d["robot_dim"]),
            scale=float(d["scale"]),
        )
    raise ValueError(f"unknown feature kind {kind!r}")


def _jsonable(x):
    if isinstance(x, dict):
        return {str(k): _jsonable(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_jsonable(v) for v in x]
    if isinstance(x, (np.floating, np.integer)):
        return x.item()
    if isinstance(x, np.ndarray):
        return x.tolist()
    return x


def save_checkpoint(
    path,
    net: ValueNetwork,
    params,
    *,
    task: str,
    input_dim: int,
    fvi: dict | None = None,
    cost: dict | None = None,
    metrics: dict | None = None,
    sidecar: bool = True,
    outputs=None,
) -> Path:
    """Write a checkpoint (and, if `sidecar`, a readable ``.json`` copy of its header).

    Both files are written to temporaries and renamed into place together
    (`prioqp_jax.outputs`), so an existing checkpoint is replaced whole or not at all.

    Args:
        path: target file; ".msgpack" is appended when missing.
        net: the network the params belong to.
        params: flax parameters.
        task: task name (checked by loaders that expect a given task).
        input_dim: feature size d the parameters were initialised with.
        fvi, cost, metrics: JSON-able dicts stored in the header.
        sidecar: also write the header as ``.json`` next to the checkpoint.
        outputs: an enclosing `prioqp_jax.outputs.OutputSet` to join (its owner commits
            it, e.g. with a run's other files); None writes these files on their own.
    Returns:
        the path written.
    """
    path = Path(path)
    if path.suffix != ".msgpack":
        path = path.with_suffix(".msgpack")
    params = jax.device_get(params)
    leaves = jax.tree_util.tree_leaves(params)
    payload = serialization.msgpack_serialize(serialization.to_state_dict(params))
    header = {
        "format_version": FORMAT_VERSION,
        "task": str(task),
        "network": net.config.to_dict(),
        "features": features_to_dict(net.features),
        "input_dim": int(input_dim),
        "param_dtype": str(np.asarray(leaves[0]).dtype) if leaves else "float32",
        "fvi": _jsonable(fvi or {}),
        "cost": _jsonable(cost or {}),
        "metrics": _jsonable(metrics or {}),
        "payload_sha256": hashlib.sha256(payload).hexdigest(),
    }
    header_text = json.dumps(header, indent=1, sort_keys=True)
    blob = serialization.msgpack_serialize(
        {"magic": MAGIC, "header": header_text, "payload": payload}
    )
    with output_set(outputs) as outs:
        outs.write_bytes(path, blob)
        if sidecar:
            outs.write_text(path.with_suffix(".json"), header_text + "\n")
    return path


def load_checkpoint(path, expect_task: str | None = None) -> Checkpoint:
    """Read and validate a checkpoint written by `save_checkpoint`.

    Args:
        path: the ``.msgpack`` file.
        expect_task: if given, the header's task must equal it.
    Raises:
        ValueError: unreadable, corrupted, wrong format version, wrong task, or parameters
            that do not match the configured architecture.
    """
    path = Path(path)
    try:
        blob = path.read_bytes()
    except OSError as err:
        raise ValueError(f"cannot read checkpoint {path}: {err}") from err
    return loads_checkpoint(blob, expect_task=expect_task, name=str(path))


def loads_checkpoint(blob: bytes, expect_task: str | None = None, name: str = "<bytes>"):
    """`load_checkpoint` from bytes."""
    where = f"checkpoint {name}"
    try:
        outer = serialization.msgpack_restore(blob)
    except Exception as err:  # msgpack raises several types on garbage
        raise ValueError(f"{where} is not a valid msgpack file (corrupted?): {err}") from err
    if not isinstance(outer, dict) or outer.get("magic") != MAGIC:
        raise ValueError(f"{where} is not a prioqp value-network checkpoint (bad magic)")
    try:
        header = json.loads(outer["header"])
        payload = outer["payload"]
    except (KeyError, TypeError, json.JSONDecodeError) as err:
        raise ValueError(f"{where} has a missing or corrupted header: {err}") from err
    version = header.get("format_version")
    if version != FORMAT_VERSION:
        raise ValueError(
            f"{where} has format version {version!r}; this prioqp_jax reads version "
            f"{FORMAT_VERSION} (retrain with `prioqp train`)"
        )
    if not isinstance(payload, bytes) or hashlib.sha256(payload).hexdigest() != header.get(
        "payload_sha256"
    ):
        raise ValueError(f"{where} is corrupted: the parameter payload fails its checksum")
    if expect_task is not None and header.get("task") != expect_task:
        raise ValueError(f"{where} holds task {header.get('task')!r}, expected {expect_task!r}")
    try:
        net = ValueNetwork(
            features_from_dict(header["features"]), NetworkConfig.from_dict(header["network"])
        )
        dtype = jnp.dtype(header.get("param_dtype", "float32"))
        template = _template(net, int(header["input_dim"]), dtype)
        state = serialization.msgpack_restore(payload)
    except (KeyError, TypeError, ValueError) as err:
        raise ValueError(f"{where} has an invalid configuration: {err}") from err
    params = _match(template, state, where)
    return Checkpoint(net=net, params=params, header=header)


def _match(template, state, where: str):
    """Restore `state` into the structure of `template`, checking shapes and dtypes."""
    t_flat = serialization.to_state_dict(template)
    t_paths = _flatten(t_flat)
    s_paths = _flatten(state) if isinstance(state, dict) else None
    if s_paths is None or set(s_paths) != set(t_paths):
        raise ValueError(
            f"{where}: parameter tree does not match the configured network "
            f"(expected {sorted(t_paths)[:4]}..., got {sorted(s_paths or {})[:4]}...)"
        )
    for k, tv in t_paths.items():
        sv = np.asarray(s_paths[k])
        if sv.shape != tuple(tv.shape) or sv.dtype != tv.dtype:
            raise ValueError(
                f"{where}: parameter {k} has shape {sv.shape} {sv.dtype}, the configured "
                f"network needs {tuple(tv.shape)} {tv.dtype}"
            )
        if not np.all(np.isfinite(sv)):
            raise ValueError(f"{where}: parameter {k} is not finite")
    return jax.device_get(serialization.from_state_dict(template, state))


def _template(net: ValueNetwork, input_dim: int, dtype):
    # Shapes and dtypes only (jax.eval_shape): no weights are computed, so validating a
    # checkpoint costs a trace, not an initialisation.
    return jax.eval_shape(lambda k: net.init(k, input_dim, dtype), jax.random.PRNGKey(0))


def _flatten(d, prefix=""):
    out = {}
    for k, v in d.items():
        key = f"{prefix}/{k}"
        if isinstance(v, dict):
            out.update(_flatten(v, key))
        else:
            out[key] = v
    return out


def check_params(net: ValueNetwork, params, input_dim: int, what: str = "params"):
    """Raise ValueError unless `params` fit `net` (same tree, shapes); returns them."""
    template = _template(net, input_dim, jnp.float32)
    try:
        state = serialization.to_state_dict(jax.device_get(params))
    except Exception as err:
        raise ValueError(f"{what}: not a parameter pytree: {err}") from err
    t_paths, s_paths = _flatten(serialization.to_state_dict(template)), _flatten(state)
    if set(t_paths) != set(s_paths):
        raise ValueError(f"{what} do not match the network's parameter tree")
    for k, tv in t_paths.items():
        if np.shape(s_paths[k]) != tuple(tv.shape):
            raise ValueError(f"{what}: {k} has shape {np.shape(s_paths[k])}, need {tv.shape}")
    return params
