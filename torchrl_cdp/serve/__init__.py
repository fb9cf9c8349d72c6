"""Serve a deployed policy over websockets: ``python -m torchrl_cdp.serve --policy policy.safetensors``.

The protocol (OpenPI-style msgpack-encoded numpy arrays over websocket binary frames, a
metadata handshake, micro-batched inference, optional bearer token) is specified in
``PROTOCOL.md`` beside this file. Needs the ``serve`` extra (``websockets``, ``msgpack``).
"""
from .client import ActionQueue, ObservationHistory, PolicyClient, PolicyClientError, PolicyServerError
from .protocol import ERROR_CODES, PROTOCOL, PROTOCOL_VERSION, ProtocolError, packb, unpackb
from .server import PolicyServer, ServeConfigError, check_bind_address, is_loopback

__all__ = ["ActionQueue", "ERROR_CODES", "ObservationHistory", "PROTOCOL", "PROTOCOL_VERSION", "PolicyClient",
           "PolicyClientError", "PolicyServer", "PolicyServerError", "ProtocolError", "ServeConfigError",
           "check_bind_address", "is_loopback", "packb", "unpackb"]
