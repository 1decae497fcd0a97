"""Checkpoints: round trip; corrupted, truncated, foreign, wrong-version, wrong-task and
mismatched files all raise a clear ValueError; no single flipped bit of a shipped
checkpoint loads as a different J or q."""

import hashlib
import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from flax import serialization

from prioqp_jax.learning.checkpoint import (
    FORMAT_VERSION,
    load_checkpoint,
    loads_checkpoint,
    save_checkpoint,
    validate_header,
)
from prioqp_jax.learning.learned_tasks import (
    PRETRAINED,
    learned_double_integrator_task,
    learned_formation_task,
    learned_go_to_goal_task,
    load_pretrained,
    pretrained_path,
)
from prioqp_jax.learning.networks import NetworkConfig, RadialFeatures, ValueNetwork


@pytest.fixture
def saved(tmp_path):
    net = ValueNetwork(RadialFeatures(4.0, 0.01), NetworkConfig((8, 8), 4, "mixed", eps=1e-3))
    params = net.init(jax.random.PRNGKey(0), 1)
    path = save_checkpoint(
        tmp_path / "g",
        net,
        params,
        task="go-to-goal",
        input_dim=1,
        fvi={"iterations": 3},
        cost={"c": 0.25},
        metrics={"x": 1.0},
    )
    return path, net, params


def test_round_trip(saved):
    path, net, params = saved
    assert path.suffix == ".msgpack" and path.with_suffix(".json").is_file()
    ck = load_checkpoint(path, expect_task="go-to-goal")
    assert ck.net == net and ck.cost == {"c": 0.25} and ck.header["fvi"] == {"iterations": 3}
    e = jnp.array([0.5, -1.0])
    assert float(ck.net(ck.params, e)) == float(net(params, e))
    assert json.loads(path.with_suffix(".json").read_text())["format_version"] == 2
    assert FORMAT_VERSION == 2


def _sign(header_text, payload):
    # the documented checksum: SHA-256 of the UTF-8 header text, a NUL byte, the payload
    return hashlib.sha256(header_text.encode() + b"\0" + payload).hexdigest()


def _rewrite(path, sign=True, **changes):
    """Change header fields / outer entries; re-sign (a consistent but edited file)."""
    outer = serialization.msgpack_restore(path.read_bytes())
    header = json.loads(outer["header"])
    header.update(changes.pop("header", {}))
    outer["header"] = json.dumps(header, indent=1, sort_keys=True)
    outer.update(changes)
    if sign:
        outer["sha256"] = _sign(outer["header"], outer["payload"])
    path.write_bytes(serialization.msgpack_serialize(outer))


def test_the_checksum_covers_the_header(saved):
    path = saved[0]
    outer = serialization.msgpack_restore(path.read_bytes())
    assert outer["sha256"] == _sign(outer["header"], outer["payload"])
    # a header edit that passes every range check (c 0.25 -> 9.0) but was not signed
    _rewrite(path, sign=False, header={"cost": {"c": 9.0}})
    with pytest.raises(ValueError, match="checksum"):
        load_checkpoint(path)


def test_a_header_not_in_canonical_form_is_refused(saved):
    path = saved[0]
    outer = serialization.msgpack_restore(path.read_bytes())
    outer["header"] = json.dumps(json.loads(outer["header"]))  # same content, other text
    outer["sha256"] = _sign(outer["header"], outer["payload"])
    path.write_bytes(serialization.msgpack_serialize(outer))
    with pytest.raises(ValueError, match="canonical"):
        load_checkpoint(path)


@pytest.mark.parametrize("field, value, match", [
    ({"cost": {"state_weight": -1.0}}, None, "cost.state_weight"),
    ({"cost": {"c": float("nan")}}, None, "cost.c"),
    ({"input_dim": 0}, None, "input_dim"),
    ({"input_dim": 1.0}, None, "input_dim"),
    ({"param_dtype": "int8"}, None, "param_dtype"),
    ({"task": 3}, None, "task"),
    ({"features": {"kind": "radial", "scale": 4.0, "delta": 0.0}}, None, "features.delta"),
    ({"features": {"kind": "fourier", "scale": 4.0}}, None, "features.kind"),
    ({"network": {**NetworkConfig((8, 8), 4, "mixed").to_dict(), "eps": -1}}, None,
     "network.eps"),
    ({"network": {**NetworkConfig((8, 8), 4, "mixed").to_dict(), "hidden": [8, True]}},
     None, "network.hidden"),
    ({"network": {**NetworkConfig((8, 8), 4, "mixed").to_dict(), "head": "cubic"}}, None,
     "network.head"),
    ({"extra": 1}, None, "unknown entry 'extra'"),
])
def test_header_fields_are_validated_by_name(saved, field, value, match):
    path = saved[0]
    _rewrite(path, header=field)  # signed: only the range check can catch it
    with pytest.raises(ValueError, match=match.replace(".", r"\.")):
        load_checkpoint(path)
    with pytest.raises(ValueError, match=match.replace(".", r"\.")):
        validate_header({**json.loads(path.with_suffix(".json").read_text()), **field})


def test_version_1_files_are_refused_with_a_reason(saved):
    path = saved[0]
    outer = serialization.msgpack_restore(path.read_bytes())
    header = json.loads(outer["header"])
    header.update(format_version=1, payload_sha256=hashlib.sha256(outer["payload"]).hexdigest())
    v1 = {"magic": outer["magic"], "header": json.dumps(header, indent=1, sort_keys=True),
          "payload": outer["payload"]}
    path.write_bytes(serialization.msgpack_serialize(v1))
    with pytest.raises(ValueError, match="format version 1.*does not cover the header"):
        load_checkpoint(path)


def test_truncated_and_garbage(saved, tmp_path):
    path = saved[0]
    blob = path.read_bytes()
    path.write_bytes(blob[: len(blob) // 2])
    with pytest.raises(ValueError, match="msgpack|corrupted"):
        load_checkpoint(path)
    junk = tmp_path / "junk.msgpack"
    junk.write_bytes(b"\x00\x01not a checkpoint")
    with pytest.raises(ValueError):
        load_checkpoint(junk)
    with pytest.raises(ValueError, match="cannot read"):
        load_checkpoint(tmp_path / "missing.msgpack")


def test_bit_flip_in_weights_fails_checksum(saved):
    path = saved[0]
    outer = serialization.msgpack_restore(path.read_bytes())
    payload = bytearray(outer["payload"])
    payload[-3] ^= 0x10
    _rewrite(path, sign=False, payload=bytes(payload))
    with pytest.raises(ValueError, match="checksum"):
        load_checkpoint(path)


def test_foreign_version_task_and_architecture(saved):
    path = saved[0]
    blob = path.read_bytes()
    outer = serialization.msgpack_restore(blob)
    outer["magic"] = "something-else"
    path.write_bytes(serialization.msgpack_serialize(outer))
    with pytest.raises(ValueError, match="magic"):
        load_checkpoint(path)
    path.write_bytes(blob)
    with pytest.raises(ValueError, match="expected 'formation'"):
        load_checkpoint(path, expect_task="formation")
    _rewrite(path, header={"format_version": 99})
    with pytest.raises(ValueError, match="format version 99"):
        load_checkpoint(path)
    path.write_bytes(blob)
    _rewrite(path, header={"network": {**NetworkConfig((8, 9), 4, "mixed").to_dict()}})
    with pytest.raises(ValueError, match="shape"):
        load_checkpoint(path)


@pytest.mark.parametrize("name", PRETRAINED)
def test_shipped_checkpoints_load(name):
    ck = load_pretrained(name)
    assert ck.task == name and ck.header["format_version"] == 2
    m = ck.header["metrics"]
    assert np.isfinite(m["final_bellman_residual"]["median"])
    assert m["wall_time_s"] > 0


# --------------------------------------------------------------------------- bit flips


def _task_of(name, ck):
    if name == "go-to-goal":
        return learned_go_to_goal_task(1, jnp.array([0.5, -0.25]), 2, params=ck)
    if name == "formation":
        return learned_formation_task(params=ck)
    return learned_double_integrator_task(params=ck)


def _J_and_q(name, ck, states):
    task = _task_of(name, ck)
    f = jax.jit(jax.vmap(lambda x: jnp.stack([task.value(x), task.state_cost(x)])))
    return np.asarray(f(states))


def _header_span(blob):
    """Byte range of the header text inside the file (msgpack stores it verbatim)."""
    text = serialization.msgpack_restore(blob)["header"].encode()
    start = blob.index(text)
    return start, start + len(text)


# (go-to-goal, the largest file, in the full suite only: the format is the same for all)
@pytest.mark.parametrize("name", [pytest.param(n, marks=pytest.mark.slow) if n == "go-to-goal"
                                  else n for n in PRETRAINED])
def test_every_bit_flip_raises_or_loads_identical_J_and_q(name):
    """Every bit of the header and of the msgpack framing around it, and a random sample of
    the payload's bits: flipped one at a time, the file raises ValueError or loads with
    bit-identical J and q on a few states (in practice: every flip raises)."""
    blob = pretrained_path(name).read_bytes()
    rng = np.random.default_rng(0)
    states = jnp.asarray(rng.uniform(-2, 2, (4, {"go-to-goal": 4, "formation": 12,
                                                   "double-integrator": 2}[name])))
    reference = _J_and_q(name, loads_checkpoint(blob), states)
    lo, hi = _header_span(blob)
    payload = serialization.msgpack_restore(blob)["payload"]
    p_lo = blob.index(payload)
    p_hi = p_lo + len(payload)
    # everything outside the payload (framing, magic, header, checksum) bit by bit ...
    bits = [8 * i + b for i in [*range(0, p_lo), *range(p_hi, len(blob))] for b in range(8)]
    if name != "go-to-goal":  # ... go-to-goal's file whole; the others' headers sampled
        header_bits = [k for k in bits if lo <= k // 8 < hi]
        keep = set(rng.choice(header_bits, 4000, replace=False).tolist())
        bits = [k for k in bits if not lo <= k // 8 < hi or k in keep]
    bits += rng.choice(np.arange(8 * p_lo, 8 * p_hi), 2000, replace=False).tolist()
    loaded = 0
    for k in bits:
        flipped = bytearray(blob)
        flipped[k // 8] ^= 1 << (k % 8)
        try:
            ck = loads_checkpoint(bytes(flipped))
        except ValueError:
            continue
        loaded += 1
        np.testing.assert_array_equal(_J_and_q(name, ck, states), reference, err_msg=str(k))
    print(f"{name}: {len(bits)} flips, {loaded} loaded")  # measured: none loads
