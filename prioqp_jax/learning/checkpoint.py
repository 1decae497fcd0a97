"""Checkpoints of trained value networks: msgpack payload + JSON header, validated on load.

File layout (format version 2; one ``.msgpack`` file, written with flax.serialization):

    {"magic":   "prioqp-value-network",
     "header":  <canonical JSON text: format_version, task, network, features, input_dim,
                 param_dtype, fvi, cost, metrics>,
     "payload": <msgpack bytes of the flax parameter state dict>,
     "sha256":  <hex SHA-256 of the UTF-8 header text, one NUL byte, and the payload>}

The checksum covers the whole header as well as the weights: the header carries numbers
the tasks use (the cost's state weight is q's factor), so a flipped bit there must not load
any more than one in the weights. "Canonical" is ``json.dumps(header, indent=1,
sort_keys=True)``; the text is re-serialised on load and must match, so one header has one
text and one checksum.

Loading checks, in order: the bytes parse as msgpack; the magic string; the header parses
as a JSON object; its format version is 2 (version 1 files, whose checksum covered only the
payload, are refused with a message saying so); the checksum; the canonical form; every
header field's type and range (`validate_header`); the task; the payload parses; and its
tree structure, shapes, dtypes and finiteness equal those of a freshly initialised network
built from the header's configuration. Every failure is a `ValueError` naming the file and
the field or check that failed. A human-readable copy of the header is also written next to
it as ``.json``.
"""

from __future__ import annotations

import hashlib
import json
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from flax import serialization

from prioqp_jax.learning.networks import (
    HEADS,
    EdgeFeatures,
    NetworkConfig,
    RadialFeatures,
    StateFeatures,
    ValueNetwork,
)
from prioqp_jax.outputs import output_set

MAGIC = "prioqp-value-network"
FORMAT_VERSION = 2
PARAM_DTYPES = ("float32", "float64")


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
    }
    validate_header(header, f"checkpoint {path}")
    header_text = canonical_header_text(header)
    blob = serialization.msgpack_serialize(
        {"magic": MAGIC, "header": header_text, "payload": payload,
         "sha256": checksum(header_text, payload)}
    )
    with output_set(outputs) as outs:
        outs.write_bytes(path, blob)
        if sidecar:
            outs.write_text(path.with_suffix(".json"), header_text + "\n")
    return path


def canonical_header_text(header: dict) -> str:
    """The one JSON text of a header that the checksum covers (sorted keys, indent 1)."""
    return json.dumps(header, indent=1, sort_keys=True)


def checksum(header_text: str, payload: bytes) -> str:
    """Hex SHA-256 of the UTF-8 header text, a NUL byte, and the payload.

    JSON text never holds a raw NUL (json escapes control characters), so the separator
    fixes where the header ends and the payload begins.
    """
    return hashlib.sha256(header_text.encode("utf-8") + b"\0" + payload).hexdigest()


# --------------------------------------------------------------------------- header fields


def _number(v) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)


def _integer(v) -> bool:
    return isinstance(v, int) and not isinstance(v, bool)


def _check(ok: bool, where: str, field: str, need: str, value) -> None:
    if not ok:
        shown = repr(value)
        shown = shown if len(shown) <= 60 else shown[:57] + "..."
        raise ValueError(f"{where}: header field {field!r} must be {need}, got {shown}")


def _check_keys(d, where: str, field: str, required: set, optional: frozenset = frozenset()):
    _check(isinstance(d, dict), where, field, "a JSON object", d)
    missing = sorted(required - set(d))
    if missing:
        raise ValueError(f"{where}: header field {field!r} lacks {missing[0]!r}")
    unknown = sorted(set(d) - required - optional)
    if unknown:
        raise ValueError(f"{where}: header field {field!r} has an unknown entry {unknown[0]!r}")


def _check_matrix(v, where: str, field: str, nonneg: bool = False) -> None:
    ok = (isinstance(v, list) and len(v) > 0
          and all(isinstance(r, list) and len(r) == len(v) for r in v)
          and all(_number(a) and (a >= 0 or not nonneg) for r in v for a in r))
    _check(ok, where, field, f"a square matrix of finite{' non-negative' if nonneg else ''} "
           "numbers", v)


_HEADER_FIELDS = {"format_version", "task", "network", "features", "input_dim",
                  "param_dtype", "fvi", "cost", "metrics"}
_NETWORK_FIELDS = {"hidden", "out_dim", "head", "eps", "scale", "pd"}
_FEATURE_FIELDS = {"state": {"kind", "scale"}, "radial": {"kind", "scale", "delta"},
                   "edges": {"kind", "edges", "robot_dim", "scale"}}


def validate_header(header, where: str = "checkpoint") -> None:
    """Check every field of a checkpoint header: its type and range.

    Fields: format_version (int), task (non-empty str), network (`NetworkConfig`'s fields:
    hidden widths >= 1, out_dim >= 1, head in HEADS, eps and scale > 0, pd >= 0),
    features (kind state / radial / edges with scale > 0, delta > 0, edges as pairs of
    distinct robot indices >= 0, robot_dim >= 1), input_dim (int >= 1), param_dtype
    (float32 or float64), fvi / metrics (JSON objects) and cost (a JSON object whose
    entries the learned tasks read are checked: c and state_weight finite >= 0, box
    finite > 0, Q a finite square matrix, W a finite non-negative square matrix, R "I" or
    a finite square matrix). Unknown fields are refused.

    Raises:
        ValueError: naming the first field that is missing, unknown, or out of range.
    """
    _check_keys(header, where, "header", _HEADER_FIELDS)
    h = header
    _check(_integer(h["format_version"]), where, "format_version", "an integer",
           h["format_version"])
    _check(isinstance(h["task"], str) and h["task"] != "", where, "task",
           "a non-empty string", h["task"])
    net = h["network"]
    _check_keys(net, where, "network", _NETWORK_FIELDS)
    _check(isinstance(net["hidden"], list) and all(_integer(w) and w >= 1
                                                   for w in net["hidden"]),
           where, "network.hidden", "a list of integers >= 1", net["hidden"])
    _check(_integer(net["out_dim"]) and net["out_dim"] >= 1, where, "network.out_dim",
           "an integer >= 1", net["out_dim"])
    _check(net["head"] in HEADS, where, "network.head", f"one of {HEADS}", net["head"])
    for k in ("eps", "scale"):
        _check(_number(net[k]) and net[k] > 0, where, f"network.{k}",
               "a finite number > 0", net[k])
    _check(_number(net["pd"]) and net["pd"] >= 0, where, "network.pd",
           "a finite number >= 0", net["pd"])
    feat = h["features"]
    _check(isinstance(feat, dict) and feat.get("kind") in _FEATURE_FIELDS, where,
           "features.kind", f"one of {tuple(_FEATURE_FIELDS)}",
           feat.get("kind") if isinstance(feat, dict) else feat)
    _check_keys(feat, where, "features", _FEATURE_FIELDS[feat["kind"]])
    _check(_number(feat["scale"]) and feat["scale"] > 0, where, "features.scale",
           "a finite number > 0", feat["scale"])
    if "delta" in feat:
        _check(_number(feat["delta"]) and feat["delta"] > 0, where, "features.delta",
               "a finite number > 0", feat["delta"])
    if "edges" in feat:
        _check(isinstance(feat["edges"], list) and all(
            isinstance(e, list) and len(e) == 2 and all(_integer(i) and i >= 0 for i in e)
            and e[0] != e[1] for e in feat["edges"]), where, "features.edges",
            "a list of [i, j] pairs of distinct robot indices >= 0", feat["edges"])
        _check(_integer(feat["robot_dim"]) and feat["robot_dim"] >= 1, where,
               "features.robot_dim", "an integer >= 1", feat["robot_dim"])
    _check(_integer(h["input_dim"]) and h["input_dim"] >= 1, where, "input_dim",
           "an integer >= 1", h["input_dim"])
    _check(h["param_dtype"] in PARAM_DTYPES, where, "param_dtype", f"one of {PARAM_DTYPES}",
           h["param_dtype"])
    for k in ("fvi", "metrics", "cost"):
        _check(isinstance(h[k], dict), where, k, "a JSON object", h[k])
    cost = h["cost"]
    for k in ("c", "state_weight"):
        if k in cost:
            _check(_number(cost[k]) and cost[k] >= 0, where, f"cost.{k}",
                   "a finite number >= 0", cost[k])
    if "box" in cost:
        _check(_number(cost["box"]) and cost["box"] > 0, where, "cost.box",
               "a finite number > 0", cost["box"])
    if "Q" in cost:
        _check_matrix(cost["Q"], where, "cost.Q")
    if "W" in cost:
        _check_matrix(cost["W"], where, "cost.W", nonneg=True)
    if "R" in cost and cost["R"] != "I":
        _check_matrix(cost["R"], where, "cost.R")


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
    text, payload = outer.get("header"), outer.get("payload")
    if not isinstance(text, str) or not isinstance(payload, bytes):
        raise ValueError(f"{where} is corrupted: its header or payload is missing")
    try:
        header = json.loads(text)
    except (ValueError, RecursionError) as err:
        raise ValueError(f"{where} has a corrupted header (not JSON): {err}") from err
    if not isinstance(header, dict):
        raise ValueError(f"{where} has a corrupted header (not a JSON object)")
    version = header.get("format_version")
    if version == 1:
        raise ValueError(
            f"{where} has format version 1, whose checksum does not cover the header; this "
            f"prioqp_jax reads version {FORMAT_VERSION} only (retrain with `prioqp train`)"
        )
    if version != FORMAT_VERSION:
        raise ValueError(
            f"{where} has format version {version!r}; this prioqp_jax reads version "
            f"{FORMAT_VERSION} (retrain with `prioqp train`)"
        )
    digest = outer.get("sha256")
    if set(outer) != {"magic", "header", "payload", "sha256"} or not isinstance(digest, str):
        raise ValueError(f"{where} is corrupted: unexpected fields {sorted(map(str, outer))}")
    if digest != checksum(text, payload):
        raise ValueError(f"{where} is corrupted: the header and parameters fail their checksum")
    if text != canonical_header_text(header):
        raise ValueError(f"{where} has a header that is not in canonical form")
    validate_header(header, where)
    if expect_task is not None and header["task"] != expect_task:
        raise ValueError(f"{where} holds task {header['task']!r}, expected {expect_task!r}")
    try:
        net = ValueNetwork(
            features_from_dict(header["features"]), NetworkConfig.from_dict(header["network"])
        )
        template = _template(net, header["input_dim"], jnp.dtype(header["param_dtype"]))
    except (KeyError, TypeError, ValueError) as err:
        raise ValueError(f"{where} has an invalid configuration: {err}") from err
    try:
        state = serialization.msgpack_restore(payload)
    except Exception as err:  # msgpack raises several types on garbage
        raise ValueError(f"{where} has a parameter payload that does not parse: {err}") from err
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
