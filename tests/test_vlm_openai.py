"""`openai` backend against a real HTTP server on 127.0.0.1 (started here): requests, errors, garbage."""

import argparse
import threading
import time

import numpy as np
import pytest

from common.bus.transport import Bus
from common.config import LabelerSettings, load_config
from common.labeling import make_backend
from common.labeling.backend import PairBatch
from common.labeling.vlm import BackendUnavailable
from common.labeling.vlm.images import data_url
from common.labeling.vlm.openai_backend import OpenAIBackend
from common.protocol import keys
from common.protocol.messages import LabelReply, LabelRequest, Metrics
from testing.stub_server import Reply, StubChatServer, completion, images_in

# Waits on Zenoh and timeouts more than it computes: `make test-fast` runs these modules on a worker of their
# own (xdist group "net"), beside the workers that compute, so the waits overlap the work.
pytestmark = pytest.mark.xdist_group("net")


def settings(url, **kw) -> LabelerSettings:
    base = dict(backend="openai", base_url=url, model="Qwen/Qwen3-VL-8B-Instruct", request_timeout_s=5.0,
                retries=2, retry_backoff_s=0.01, concurrency=4, cache_path="", max_tokens=512,
                api_key_env="PBRS_TEST_VLM_KEY")
    base.update(kw)
    return LabelerSettings(**base)


def batch(n=2, size=12, task="button-press", goal="Press a button.", seed=0) -> PairBatch:
    rng = np.random.default_rng(seed)
    return PairBatch(goal=[goal] * n, images0=rng.integers(0, 255, (n, size, size, 3), dtype=np.uint8),
                     images1=rng.integers(0, 255, (n, size, size, 3), dtype=np.uint8),
                     truth0=np.full((n, 2), 0.123, np.float32), truth1=np.full((n, 2), 0.456, np.float32),
                     task=[task] * n, run=["r"] * n)


def test_requests_carry_both_images_the_prompt_and_the_sampling_settings(monkeypatch):
    monkeypatch.setenv("PBRS_TEST_VLM_KEY", "sk-test-123")
    with StubChatServer() as srv:
        b = batch(2, task="microwave", goal="Open the microwave door.")
        be = OpenAIBackend(settings(srv.url))
        out = be.label(b)
        assert len(srv.requests) == 2
        for body, hdr in zip(srv.requests, srv.headers):
            assert set(body) == {"model", "messages", "temperature", "top_p", "presence_penalty", "max_tokens",
                                 "n", "stream", "top_k", "repetition_penalty"}
            assert body["model"] == "Qwen/Qwen3-VL-8B-Instruct"
            assert (body["temperature"], body["top_p"], body["top_k"]) == (0.7, 0.8, 20)
            assert (body["repetition_penalty"], body["presence_penalty"], body["max_tokens"]) == (1.0, 1.5, 512)
            assert hdr.get("Authorization") == "Bearer sk-test-123"
            system, user = body["messages"]
            assert system["role"] == "system" and system["content"].startswith("You are an intelligent")
            types = [p["type"] for p in user["content"]]
            assert types == ["text", "image_url", "text", "image_url", "text"]
            assert user["content"][0]["text"].startswith("Goal description: Open the microwave door.")
            assert user["content"][1]["image_url"]["url"].startswith("data:image/png;base64,")
            assert "0.123" not in str(body) and "0.456" not in str(body)      # never the privileged state
        got = {images_in(body)[0].tobytes(): images_in(body) for body in srv.requests}
        for i in range(2):                            # the exact pixels, Image 1 then Image 2
            im1, im2 = got[b.images0[i].tobytes()]
            assert np.array_equal(im1, b.images0[i]) and np.array_equal(im2, b.images1[i])
        expected = [0 if b.images0[i].mean() > b.images1[i].mean() else 1 for i in range(2)]
        assert out.labels == expected and out.parsed == [True, True] and out.failed == [False, False]
        assert all("the answer is" in a for a in out.answers)


def test_no_key_no_authorization_header_and_hosted_api_mode(monkeypatch):
    monkeypatch.delenv("PBRS_TEST_VLM_KEY", raising=False)
    for var in ("OPENAI_API_KEY", "OPENAI_ORG_ID", "OPENAI_PROJECT_ID"):   # the client's own: never used
        monkeypatch.setenv(var, "from-the-client-environment")
    with StubChatServer() as srv:
        OpenAIBackend(settings(srv.url, extended_sampling=False)).label(batch(1))
        assert "Authorization" not in srv.headers[0]
        assert "from-the-client-environment" not in str(srv.headers[0].items())
        assert "top_k" not in srv.requests[0] and "repetition_penalty" not in srv.requests[0]
        system_less = srv.requests[0]["messages"]
        assert [m["role"] for m in system_less] == ["user"]        # Meta-World: no system prompt


def test_vllm_sampling_fields_reach_the_server_as_top_level_body_fields():
    with StubChatServer() as srv:
        OpenAIBackend(settings(srv.url, top_k=7, repetition_penalty=1.05, temperature=0.3)).label(batch(1))
        body = srv.requests[0]
        assert (body["top_k"], body["repetition_penalty"], body["temperature"]) == (7, 1.05, 0.3)
        assert "extra_body" not in body


def test_timeout_is_retried_then_answered():
    calls = []

    def respond(body):
        calls.append(1)
        return Reply(text="the answer is 0", delay_s=1.0 if len(calls) == 1 else 0.0)

    with StubChatServer(respond) as srv:
        be = OpenAIBackend(settings(srv.url, request_timeout_s=0.3))
        out = be.label(batch(1))
        assert out.labels == [0] and out.parsed == [True]
        assert len(calls) == 2
        assert be.stats == {"requests": 2, "retries": 1, "errors": 0}


def test_every_pair_timing_out_is_backend_unavailable_not_a_crash():
    with StubChatServer(lambda body: Reply(delay_s=1.0)) as srv:
        be = OpenAIBackend(settings(srv.url, request_timeout_s=0.2, retries=1))
        with pytest.raises(BackendUnavailable, match="no pair of 1"):
            be.label(batch(1))
        assert be.stats["errors"] == 1 and be.stats["requests"] == 2


def test_http_errors_retryable_and_not():
    state = {"n": 0}

    def respond(body):
        goal = body["messages"][0]["content"][-1]["text"]
        if "fail-400" in goal:
            return Reply(400, {"error": {"message": "bad image"}})
        state["n"] += 1
        if state["n"] == 1:
            return Reply(503, {"error": {"message": "loading"}}, headers={"Retry-After": "0"})
        return Reply(text="So the answer is -1.")

    with StubChatServer(respond) as srv:
        be = OpenAIBackend(settings(srv.url, concurrency=1))
        b = batch(2)
        b.goal = ["fail-400", "Press a button."]
        out = be.label(b)
        assert out.labels == [-1, -1]
        assert out.failed == [True, False] and out.parsed == [False, True]   # a failure is not "no difference"
        assert "HTTP 400" in out.answers[0]
        bodies = [r["messages"][0]["content"][-1]["text"] for r in srv.requests]
        assert sum("fail-400" in t for t in bodies) == 1                 # 400: not retried
        assert sum("fail-400" not in t for t in bodies) == 2             # 503: retried once


def test_a_server_that_is_down_is_backend_unavailable():
    with StubChatServer() as srv:
        url = srv.url
    be = OpenAIBackend(settings(url, retries=1))                 # nothing listens there any more
    with pytest.raises(BackendUnavailable, match="no pair of 1.*APIConnectionError"):
        be.label(batch(1))
    assert be.stats == {"requests": 2, "retries": 1, "errors": 1}
    be.close()


@pytest.mark.parametrize("retries,answered", [(2, True), (1, False)])
def test_http_and_body_retries_share_one_budget(retries, answered):
    replies = iter([Reply(503, {"error": {"message": "loading"}}), Reply(body=b"not json"),
                    Reply(text="So the answer is 1.")])
    with StubChatServer(lambda body: next(replies)) as srv:
        be = OpenAIBackend(settings(srv.url, retries=retries))
        if answered:
            assert be.label(batch(1)).labels == [1]
        else:
            with pytest.raises(BackendUnavailable, match="not JSON"):
                be.label(batch(1))
        assert len(srv.requests) == retries + 1                  # at most retries + 1 requests per pair
        assert be.stats == {"requests": retries + 1, "retries": retries, "errors": 0 if answered else 1}


def test_unauthorized_names_the_key_variable():
    with StubChatServer(lambda body: Reply(401, {"error": {"message": "invalid key"}})) as srv:
        be = OpenAIBackend(settings(srv.url))
        with pytest.raises(BackendUnavailable, match=r"HTTP 401.*PBRS_TEST_VLM_KEY"):
            be.label(batch(1))
        assert len(srv.requests) == 1


@pytest.mark.parametrize("reply,label,parsed,failed", [
    (Reply(body=b"<html>502 Bad Gateway</html>"), -1, False, True),          # not JSON: retried, then failed
    (Reply(body={"object": "chat.completion"}), -1, False, True),            # no choices
    (Reply(body={"choices": [{"message": "x"}]}), -1, False, True),           # message not an object
    (Reply(body=completion(None)), -1, False, False),                          # no content: an answer w/o label
    (Reply(text="I cannot tell which image is better."), -1, False, False),   # garbage text
    (Reply(text="The answer is 7."), -1, False, False),
    (Reply(body={"choices": [{"message": {"content": [{"type": "text", "text": "the answer is 1"}]}}]}),
     1, True, False),                                                          # content parts
])
def test_garbage_answers_are_no_label_never_a_crash(reply, label, parsed, failed):
    with StubChatServer(lambda body: reply) as srv:
        be = OpenAIBackend(settings(srv.url, retries=1))
        b = batch(2)
        b.goal = ["Press a button.", "Press a button."]
        try:
            out = be.label(b)
        except BackendUnavailable:
            assert failed                        # every pair failed: the labeler answers an error
            assert len(srv.requests) == 4        # each pair tried 1 + 1 times
            return
        assert out.labels == [label] * 2 and out.parsed == [parsed] * 2 and out.failed == [failed] * 2


def test_concurrency_is_bounded():
    with StubChatServer(lambda body: Reply(text="the answer is 1", delay_s=0.15)) as srv:
        be = OpenAIBackend(settings(srv.url, concurrency=2))
        be.label(batch(6))
        assert len(srv.requests) == 6
        assert srv.max_inflight == 2                           # two at once, never more
        be.close()


def test_an_image_held_twice_in_a_batch_is_encoded_once_and_sent_in_every_pair(monkeypatch):
    import common.labeling.vlm.openai_backend as ob

    encoded = []
    monkeypatch.setattr(ob, "data_url", lambda img, level: encoded.append(img.tobytes()) or data_url(img, level))
    frames = batch(3, size=16, seed=1).images0                  # three distinct frames
    order = [(0, 1), (1, 0), (2, 1), (0, 0), (2, 0), (1, 2)]    # as order=both and one trajectory ask
    b = PairBatch(goal=["Press a button."] * 6, images0=frames[[i for i, _ in order]],
                  images1=frames[[j for _, j in order]], truth0=np.zeros((6, 2), np.float32),
                  truth1=np.zeros((6, 2), np.float32), task=["button-press"] * 6, run=["r"] * 6)
    with StubChatServer() as srv:
        be = OpenAIBackend(settings(srv.url, concurrency=4))
        out = be.label(b)
        be.close()
    assert sorted(encoded) == sorted(f.tobytes() for f in frames)        # each frame encoded once
    assert out.failed == [False] * 6 and out.parsed == [True] * 6
    sent = sorted((images_in(body)[0].tobytes(), images_in(body)[1].tobytes()) for body in srv.requests)
    assert sent == sorted((frames[i].tobytes(), frames[j].tobytes()) for i, j in order)   # lossless, every pair


def test_behind_the_cache_each_image_is_hashed_once(tmp_path, monkeypatch):
    import common.labeling.vlm.cache as cache_module
    import common.labeling.vlm.images as images
    import common.labeling.vlm.openai_backend as ob

    hashed = []

    def counted(img):
        hashed.append(img.tobytes())
        return images.image_hash(img)

    monkeypatch.setattr(cache_module, "image_hash", counted)
    monkeypatch.setattr(ob, "image_hash", counted)
    b = batch(3, seed=4)
    b.images1[2] = b.images0[0]                                 # one frame in two pairs: shared, still
    with StubChatServer() as srv:
        be = make_backend(settings(srv.url, cache_path=str(tmp_path / "cache.sqlite")))
        out = be.label(b)
        be.close()
    assert out.failed == [False] * 3 and len(srv.requests) == 3
    assert len(hashed) == 6                                     # by the cache; the backend reuses them


def test_cached_pairs_never_reach_the_server_even_after_a_restart(tmp_path):
    path = tmp_path / "cache.sqlite"
    with StubChatServer() as srv:
        s = settings(srv.url, cache_path=str(path))
        b = batch(3)
        first = make_backend(s).label(b)
        assert len(srv.requests) == 3 and first.cached == [False] * 3
        again = make_backend(s).label(b)              # a new backend: the labeler restarted
        assert len(srv.requests) == 3
        assert again.labels == first.labels and again.answers == first.answers and again.cached == [True] * 3
        swapped = PairBatch(goal=b.goal, images0=b.images1, images1=b.images0, truth0=b.truth1, truth1=b.truth0,
                            task=b.task, run=b.run)
        make_backend(s).label(swapped)                # the other order is another query
        assert len(srv.requests) == 6


def test_labeler_service_over_zenoh_with_the_openai_backend(zenoh_router):
    from services import labeler

    with StubChatServer() as srv:
        cfg = load_config("paper", overrides=[
            f"zenoh.connect={zenoh_router.connect}", "labeler.name=vlm-t", "labeler.backend=openai",
            f"labeler.base_url={srv.url}", "labeler.cache_path=", "run.report_every_s=0.2",
            "labeler.retry_backoff_s=0.01", "run.follow_launcher=false"])
        stop = threading.Event()
        thread = threading.Thread(target=labeler.main, args=(cfg, argparse.Namespace(), stop), daemon=True)
        thread.start()
        client = Bus(zenoh_router, "run-a", "potential_trainer")
        metrics = []
        client.subscribe(keys.metrics("run-a", "labeler"), Metrics, metrics.append)
        try:
            rng = np.random.default_rng(3)
            imgs0 = rng.integers(0, 255, (4, 10, 10, 3), dtype=np.uint8)
            imgs1 = imgs0 // 2                       # darker: image 1 wins with the stub's rule
            truth0 = np.tile([[0.3141, 0.2718]], (4, 1)).astype(np.float32)   # image 1 truly better
            truth1 = np.tile([[0.9271, 0.2718]], (4, 1)).astype(np.float32)
            req = LabelRequest(run="run-a", request_id="q1", task="button-press", goal="Press a button.",
                               images0=imgs0, images1=imgs1, truth0=truth0, truth1=truth1)
            reply = None
            for _ in range(50):
                reply = client.request(keys.labeler_queries("vlm-t"), req, LabelReply, timeout_s=5.0)
                if reply is not None:
                    break
                time.sleep(0.1)
            assert reply is not None and reply.backend == "openai"
            assert reply.labels == [0] * 4 and reply.parsed == [True] * 4 and len(reply.answers) == 4
            # an empty goal is a counted rejection, and the labeler keeps serving
            bad = LabelRequest(run="run-a", request_id="q2", task="button-press", goal=" ",
                               images0=imgs0, images1=imgs1, truth0=truth0, truth1=truth1)
            assert client.request(keys.labeler_queries("vlm-t"), bad, LabelReply, timeout_s=2.0) is None
            slash = LabelRequest(**{**req.__dict__, "run": "a/b"})          # not a valid run namespace
            assert client.request(keys.labeler_queries("vlm-t"), slash, LabelReply, timeout_s=2.0) is None
            deadline = time.monotonic() + 10
            while time.monotonic() < deadline and not any(m.values.get("messages/rejected", 0) >= 2 for m in metrics):
                time.sleep(0.05)
            last = metrics[-1].values
            assert last["labeler/served"] == 4 and last["labeler/image1_fraction"] == 1.0
            assert last["labeler/truth_agreement"] == 1.0 and last["labeler/order_bias"] == -1.0
            assert last["labeler/parse_failures"] == 0 and last["messages/rejected"] >= 2
            assert thread.is_alive()
            assert "0.314" not in str(srv.requests) and "0.927" not in str(srv.requests)
        finally:
            stop.set()
            thread.join(5)
            client.close()


@pytest.mark.parametrize("level", [0, 1, 9])
def test_pngs_are_sent_at_the_configured_zlib_level_and_stay_lossless(level):
    import base64
    import zlib

    b = batch(2, size=16, seed=2)
    b.images0[:, :8] = 40                                     # half flat: compressible at levels > 0
    with StubChatServer() as srv:
        be = OpenAIBackend(settings(srv.url, concurrency=1, png_compress_level=level))
        be.label(b)
        be.close()
    body = srv.requests[0]
    assert images_in(body)[0].tobytes() == b.images0[0].tobytes() and images_in(body)[1].tobytes() == b.images1[0].tobytes()
    urls = [part["image_url"]["url"] for m in body["messages"] if isinstance(m["content"], list)
            for part in m["content"] if part.get("type") == "image_url"]
    png = base64.b64decode(urls[0].split(",", 1)[1])
    at = png.index(b"IDAT")
    idat = png[at + 4: at + 4 + int.from_bytes(png[at - 4:at], "big")]
    assert idat[1] >> 6 == {0: 0, 1: 0, 9: 3}[level]          # zlib header FLEVEL: fastest … max
    raw = 16 * (1 + 16 * 3)
    assert len(zlib.decompress(idat)) == raw
    assert (len(idat) > raw) == (level == 0)                  # level 0: stored, larger than the pixels


# ---------------------------------------------------------------- the http:// transport (common/labeling/vlm/http11.py)

def test_plain_http_goes_through_the_stdlib_transport_and_https_through_httpx():
    from common.labeling.vlm.http11 import StdlibTransport

    plain = OpenAIBackend(settings("http://127.0.0.1:9/v1"))
    tls = OpenAIBackend(settings("https://api.example.invalid/v1"))
    try:
        assert isinstance(plain._client._client._transport, StdlibTransport)
        assert not isinstance(tls._client._client._transport, StdlibTransport)
    finally:
        plain.close()
        tls.close()


def test_each_worker_keeps_one_connection_alive_across_batches():
    with StubChatServer() as srv:
        be = OpenAIBackend(settings(srv.url, concurrency=2))
        for seed in range(3):
            assert be.label(batch(4, seed=seed)).failed == [False] * 4
        be.close()
    assert len(srv.requests) == 12 and len(set(srv.peers)) <= 2          # 12 requests over at most 2 connections
    assert be.stats == {"requests": 12, "retries": 0, "errors": 0}


def test_a_server_restarted_between_batches_costs_no_request_and_no_retry():
    with StubChatServer() as srv:
        be = OpenAIBackend(settings(srv.url, concurrency=1))
        assert be.label(batch(2)).failed == [False, False]
        port = srv.port
    with StubChatServer(port=port) as again:                             # the idle connection is dead now
        out = be.label(batch(2, seed=1))
        be.close()
    assert out.failed == [False, False] and len(again.requests) == 2
    assert be.stats == {"requests": 4, "retries": 0, "errors": 0}


def test_connection_close_and_a_hang_up_open_a_new_connection():
    replies = iter([Reply(headers={"Connection": "close"}), Reply(hang_up=True)])

    with StubChatServer(lambda body: next(replies, Reply())) as srv:
        be = OpenAIBackend(settings(srv.url, concurrency=1))
        out = be.label(batch(3))
        be.close()
    assert out.failed == [False] * 3 and out.parsed == [True] * 3
    assert len(srv.requests) == 4                       # the hung-up request was sent again, by the client's retry
    assert be.stats == {"requests": 4, "retries": 1, "errors": 0}
    assert len(set(srv.peers)) == 3                     # closed after the 1st reply, and after the hang-up


def test_a_gzip_encoded_reply_is_decoded():
    import gzip
    import json

    body = gzip.compress(json.dumps(completion("so the answer is 1")).encode())
    with StubChatServer(lambda b: Reply(body=body, headers={"Content-Encoding": "gzip"})) as srv:
        be = OpenAIBackend(settings(srv.url, concurrency=1))
        out = be.label(batch(1))
        be.close()
    assert out.labels == [1] and out.parsed == [True]


def test_a_proxy_from_the_environment_still_carries_plain_http(monkeypatch):
    with StubChatServer() as target, StubChatServer() as proxy:
        for var in ("NO_PROXY", "no_proxy", "ALL_PROXY", "all_proxy", "http_proxy"):
            monkeypatch.delenv(var, raising=False)
        monkeypatch.setenv("HTTP_PROXY", f"http://127.0.0.1:{proxy.port}")
        be = OpenAIBackend(settings(target.url, concurrency=1))
        out = be.label(batch(1))
        be.close()
    assert out.parsed == [True]
    assert len(proxy.requests) == 1 and not target.requests             # httpx's transport, with its proxy


class RawServer:
    """A TCP server on 127.0.0.1 that reads each HTTP request whole and writes ``reply`` (raw bytes) back, then
    closes the connection: for answers no well-behaved server gives (a broken status line, a cut body, chunks)."""

    def __init__(self, reply: bytes):
        import socket

        self.reply, self.requests = reply, 0
        self._sock = socket.socket()
        self._sock.bind(("127.0.0.1", 0))
        self._sock.listen(16)
        self.url = f"http://127.0.0.1:{self._sock.getsockname()[1]}/v1"
        threading.Thread(target=self._serve, daemon=True).start()

    def _serve(self) -> None:
        while True:
            try:
                conn, _ = self._sock.accept()
            except OSError:
                return
            with conn:
                data = b""
                while b"\r\n\r\n" not in data:
                    data += conn.recv(65536)
                head, _, body = data.partition(b"\r\n\r\n")
                length = int(next(line.split(b":")[1] for line in head.split(b"\r\n")
                                  if line.lower().startswith(b"content-length")))
                while len(body) < length:
                    body += conn.recv(65536)
                self.requests += 1
                conn.sendall(self.reply)

    def close(self) -> None:
        self._sock.close()


def test_a_chunked_reply_is_read_whole():
    import json

    payload = json.dumps(completion("so the answer is 0")).encode()
    half = len(payload) // 2
    chunks = b"".join(b"%x\r\n%s\r\n" % (len(c), c) for c in (payload[:half], payload[half:])) + b"0\r\n\r\n"
    srv = RawServer(b"HTTP/1.1 200 OK\r\nContent-Type: application/json\r\nTransfer-Encoding: chunked\r\n"
                    b"Connection: close\r\n\r\n" + chunks)
    be = OpenAIBackend(settings(srv.url, concurrency=1))
    out = be.label(batch(1))
    be.close()
    srv.close()
    assert out.labels == [0] and out.parsed == [True] and srv.requests == 1


@pytest.mark.parametrize("reply,why", [
    (b"garbage\r\n\r\n", "broken status line"),
    (b"HTTP/1.1 200 OK\r\nContent-Type: application/json\r\nContent-Length: 500\r\n\r\n{\"choi", "body cut short"),
    (b"", "closed without an answer"),
])
def test_a_broken_answer_is_retried_then_reported_never_a_hang(reply, why):
    srv = RawServer(reply)
    be = OpenAIBackend(settings(srv.url, concurrency=1, retries=1, request_timeout_s=5.0))
    t = time.monotonic()
    with pytest.raises(BackendUnavailable, match="APIConnectionError"):
        be.label(batch(1))
    assert time.monotonic() - t < 4.0, why                    # not the timeout: the error is seen at once
    assert srv.requests == 2 and be.stats == {"requests": 2, "retries": 1, "errors": 1}
    be.close()
    srv.close()


def test_an_idle_connection_on_a_descriptor_above_1023_is_still_checked():
    import os
    import resource

    if resource.getrlimit(resource.RLIMIT_NOFILE)[0] < 1200:
        pytest.skip("needs an open-files limit above 1200")
    pipes = [os.pipe() for _ in range(520)]                # push the next sockets past select()'s 1023
    try:
        with StubChatServer() as srv:
            be = OpenAIBackend(settings(srv.url, concurrency=1))
            assert be.label(batch(1)).failed == [False]
            port = srv.port
        with StubChatServer(port=port) as again:             # the idle connection (fd > 1023) is dead now
            out = be.label(batch(1, seed=1))
            be.close()
        assert max(fd for pair in pipes for fd in pair) > 1023
        assert out.failed == [False] and len(again.requests) == 1
        assert be.stats == {"requests": 2, "retries": 0, "errors": 0}
    finally:
        for r, w in pipes:
            os.close(r)
            os.close(w)
