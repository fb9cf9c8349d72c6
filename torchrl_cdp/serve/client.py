"""Blocking client of the policy server (one connection, one request in flight at a time), and the
client-side pieces a control loop needs for chunked policies: :class:`ActionQueue` (receding horizon,
optional temporal ensembling) and :class:`ObservationHistory`.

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
import math
import time
from collections import deque
from typing import Any, Callable, Mapping

import numpy as np
from websockets.exceptions import ConnectionClosed, InvalidStatus, WebSocketException
from websockets.sync.client import connect

from .protocol import PROTOCOL, PROTOCOL_VERSION, ProtocolError, packb, unpackb

__all__ = ["ActionQueue", "ObservationHistory", "PolicyClient", "PolicyClientError", "PolicyServerError"]


class PolicyClientError(ConnectionError):
    """The client could not talk to the server (refused, closed, timed out, or an unexpected reply)."""


class PolicyServerError(RuntimeError):
    """The server answered with an error; ``code`` is one of ``protocol.ERROR_CODES`` or ``"unauthorized"``."""

    def __init__(self, code: str, message: str):
        super().__init__(f"{code}: {message}")
        self.code, self.message = code, message


def _as_wire_array(value):
    """float32 arrays (uint8 arrays, i.e. images, stay uint8); a mapping becomes a map of them."""
    if isinstance(value, Mapping):
        return {str(key): _as_wire_array(item) for key, item in value.items()}
    array = np.asarray(value)
    return array if array.dtype == np.uint8 else array.astype(np.float32, copy=False)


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
        """Actions for ``{"observation": array}`` (one observation, or a batch ``[B, *obs_shape]``); for a
        policy with named observations (``metadata["observation"]["keys"]``) ``{"observation": {key: array}}``,
        images as uint8.

        Returns:
            ``{"action": np.ndarray, "server_timing": {"queue_ms", "infer_ms", "total_ms",
            "batch_rows", "batch_requests"}, "request_id": int}``.
        """
        if set(observation) != {"observation"}:
            raise ValueError(f"infer takes {{'observation': array}}, got keys {sorted(observation)}")
        message: dict[str, Any] = {"observation": _as_wire_array(observation["observation"])}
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


class ObservationHistory:
    """The last ``steps`` observations, oldest first: the input of a policy with observation history.

    After :meth:`reset` the history is the first observation repeated (as in training's padding and
    ``torchrl_cdp.envs.robosuite.evaluate_chunked_policy``).

    Example:
        >>> history = ObservationHistory(2)
        >>> history.reset([0.0, 1.0]).tolist(), history.append([2.0, 3.0]).tolist()
        ([[0.0, 1.0], [0.0, 1.0]], [[0.0, 1.0], [2.0, 3.0]])
    """

    def __init__(self, steps: int):
        if not (isinstance(steps, int) and steps >= 1):
            raise ValueError(f"steps must be an int >= 1, got {steps!r}")
        self.steps = steps
        self._frames: deque[np.ndarray] = deque(maxlen=steps)

    def reset(self, observation) -> np.ndarray:
        """Start a new episode at ``observation``; returns the history ``[steps, *obs_shape]``."""
        self._frames.clear()
        self._frames.extend([np.asarray(observation, dtype=np.float32)] * self.steps)
        return self.get()

    def append(self, observation) -> np.ndarray:
        """Add the newest observation; returns the history ``[steps, *obs_shape]``."""
        if not self._frames:
            return self.reset(observation)
        self._frames.append(np.asarray(observation, dtype=np.float32))
        return self.get()

    def get(self) -> np.ndarray:
        if not self._frames:
            raise RuntimeError("ObservationHistory is empty: call reset(observation) first")
        return np.stack(self._frames)


class ActionQueue:
    """Execute a chunked policy one action at a time: receding horizon, optionally temporally ensembled.

    Each call takes the current observation and returns the action to execute now. Every
    ``action_steps`` calls the policy is queried for a chunk ``[horizon, action_dim]`` (a policy
    answering one action ``[action_dim]`` is a chunk of 1). Without ensembling, the first
    ``action_steps`` actions of each chunk are executed, then the policy is queried again
    (receding horizon, as Diffusion Policy executes 8 of 16). With ``temporal_ensemble_coef=m``
    every chunk still covering the current step contributes its action for that step, averaged
    with weights ``exp(-m * i)``, ``i = 0`` for the oldest chunk (ACT's temporal ensembling,
    Zhao et al. 2023, which queries every step, ``action_steps=1``, with ``m = 0.01``).

    Args:
        policy: a :class:`PolicyClient` (queried with ``infer({"observation": obs})``) or any
            callable mapping an observation to a chunk.

    Keyword Args:
        action_steps: actions executed per query, ``1 <= action_steps <= horizon``.
        temporal_ensemble_coef: ``None`` (plain receding horizon) or ``m >= 0``.
        deterministic: passed to :meth:`PolicyClient.infer` (ignored for a callable).

    Attributes:
        latencies_ms: wall-clock time of each query (a server round trip), in ms.
        last_reply: the last reply of a :class:`PolicyClient` (with ``server_timing``), else None.

    Example:
        >>> import numpy as np
        >>> chunks = iter([np.arange(4.0)[:, None] + 10 * q for q in range(3)])   # chunk q: 10q .. 10q + 3
        >>> queue = ActionQueue(lambda obs: next(chunks), action_steps=2)
        >>> [float(queue(None)[0]) for _ in range(5)]
        [0.0, 1.0, 10.0, 11.0, 20.0]
    """

    def __init__(self, policy: PolicyClient | Callable[[Any], Any], *, action_steps: int,
                 temporal_ensemble_coef: float | None = None, deterministic: bool | None = None):
        if not (isinstance(action_steps, int) and action_steps >= 1):
            raise ValueError(f"action_steps must be an int >= 1, got {action_steps!r}")
        if temporal_ensemble_coef is not None and not (math.isfinite(temporal_ensemble_coef)
                                                       and temporal_ensemble_coef >= 0):
            raise ValueError(f"temporal_ensemble_coef must be None or a finite number >= 0, "
                             f"got {temporal_ensemble_coef!r}")
        self.policy, self.action_steps = policy, action_steps
        self.temporal_ensemble_coef, self.deterministic = temporal_ensemble_coef, deterministic
        self.latencies_ms: list[float] = []
        self.last_reply: dict[str, Any] | None = None
        self.reset()

    def reset(self) -> None:
        """Forget the stored chunks (a new episode); the next call queries the policy."""
        self._chunks: deque[tuple[int, np.ndarray]] = deque()  # (step it starts at, chunk), oldest first
        self._step = 0
        self._next_query = 0

    @property
    def num_queries(self) -> int:
        return len(self.latencies_ms)

    def _query(self, observation) -> np.ndarray:
        start = time.perf_counter()
        if isinstance(self.policy, PolicyClient):
            self.last_reply = self.policy.infer({"observation": observation}, deterministic=self.deterministic)
            chunk = self.last_reply["action"]
        else:
            chunk = self.policy(observation)
        self.latencies_ms.append(1000 * (time.perf_counter() - start))
        chunk = np.asarray(chunk, dtype=np.float32)
        if chunk.ndim == 1:
            chunk = chunk[None]
        if chunk.ndim != 2 or chunk.shape[0] < self.action_steps:
            raise ValueError(f"the policy must answer a chunk [horizon, action_dim] with horizon >= action_steps="
                             f"{self.action_steps}, got shape {list(chunk.shape)}")
        return chunk

    def __call__(self, observation) -> np.ndarray:
        """The action ``[action_dim]`` to execute at this step (queries the policy when due)."""
        step = self._step
        if step >= self._next_query:
            self._chunks.append((step, self._query(observation)))
            self._next_query = step + self.action_steps
        while self._chunks and self._chunks[0][0] + len(self._chunks[0][1]) <= step:
            self._chunks.popleft()  # chunks that end before this step
        self._step += 1
        if self.temporal_ensemble_coef is None:
            start, chunk = self._chunks[-1]
            return chunk[step - start].copy()
        candidates = np.stack([chunk[step - start] for start, chunk in self._chunks])  # oldest first
        weights = np.exp(-self.temporal_ensemble_coef * np.arange(len(candidates)))
        return (weights[:, None] * candidates).sum(0) / weights.sum()
