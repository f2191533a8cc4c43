"""``openai`` backend: any OpenAI-compatible chat-completions server.

``vllm serve``, SGLang, llama.cpp's ``llama-server``, LM Studio, a hosted API — one POST to
``{base_url}/chat/completions`` per pair, the two images as base64 PNG data URLs in their places
in the prompt, the system prompt (Kitchen template) as a system message.

Standard library only (urllib + a thread pool): nothing to install. Per request: a socket
timeout (``request_timeout_s``), retries with exponential back-off and jitter on connection
errors, timeouts, HTTP 408/409/429/5xx and unreadable bodies (``Retry-After`` is honoured,
≤ 30 s); other HTTP errors (400, 401, 404, …) are not retried. ``concurrency`` requests are in
flight at once. The API key comes from the environment variable named by ``api_key_env`` and
is never logged; unset means no ``Authorization`` header (local servers).

Sampling: temperature, top_p, presence_penalty, max_tokens always; top_k and
repetition_penalty too when ``extended_sampling`` (vLLM, SGLang and llama.cpp accept them; a
hosted API may refuse unknown fields — set it false there).
"""

from __future__ import annotations

import json
import logging
import os
import random
import socket
import threading
import time
import urllib.error
import urllib.request
from concurrent.futures import ThreadPoolExecutor

from common.vlm.base import Answer, Query, VLMBackend
from common.vlm.images import data_url

log = logging.getLogger("labeler.openai")

RETRY_STATUS = frozenset({408, 409, 425, 429, 500, 502, 503, 504})
MAX_BACKOFF_S = 30.0


class _Retryable(Exception):
    def __init__(self, msg: str, retry_after: float | None = None):
        super().__init__(msg)
        self.retry_after = retry_after


class _Fatal(Exception):
    pass


def endpoint(base_url: str) -> str:
    url = base_url.rstrip("/")
    return url if url.endswith("/chat/completions") else url + "/chat/completions"


def request_body(settings, query: Query) -> dict:
    """The JSON body for one pair (exposed for tests and for users who want to see it)."""
    body = {
        "model": settings.model,
        "messages": query.prompt.openai_messages(data_url(query.image1), data_url(query.image2)),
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


class OpenAIBackend(VLMBackend):
    name = "openai"

    def __init__(self, settings):
        super().__init__(settings)
        self.url = endpoint(settings.base_url)
        key = os.environ.get(settings.api_key_env, "") if settings.api_key_env else ""
        self._headers = {"Content-Type": "application/json", "Accept": "application/json"}
        if key:
            self._headers["Authorization"] = f"Bearer {key}"
        self._pool = ThreadPoolExecutor(max_workers=settings.concurrency, thread_name_prefix="openai")
        self._rng = random.Random(settings.seed)
        self._lock = threading.Lock()
        self.stats = {"requests": 0, "retries": 0, "errors": 0}
        log.info("openai backend: %s, model %r, %d in flight, key from $%s (%s)", self.url, settings.model,
                 settings.concurrency, settings.api_key_env, "set" if key else "unset: no key sent")

    def generate(self, queries: list[Query]) -> list[Answer]:
        return list(self._pool.map(self._one, queries))

    def _one(self, query: Query) -> Answer:
        s = self.settings
        data = json.dumps(request_body(s, query)).encode()
        error, retry_after = "not tried", None
        for attempt in range(s.retries + 1):
            if attempt:
                with self._lock:
                    jitter = self._rng.uniform(0.5, 1.0)
                    self.stats["retries"] += 1
                delay = min(MAX_BACKOFF_S, s.retry_backoff_s * 2 ** (attempt - 1)) * jitter
                if retry_after is not None:
                    delay = max(delay, min(retry_after, MAX_BACKOFF_S))
                time.sleep(delay)
            retry_after = None
            try:
                with self._lock:
                    self.stats["requests"] += 1
                text, meta = self._post(data)
                return Answer(text, meta=meta)
            except _Fatal as e:
                error = str(e)
                break
            except _Retryable as e:
                error, retry_after = str(e), e.retry_after
                log.info("request failed (try %d of %d): %s", attempt + 1, s.retries + 1, error)
        with self._lock:
            self.stats["errors"] += 1
        log.warning("no answer from %s for one pair: %s", self.url, error)
        return Answer(None, error=error)

    def _post(self, data: bytes) -> tuple[str, dict]:
        req = urllib.request.Request(self.url, data=data, headers=self._headers, method="POST")
        try:
            with urllib.request.urlopen(req, timeout=self.settings.request_timeout_s) as resp:
                raw = resp.read()
        except urllib.error.HTTPError as e:
            detail = _snippet(e)
            msg = f"HTTP {e.code} {e.reason}: {detail}"
            if e.code in RETRY_STATUS:
                raise _Retryable(msg, _retry_after(e.headers.get("Retry-After") if e.headers else None)) from None
            if e.code in (401, 403):
                msg += f" (check the key in ${self.settings.api_key_env})"
            raise _Fatal(msg) from None
        except (urllib.error.URLError, socket.timeout, TimeoutError, ConnectionError, OSError) as e:
            reason = getattr(e, "reason", e)
            raise _Retryable(f"{type(e).__name__}: {reason}") from None
        try:
            payload = json.loads(raw)
        except (ValueError, UnicodeDecodeError):
            raise _Retryable(f"response is not JSON: {raw[:120]!r}") from None
        return answer_text(payload)

    def close(self) -> None:
        self._pool.shutdown(wait=False, cancel_futures=True)


def _snippet(e: urllib.error.HTTPError) -> str:
    try:
        return e.read(300).decode(errors="replace").strip()
    except Exception:  # noqa: BLE001 — the body of an error response is best effort
        return ""


def _retry_after(value: str | None) -> float | None:
    try:
        return max(0.0, float(value)) if value is not None else None
    except ValueError:
        return None
