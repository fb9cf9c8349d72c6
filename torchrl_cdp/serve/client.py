"""Blocking client of the policy server (one connection, one request in flight at a time).

Example:
    >>> from torchrl_cdp import ContractiveDiffusionActor
    >>> from torchrl_cdp.export import DeployedPolicy
    >>> from torchrl_cdp.serve import PolicyClient, PolicyServer
    >>> with PolicyServer(DeployedPolicy(ContractiveDiffusionActor(2, 3, num_steps=3)), port=0) as server:
    ...     with PolicyClient("127.0.0.1", server.port) as client:
    ...         shapes = client.metadata["observation"]["shape"], client.metadata["action"]["shape"]
    ...         batch = client.infer({"observation": [[0.0, 1.0, 2.0]] * 4}, num_samples=2)["action"]
    >>> shapes, batch.shape
    (([3], [2]), (4, 2, 2))
"""
from __future__ import annotations

import contextlib
import itertools
from typing import Any, Mapping

import numpy as np
from websockets.exceptions import ConnectionClosed, InvalidStatus, WebSocketException
from websockets.sync.client import connect

from .protocol import PROTOCOL, PROTOCOL_VERSION, ProtocolError, packb, unpackb

__all__ = ["PolicyClient", "PolicyClientError", "PolicyServerError"]


class PolicyClientError(ConnectionError):
    """The client could not talk to the server (refused, closed, timed out, or an unexpected reply)."""


class PolicyServerError(RuntimeError):
    """The server answered with an error; ``code`` is one of ``protocol.ERROR_CODES`` or ``"unauthorized"``."""

    def __init__(self, code: str, message: str):
        super().__init__(f"{code}: {message}")
        self.code, self.message = code, message


class PolicyClient:
    """Connect to ``ws://host:port``, read the metadata handshake, then :meth:`infer`.

    Args:
        host / port: the server.
        token: the server's shared token, sent as ``Authorization: Bearer <token>``.

    Keyword Args:
        timeout: seconds for connecting and for each reply.
        max_message_bytes: largest reply accepted.

    Attributes:
        metadata: the server's handshake (observation / action shapes and dtypes, versions, limits).
    """

    def __init__(self, host: str = "127.0.0.1", port: int = 8000, token: str | None = None, *,
                 timeout: float = 30.0, max_message_bytes: int = 64 * 2 ** 20):
        self.timeout = timeout
        netloc = f"[{host}]" if ":" in host else host
        self.url = f"ws://{netloc}:{port}"
        headers = {"Authorization": f"Bearer {token}"} if token else None
        self._stack = contextlib.ExitStack()  # connect() is a context manager (websockets >= 17 insists)
        try:
            self._ws = self._stack.enter_context(connect(
                self.url, additional_headers=headers, compression=None, proxy=None, open_timeout=timeout,
                max_size=max_message_bytes))
        except InvalidStatus as err:
            status = err.response.status_code
            if status == 401:
                raise PolicyServerError("unauthorized", f"{self.url} refused the connection (HTTP 401): "
                                        f"{'wrong token' if token else 'it requires a token'}") from None
            body = (err.response.body or b"").decode("utf-8", "replace").strip()[:300]
            raise PolicyClientError(f"{self.url} refused the websocket handshake with HTTP {status}"
                                    + (f": {body}" if body else "")) from None
        except (OSError, TimeoutError, WebSocketException) as err:
            raise PolicyClientError(f"cannot connect to {self.url}: {type(err).__name__}: {err}") from None
        self._ids = itertools.count()
        self.metadata = self._receive()
        if self.metadata.get("protocol") != PROTOCOL:
            self.close()
            raise PolicyClientError(f"{self.url} does not speak {PROTOCOL!r}; its handshake was {self.metadata!r:.200}")
        if self.metadata.get("protocol_version", 0) > PROTOCOL_VERSION:
            self.close()
            raise PolicyClientError(f"{self.url} speaks protocol version {self.metadata['protocol_version']}; "
                                    f"this client reads up to {PROTOCOL_VERSION}: upgrade torchrl_cdp")

    def _receive(self) -> dict[str, Any]:
        try:
            data = self._ws.recv(timeout=self.timeout)
        except TimeoutError:
            raise PolicyClientError(f"no reply from {self.url} within {self.timeout} s") from None
        except ConnectionClosed as err:
            raise PolicyClientError(f"{self.url} closed the connection ({err})") from None
        try:
            reply = unpackb(data)
        except ProtocolError as err:
            raise PolicyClientError(f"unreadable reply from {self.url}: {err}") from None
        if not isinstance(reply, dict):
            raise PolicyClientError(f"unexpected reply from {self.url}: a {type(reply).__name__}, expected a map")
        return reply

    def request(self, message: Mapping[str, Any]) -> dict[str, Any]:
        """Send one protocol message (see PROTOCOL.md) and return the reply; error replies raise
        :class:`PolicyServerError`. A ``request_id`` is added and checked against the reply's."""
        request_id = next(self._ids)
        try:
            self._ws.send(packb({**message, "request_id": request_id}))
        except ConnectionClosed as err:
            raise PolicyClientError(f"{self.url} closed the connection ({err})") from None
        reply = self._receive()
        if "error" in reply:
            error = reply["error"] if isinstance(reply["error"], dict) else {}
            raise PolicyServerError(str(error.get("code", "unknown")), str(error.get("message", reply["error"])))
        if reply.get("request_id") != request_id:
            raise PolicyClientError(f"reply for request {reply.get('request_id')!r}, expected {request_id}")
        return reply

    def infer(self, observation: Mapping[str, Any], *, deterministic: bool | None = None,
              num_samples: int | None = None) -> dict[str, Any]:
        """Actions for ``{"observation": array}`` (one observation, or a batch ``[B, *obs_shape]``).

        Returns:
            ``{"action": np.ndarray, "server_timing": {"queue_ms", "infer_ms", "total_ms",
            "batch_rows", "batch_requests"}, "request_id": int}``.
        """
        if set(observation) != {"observation"}:
            raise ValueError(f"infer takes {{'observation': array}}, got keys {sorted(observation)}")
        message: dict[str, Any] = {"observation": np.asarray(observation["observation"], dtype=np.float32)}
        options = {k: v for k, v in (("deterministic", deterministic), ("num_samples", num_samples)) if v is not None}
        if options:
            message["options"] = options
        return self.request(message)

    def stats(self) -> dict[str, Any]:
        """The server's counters and latency percentiles."""
        return self.request({"type": "stats"})

    def close(self) -> None:
        self._stack.close()

    def __enter__(self) -> PolicyClient:
        return self

    def __exit__(self, *exc) -> None:
        self.close()
