"""``openai`` backend: any OpenAI-compatible chat-completions server.

``vllm serve``, SGLang, llama.cpp's ``llama-server``, LM Studio, a hosted API — one request to
``{base_url}/chat/completions`` per pair, the two images as base64 PNG data URLs in their places
in the prompt, the system prompt (Kitchen template) as a system message.

Built on the official ``openai`` client (``OpenAI``, shared by a pool of ``concurrency`` worker
threads, so that many requests are in flight; each worker encodes its pair's PNGs and then asks).
An image that occurs more than once in a batch (``labeler.order=both`` asks every image twice; pairs
drawn from one trajectory share frames) is encoded once: the first worker to need it encodes it, the
others wait for that PNG, and it is dropped after its last pair.
Threads rather than ``AsyncOpenAI`` on an event loop: the client costs about 0.9 ms of CPU a request
synchronously and 1.3–1.6 ms through its asynchronous stack (measured side by side on this project's
2-core machine against the stub server), and one event-loop thread serialises all of that work, while
blocked threads overlap their sockets' sends and receives. Requests go through the client's own
``post`` (its call for an endpoint with a body as given), not ``chat.completions.create``: the body
is plain JSON already, and ``create`` walks it, base64 images included, through its typed-params
transform (~0.8 ms a request here) and more per-call wrapping; the bytes sent are the same. Retries,
timeout, headers, authentication and ``extra_body`` (the client's ``extra_json``) are the client's
either way. Under the client, a plain-``http://`` server (a server on the lab network) is reached
through the standard library's ``http.client`` (``common/labeling/vlm/http11.py``; ~0.15 ms of CPU a request
less than httpx's own transport), an ``https://`` one, or any where the environment names a proxy,
through httpx's. Images already hashed by the label cache are not hashed again. Per request: the client's
timeout (``request_timeout_s``) and its retries (``max_retries`` = ``retries``) on connection
errors, timeouts and HTTP 408/409/429/5xx, with the client's exponential back-off and jitter
(``Retry-After`` honoured); other HTTP errors (400, 401, 404, …) are not retried. A reply the
client accepts but that holds no answer (not JSON, no choices) is retried here, after
``retry_backoff_s`` doubling each try (with jitter, ≤ 30 s), from the same budget: at most
``retries + 1`` requests per pair. The API key comes from the environment variable named by
``api_key_env`` and is never logged; unset means no ``Authorization`` header (local servers).
The client's own environment variables (``OPENAI_API_KEY``, ``OPENAI_ORG_ID``, …) are not used.

Sampling: temperature, top_p, presence_penalty, max_tokens always; top_k and
repetition_penalty too, through ``extra_body``, when ``extended_sampling`` (vLLM, SGLang and
llama.cpp accept them; a hosted API may refuse unknown fields — set it false there).
"""

from __future__ import annotations

import json
import logging
import os
import random
import threading
import time
import urllib.error
import urllib.request
import weakref
from collections import Counter
from concurrent.futures import Future, ThreadPoolExecutor
from functools import partial

from common.labeling.vlm.base import Answer, BackendUnavailable, Query, VLMBackend
from common.labeling.vlm.images import data_url, image_hash

try:
    import openai

    from common.labeling.vlm.http11 import StdlibTransport
except ImportError:          # a core dependency; a stale install gets BackendUnavailable, not a traceback
    openai = None

log = logging.getLogger("labeler.openai")

EXTRA_SAMPLING = ("top_k", "repetition_penalty")   # not OpenAI API fields: sent through ``extra_body``
MAX_BACKOFF_S = 30.0
NO_KEY = "no-key"            # the client wants a key; with none set its Authorization header is omitted
ENV_HEADERS = ("OpenAI-Organization", "OpenAI-Project")   # filled by the client from its environment
CHAT = "/chat/completions"
BEARER = {"bearer_auth": True}   # as create sends: the api_key only (never $OPENAI_ADMIN_KEY)
RAW = openai.APIResponse[object] if openai is not None else None   # the reply unparsed, with retries_taken


_STATS_LOCK = threading.Lock()      # the workers count into one dict


def probe(settings, timeout_s: float = 10.0) -> str | None:
    """Whether the server at ``labeler.base_url`` answers, asked before any service starts: a GET of
    ``…/models`` (served by vLLM, SGLang, llama.cpp and hosted APIs). The problem naming the URL, or None.
    A server that answers at all (even 404: no /models route) is up; a refused key is a problem."""
    url = endpoint(settings.base_url).removesuffix(CHAT) + "/models"
    key = os.environ.get(settings.api_key_env, "") if settings.api_key_env else ""
    req = urllib.request.Request(url, headers={"Authorization": f"Bearer {key}"} if key else {})
    opener = urllib.request.build_opener(urllib.request.ProxyHandler(urllib.request.getproxies()))
    try:
        with opener.open(req, timeout=timeout_s) as reply:
            reply.read(1 << 20)
        return None
    except urllib.error.HTTPError as e:
        if e.code in (401, 403):
            return (f"labeler.base_url {settings.base_url}: the server refused the key (HTTP {e.code}); "
                    f"check ${settings.api_key_env}")
        return None
    except (urllib.error.URLError, OSError) as e:
        reason = getattr(e, "reason", e)
        return (f"labeler.base_url {settings.base_url}: no VLM server answers at {url} ({reason}); start one "
                f"(deploy/labeler.md) or fix the URL")


class _Retryable(Exception):
    """A reply that holds no answer although the client took it as a success."""


def endpoint(base_url: str) -> str:
    url = base_url.rstrip("/")
    return url if url.endswith("/chat/completions") else url + "/chat/completions"


def request_body(settings, query: Query, url1: str | None = None, url2: str | None = None) -> dict:
    """The JSON body for one pair (exposed for tests and for users who want to see it); ``url1``/``url2``:
    the images' data URLs when they are encoded already."""
    body = {
        "model": settings.model,
        "messages": query.prompt.openai_messages(url1 or data_url(query.image1, settings.png_compress_level),
                                                 url2 or data_url(query.image2, settings.png_compress_level)),
        "temperature": settings.temperature,
        "top_p": settings.top_p,
        "presence_penalty": settings.presence_penalty,
        "max_tokens": settings.max_tokens,
        "n": 1,
        "stream": False,
    }
    if settings.extended_sampling:
        body["top_k"] = settings.top_k
        body["repetition_penalty"] = settings.repetition_penalty
    return body


def answer_text(payload: object) -> tuple[str, dict]:
    """The assistant text of a chat-completions response; raises _Retryable on a malformed body."""
    if not isinstance(payload, dict):
        raise _Retryable(f"response is {type(payload).__name__}, not a JSON object")
    if "error" in payload and "choices" not in payload:
        raise _Retryable(f"server error in body: {str(payload['error'])[:200]}")
    choices = payload.get("choices")
    if not isinstance(choices, list) or not choices or not isinstance(choices[0], dict):
        raise _Retryable("response has no choices")
    message = choices[0].get("message")
    if not isinstance(message, dict):
        raise _Retryable("response choice has no message")
    content = message.get("content")
    if isinstance(content, list):          # some servers answer with content parts
        content = "".join(p.get("text", "") for p in content if isinstance(p, dict))
    if content is None:
        content = ""                       # e.g. a refusal: an answer without a label
    if not isinstance(content, str):
        raise _Retryable(f"message content is {type(content).__name__}")
    meta = {"finish_reason": choices[0].get("finish_reason")}
    usage = payload.get("usage")
    if isinstance(usage, dict):
        meta["completion_tokens"] = usage.get("completion_tokens")
    return content, meta


def _payload(raw: str) -> object:
    try:
        return json.loads(raw)
    except ValueError:
        raise _Retryable(f"response is not JSON: {raw[:120]!r}") from None


class OpenAIBackend(VLMBackend):
    name = "openai"

    def __init__(self, settings):
        super().__init__(settings)
        if openai is None:
            raise BackendUnavailable("the openai backend needs the `openai` package: pip install -e .")
        self.url = endpoint(settings.base_url)
        key = os.environ.get(settings.api_key_env, "") if settings.api_key_env else ""
        self._headers = {h: openai.Omit() for h in ENV_HEADERS + (() if key else ("Authorization",))}
        self.stats = {"requests": 0, "retries": 0, "errors": 0}
        self._rng = random.Random(settings.seed)
        for name in ("httpx", "httpx2"):   # not a log line per request (the old backend wrote none)
            if logging.getLogger(name).level == logging.NOTSET:
                logging.getLogger(name).setLevel(logging.WARNING)
        # plain http (a server on the lab network): the standard library's http.client under the client
        # (common/labeling/vlm/http11.py); https, or a proxy in the environment (which httpx then applies, NO_PROXY
        # and all): httpx's own transport
        direct = not {"http", "all"} & set(urllib.request.getproxies())
        transport = {"transport": StdlibTransport()} if direct and self.url.lower().startswith("http://") else {}
        self._client = openai.OpenAI(
            api_key=key or NO_KEY, base_url=self.url.removesuffix(CHAT),
            timeout=settings.request_timeout_s, max_retries=settings.retries,
            http_client=openai.DefaultHttpxClient(event_hooks={"request": [partial(_count, self.stats)]},
                                                  **transport))
        # at most `concurrency` requests in flight: one per worker
        self._pool = ThreadPoolExecutor(max_workers=settings.concurrency, thread_name_prefix="openai")
        self._closer = weakref.finalize(self, _stop, self._pool, self._client)   # close(), or when dropped
        log.info("openai backend: %s, model %r, %d in flight, key from $%s (%s)", self.url, settings.model,
                 settings.concurrency, settings.api_key_env, "set" if key else "unset: no key sent")

    def generate(self, queries: list[Query]) -> list[Answer]:
        keys = [q.hashes or (image_hash(q.image1), image_hash(q.image2)) for q in queries]
        shared = _SharedImages(Counter(k for pair in keys for k in pair), self.settings.png_compress_level)
        return list(self._pool.map(partial(self._one, shared), queries, keys))

    def _one(self, shared: _SharedImages, query: Query, keys: tuple[str, str]) -> Answer:
        # PNG encoding here, beside the others' requests
        try:
            body = request_body(self.settings, query, shared.url(keys[0], query.image1),
                                shared.url(keys[1], query.image2))
        finally:
            shared.used(keys)
        return self._ask(body)

    def _ask(self, body: dict) -> Answer:
        s = self.settings
        extra = {k: body.pop(k) for k in EXTRA_SAMPLING if k in body}
        left, attempt = s.retries, 0          # retries left for this pair, the client's and ours
        while True:
            try:
                options = {"max_retries": left, "headers": self._headers, "security": BEARER}
                if extra:
                    options["extra_json"] = extra        # what create's extra_body becomes
                raw = self._client.post(CHAT, cast_to=RAW, body=body, options=options)
                text, meta = answer_text(_payload(raw.text()))
                return Answer(text, meta=meta)
            except openai.APIStatusError as e:      # not retryable, or the client's retries are spent
                error = f"HTTP {e.status_code} {e.response.reason_phrase}: {e.response.text[:300].strip()}"
                if e.status_code in (401, 403):
                    error += f" (check the key in ${s.api_key_env})"
                break
            except openai.APIConnectionError as e:  # connection errors and timeouts, retries spent
                cause = e.__cause__
                detail = ": ".join(filter(None, (type(cause).__name__, str(cause)))) if cause else ""
                error = f"{type(e).__name__}: {e}" + (f" ({detail})" if detail else "")
                break
            except _Retryable as e:
                error = str(e)
                left -= raw.retries_taken
                if left <= 0:
                    break
                log.info("request failed (try %d of %d): %s", s.retries - left + 1, s.retries + 1, error)
                left, attempt = left - 1, attempt + 1
                with _STATS_LOCK:
                    self.stats["retries"] += 1
                delay = min(MAX_BACKOFF_S, s.retry_backoff_s * 2 ** (attempt - 1)) * self._rng.uniform(0.5, 1.0)
                time.sleep(delay)
        with _STATS_LOCK:
            self.stats["errors"] += 1
        log.warning("no answer from %s for one pair: %s", self.url, error)
        return Answer(None, error=error)

    def close(self) -> None:
        self._closer()


class _SharedImages:
    """One batch's data URLs of the images it holds more than once, each encoded by the first worker that
    needs it (the others wait for it) and dropped after its last pair; an image held once is not kept."""

    def __init__(self, uses: Counter, level: int):
        self._level = level                                       # the PNGs' zlib level
        self._left = {k: n for k, n in uses.items() if n > 1}    # pairs still to take each shared image
        self._urls: dict[str, Future] = {}
        self._lock = threading.Lock()

    def url(self, key: str, img) -> str:
        if key not in self._left:                    # held once: nothing to share
            return data_url(img, self._level)
        with self._lock:
            url = self._urls.get(key)
            mine = url is None
            if mine:
                url = self._urls[key] = Future()
        if mine:
            try:
                url.set_result(data_url(img, self._level))
            except BaseException as e:               # the pairs waiting for it fail as this one does
                url.set_exception(e)
                raise
        return url.result()

    def used(self, keys: tuple[str, str]) -> None:
        with self._lock:
            for key in keys:
                if key in self._left:
                    self._left[key] -= 1
                    if not self._left[key]:
                        del self._left[key]
                        self._urls.pop(key, None)


def _count(stats: dict, request) -> None:
    """Every request the client sends, its own retries included (they carry their number)."""
    with _STATS_LOCK:
        stats["requests"] += 1
        if request.headers.get("x-stainless-retry-count", "0") != "0":
            stats["retries"] += 1


def _stop(pool: ThreadPoolExecutor, client) -> None:
    pool.shutdown(wait=False, cancel_futures=True)     # pairs not yet asked are not asked
    client.close()                                     # its connections; a request in flight fails
