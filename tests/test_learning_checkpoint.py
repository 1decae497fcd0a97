"""Checkpoints: round trip; corrupted, truncated, foreign, wrong-version, wrong-task and
mismatched files all raise a clear ValueError."""

import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from flax import serialization

from prioqp_jax.learning.checkpoint import load_checkpoint, save_checkpoint
from prioqp_jax.learning.networks import NetworkConfig, RadialFeatures, ValueNetwork
from prioqp_jax.learning.tasks import PRETRAINED, load_pretrained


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
    assert json.loads(path.with_suffix(".json").read_text())["format_version"] == 1


def _rewrite(path, **changes):
    outer = serialization.msgpack_restore(path.read_bytes())
    header = json.loads(outer["header"])
    header.update(changes.pop("header", {}))
    outer["header"] = json.dumps(header)
    outer.update(changes)
    path.write_bytes(serialization.msgpack_serialize(outer))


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
    _rewrite(path, payload=bytes(payload))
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
    assert ck.task == name and ck.header["format_version"] == 1
    m = ck.header["metrics"]
    assert np.isfinite(m["final_bellman_residual"]["median"])
    assert m["wall_time_s"] > 0
