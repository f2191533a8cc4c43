"""A minimal OpenAI-compatible chat-completions server on 127.0.0.1, for tests and benchmarks.

It speaks just enough of ``POST /v1/chat/completions`` for the ``openai`` backend: it records
every request (its JSON body, and its headers, looked up case-insensitively), and answers
through a ``respond(body) -> Reply`` callback (status, body, headers, delay), so a test can
script timeouts, HTTP errors and garbage. The default answer is a fake "VLM": the brighter
image wins, "... the answer is y.".

    python -m testing.stub_server --port 8000     # then labeler.backend=openai (a dry run, no GPU)

The standard library's http.server (images decoded with Pillow); it binds the loopback address
and nothing else.
"""

from __future__ import annotations

import argparse
import base64
import contextlib
import json
import socket
import threading
import time
from dataclasses import dataclass, field
from email.message import Message
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from typing import Callable

import numpy as np

from common.labeling.vlm.images import decode_png

MAX_DELAY_S = 10.0


@dataclass
class Reply:
    status: int = 200
    body: bytes | str | dict | None = None     # dict → JSON; None → a completion with ``text``
    text: str = "The answer is 1."
    headers: dict = field(default_factory=dict)
    delay_s: float = 0.0
    hang_up: bool = False      # close the connection without an answer (after the delay)


def completion(text: str | None, model: str = "stub") -> dict:
    return {"id": "chatcmpl-stub", "object": "chat.completion", "created": int(time.time()), "model": model,
            "choices": [{"index": 0, "message": {"role": "assistant", "content": text}, "finish_reason": "stop"}],
            "usage": {"prompt_tokens": 1, "completion_tokens": len((text or "").split()), "total_tokens": 1}}


def images_in(body: dict) -> list[np.ndarray]:
    """The images of a request, decoded from their data URLs, in message order."""
    out = []
    for m in body.get("messages", []):
        content = m.get("content")
        for part in content if isinstance(content, list) else []:
            if part.get("type") == "image_url":
                url = part["image_url"]["url"]
                out.append(decode_png(base64.b64decode(url.split(",", 1)[1])))
    return out


def brighter_wins(body: dict) -> Reply:
    imgs = images_in(body)
    if len(imgs) != 2:
        return Reply(400, {"error": {"message": f"expected 2 images, got {len(imgs)}"}})
    a, b = float(imgs[0].mean()), float(imgs[1].mean())
    y = -1 if abs(a - b) < 1e-9 else (0 if a > b else 1)
    return Reply(text=f"1. Both images show a robot arm.\n2. Image {1 if y == 0 else 2} is brighter.\n"
                      f"3. Therefore, the answer is {y}.")


class _Server(ThreadingHTTPServer):
    request_queue_size = 128      # the default 5 drops concurrent connects (clients then wait 1 s to retry)

    def __init__(self, *args, **kwargs):
        self.open_connections: set[socket.socket] = set()     # closed with the server, as a real one's are
        super().__init__(*args, **kwargs)

    def process_request(self, request, client_address):
        self.open_connections.add(request)
        super().process_request(request, client_address)

    def shutdown_request(self, request):
        self.open_connections.discard(request)
        super().shutdown_request(request)

    def server_close(self):
        super().server_close()
        for conn in list(self.open_connections):
            with contextlib.suppress(OSError):
                conn.shutdown(socket.SHUT_RDWR)


class StubChatServer:
    def __init__(self, respond: Callable[[dict], Reply] = brighter_wins, port: int = 0):
        self.respond = respond
        self.requests: list[dict] = []
        self.headers: list[Message] = []        # case-insensitive: headers[i]["Authorization"]
        self.peers: list[tuple[str, int]] = []  # each request's client address: one per TCP connection
        self.inflight = 0
        self.max_inflight = 0
        self._lock = threading.Lock()
        server = self

        class Handler(BaseHTTPRequestHandler):
            protocol_version = "HTTP/1.1"
            # TCP_NODELAY, as asyncio (uvicorn, so vLLM) sets on every connection. http.server writes
            # a reply's headers and body in two sends; with Nagle on, the body waits for the
            # client's delayed ACK of the headers (~40 ms on Linux) on every reused keep-alive
            # connection — which the openai client pools, and the old urllib backend did not.
            disable_nagle_algorithm = True

            def log_message(self, *args) -> None:   # quiet
                pass

            def do_GET(self) -> None:  # noqa: N802 — the model list (the launcher's preflight asks it)
                if not self.path.rstrip("/").endswith("/models"):
                    return self._send(Reply(404, {"error": {"message": f"no route {self.path}"}}))
                self._send(Reply(200, {"object": "list", "data": [{"id": "stub", "object": "model"}]}))

            def do_POST(self) -> None:  # noqa: N802 — http.server's naming
                with server._lock:
                    server.inflight += 1
                    server.max_inflight = max(server.max_inflight, server.inflight)
                try:
                    self._serve()
                except (BrokenPipeError, ConnectionResetError):
                    pass            # the client gave up (its timeout): nothing to answer
                finally:
                    with server._lock:
                        server.inflight -= 1

            def _serve(self) -> None:
                raw = self.rfile.read(int(self.headers.get("Content-Length") or 0))
                if not self.path.rstrip("/").endswith("/chat/completions"):
                    return self._send(Reply(404, {"error": {"message": f"no route {self.path}"}}))
                try:
                    body = json.loads(raw)
                except ValueError:
                    return self._send(Reply(400, {"error": {"message": "body is not JSON"}}))
                with server._lock:
                    server.requests.append(body)
                    server.headers.append(self.headers)
                    server.peers.append(self.client_address)
                reply = server.respond(body)
                if reply.delay_s:
                    time.sleep(min(reply.delay_s, MAX_DELAY_S))
                if reply.hang_up:
                    self.close_connection = True
                    return
                self._send(reply, body.get("model", "stub"))

            def _send(self, reply: Reply, model: str = "stub") -> None:
                body = reply.body
                if body is None:
                    body = completion(reply.text, model)
                data = json.dumps(body).encode() if isinstance(body, dict) else (
                    body.encode() if isinstance(body, str) else body)
                self.send_response(reply.status)
                self.send_header("Content-Type", "application/json")
                self.send_header("Content-Length", str(len(data)))
                for k, v in reply.headers.items():
                    self.send_header(k, str(v))
                self.end_headers()
                self.wfile.write(data)

        self._httpd = _Server(("127.0.0.1", port), Handler)
        self._httpd.daemon_threads = True
        self.port = self._httpd.server_address[1]
        self.url = f"http://127.0.0.1:{self.port}/v1"
        self._thread = threading.Thread(target=self._httpd.serve_forever, kwargs={"poll_interval": 0.05},
                                        daemon=True)

    def __enter__(self) -> "StubChatServer":
        self._thread.start()
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def close(self) -> None:
        self._httpd.shutdown()
        self._httpd.server_close()


def main() -> None:
    parser = argparse.ArgumentParser(prog="python -m testing.stub_server", description=__doc__.split("\n\n")[0])
    parser.add_argument("--port", type=int, default=8000)
    args = parser.parse_args()
    with StubChatServer(port=args.port) as s:
        print(f"stub chat-completions server on {s.url} (Ctrl-C stops it)", flush=True)
        try:
            threading.Event().wait()
        except KeyboardInterrupt:
            pass


if __name__ == "__main__":
    main()
