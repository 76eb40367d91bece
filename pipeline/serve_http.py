"""The advisor's HTTP layer: uvicorn (its h11 protocol) with header and body timeouts, an
idle timeout, a connection cap, JSON for every answer, and a graceful stop; around it a plain
ASGI app that applies the AccessPolicy and hands the request to AdviceService
(pipeline/serve.py, which knows nothing of HTTP servers).

What uvicorn does not do by itself, and this module adds (docs/serve.md):
- A connection that never sends a request, or sends its head slowly, has no timeout in
  uvicorn (its keep-alive timer starts after a first answer): `AdvisorProtocol` closes a
  connection idle for `idle_timeout` and answers 408 to a head not complete within
  `header_timeout` of its first byte. The body timeout is the app's (`body_timeout`, 408).
- uvicorn answers a malformed request (request line, headers, Content-Length) with a
  text/plain 400 and its `limit_concurrency` with a text/plain 503: here both are JSON
  (`send_400_response` is overridden; the cap is this protocol's own).
- Beyond `max_connections`, a new connection closes the connection idle the longest; when
  none is idle it is answered 503 and closed.
- SIGTERM/SIGINT: uvicorn's graceful shutdown (stop accepting, close idle connections, let
  answers in flight finish), with a request whose body is still arriving answered 503, and
  without re-raising the signal afterwards (the command prints `stopped` and exits 0).
  Before the listening socket closes, the connections the kernel has already queued on it
  are accepted and their requests answered (closing it would reset them): `drain_s`.
"""

from __future__ import annotations

import asyncio
import contextlib
import http
import logging
import select
import signal
import socket
import sys
import threading
from typing import Any, Callable, Iterator

import h11
from uvicorn.config import Config
from uvicorn.protocols.http.h11_impl import H11Protocol
from uvicorn.server import Server

from pipeline.explain.records import record_json
from pipeline.serve import AccessPolicy, AdviceService, Limits

log = logging.getLogger("whyfail.serve")

# At shutdown: how long connections still queued on the listening socket are accepted, and
# how long those accepted get to deliver the request they already sent.
DRAIN_S = 0.2
DRAIN_READ_S = 0.02

# Methods HTTP defines; another one is answered 501 (these get 405 where a route lacks them).
KNOWN_METHODS = frozenset({"GET", "HEAD", "POST", "PUT", "DELETE", "PATCH", "OPTIONS", "CONNECT", "TRACE"})


def json_bytes(obj: dict[str, Any]) -> bytes:
    """The bytes of a JSON answer (one line; NaN written as null)."""
    return (record_json(obj) + "\n").encode()


def _raw_response(status: int, obj: dict[str, Any]) -> bytes:
    """A whole HTTP/1.1 answer closing the connection, for answers given before (or instead
    of) a parsed request: 400 malformed, 408 head timeout, 503 over the cap."""
    body = json_bytes(obj)
    head = (f"HTTP/1.1 {status} {http.HTTPStatus(status).phrase}\r\ncontent-type: application/json\r\n"
            f"content-length: {len(body)}\r\nconnection: close\r\n\r\n")
    return head.encode() + body


class _CoalescingTransport:
    """An asyncio transport whose writes made in one turn of the event loop go out in one
    send: uvicorn writes an answer's head and its body separately, two sends that wake the
    client twice (each wake-up can hand the core to the client in the middle of the
    server's work; on 2 shared cores that doubled the tail latency). Everything else is
    the transport's own."""

    __slots__ = ("_transport", "_loop", "_pending")

    def __init__(self, transport: asyncio.Transport, loop: asyncio.AbstractEventLoop):
        self._transport = transport
        self._loop = loop
        self._pending: list[bytes] = []

    def write(self, data: bytes) -> None:
        if not data:
            return
        if not self._pending:
            self._loop.call_soon(self._flush)
        self._pending.append(bytes(data))

    def _flush(self) -> None:
        if self._pending:
            data = b"".join(self._pending)
            self._pending = []
            if not self._transport.is_closing():
                self._transport.write(data)

    def close(self) -> None:
        self._flush()
        self._transport.close()

    def __getattr__(self, name: str) -> Any:
        return getattr(self._transport, name)


class AdvisorProtocol(H11Protocol):
    """uvicorn's h11 protocol with the idle and header timeouts, the connection cap and JSON
    errors (the module docstring). `limits` is set on a subclass by `serve`."""

    limits: Limits = Limits()

    def connection_made(self, transport: asyncio.Transport) -> None:  # type: ignore[override]
        super().connection_made(_CoalescingTransport(transport, self.loop))  # type: ignore[arg-type]
        self._head_timer: asyncio.TimerHandle | None = None
        self._refused = False
        self._idle_since = 0.0
        if len(self.connections) > self.limits.max_connections:
            idle = [c for c in self.connections if c is not self and getattr(c, "timeout_keep_alive_task", None) is not None]
            if idle:
                min(idle, key=lambda c: c._idle_since)._close_idle()
            else:
                self._refused = True
        self._wait_idle()

    def _wait_idle(self) -> None:
        """Arm the idle timer (uvicorn's keep-alive timer, cancelled by any data received)."""
        self._unset_keepalive_if_required()
        self._idle_since = self.loop.time()
        self.timeout_keep_alive_task = self.loop.call_later(self.timeout_keep_alive, self.timeout_keep_alive_handler)

    def _close_idle(self) -> None:
        self._unset_keepalive_if_required()
        if not self.transport.is_closing():
            self.transport.close()

    def _cancel_head_timer(self) -> None:
        if self._head_timer is not None:
            self._head_timer.cancel()
            self._head_timer = None

    def _answer_and_close(self, status: int, obj: dict[str, Any]) -> None:
        self._unset_keepalive_if_required()
        self._cancel_head_timer()
        if not self.transport.is_closing():
            self.transport.write(_raw_response(status, obj))
            self.transport.close()

    def data_received(self, data: bytes) -> None:
        if self._refused:
            return self._answer_and_close(503, {"error": f"too many connections (at most {self.limits.max_connections}, "
                                                         "none idle); try again"})
        try:
            super().data_received(data)
        except Exception as e:  # noqa: BLE001 - uvicorn refused what h11 let through (a non-ASCII path)
            log.warning("malformed request: %s: %s", type(e).__name__, e)
            return self._answer_and_close(400, {"error": f"malformed HTTP request: {type(e).__name__}: {e}"})
        if self.transport.is_closing():
            return self._cancel_head_timer()
        if self.conn.their_state is h11.IDLE:  # data received, yet no whole head: the head timer runs
            if self._head_timer is None:
                self._head_timer = self.loop.call_later(self.limits.header_timeout, self._head_timeout)
        else:
            self._cancel_head_timer()

    def _head_timeout(self) -> None:
        self._head_timer = None
        if self.conn.their_state is h11.IDLE:
            self._answer_and_close(408, {"error": f"request head (request line and headers) not complete within "
                                                  f"{self.limits.header_timeout:g} s"})

    def on_response_complete(self) -> None:
        super().on_response_complete()
        if self.timeout_keep_alive_task is not None:
            self._idle_since = self.loop.time()

    def send_400_response(self, msg: str) -> None:
        # Called by uvicorn inside its `except h11.RemoteProtocolError` clause: the error is
        # the one being handled.
        exc = sys.exc_info()[1]
        status = getattr(exc, "error_status_hint", 400)
        detail = str(exc) if exc is not None and str(exc) else msg
        if status == 431:
            detail = f"request head above {self.limits.max_head} bytes"
        log.warning("malformed request from %s: %s", self.client, detail)
        self._answer_and_close(status, {"error": f"malformed HTTP request: {detail}"})

    def connection_lost(self, exc: Exception | None) -> None:
        self._cancel_head_timer()
        super().connection_lost(exc)

    def shutdown(self) -> None:
        self._cancel_head_timer()
        if self.cycle is not None and not self.cycle.response_complete and self.conn.their_state is h11.SEND_BODY:
            # Its body is still arriving: wake the app, which answers 503 (AdvisorApp.stopping).
            self.cycle.keep_alive = False
            self.cycle.message_event.set()
            return
        super().shutdown()


class AdvisorApp:
    """The ASGI app: AccessPolicy, then the request body (Content-Length, size cap, body
    timeout), then AdviceService.handle; every answer is JSON (a 204 preflight has no body)."""

    def __init__(self, service: AdviceService, policy: AccessPolicy, limits: Limits):
        self.service = service
        self.policy = policy
        self.limits = limits
        self.stopping = False  # set at shutdown: a body still arriving is answered 503

    async def __call__(self, scope: dict, receive: Callable, send: Callable) -> None:
        if scope["type"] != "http":
            return
        started = False

        async def send_tracked(message: dict) -> None:
            nonlocal started
            started = True
            await send(message)

        try:
            await self._handle(scope, receive, send_tracked)
        except Exception as e:  # noqa: BLE001 - one request's failure never stops the server
            log.exception("%s %s failed", scope.get("method"), scope.get("path"))
            if not started:
                await self._answer(send, 500, {"error": f"internal error: {type(e).__name__}: {e}"}, close=True)

    async def _answer(self, send: Callable, status: int, obj: dict[str, Any] | None, close: bool = False,
                      extra: list[tuple[bytes, bytes]] | None = None) -> None:
        data = b"" if obj is None else json_bytes(obj)
        headers = [(b"content-type", b"application/json"), (b"content-length", str(len(data)).encode())] if obj is not None else []
        headers += extra or []
        if close:
            headers.append((b"connection", b"close"))
        await send({"type": "http.response.start", "status": status, "headers": headers})
        await send({"type": "http.response.body", "body": data})

    async def _handle(self, scope: dict, receive: Callable, send: Callable) -> None:
        method = scope["method"]
        one: dict[str, str] = {}
        for key, value in scope["headers"]:
            name = key.decode("latin-1")
            if name in ("host", "origin", "authorization", "content-length", "transfer-encoding"):
                if name in one:
                    return await self._answer(send, 400, {"error": f"more than one {name} header"}, close=True)
                one[name] = value.decode("latin-1")
        origin = one.get("origin")
        cors: list[tuple[bytes, bytes]] = []
        if origin is not None and origin.lower() in self.policy.origins:
            cors = [(b"access-control-allow-origin", origin.encode("latin-1")), (b"vary", b"Origin")]
        refusal = self.policy.refuse(method, one.get("host"), origin, one.get("authorization"))
        if refusal is not None:
            status, obj = refusal
            extra = [(b"www-authenticate", b"Bearer")] if status == 401 else []
            return await self._answer(send, status, obj, close=status == 400, extra=extra + cors)
        if method == "OPTIONS" and cors:  # a CORS preflight from an allowed origin
            return await self._answer(send, 204, None, extra=cors + [
                (b"access-control-allow-methods", b"GET, POST"),
                (b"access-control-allow-headers", b"Authorization, Content-Type"),
                (b"access-control-max-age", b"600")])
        if method not in KNOWN_METHODS:
            return await self._answer(send, 501, {"error": f"method {method} not implemented: GET /health, GET /models, "
                                                           "POST /advise"}, close=True, extra=cors)
        body = None
        if method == "POST":
            if "transfer-encoding" in one:
                return await self._answer(send, 411, {"error": "POST needs a Content-Length header (no chunked bodies)"},
                                          close=True, extra=cors)
            length = one.get("content-length")
            if length is None:
                return await self._answer(send, 411, {"error": "POST needs a Content-Length header (no chunked bodies)"},
                                          close=True, extra=cors)
            n = int(length)  # h11 let through digits only
            if n > self.service.max_body:
                # The body is not read: answer and close the connection.
                return await self._answer(send, 413, {"error": f"request body of {n} bytes is above the limit of "
                                                               f"{self.service.max_body}"}, close=True, extra=cors)
            body = await self._read_body(receive, n)
            if not isinstance(body, bytes):
                if body is not None:
                    await self._answer(send, *body, close=True, extra=cors)
                return
        target = scope["raw_path"].decode("latin-1")
        if scope["query_string"]:
            target += "?" + scope["query_string"].decode("latin-1")
        status, obj = self.service.handle(method, target, body)
        await self._answer(send, status, obj, extra=cors)

    async def _read_body(self, receive: Callable, n: int) -> bytes | tuple[int, dict[str, Any]] | None:
        """The request body; or (status, JSON) for a body not complete within the timeout
        (408) or at shutdown (503); or None when the client went away."""
        parts: list[bytes] = []
        try:
            async with asyncio.timeout(self.limits.body_timeout):
                while True:
                    message = await receive()
                    if message["type"] == "http.disconnect":
                        return None
                    parts.append(message.get("body", b""))
                    if not message.get("more_body", False):
                        return b"".join(parts)
                    if self.stopping:
                        return 503, {"error": "the server is shutting down; the request body was not complete"}
        except TimeoutError:
            got = sum(map(len, parts))
            return 408, {"error": f"request body not complete within {self.limits.body_timeout:g} s: {got} of {n} bytes "
                                  "(Content-Length)"}


class AdvisorServer(Server):
    """uvicorn's Server: SIGTERM and SIGINT set `should_exit` (graceful shutdown) without
    being raised again afterwards; `on_started` runs once it listens."""

    def __init__(self, config: Config, app: AdvisorApp, on_started: Callable[[], None]):
        super().__init__(config)
        self.app = app
        self.on_started = on_started

    @contextlib.contextmanager
    def capture_signals(self) -> Iterator[None]:
        if threading.current_thread() is not threading.main_thread():
            yield
            return
        old = {s: signal.signal(s, self.handle_exit) for s in (signal.SIGTERM, signal.SIGINT)}
        try:
            yield
        finally:
            for s, h in old.items():
                signal.signal(s, h)

    async def startup(self, sockets: list[socket.socket] | None = None) -> None:
        await super().startup(sockets=sockets)
        if self.started:
            self.on_started()

    async def shutdown(self, sockets: list[socket.socket] | None = None) -> None:
        self.app.stopping = True
        await self.drain_accept_queue()
        await super().shutdown(sockets=sockets)

    async def drain_accept_queue(self, drain_s: float = DRAIN_S) -> None:
        """Let the event loop accept the connections queued on the listening sockets (for at
        most `drain_s`), and read what the connections have sent, before the sockets close."""
        listening = [s for server in self.servers for s in server.sockets]
        deadline = asyncio.get_running_loop().time() + drain_s
        while listening and asyncio.get_running_loop().time() < deadline:
            if not select.select(listening, [], [], 0)[0]:
                break
            await asyncio.sleep(0)  # the loop's accept handler runs
        # Accepted (now or just before): their transports read, and a request already sent is
        # parsed and handed to the app (a task the graceful shutdown waits for).
        await asyncio.sleep(DRAIN_READ_S)


def make_server(service: AdviceService, policy: AccessPolicy, limits: Limits,
                on_started: Callable[[], None], access_log: bool = False) -> AdvisorServer:
    """The uvicorn server of `service` (not yet listening; `serve` runs it)."""
    app = AdvisorApp(service, policy, limits)
    protocol = type("LimitedAdvisorProtocol", (AdvisorProtocol,), {"limits": limits})
    config = Config(
        app, http=protocol, ws="none", lifespan="off", loop="asyncio", interface="asgi3", log_config=None,
        access_log=access_log, server_header=False, proxy_headers=False, timeout_keep_alive=limits.idle_timeout,
        timeout_graceful_shutdown=limits.shutdown_timeout, h11_max_incomplete_event_size=limits.max_head,
    )
    if not access_log:  # uvicorn's warnings repeat this module's (a malformed request is logged here with its reason)
        logging.getLogger("uvicorn.error").setLevel(logging.ERROR)
    return AdvisorServer(config, app, on_started)


def serve(service: AdviceService, policy: AccessPolicy, limits: Limits, sock: socket.socket,
          on_started: Callable[[], None], access_log: bool = False) -> None:
    """Serve on the listening socket `sock` until SIGTERM or SIGINT (then stop gracefully)."""
    make_server(service, policy, limits, on_started, access_log).run(sockets=[sock])
