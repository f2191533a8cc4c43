"""The ``openai`` client's transport for a plain-``http://`` server: the standard library's ``http.client``.

The client (``openai.OpenAI``) keeps everything it does — retries and their back-off, timeouts,
headers, authentication, ``extra_body``, status errors — and hands each finished request to an
httpx transport, which only moves bytes. httpx's default transport (httpcore over h11, pure Python)
spends about 0.4 ms of CPU a request there; ``http.client`` (C-accelerated header parsing, one
``sendall``) about 0.15 ms (measured side by side against the stub server on this project's 2-core
machine). A labeler sending 84 px images to a local server is bound by that CPU under the GIL, so
the backend mounts this transport for ``http://`` URLs (``vllm serve``, SGLang, ``llama-server`` on
the lab network) and keeps httpx's own for ``https://`` (TLS, a hosted API) and wherever the
environment names a proxy (``HTTP_PROXY``, ``ALL_PROXY``: httpx then applies it, and ``NO_PROXY``).

What it does, as httpcore would: one keep-alive HTTP/1.1 connection per worker thread (the backend's
pool is ``concurrency`` threads, so at most that many), TCP_NODELAY; a connection the server has
closed while idle is seen before it is reused (its socket is readable) and replaced, so a server's
restart costs no request; the client's connect, write and read timeouts; a connection is dropped on
any error and on ``Connection: close``. Errors are httpx's (``ConnectError``, ``ConnectTimeout``,
``WriteTimeout``, ``ReadTimeout``, ``RemoteProtocolError``, …), which the client retries. Bodies are
read whole (the backend never streams); a gzip- or deflate-encoded reply is decoded by httpx.
"""

from __future__ import annotations

import contextlib
import http.client
import importlib
import select
import socket
import threading
from collections.abc import Callable

import openai


def _clients_httpx():
    """The httpx the installed openai client is built on: ``httpx2`` (openai 3) or ``httpx`` (1 and 2), whose
    transport interface and exceptions this transport must speak."""
    for cls in openai.DefaultHttpxClient.__mro__:
        name = cls.__module__.split(".")[0]
        if name in ("httpx", "httpx2"):
            return importlib.import_module(name)
    raise ImportError(f"openai {openai.__version__}: its HTTP client is not httpx")


httpx = _clients_httpx()


class StdlibTransport(httpx.BaseTransport):
    def __init__(self):
        self._local = threading.local()      # this thread's (host, port, connection)
        self._conns: set[http.client.HTTPConnection] = set()
        self._lock = threading.Lock()

    def handle_request(self, request: httpx.Request) -> httpx.Response:
        url = request.url
        if url.scheme != "http":
            raise httpx.UnsupportedProtocol(f"{url.scheme}:// is not served by this transport", request=request)
        timeout = request.extensions.get("timeout", {})
        body = request.read()
        conn = self._connection(url.host, url.port or 80, timeout.get("connect"), request)
        with _mapped(httpx.WriteTimeout, httpx.WriteError, request, lambda: self._drop(conn)):
            _settimeout(conn, timeout.get("write"))
            conn.putrequest(request.method, url.raw_path.decode("ascii"), skip_host=True, skip_accept_encoding=True)
            for name, value in request.headers.raw:        # Host, Content-Length, … as httpx set them
                conn.putheader(name, value)
            conn.endheaders(body)
        with _mapped(httpx.ReadTimeout, httpx.ReadError, request, lambda: self._drop(conn)):
            _settimeout(conn, timeout.get("read"))
            reply = conn.getresponse()
            content = reply.read()
        if reply.will_close:
            self._drop(conn)
        # http.client has undone any chunking: the body is whole, so that header no longer applies
        headers = [(k, v) for k, v in reply.getheaders() if k.lower() != "transfer-encoding"]
        return httpx.Response(reply.status, headers=headers, content=content, request=request,
                              extensions={"http_version": b"HTTP/1.1",
                                          "reason_phrase": reply.reason.encode("ascii", "replace")})

    def close(self) -> None:
        with self._lock:
            conns, self._conns = self._conns, set()
        for conn in conns:
            conn.close()

    def _connection(self, host: str, port: int, timeout: float | None,
                    request: httpx.Request) -> http.client.HTTPConnection:
        held = getattr(self._local, "held", None)
        if held is not None:
            (h, p), conn = held
            if (h, p) == (host, port) and conn.sock is not None and not _readable(conn.sock):
                return conn
            self._drop(conn)        # another server, or closed by this one (EOF is readable) while idle
        conn = http.client.HTTPConnection(host, port, timeout=timeout)
        with _mapped(httpx.ConnectTimeout, httpx.ConnectError, request, conn.close):
            conn.connect()
            conn.sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        with self._lock:
            self._conns.add(conn)
        self._local.held = ((host, port), conn)
        return conn

    def _drop(self, conn: http.client.HTTPConnection) -> None:
        conn.close()
        with self._lock:
            self._conns.discard(conn)
        held = getattr(self._local, "held", None)
        if held is not None and held[1] is conn:
            self._local.held = None


def _readable(sock: socket.socket) -> bool:
    """Whether an idle connection has something to read: EOF (the server closed it) or bytes it never asked for.
    ``poll`` where there is one: ``select`` refuses descriptors above 1023, which a busy labeler can hold."""
    if hasattr(select, "poll"):
        p = select.poll()
        p.register(sock, select.POLLIN)
        return bool(p.poll(0))
    return bool(select.select([sock], [], [], 0)[0])


def _settimeout(conn: http.client.HTTPConnection, seconds: float | None) -> None:
    if conn.sock is None:
        raise ConnectionResetError("the connection is closed")
    conn.sock.settimeout(seconds)


@contextlib.contextmanager
def _mapped(on_timeout: type, on_error: type, request: httpx.Request, drop: Callable[[], None]):
    """On any exception while connecting, sending or receiving: ``drop`` the connection, and raise httpx's
    exception for it (``on_timeout``, a protocol error, ``on_error``); any other exception passes through."""
    try:
        yield
    except BaseException as e:
        drop()
        if isinstance(e, TimeoutError):                  # socket.timeout
            raise on_timeout(str(e) or "timed out", request=request) from e
        if isinstance(e, (http.client.BadStatusLine, http.client.IncompleteRead, http.client.LineTooLong)):
            # RemoteDisconnected (closed before the status line) is a BadStatusLine
            raise httpx.RemoteProtocolError(str(e) or type(e).__name__, request=request) from e
        if isinstance(e, (OSError, http.client.HTTPException)):
            raise on_error(f"{type(e).__name__}: {e}", request=request) from e
        raise
