"""A seeded generator of hostile payloads for every message type (used by the fuzz tests).

Each payload starts from a valid message and breaks it one way: a field replaced by a value
of the wrong kind (nested lists and maps, unhashable values where a dtype or key belongs,
huge or negative numbers, NaN, bytes), a field dropped or added, a wrong tag or schema version,
a cut-off or random byte string. Whether a payload is invalid is not assumed: callers decode it
themselves and count only the ones ``decode`` rejects.
"""

from __future__ import annotations

import random

import msgpack
import numpy as np

from common.protocol.messages import (
    Control,
    Credit,
    LabelReply,
    LabelRequest,
    Message,
    Metrics,
    RunInfo,
    TransitionChunk,
    Weights,
    encode,
)


def valid_examples(run: str = "r") -> dict[type[Message], Message]:
    n, size = 3, 8
    z = np.zeros
    start = z(n, bool)
    start[0] = True
    imgs = z((2, size, size, 3), np.uint8)
    return {
        TransitionChunk: TransitionChunk(
            run=run, actor="fuzz", incarnation="f", seq=0, policy_version=0, obs=z((n, 4), np.float32),
            action=z((n, 4), np.float32), reward=z(n, np.float32), dense_reward=z(n, np.float32),
            next_obs=z((n, 4), np.float32), terminated=z(n, bool), truncated=z(n, bool), success=z(n, bool),
            episode=z(n, np.int64), episode_start=start, next_image=z((n, size, size, 3), np.uint8),
            start_images=z((1, size, size, 3), np.uint8), next_truth=z((n, 2), np.float32),
            start_truth=z((1, 2), np.float32)),
        Credit: Credit(acked={"a/b": 1}, env_steps=1, updates=1),
        Weights: Weights(kind="policy", version=1, tensors={"w": z((2, 2), np.float32)}, meta={"x": 1}),
        LabelRequest: LabelRequest(run=run, request_id="q", task="button-press", goal="Press a button.",
                                   images0=imgs, images1=imgs, truth0=z((2, 2), np.float32),
                                   truth1=z((2, 2), np.float32)),
        LabelReply: LabelReply(request_id="q", labels=[0, 1], backend="oracle"),
        Metrics: Metrics(source="fuzz", env_step=1, wall_time=0.0, values={"a": 1.0}),
        RunInfo: RunInfo(run=run, config_yaml="run: {}\n"),
        Control: Control(command="stop", reason="fuzz"),
    }


def _garbage(rng: random.Random, depth: int = 0):
    """A value of any wire kind, often nested, often unhashable."""
    pick = rng.randrange(16 if depth < 3 else 9)
    if pick == 0:
        return None
    if pick == 1:
        return rng.choice([True, False])
    if pick == 2:
        return rng.choice([0, -1, 1, 2**31, 2**63 - 1, -2**63, 2**64 - 1])
    if pick == 3:
        return rng.choice([0.0, -0.0, float("nan"), float("inf"), -float("inf"), 1e308, 3.5])
    if pick == 4:
        return rng.choice(["", "stop", "uint8", "a/b", "x" * 300, "\u00e9\u0000", "pbrs/*"])
    if pick == 5:
        return bytes(rng.randrange(256) for _ in range(rng.randrange(12)))
    if pick == 6:
        return {"dtype": [rng.choice(["uint8", "float32"])], "shape": [1], "data": b"\0"}      # unhashable dtype
    if pick == 7:
        return {"dtype": {"k": "float32"}, "shape": {"a": 1}, "data": [1, 2]}
    if pick == 8:
        return {"dtype": "float32", "shape": [rng.choice([-1, 2**40, 3])], "data": b"\0" * rng.randrange(16)}
    if pick in (9, 10, 11):
        return [_garbage(rng, depth + 1) for _ in range(rng.randrange(4))]
    return {rng.choice(["a", "dtype", "shape", "data", "t", "v", ""]): _garbage(rng, depth + 1)
            for _ in range(rng.randrange(4))}


def payloads(kind: type[Message], count: int, seed: int, run: str = "r"):
    """``count`` hostile payloads built from a valid ``kind`` message."""
    rng = random.Random(seed)
    base = msgpack.unpackb(encode(valid_examples(run)[kind]), raw=False)
    fields = [k for k in base if k not in ("t", "v")]
    for _ in range(count):
        how = rng.randrange(10)
        body = dict(base)
        if how <= 4:                                   # one field of the wrong kind
            body[rng.choice(fields)] = _garbage(rng)
        elif how == 5:                                 # a nested structure inside a field
            f = rng.choice(fields)
            body[f] = {"inner": [body[f], _garbage(rng)]} if rng.random() < 0.5 else [body[f], [body[f]]]
        elif how == 6:                                 # a field missing, or one too many
            if rng.random() < 0.5:
                body.pop(rng.choice(fields))
            else:
                body[rng.choice(["extra", "x", "T"])] = _garbage(rng)
        elif how == 7:                                 # wrong tag or schema version
            body[rng.choice(["t", "v"])] = _garbage(rng)
        if how == 8:                                   # cut off
            raw = msgpack.packb(body, use_bin_type=True)
            yield raw[: rng.randrange(max(1, len(raw)))]
        elif how == 9:                                 # not msgpack at all / not a map
            yield rng.choice([bytes(rng.randrange(256) for _ in range(rng.randrange(40))),
                              msgpack.packb([1, 2, 3]), msgpack.packb("stop")])
        else:
            yield msgpack.packb(body, use_bin_type=True)
