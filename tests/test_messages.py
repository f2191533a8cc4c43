"""Every message type round-trips; malformed payloads are rejected with a reason, never a crash."""

import msgpack
import numpy as np
import pytest

from common.protocol.messages import (
    MESSAGE_TYPES,
    Control,
    Credit,
    LabelReply,
    LabelRequest,
    MessageRejected,
    Metrics,
    RunInfo,
    TransitionChunk,
    Weights,
    decode,
    encode,
)


def chunk(n=3, k=1, size=8) -> TransitionChunk:
    rng = np.random.default_rng(0)
    start = np.zeros(n, bool)
    start[0] = k > 0
    return TransitionChunk(
        run="r", actor="actor-0", incarnation="abc", seq=4, policy_version=2,
        obs=rng.normal(size=(n, 39)).astype(np.float32), action=rng.normal(size=(n, 4)).astype(np.float32),
        reward=np.zeros(n, np.float32), dense_reward=np.ones(n, np.float32),
        next_obs=rng.normal(size=(n, 39)).astype(np.float32), terminated=np.zeros(n, bool),
        truncated=np.zeros(n, bool), success=np.zeros(n, bool), episode=np.zeros(n, np.int64), episode_start=start,
        next_image=rng.integers(0, 256, (n, size, size, 3), dtype=np.uint8),
        start_images=rng.integers(0, 256, (k, size, size, 3), dtype=np.uint8),
        next_truth=rng.random((n, 2)).astype(np.float32), start_truth=rng.random((k, 2)).astype(np.float32))


def examples():
    imgs = np.zeros((2, 8, 8, 3), np.uint8)
    return [
        chunk(),
        Credit(acked={"actor-0/abc": 3}, env_steps=100, updates=50),
        Weights(kind="policy", version=3, env_steps=10, tensors={"w": np.ones((2, 2), np.float32)}, meta={"u": 1}),
        LabelRequest(run="r", request_id="q1", task="button-press", goal="Press a button.", images0=imgs,
                     images1=imgs + 1, truth0=np.zeros((2, 2), np.float32), truth1=np.ones((2, 2), np.float32)),
        LabelReply(request_id="q1", labels=[0, 1], backend="oracle"),
        Metrics(source="learner", env_step=5, wall_time=1.5, values={"a": 1.0}),
        RunInfo(run="r", config_yaml="run: {}\n"),
        Control(command="stop", reason="done"),
    ]


def test_every_type_has_an_example():
    assert {type(m) for m in examples()} == set(MESSAGE_TYPES)


@pytest.mark.parametrize("msg", examples(), ids=lambda m: m.TAG)
def test_round_trip(msg):
    back = decode(encode(msg), type(msg))
    for name in type(msg).model_fields:
        a, b = getattr(msg, name), getattr(back, name)
        if isinstance(a, np.ndarray):
            assert a.dtype == b.dtype and np.array_equal(a, b)
        elif isinstance(a, dict) and a and isinstance(next(iter(a.values())), np.ndarray):
            assert all(np.array_equal(a[k], b[k]) for k in a)
        else:
            assert a == b


def test_wrong_type_tag_rejected():
    with pytest.raises(MessageRejected, match="expected 'credit'"):
        decode(encode(Control(command="stop")), Credit)


def test_wrong_schema_version_rejected():
    body = msgpack.unpackb(encode(Control(command="stop")))
    body["v"] = 99
    with pytest.raises(MessageRejected, match="schema version"):
        decode(msgpack.packb(body), Control)


@pytest.mark.parametrize("payload", [b"", b"\xc1", b"not msgpack at all \xff\xfe", msgpack.packb([1, 2, 3])])
def test_garbage_rejected(payload):
    with pytest.raises(MessageRejected):
        decode(payload, Metrics)


def _tamper(msg, **changes):
    body = msgpack.unpackb(encode(msg))
    body.update(changes)
    return msgpack.packb(body, use_bin_type=True)


def test_array_with_wrong_byte_count_rejected():
    c = chunk()
    bad = {"dtype": "float32", "shape": [3, 39], "data": b"\0" * 10}
    with pytest.raises(MessageRejected, match="obs"):
        decode(_tamper(c, obs=bad), TransitionChunk)


def test_object_dtype_rejected():
    c = chunk()
    bad = {"dtype": "object", "shape": [3], "data": b"\0" * 24}
    with pytest.raises(MessageRejected, match="not allowed"):
        decode(_tamper(c, reward=bad), TransitionChunk)


def test_inconsistent_rows_rejected():
    c = chunk()
    other = chunk(n=2)
    body = msgpack.unpackb(encode(c))
    body["reward"] = msgpack.unpackb(encode(other))["reward"]
    with pytest.raises(MessageRejected, match="rows"):
        decode(msgpack.packb(body, use_bin_type=True), TransitionChunk)


def test_missing_start_image_rejected():
    c = chunk(k=1)
    no_start = chunk(k=0)
    body = msgpack.unpackb(encode(c))
    body["start_images"] = msgpack.unpackb(encode(no_start))["start_images"]
    with pytest.raises(MessageRejected, match="episode starts"):
        decode(msgpack.packb(body, use_bin_type=True), TransitionChunk)


def test_non_finite_rejected_and_label_values_checked():
    c = chunk()
    obs = c.obs.copy()
    obs[0, 0] = np.nan
    bad = {"dtype": "float32", "shape": list(obs.shape), "data": obs.tobytes()}
    with pytest.raises(MessageRejected, match="non-finite"):
        decode(_tamper(c, obs=bad), TransitionChunk)
    with pytest.raises(MessageRejected, match="labels"):
        decode(_tamper(LabelReply(request_id="q", labels=[0], backend="x"), labels=[2]), LabelReply)


def test_extra_field_rejected():
    with pytest.raises(MessageRejected):
        decode(_tamper(Control(command="stop"), surprise=1), Control)
