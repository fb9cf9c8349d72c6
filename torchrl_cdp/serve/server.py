"""Websocket policy server with micro-batching (protocol: ``PROTOCOL.md`` beside this file).

One asyncio loop owns the sockets; one worker thread runs the policy. When the worker is free,
every waiting request is stacked into one :meth:`DeployedPolicy.act` call of at most
``max_batch`` actions (waiting up to ``batch_window_ms`` only for connections answered within
that window, never for idle ones), and the actions are scattered back to their connections.
Each request's msgpack structure is walked with bounded work before it is decoded
(``protocol.check_structure``), sockets are capped (``max_connections``, ``HTTP 503`` beyond),
and a shutdown answers every request already read before closing the connections.

Example:
    >>> from torchrl_cdp import ContractiveDiffusionActor
    >>> from torchrl_cdp.export import DeployedPolicy
    >>> from torchrl_cdp.serve import PolicyClient, PolicyServer
    >>> policy = DeployedPolicy(ContractiveDiffusionActor(2, 3, num_steps=3))
    >>> with PolicyServer(policy, port=0, deterministic=True) as server:   # a background thread
    ...     with PolicyClient("127.0.0.1", server.port) as client:
    ...         reply = client.infer({"observation": [0.0, 1.0, 2.0]})
    >>> reply["action"].shape, sorted(reply["server_timing"])
    ((2,), ['batch_requests', 'batch_rows', 'infer_ms', 'queue_ms', 'total_ms'])
"""
from __future__ import annotations

import asyncio
import hmac
import http
import ipaddress
import json
import logging
import math
import os
import resource
import threading
import time
from collections import Counter, deque
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from typing import Any

import numpy as np
from websockets.asyncio.server import ServerConnection, serve
from websockets.exceptions import ConnectionClosed

from ..checkpoint import _package_version
from .protocol import (PROTOCOL, PROTOCOL_VERSION, InferRequest, ProtocolError, error_message, observation_layout,
                       packb, parse_request)

__all__ = ["DEFAULT_HOST", "DEFAULT_PORT", "DEFAULT_MAX_BATCH", "DEFAULT_MAX_CONNECTIONS", "DEFAULT_MAX_MESSAGE_BYTES",
           "TOKEN_ENV", "PolicyServer", "ServeConfigError", "check_bind_address", "is_loopback"]

logger = logging.getLogger("torchrl_cdp.serve")

DEFAULT_HOST = "127.0.0.1"
DEFAULT_PORT = 8000
DEFAULT_MAX_BATCH = 32
DEFAULT_MAX_MESSAGE_BYTES = 4 * 2 ** 20
DEFAULT_MAX_CONNECTIONS = 256
#: environment variable read for the token when ``--token`` is not given (keeps it out of ``ps``)
TOKEN_ENV = "TORCHRL_CDP_SERVE_TOKEN"
_LATENCY_WINDOW = 10_000  # requests kept for the percentiles of the stats
_ACCEPT_BACKLOG = 32  # listen backlog, and the most sockets asyncio accepts per loop iteration
_MAX_REFUSING = 32  # refusals answered with an HTTP 503 at once; beyond, new sockets are reset
# file descriptors kept free beyond the connection cap: one iteration's accepts, refusals in progress, the rest
_FD_RESERVE = _ACCEPT_BACKLOG + _MAX_REFUSING + 32
_REFUSAL_LINGER_S = 2.0  # how long a refused socket may take to send its request and read the 503
_ACCEPT_LOG_INTERVAL_S = 10.0  # at most one "cannot accept" warning per interval


class ServeConfigError(ValueError):
    """The server refuses to start with these settings; the message says which and why."""


def is_loopback(host: str) -> bool:
    """Whether ``host`` names only this machine: ``localhost`` or a loopback IP (127.0.0.0/8, ::1)."""
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host.strip("[]")).is_loopback
    except ValueError:  # a host name, "" or "0.0.0.0"-like wildcards are not provably local
        return False


def check_bind_address(host: str, token: str | None) -> None:
    """Refuse a non-loopback ``host`` without a shared ``token`` (anyone on the network could act).

    Raises:
        ServeConfigError: ``host`` is not loopback and ``token`` is empty.
    """
    if not is_loopback(host) and not token:
        raise ServeConfigError(
            f"refusing to bind to {host!r} without a token: a non-loopback address exposes the policy to the "
            f"network; pass --token (or set {TOKEN_ENV}) so clients must authenticate, or bind to 127.0.0.1"
        )


@dataclass
class _Pending:
    request: InferRequest
    future: asyncio.Future
    received: float  # time.perf_counter() when the frame arrived


@dataclass
class _ConnectionState:
    """What the batcher and the shutdown need to know about one open websocket connection."""

    connection: ServerConnection
    busy: bool = False  # a request of it is being answered (queued or computed)
    last_reply: float = -math.inf  # time.perf_counter() when its last reply was sent
    owed: int = 0  # at shutdown: requests it had sent that are still to be answered for real


def _buffered_requests(connection: ServerConnection) -> int:
    """Complete messages the server has read from ``connection`` and its handler not yet taken."""
    try:  # websockets' Assembler keeps the received frames in a deque; a message ends with a fin frame
        return sum(1 for frame in connection.recv_messages.frames.queue if frame.fin)
    except AttributeError:  # another websockets layout: count none (they then get ``shutting_down``)
        return 0


def _refusal(status: int, reason: str, text: str) -> bytes:
    body = text.encode()
    return (f"HTTP/1.1 {status} {reason}\r\nContent-Type: text/plain; charset=utf-8\r\n"
            f"Content-Length: {len(body)}\r\nConnection: close\r\n\r\n").encode() + body


def _fd_budget() -> int | None:
    """File descriptors this process may still open (soft RLIMIT_NOFILE minus those open), or None."""
    soft, _ = resource.getrlimit(resource.RLIMIT_NOFILE)
    if soft == resource.RLIM_INFINITY:
        return None
    try:
        in_use = len(os.listdir("/proc/self/fd"))
    except OSError:
        in_use = 64  # no /proc: a guess at what an imported torch holds
    return soft - in_use


def _connection_class(server: PolicyServer) -> type[ServerConnection]:
    """websockets' connection, counted from the TCP accept on: a socket beyond the cap is answered
    ``HTTP 503`` at once, before any handshake, so that sockets never exhaust the descriptors."""

    class CountedConnection(ServerConnection):
        refusing = False
        _linger = None

        def connection_made(self, transport):
            server._sockets += 1
            if server._sockets > server.max_connections:
                self.refusing, self.transport, self._head = True, transport, b""
                server._stats.errors["too_many_connections"] += 1
                if server._refusing >= _MAX_REFUSING:
                    transport.abort()
                    return
                server._refusing += 1
                self._linger = asyncio.get_running_loop().call_later(_REFUSAL_LINGER_S, transport.abort)
                return
            super().connection_made(transport)

        def data_received(self, data):
            if not self.refusing:
                return super().data_received(data)
            if self._head is None:
                return  # answered; the rest is dropped
            self._head += data
            # answer once the request head is in: clients (websockets' among them) expect the response after it
            if b"\r\n\r\n" in self._head or len(self._head) > 16384:
                self._head = None
                self.transport.write(server._refusal)
                if self.transport.can_write_eof():
                    self.transport.write_eof()  # keep reading until the client closes: closing now could reset

        def eof_received(self):
            if self.refusing:
                self.transport.close()
                return False
            return super().eof_received()

        def connection_lost(self, exc):
            server._sockets -= 1
            if not self.refusing:
                return super().connection_lost(exc)
            if self._linger is not None:
                self._linger.cancel()
                server._refusing -= 1

    return CountedConnection


class _Stats:
    """Counters and a rolling latency window, read by the stats request, ``/stats`` and the log."""

    def __init__(self):
        self.started = time.monotonic()
        self.requests = self.batches = self.batch_rows = self.max_batch_rows = self.dropped = 0
        self.connections_open = self.connections_total = 0
        self.errors: Counter[str] = Counter()
        self.latencies: deque[float] = deque(maxlen=_LATENCY_WINDOW)
        self.since_log: list[float] = []

    def record(self, total_ms: float) -> None:
        self.requests += 1
        self.latencies.append(total_ms)
        self.since_log.append(total_ms)

    @staticmethod
    def percentiles(values) -> dict[str, float]:
        if not len(values):
            return {"count": 0}
        v = np.asarray(values)
        return {"count": int(v.size), "mean": float(v.mean()), "p50": float(np.percentile(v, 50)),
                "p90": float(np.percentile(v, 90)), "p99": float(np.percentile(v, 99)), "max": float(v.max())}

    def summary(self) -> dict[str, Any]:
        return {
            "uptime_s": time.monotonic() - self.started,
            "requests": self.requests,
            "errors": dict(self.errors),
            "dropped_replies": self.dropped,
            "batches": self.batches,
            "mean_batch_rows": self.batch_rows / self.batches if self.batches else 0.0,
            "max_batch_rows": self.max_batch_rows,
            "connections_open": self.connections_open,
            "connections_total": self.connections_total,
            "latency_ms": self.percentiles(self.latencies),
        }


def _chunk_horizon(policy) -> int | None:
    """Actions per reply for a chunked policy (action shape ``[horizon, action_dim]``), else None."""
    horizon = getattr(policy, "horizon", None)
    if isinstance(horizon, int):
        return horizon
    shape = tuple(policy.action_shape)
    return int(shape[0]) if len(shape) == 2 else None


class PolicyServer:
    """Serve a :class:`~torchrl_cdp.export.DeployedPolicy` over websockets, micro-batching requests.

    Args:
        policy: the policy (``load_policy(path)``); it maps raw observations to raw actions.

    Keyword Args:
        host / port: where to listen; ``port=0`` picks a free port (read :attr:`port`). A
            non-loopback host needs ``token``.
        token: shared secret clients send as ``Authorization: Bearer <token>`` (or OpenPI's
            ``Api-Key <token>``); ``None`` on loopback accepts every local client.
        max_batch: most actions (observations x samples) per policy call, and per request.
        max_message_bytes: largest request answered; frames up to twice that are read and refused
            with an error reply, larger ones close the connection (code 1009). A request also holds
            at most ``protocol.MAX_OBJECTS`` msgpack objects, nested at most ``protocol.MAX_DEPTH``
            deep (checked before it is decoded).
        max_connections: most open sockets (websocket connections and handshakes in progress); one
            more is answered ``HTTP 503`` and closed. Lowered, with a warning, to what the file
            descriptor limit (``ulimit -n``) leaves.
        batch_window_ms: how long the oldest queued request may wait for company: only while a
            connection answered less than this long before it arrived has not sent again.
        deterministic: default sampling mode of requests that do not choose (see ``DeployedPolicy``).
        log_every_s: seconds between latency log lines (``logging`` at INFO); ``0`` turns them off.
        drain_timeout_s: on shutdown, how long in-flight requests are waited for.

    Use ``await server.serve()`` in a running loop (stops on :meth:`request_stop`), or
    ``with PolicyServer(...) as server:`` / :meth:`start` / :meth:`stop` for a background thread.
    """

    def __init__(self, policy, *, host: str = DEFAULT_HOST, port: int = DEFAULT_PORT, token: str | None = None,
                 max_batch: int = DEFAULT_MAX_BATCH, max_message_bytes: int = DEFAULT_MAX_MESSAGE_BYTES,
                 max_connections: int = DEFAULT_MAX_CONNECTIONS, batch_window_ms: float = 2.0,
                 deterministic: bool | None = None, log_every_s: float = 30.0,
                 drain_timeout_s: float = 10.0):
        check_bind_address(host, token)
        if not (isinstance(max_batch, int) and max_batch >= 1):
            raise ServeConfigError(f"max_batch must be an int >= 1, got {max_batch!r}")
        if not (isinstance(max_message_bytes, int) and max_message_bytes >= 1024):
            raise ServeConfigError(f"max_message_bytes must be an int >= 1024, got {max_message_bytes!r}")
        if not (isinstance(max_connections, int) and max_connections >= 1):
            raise ServeConfigError(f"max_connections must be an int >= 1, got {max_connections!r}")
        if not (math.isfinite(batch_window_ms) and batch_window_ms >= 0):
            raise ServeConfigError(f"batch_window_ms must be a finite number >= 0, got {batch_window_ms!r}")
        self.policy = policy
        self.host, self.token = host, token or None
        self.max_batch, self.max_message_bytes = max_batch, max_message_bytes
        self.max_connections = max_connections
        self.batch_window_s = batch_window_ms / 1000.0
        self.deterministic = deterministic
        self.log_every_s, self.drain_timeout_s = log_every_s, drain_timeout_s
        self._requested_port = port
        self.port: int | None = None
        self._layout, self._named = observation_layout(policy)
        self.metadata = self._make_metadata()
        self._stats = _Stats()
        self._pending: deque[_Pending] = deque()
        self._connections: dict[ServerConnection, _ConnectionState] = {}
        self._sockets = self._refusing = 0
        self._in_flight = 0
        self._draining = False
        self._loop: asyncio.AbstractEventLoop | None = None
        self._stop: asyncio.Event | None = None
        self._thread: threading.Thread | None = None
        self._ready = threading.Event()
        self._thread_error: BaseException | None = None

    def _observation_metadata(self) -> dict[str, Any]:
        if self._named:
            return {"keys": {str(key): {"shape": list(shape), "dtype": dtype}
                             for key, (shape, dtype) in self._layout.items()}}
        shape, dtype = self._layout[None]
        return {"shape": list(shape), "dtype": dtype}

    def _make_metadata(self) -> dict[str, Any]:
        low, high = getattr(self.policy, "action_low", None), getattr(self.policy, "action_high", None)
        actor = getattr(self.policy, "actor", None)
        return {
            "type": "metadata",
            "protocol": PROTOCOL,
            "protocol_version": PROTOCOL_VERSION,
            "torchrl_cdp_version": _package_version(),
            "policy_format_version": getattr(self.policy, "format_version", None),
            "policy_library_version": getattr(self.policy, "library_version", None),
            "observation": self._observation_metadata(),
            "action": {"shape": list(self.policy.action_shape), "dtype": "float32",
                       "low": None if low is None else low.cpu().numpy().astype(np.float32),
                       "high": None if high is None else high.cpu().numpy().astype(np.float32),
                       "chunk_horizon": _chunk_horizon(self.policy)},
            "max_batch": self.max_batch,
            "max_message_bytes": self.max_message_bytes,
            "max_connections": self.max_connections,
            "solver": getattr(actor, "solver", None),
            "num_steps": getattr(actor, "num_steps", None),
            "deterministic": self.deterministic,
            "auth": self.token is not None,
            "policy_metadata": getattr(self.policy, "metadata", None) or {},
        }

    # --- public ----------------------------------------------------------------------------------

    @property
    def url(self) -> str:
        host = f"[{self.host}]" if ":" in self.host else self.host
        return f"ws://{host}:{self.port}"

    def stats(self) -> dict[str, Any]:
        """Counters since start and latency percentiles (ms) of the last 10000 requests."""
        return {**self._stats.summary(), "in_flight": self._in_flight, "queued": len(self._pending),
                "max_connections": self.max_connections, "sockets_open": self._sockets, "refusing": self._refusing}

    def request_stop(self) -> None:
        """Ask a running server to shut down (thread- and signal-safe): answer in-flight requests, close
        connections with code 1001, return from :meth:`serve`."""
        if self._loop is not None and self._stop is not None and not self._loop.is_closed():
            try:
                self._loop.call_soon_threadsafe(self._stop.set)
            except RuntimeError:  # the loop closed in between: the server has stopped already
                pass

    async def serve(self) -> None:
        """Listen until :meth:`request_stop`, then drain and close."""
        self._loop = asyncio.get_running_loop()
        self._stop = asyncio.Event()
        self._wakeup = asyncio.Event()
        self._install_exception_handler(self._loop)
        budget = _fd_budget()
        if budget is not None and self.max_connections > budget - _FD_RESERVE:
            cap = max(1, budget - _FD_RESERVE)
            logger.warning("max_connections lowered from %d to %d: the file descriptor limit (ulimit -n %d) leaves "
                           "%d free, and %d stay in reserve", self.max_connections, cap,
                           resource.getrlimit(resource.RLIMIT_NOFILE)[0], budget, _FD_RESERVE)
            self.max_connections = cap
            self.metadata["max_connections"] = cap
        self._refusal = _refusal(503, "Service Unavailable",
                                 f"too many connections: the server holds max_connections={self.max_connections}; "
                                 "retry later\n")
        executor = ThreadPoolExecutor(max_workers=1, thread_name_prefix="torchrl_cdp.serve.policy")
        server = await serve(
            self._handle, self.host, self._requested_port, process_request=self._process_request,
            compression=None,  # arrays of floats barely compress; deflate would only add latency
            origins=[None],  # browsers always send Origin: refuse web pages talking to a local server
            max_size=2 * self.max_message_bytes, max_queue=4, ping_interval=20, ping_timeout=20,
            create_connection=_connection_class(self), backlog=_ACCEPT_BACKLOG,
        )
        self.port = server.sockets[0].getsockname()[1]
        batcher = asyncio.create_task(self._batch_loop(executor))
        reporter = asyncio.create_task(self._report_loop()) if self.log_every_s > 0 else None
        logger.info("serving %s on %s (observation %s -> action %s, max_batch %d, window %.1f ms, auth %s)",
                    type(self.policy).__name__, self.url, self.metadata["observation"],
                    list(self.policy.action_shape), self.max_batch, 1000 * self.batch_window_s,
                    "token" if self.token else "none (loopback)")
        self._ready.set()
        try:
            await self._stop.wait()
        finally:
            await self._shutdown(server, batcher, reporter, executor)

    def _install_exception_handler(self, loop: asyncio.AbstractEventLoop) -> None:
        """Rate-limit asyncio's "socket.accept() out of system resource" reports (a traceback per failed
        accept, thousands a second when descriptors run out) to one warning per interval."""
        previous = loop.get_exception_handler()
        last, suppressed = -math.inf, 0

        def handler(loop, context):
            nonlocal last, suppressed
            if not str(context.get("message", "")).startswith("socket.accept() out of system resource"):
                return previous(loop, context) if previous is not None else loop.default_exception_handler(context)
            now = time.monotonic()
            if now - last < _ACCEPT_LOG_INTERVAL_S:
                suppressed += 1
                return
            logger.warning("cannot accept connections (%s): the process is out of file descriptors (%d such errors "
                           "not logged since the last warning; at most one warning per %.0f s). Lower "
                           "--max-connections or raise ulimit -n", context.get("exception"), suppressed,
                           _ACCEPT_LOG_INTERVAL_S)
            last, suppressed = now, 0

        loop.set_exception_handler(handler)

    def start(self, timeout: float = 30.0) -> PolicyServer:
        """Run :meth:`serve` in a daemon thread; returns once it listens (``port`` is then set)."""
        if self._thread is not None:
            raise RuntimeError("this PolicyServer was already started")

        def target():
            try:
                asyncio.run(self.serve())
            except BaseException as err:  # noqa: BLE001 - handed to start() / stop()
                self._thread_error = err
                self._ready.set()

        self._thread = threading.Thread(target=target, name="torchrl_cdp.serve", daemon=True)
        self._thread.start()
        if not self._ready.wait(timeout):
            raise TimeoutError(f"policy server did not start listening within {timeout} s")
        if self._thread_error is not None:
            raise self._thread_error
        return self

    def stop(self, timeout: float = 30.0) -> None:
        """Stop a server started with :meth:`start` and wait for its thread."""
        self.request_stop()
        if self._thread is not None:
            self._thread.join(timeout)
            if self._thread.is_alive():
                raise TimeoutError(f"policy server did not stop within {timeout} s")

    def __enter__(self) -> PolicyServer:
        return self.start()

    def __exit__(self, *exc) -> None:
        self.stop()

    # --- connections -----------------------------------------------------------------------------

    def _token_ok(self, header: str | None) -> bool:
        scheme, _, value = (header or "").partition(" ")
        # "Api-Key" is the scheme OpenPI's WebsocketClientPolicy(api_key=...) sends
        return scheme.lower() in ("bearer", "api-key") and hmac.compare_digest(value.strip().encode(), self.token.encode())

    def _process_request(self, connection: ServerConnection, request):
        path = request.path.split("?", 1)[0]
        if path == "/healthz":
            return connection.respond(http.HTTPStatus.OK, "ok\n")
        if self.token is not None and not self._token_ok(request.headers.get("Authorization")):
            self._stats.errors["unauthorized"] += 1
            response = connection.respond(http.HTTPStatus.UNAUTHORIZED,
                                          "missing or wrong token: send the header 'Authorization: Bearer <token>'\n")
            response.headers["WWW-Authenticate"] = "Bearer"
            return response
        if path == "/stats":
            response = connection.respond(http.HTTPStatus.OK, json.dumps(self.stats()) + "\n")
            response.headers["Content-Type"] = "application/json"
            return response
        return None

    async def _handle(self, connection: ServerConnection) -> None:
        state = self._connections[connection] = _ConnectionState(connection)
        self._stats.connections_open += 1
        self._stats.connections_total += 1
        try:
            await connection.send(packb(self.metadata))
            async for data in connection:
                received = time.perf_counter()
                state.busy = True
                self._in_flight += 1
                try:
                    try:
                        if self._draining and state.owed <= 0:  # read after shutdown began
                            self._stats.errors["shutting_down"] += 1
                            answer = error_message("shutting_down",
                                                   "the server is shutting down; reconnect to its replacement")
                        else:
                            if self._draining:
                                state.owed -= 1
                            answer = await self._answer(data, received)
                        reply = packb(answer)
                    except Exception as err:  # noqa: BLE001 - a bug answering one request must not end the connection
                        logger.exception("failed to answer a request")
                        self._stats.errors["internal"] += 1
                        reply = packb(error_message("internal", f"{type(err).__name__}: {err}"))
                    await connection.send(reply)
                    state.last_reply = time.perf_counter()
                except ConnectionClosed:
                    self._stats.dropped += 1  # the client left before its reply
                    raise
                finally:
                    self._in_flight -= 1
                    state.busy = False
        except ConnectionClosed:
            pass
        finally:
            self._stats.connections_open -= 1
            del self._connections[connection]

    async def _answer(self, data, received: float) -> dict[str, Any]:
        try:
            kind, request_id, request = parse_request(data, layout=self._layout, named=self._named,
                                                      max_batch=self.max_batch, max_message_bytes=self.max_message_bytes)
        except ProtocolError as err:
            self._stats.errors[err.code] += 1
            return error_message(err.code, err.message, err.request_id)
        with_id = {} if request_id is None else {"request_id": request_id}
        if kind == "metadata":
            return {**self.metadata, **with_id}
        if kind == "stats":
            return {"type": "stats", **self.stats(), **with_id}
        future = self._loop.create_future()
        self._pending.append(_Pending(request, future, received))
        self._wakeup.set()
        outcome = await future
        if "error" in outcome:
            return {**outcome, **with_id}
        action = outcome["action"] if request.batched else outcome["action"][0]
        timing = {**outcome["timing"], "total_ms": 1000 * (time.perf_counter() - received)}
        self._stats.record(timing["total_ms"])
        return {"action": action, "server_timing": timing, **with_id}

    # --- batching --------------------------------------------------------------------------------

    def _pending_rows(self) -> int:
        return sum(p.request.rows for p in self._pending)

    def _expecting(self, oldest: float) -> bool:
        """Whether a connection without a request waiting got its reply less than a window before the
        oldest waiting request arrived (a closed-loop client about to send)."""
        return any(not state.busy and state.last_reply > oldest - self.batch_window_s
                   for state in self._connections.values())

    async def _batch_loop(self, executor: ThreadPoolExecutor) -> None:
        loop = asyncio.get_running_loop()
        while True:
            while not self._pending:
                if self._stop.is_set() and self._in_flight == 0:
                    return
                self._wakeup.clear()
                try:
                    await asyncio.wait_for(self._wakeup.wait(), 0.05 if self._stop.is_set() else None)
                except asyncio.TimeoutError:
                    pass
            # the window runs from the oldest request's arrival, so under load batches go at once; it
            # waits only for connections answered just before that arrival that have not sent again
            # (closed-loop clients about to send), never for connections that are merely open
            deadline = self._pending[0].received + self.batch_window_s
            while (self._pending_rows() < self.max_batch and self._expecting(self._pending[0].received)
                   and (remaining := deadline - time.perf_counter()) > 0):
                self._wakeup.clear()
                try:
                    await asyncio.wait_for(self._wakeup.wait(), remaining)
                except asyncio.TimeoutError:
                    break
            batch, rows = [], 0
            while self._pending and rows + self._pending[0].request.rows <= self.max_batch:
                item = self._pending.popleft()
                batch.append(item)
                rows += item.request.rows
            await self._run_batch(batch, executor, loop)

    def _resolve_deterministic(self, request: InferRequest) -> bool | None:
        return self.deterministic if request.deterministic is None else request.deterministic

    async def _run_batch(self, batch: list[_Pending], executor, loop) -> None:
        groups: dict[tuple, list[_Pending]] = {}
        for item in batch:  # one policy call per sampling setting
            groups.setdefault((self._resolve_deterministic(item.request), item.request.num_samples), []).append(item)
        for (deterministic, num_samples), group in groups.items():
            started = time.perf_counter()
            count = sum(item.request.batch_size for item in group)
            if self._named:
                observation = {key: np.concatenate([item.request.observation[key] for item in group])
                               for key in self._layout}
            else:
                observation = np.concatenate([item.request.observation for item in group])
            try:
                actions = await loop.run_in_executor(executor, self._infer, observation, deterministic, num_samples)
            except Exception as err:  # noqa: BLE001 - every request of the group gets the error, the server goes on
                logger.exception("policy call failed on a batch of %d observations", count)
                for item in group:
                    self._stats.errors["internal"] += 1
                    if not item.future.done():
                        item.future.set_result(error_message("internal", f"policy call failed: {type(err).__name__}: {err}"))
                continue
            infer_ms = 1000 * (time.perf_counter() - started)
            rows = count * (num_samples or 1)
            self._stats.batches += 1
            self._stats.batch_rows += rows
            self._stats.max_batch_rows = max(self._stats.max_batch_rows, rows)
            offset = 0
            for item in group:
                count = item.request.batch_size
                timing = {"queue_ms": 1000 * (started - item.received), "infer_ms": infer_ms, "batch_rows": rows,
                          "batch_requests": len(group)}
                if not item.future.done():
                    item.future.set_result({"action": actions[offset: offset + count], "timing": timing})
                offset += count

    def _infer(self, observation: np.ndarray | dict[str, np.ndarray], deterministic: bool | None,
               num_samples: int | None) -> np.ndarray:
        actions = self.policy.act(observation, deterministic=deterministic, num_samples=num_samples)
        return np.ascontiguousarray(actions, dtype=np.float32)

    # --- logging and shutdown --------------------------------------------------------------------

    async def _report_loop(self) -> None:
        last = time.monotonic()
        while True:
            await asyncio.sleep(self.log_every_s)
            now, latencies = time.monotonic(), self._stats.since_log
            self._stats.since_log = []
            if latencies:
                p = _Stats.percentiles(latencies)
                logger.info("%d requests in %.1f s (%.1f/s): latency p50 %.2f ms, p99 %.2f ms, max %.2f ms; "
                            "%d batches so far, mean %.2f rows; errors %s", p["count"], now - last,
                            p["count"] / (now - last), p["p50"], p["p99"], p["max"], self._stats.batches,
                            self._stats.summary()["mean_batch_rows"], dict(self._stats.errors) or "none")
            last = now

    async def _shutdown(self, server, batcher, reporter, executor) -> None:
        self._draining = True
        inner = getattr(server, "server", None)
        if inner is not None:
            inner.close()  # stop accepting connections; open ones stay up until drained
        # every request already read from a connection (the one being answered and those pipelined
        # behind it) is answered for real; requests read from now on get ``shutting_down``
        for state in self._connections.values():
            state.owed = _buffered_requests(state.connection)
        in_flight = self._in_flight + sum(state.owed for state in self._connections.values())
        deadline = time.monotonic() + self.drain_timeout_s

        def owed() -> int:
            return sum(state.busy + max(state.owed, 0) for state in self._connections.values())

        while (owed() or self._pending) and time.monotonic() < deadline:
            await asyncio.sleep(0.01)
        if owed():
            logger.warning("shutting down with %d requests still unanswered after %.1f s", owed(),
                           self.drain_timeout_s)
        server.close(close_connections=True)  # code 1001, going away
        await server.wait_closed()
        self._wakeup.set()
        try:
            await asyncio.wait_for(batcher, 5.0)
        except (asyncio.TimeoutError, asyncio.CancelledError):
            batcher.cancel()
        if reporter is not None:
            reporter.cancel()
        executor.shutdown(wait=True)
        logger.info("shut down cleanly (%d requests were in flight, %d served in total)", in_flight,
                    self._stats.requests)
