"""Every message that crosses a process boundary, and its wire format.

Messages are pydantic models. On the wire a message is a msgpack map
``{"t": <type tag>, "v": <schema version>, **fields}``; numpy arrays travel as
``{"dtype": str, "shape": [..], "data": bytes}`` (raw bytes, no copy through lists).

``decode`` is the only way in: a payload that is not msgpack, carries another type
tag or schema version, fails validation — or makes validation fail in any other way (an
unhashable dtype, a nested map where a number belongs) — raises ``MessageRejected`` with a
reason, and nothing else.
Services count and log those rejections (see ``common.bus.transport``); they never crash.
"""

from __future__ import annotations

from typing import Annotated, Any, ClassVar, Literal, TypeVar

import msgpack
import numpy as np
from pydantic import BaseModel, ConfigDict, Field, PlainSerializer, PlainValidator, ValidationError

SCHEMA_VERSION = 1

# dtypes allowed on the wire: a closed list, so a hostile payload cannot ask for objects.
_DTYPES = frozenset({"uint8", "bool", "int32", "int64", "float32", "float64"})


class MessageRejected(ValueError):
    """A payload that is not a valid message of the expected type."""


def _array_in(value: Any) -> np.ndarray:
    if isinstance(value, np.ndarray):
        if value.dtype.name not in _DTYPES:
            raise ValueError(f"array dtype {value.dtype.name} not allowed")
        return value
    if not isinstance(value, dict) or set(value) != {"dtype", "shape", "data"}:
        raise ValueError("array must be a map with exactly dtype, shape, data")
    dtype, shape, data = value["dtype"], value["shape"], value["data"]
    if dtype not in _DTYPES:
        raise ValueError(f"array dtype {dtype!r} not allowed")
    if not isinstance(shape, (list, tuple)) or not all(isinstance(d, int) and d >= 0 for d in shape):
        raise ValueError(f"array shape {shape!r} is not a list of non-negative ints")
    if not isinstance(data, (bytes, bytearray, memoryview)):
        raise ValueError("array data must be bytes")
    expected = int(np.prod(shape, dtype=np.int64)) * np.dtype(dtype).itemsize
    if len(data) != expected:
        raise ValueError(f"array data has {len(data)} bytes, shape {shape} of {dtype} needs {expected}")
    return np.frombuffer(data, dtype=dtype).reshape(shape)


def _array_out(a: np.ndarray) -> dict[str, Any]:
    a = np.asarray(a)      # (np.ascontiguousarray would turn a 0-d array into shape (1,))
    return {"dtype": a.dtype.name, "shape": list(a.shape), "data": a.tobytes(order="C")}


Array = Annotated[np.ndarray, PlainValidator(_array_in), PlainSerializer(_array_out)]


class Message(BaseModel):
    model_config = ConfigDict(extra="forbid", arbitrary_types_allowed=True, frozen=True)
    TAG: ClassVar[str]
    # Fields added after a message type first shipped: sent only when they differ from their default, so
    # a peer of an older build (a long-running shared labeler, say) still reads every message that does
    # not use them — and refuses, saying which field, one that does.
    LATER_FIELDS: ClassVar[tuple[str, ...]] = ()


def _check_rows(n: int, **arrays: np.ndarray) -> None:
    for name, a in arrays.items():
        if a.shape[:1] != (n,):
            raise ValueError(f"{name} has {a.shape[:1]} rows, expected {n}")


class TransitionChunk(Message):
    """Consecutive env steps of one actor. Row i is (s_i, a_i, r_i, s'_i) with the image of s'_i.

    An episode that starts inside the chunk has ``episode_start[i]`` set; its reset image
    (the image of s_i) is the next row of ``start_images``, so the learner can compute
    Φ(s) for the first step of every episode.
    """

    TAG: ClassVar[str] = "transitions"
    run: str
    actor: str                  # stable actor id, e.g. "actor-0"
    incarnation: str            # random per process start: a restarted actor is a new stream
    seq: int = Field(ge=0)      # chunk number within this stream, from 0
    first_unacked: int = Field(0, ge=0)   # the sender's oldest chunk not yet acknowledged (all below it were)
    policy_version: int = Field(ge=0)
    obs: Array                  # (n, obs_dim) float32
    action: Array               # (n, act_dim) float32
    reward: Array               # (n,) float32, the paper's sparse reward
    dense_reward: Array         # (n,) float32, the environment's dense reward (baselines)
    next_obs: Array             # (n, obs_dim) float32
    terminated: Array           # (n,) bool
    truncated: Array            # (n,) bool
    success: Array              # (n,) bool
    episode: Array              # (n,) int64 episode index within this stream
    episode_start: Array        # (n,) bool
    next_image: Array           # (n, H, W, 3) uint8, image of s'
    start_images: Array         # (k, H, W, 3) uint8, k = episode_start.sum()
    next_truth: Array           # (n, 2) float32 [obj_to_goal, grip_to_obj] of s' (oracle only)
    start_truth: Array          # (k, 2) float32, the same for each start image
    env: int = Field(0, ge=0, lt=1000)    # which of the actor process's environments (actors.envs_per_actor)
    LATER_FIELDS: ClassVar[tuple[str, ...]] = ("env",)

    def model_post_init(self, _: Any) -> None:
        n = self.obs.shape[0]
        if n == 0:
            raise ValueError("empty chunk")
        _check_rows(n, action=self.action, reward=self.reward, dense_reward=self.dense_reward,
                    next_obs=self.next_obs, terminated=self.terminated, truncated=self.truncated,
                    success=self.success, episode=self.episode, episode_start=self.episode_start,
                    next_image=self.next_image, next_truth=self.next_truth)
        if self.next_image.dtype != np.uint8 or self.next_image.ndim != 4 or self.next_image.shape[-1] != 3:
            raise ValueError(f"next_image must be (n, H, W, 3) uint8, got {self.next_image.shape} {self.next_image.dtype}")
        k = int(self.episode_start.sum())
        if self.start_images.shape != (k, *self.next_image.shape[1:]):
            raise ValueError(f"start_images shape {self.start_images.shape} does not match {k} episode starts")
        if self.start_truth.shape != (k, 2) or self.next_truth.shape != (n, 2):
            raise ValueError("next_truth must be (n, 2) and start_truth (k, 2)")
        if self.obs.shape != self.next_obs.shape:
            raise ValueError("obs and next_obs differ in shape")
        for name in ("obs", "action", "reward", "next_obs", "next_truth", "start_truth"):
            if not np.isfinite(getattr(self, name)).all():
                raise ValueError(f"{name} has non-finite values")

    @property
    def steps(self) -> int:
        return int(self.obs.shape[0])

    def rows(self, start: int, stop: int | None = None) -> "TransitionChunk":
        """Rows ``start:stop`` (and the start images of the episodes that open among them)."""
        stop = self.steps if stop is None else min(stop, self.steps)
        if start <= 0 and stop >= self.steps:
            return self
        k0, k1 = int(self.episode_start[:start].sum()), int(self.episode_start[:stop].sum())
        names = ("obs", "action", "reward", "dense_reward", "next_obs", "terminated", "truncated", "success",
                 "episode", "episode_start", "next_image", "next_truth")
        return self.model_copy(update={**{r: getattr(self, r)[start:stop] for r in names},
                                       "start_images": self.start_images[k0:k1],
                                       "start_truth": self.start_truth[k0:k1]})

    @property
    def stream(self) -> str:
        """One environment's sequence of chunks: ``stream_name(actor, incarnation, env)``."""
        return stream_name(self.actor, self.incarnation, self.env)


def stream_name(actor: str, incarnation: str, env: int = 0) -> str:
    """The stream of environment ``env`` of one actor process: ``<actor>/<incarnation>`` for its first
    (the only one of a single-env actor), ``<actor>/<incarnation>/<env>`` for the others. Seqs, episode
    numbers, acknowledgements and re-sends are per stream; the name (``actor``) and its one incarnation
    (common/protocol/provenance.py) are the process's, shared by all its streams."""
    return f"{actor}/{incarnation}" if env == 0 else f"{actor}/{incarnation}/{env}"


class Credit(Message):
    """Learner → actors: which chunks have been trained on (bounded lag, replay ratio)."""

    TAG: ClassVar[str] = "credit"
    acked: dict[str, int]       # stream ("<actor>/<incarnation>[/<env>]") -> highest chunk seq fully trained on
    env_steps: int              # env steps ingested so far by the learner
    updates: int                # gradient updates so far
    incarnation: str = ""       # the learner's start id: receivers follow one learner (common/protocol/provenance.py)
    LATER_FIELDS: ClassVar[tuple[str, ...]] = ("incarnation",)


class Weights(Message):
    """Versioned network weights (policy π_θ or preference model r_ψ); receivers keep the newest."""

    TAG: ClassVar[str] = "weights"
    kind: Literal["policy", "potential"]
    version: int = Field(ge=1)
    incarnation: str = ""       # the publishing process's start id: versions compare within one incarnation
    env_steps: int = 0
    tensors: dict[str, Array]
    meta: dict[str, Any] = {}   # e.g. network shape, labels used


class LabelRequest(Message):
    """A batch of M image pairs to label; images0[i] is "Image 1", images1[i] is "Image 2"."""

    TAG: ClassVar[str] = "label_request"
    run: str
    request_id: str
    task: str
    goal: str
    images0: Array              # (m, H, W, 3) uint8
    images1: Array              # (m, H, W, 3) uint8
    truth0: Array               # (m, 2) float32 privileged [obj_to_goal, grip_to_obj]; oracle only
    truth1: Array
    env_step: int = Field(0, ge=0)   # the run's env step when the round was asked (its labeler metrics' step)
    order: Literal["single", "both"] = "single"   # both: the labeler asks each pair in both orders (debiasing)
    LATER_FIELDS: ClassVar[tuple[str, ...]] = ("order",)

    def model_post_init(self, _: Any) -> None:
        m = self.images0.shape[0]
        if m == 0:
            raise ValueError("no pairs")
        _check_rows(m, images1=self.images1, truth0=self.truth0, truth1=self.truth1)
        if self.images0.shape != self.images1.shape or self.images0.dtype != np.uint8:
            raise ValueError("images0 and images1 must be uint8 arrays of one shape")
        if self.truth0.shape != (m, 2) or self.truth1.shape != (m, 2):
            raise ValueError("truth arrays must be (m, 2)")


class LabelReply(Message):
    """Labels y ∈ {0: image 1 better, 1: image 2 better, -1: no preference} for each pair."""

    TAG: ClassVar[str] = "label_reply"
    request_id: str
    labels: list[Literal[0, 1, -1]]
    backend: str
    answers: list[str] = []     # raw model answers (VLM backends), for inspection
    parsed: list[bool] = []     # False: the answer held no label ("no label", sent as −1); empty: all parsed

    def model_post_init(self, _: Any) -> None:
        for name in ("answers", "parsed"):
            got = getattr(self, name)
            if got and len(got) != len(self.labels):
                raise ValueError(f"{name} has {len(got)} entries for {len(self.labels)} labels")


class Metrics(Message):
    """Scalar metrics from one service at one env step."""

    TAG: ClassVar[str] = "metrics"
    source: str
    env_step: int
    wall_time: float
    values: dict[str, float]
    incarnation: str = ""       # the reporting process's start id: the launcher follows one per source
    LATER_FIELDS: ClassVar[tuple[str, ...]] = ("incarnation",)


class RunInfo(Message):
    """The run's resolved config (YAML), served to processes that join a running run."""

    TAG: ClassVar[str] = "run_info"
    run: str
    config_yaml: str


class Control(Message):
    TAG: ClassVar[str] = "control"
    command: Literal["stop"]
    reason: str = ""
    incarnation: str = ""       # the sending launcher's start id: its liveliness token names it (common/bus/transport.py)
    LATER_FIELDS: ClassVar[tuple[str, ...]] = ("incarnation",)


M = TypeVar("M", bound=Message)

MESSAGE_TYPES: tuple[type[Message], ...] = (TransitionChunk, Credit, Weights, LabelRequest, LabelReply, Metrics,
                                           RunInfo, Control)


def encode(msg: Message) -> bytes:
    body = msg.model_dump(mode="python")
    for name in msg.LATER_FIELDS:
        if body.get(name) == type(msg).model_fields[name].default:
            del body[name]
    body["t"] = msg.TAG
    body["v"] = SCHEMA_VERSION
    return msgpack.packb(body, use_bin_type=True)


def decode(payload: bytes | bytearray | memoryview, expected: type[M]) -> M:
    """Parse and validate a payload as ``expected``; raise MessageRejected saying why not."""
    reason = None
    try:
        body = msgpack.unpackb(payload, raw=False, strict_map_key=True)
    except Exception as e:  # msgpack raises several unrelated exception types
        reason = f"not msgpack: {e}"
    if reason is not None:
        raise MessageRejected(reason)
    if not isinstance(body, dict):
        raise MessageRejected(f"not a map but {type(body).__name__}")
    tag, version = body.pop("t", None), body.pop("v", None)
    if tag != expected.TAG:
        raise MessageRejected(f"type {tag!r}, expected {expected.TAG!r}")
    if version != SCHEMA_VERSION:
        raise MessageRejected(f"schema version {version!r}, this build speaks {SCHEMA_VERSION}")
    # The reason is a plain string, raised after the except blocks: nothing of the validation error
    # (whose context holds the validator's frame, and so every caller's frame back to the Zenoh
    # callback) survives in a reference cycle — that kept rejected Zenoh queries alive until the
    # garbage collector ran, and their askers waiting for the final reply until their timeout.
    try:
        return expected.model_validate(body)
    except ValidationError as e:
        first = e.errors(include_context=False, include_input=False)[0]   # (its context holds the error's frames)
        where = ".".join(str(p) for p in first["loc"]) or "message"
        reason = f"{expected.TAG}: {where}: {first['msg']} ({e.error_count()} errors)"
        del first
    except Exception as e:  # noqa: BLE001 — any other failure of a hostile payload is a rejection too
        reason = f"{expected.TAG}: {type(e).__name__}: {e}"
    raise MessageRejected(reason)
