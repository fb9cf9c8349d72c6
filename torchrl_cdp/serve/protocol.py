"""The wire format of the policy server: msgpack messages with numpy arrays, and their checks.

Arrays are encoded as OpenPI's ``openpi_client.msgpack_numpy`` does, a msgpack map
``{b"__ndarray__": True, b"data": <raw bytes>, b"dtype": "<f4", b"shape": [..]}`` (C order), so
that either side can talk to the other's clients with the same packer. Everything here is a
pure function of bytes and limits; ``PROTOCOL.md`` beside this file is the specification.

Example:
    >>> import numpy as np
    >>> from torchrl_cdp.serve.protocol import packb, unpackb
    >>> unpackb(packb({"observation": np.arange(3, dtype=np.float32)}))["observation"]
    array([0., 1., 2.], dtype=float32)
"""
from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import msgpack
import numpy as np

__all__ = ["PROTOCOL", "PROTOCOL_VERSION", "ERROR_CODES", "MAX_OBJECTS", "MAX_DEPTH", "ProtocolError", "InferRequest",
           "check_structure", "packb", "unpackb", "error_message", "parse_request"]

PROTOCOL = "torchrl_cdp.serve"
PROTOCOL_VERSION = 1
#: every ``error.code`` a server may answer (PROTOCOL.md, "Errors")
ERROR_CODES = ("bad_message", "message_too_large", "bad_request", "bad_shape", "bad_dtype", "non_finite",
               "batch_too_large", "shutting_down", "internal")
REQUEST_TYPES = ("infer", "metadata", "stats")
REQUEST_KEYS = {"type", "observation", "request_id", "options"}
OPTION_KEYS = {"deterministic", "num_samples"}
MAX_REQUEST_ID_CHARS = 128
MAX_NDIM = 16
#: most msgpack objects (maps, arrays, strings, numbers ... each counts one) in a request; a request has about 20
MAX_OBJECTS = 1024
#: deepest nesting of maps and arrays in a request; a request nests 4 deep (request, observation, array, shape)
MAX_DEPTH = 8

# plain numeric dtypes only (no object, void, structured or sub-array dtypes), either byte order
_NUMERIC = (np.bool_, np.int8, np.int16, np.int32, np.int64, np.uint8, np.uint16, np.uint32, np.uint64,
            np.float16, np.float32, np.float64)
_DTYPES = {d.str: d for t in _NUMERIC for d in (np.dtype(t), np.dtype(t).newbyteorder(">"), np.dtype(t).newbyteorder("<"))}
_FLOAT_KINDS = "f"


class ProtocolError(ValueError):
    """A message the server refuses; ``code`` is one of :data:`ERROR_CODES`."""

    def __init__(self, code: str, message: str):
        super().__init__(f"{code}: {message}")
        self.code, self.message = code, message
        self.request_id = None


def _encode(obj):
    if isinstance(obj, np.ndarray):
        if obj.dtype.str not in _DTYPES:
            raise TypeError(f"cannot encode arrays of dtype {obj.dtype}: the protocol carries numeric dtypes only")
        return {b"__ndarray__": True, b"data": np.ascontiguousarray(obj).tobytes(), b"dtype": obj.dtype.str,
                b"shape": list(obj.shape)}
    if isinstance(obj, np.generic):
        if obj.dtype.str not in _DTYPES:
            raise TypeError(f"cannot encode numpy scalars of dtype {obj.dtype}")
        return {b"__npgeneric__": True, b"data": obj.item(), b"dtype": obj.dtype.str}
    raise TypeError(f"cannot encode {type(obj).__name__} in a message")


def _field(obj: dict, name: str):
    return obj[name.encode()] if name.encode() in obj else obj.get(name)


def _decode(obj: dict):
    """msgpack object hook: ndarray / numpy-scalar maps back to numpy, checked before any allocation."""
    if _field(obj, "__ndarray__") is True:
        if len(obj) != 4:
            raise ProtocolError("bad_message", "an ndarray map holds exactly __ndarray__, data, dtype and shape")
        data, dtype, shape = _field(obj, "data"), _field(obj, "dtype"), _field(obj, "shape")
        if not isinstance(dtype, str) or dtype not in _DTYPES:
            raise ProtocolError("bad_dtype", f"ndarray dtype must be one of {sorted(_DTYPES)}, got {dtype!r}")
        if not isinstance(shape, (list, tuple)) or len(shape) > MAX_NDIM or not all(
                type(d) is int and d >= 0 for d in shape):
            raise ProtocolError("bad_message",
                                f"ndarray shape must be a list of at most {MAX_NDIM} ints >= 0, got {shape!r}")
        dtype = _DTYPES[dtype]
        if not isinstance(data, bytes) or len(data) != math.prod(shape) * dtype.itemsize:
            size = len(data) if isinstance(data, bytes) else type(data).__name__
            raise ProtocolError("bad_message", f"ndarray data must be {math.prod(shape) * dtype.itemsize} bytes "
                                               f"for shape {list(shape)} and dtype {dtype.str}, got {size}")
        return np.frombuffer(data, dtype=dtype).reshape(shape)
    if _field(obj, "__npgeneric__") is True:
        dtype = _field(obj, "dtype")
        if len(obj) != 3 or not isinstance(dtype, str) or dtype not in _DTYPES:
            raise ProtocolError("bad_dtype", f"numpy scalar dtype must be one of {sorted(_DTYPES)}, got {dtype!r}")
        try:
            return _DTYPES[dtype].type(_field(obj, "data"))
        except (TypeError, ValueError, OverflowError) as err:
            raise ProtocolError("bad_message", f"bad numpy scalar: {err}") from None
    return obj


# msgpack type bytes -> (length bytes to read, then: "skip" that many payload bytes / "fixed" payload / ...)
_FIXED = {0xc0: 0, 0xc2: 0, 0xc3: 0, 0xca: 4, 0xcb: 8, 0xcc: 1, 0xcd: 2, 0xce: 4, 0xcf: 8, 0xd0: 1, 0xd1: 2,
          0xd2: 4, 0xd3: 8, 0xd4: 2, 0xd5: 3, 0xd6: 5, 0xd7: 9, 0xd8: 17}
_SIZED = {0xc4: 1, 0xc5: 2, 0xc6: 4, 0xd9: 1, 0xda: 2, 0xdb: 4}  # bin / str: length, then payload
_EXT = {0xc7: 1, 0xc8: 2, 0xc9: 4}  # ext: length, type byte, payload
_CONTAINERS = {0xdc: (2, 1), 0xdd: (4, 1), 0xde: (2, 2), 0xdf: (4, 2)}  # array / map: length, children per entry


def check_structure(data: bytes, *, max_objects: int = MAX_OBJECTS, max_depth: int = MAX_DEPTH) -> int:
    """Walk the msgpack structure of ``data`` without building it; returns its object count.

    The walk reads type bytes and lengths only (payloads are skipped), and stops at the first
    object past ``max_objects`` or the first container past ``max_depth``: its cost is bounded by
    the limits, not by the message's size (a 4 MiB frame can hold four million empty maps).

    Raises:
        ProtocolError: ``bad_message`` naming the limit exceeded, or where the bytes stop being msgpack.
    """
    view = memoryview(data)
    size, pos, objects = len(view), 0, 0
    remaining = [1]  # children still expected at each open nesting level; the top holds one object
    while remaining:
        if remaining[-1] == 0:
            remaining.pop()
            continue
        remaining[-1] -= 1
        objects += 1
        if objects > max_objects:
            raise ProtocolError("bad_message", f"message holds more than {max_objects} msgpack objects "
                                               "(a request holds a few dozen)")
        if pos >= size:
            raise ProtocolError("bad_message", f"not a msgpack message (truncated at byte {pos})")
        byte = view[pos]
        pos += 1
        children = 0
        if byte <= 0x7f or byte >= 0xe0:  # fixints
            continue
        if byte <= 0x8f:
            children = 2 * (byte & 0x0f)
        elif byte <= 0x9f:
            children = byte & 0x0f
        elif byte <= 0xbf:
            pos += byte & 0x1f
        elif byte in _FIXED:
            pos += _FIXED[byte]
        elif byte in _SIZED or byte in _EXT:
            width = _SIZED.get(byte) or _EXT[byte]
            pos += width + int.from_bytes(view[pos: pos + width], "big") + (byte in _EXT)
        elif byte in _CONTAINERS:
            width, per_entry = _CONTAINERS[byte]
            children = per_entry * int.from_bytes(view[pos: pos + width], "big")
            pos += width
        else:
            raise ProtocolError("bad_message", f"not a msgpack message (type byte 0x{byte:02x} at byte {pos - 1})")
        if children:
            if objects + children > max_objects:  # refused on the header, before reading its entries
                raise ProtocolError("bad_message", f"message holds more than {max_objects} msgpack objects "
                                                   f"(a container declares {children} entries)")
            if len(remaining) >= max_depth:
                raise ProtocolError("bad_message", f"message nests maps and arrays deeper than {max_depth} levels")
            remaining.append(children)
    if pos > size:
        raise ProtocolError("bad_message", f"not a msgpack message (truncated: {pos} bytes needed, {size} given)")
    if pos < size:
        raise ProtocolError("bad_message", f"not one msgpack message ({size - pos} trailing bytes after it)")
    return objects


def packb(message: Any) -> bytes:
    """msgpack bytes of ``message`` (dicts, lists, str, numbers, bytes, numpy arrays and scalars)."""
    return msgpack.packb(message, default=_encode, use_bin_type=True)


def unpackb(data: bytes) -> Any:
    """Inverse of :func:`packb`; raises :class:`ProtocolError` (``bad_message`` / ``bad_dtype``)."""
    try:
        return msgpack.unpackb(data, object_hook=_decode, raw=False, strict_map_key=True)
    except ProtocolError:
        raise
    except Exception as err:  # msgpack raises ValueError, ExtraData, FormatError, StackError, UnicodeDecodeError ...
        raise ProtocolError("bad_message", f"not a msgpack message ({type(err).__name__}: {err})") from None


def error_message(code: str, message: str, request_id=None) -> dict[str, Any]:
    """The reply to a refused request."""
    reply: dict[str, Any] = {"error": {"code": code, "message": message}}
    if request_id is not None:
        reply["request_id"] = request_id
    return reply


@dataclass
class InferRequest:
    """A checked ``infer`` request: ``observation`` is ``[batch_size, *obs_shape]`` float32, or for a
    policy with named observations a dict ``{key: [batch_size, *shape]}`` (float32, or uint8 images)."""

    observation: np.ndarray | dict[str, np.ndarray]
    batched: bool
    deterministic: bool | None
    num_samples: int | None
    request_id: Any = None
    batch_size: int = 0

    @property
    def rows(self) -> int:
        """Actions this request costs the batch: observations x samples."""
        return self.batch_size * (self.num_samples or 1)


#: ``{key: (shape, dtype)}`` of one observation; the key ``None`` stands for a single unnamed array
ObservationLayout = Mapping[Any, tuple[tuple[int, ...], str]]


def observation_layout(policy) -> tuple[dict, bool]:
    """``(layout, named)`` of a policy: ``named`` when it reads several keys (``policy.observation_spec``,
    ``{key: (shape, dtype)}``), else one array of ``policy.observation_shape``."""
    spec = getattr(policy, "observation_spec", None)
    if isinstance(spec, Mapping) and len(spec) > 1:
        return {key: (tuple(shape), str(dtype)) for key, (shape, dtype) in spec.items()}, True
    if isinstance(spec, Mapping) and len(spec) == 1:
        shape, dtype = next(iter(spec.values()))
        return {None: (tuple(shape), str(dtype))}, False
    return {None: (tuple(policy.observation_shape), "float32")}, False


def _request_id(message: dict):
    request_id = message.get("request_id")
    if request_id is None:
        return None
    if type(request_id) is int and -2 ** 63 <= request_id < 2 ** 63:
        return request_id
    if isinstance(request_id, str) and len(request_id) <= MAX_REQUEST_ID_CHARS:
        return request_id
    raise ProtocolError("bad_request", f"request_id must be an int64 or a str of at most {MAX_REQUEST_ID_CHARS} chars")


def parse_request(data, *, obs_shape: tuple[int, ...] | None = None, max_batch: int, max_message_bytes: int,
                  layout: ObservationLayout | None = None, named: bool = False):
    """Check one received frame; returns ``(type, request_id, InferRequest | None)``.

    The observation is one float array of ``obs_shape``, or per ``layout`` (:func:`observation_layout`):
    with ``named``, a map ``{key: ndarray}`` holding every key of the layout.

    Raises:
        ProtocolError: with the code and a message naming the key, shape, dtype or limit at fault.
            Its ``request_id`` attribute holds the request's id when it could be read.
    """
    if not isinstance(data, (bytes, bytearray)):
        raise ProtocolError("bad_message", "messages are msgpack in binary frames, got a text frame")
    if len(data) > max_message_bytes:
        raise ProtocolError("message_too_large",
                            f"message of {len(data)} bytes exceeds max_message_bytes={max_message_bytes}")
    check_structure(data)  # bounded work before anything is built
    message = unpackb(bytes(data))
    if not isinstance(message, dict):
        raise ProtocolError("bad_message", f"a request is a msgpack map, got {type(message).__name__}")
    request_id = None
    try:
        request_id = _request_id(message)
        if layout is None:
            layout = {None: (tuple(obs_shape), "float32")}
        return _parse_map(message, layout=layout, named=named, max_batch=max_batch, request_id=request_id)
    except ProtocolError as err:
        err.request_id = request_id
        raise


def _parse_map(message: dict, *, layout, named, max_batch, request_id=None):
    unknown = set(message) - REQUEST_KEYS
    if unknown:
        raise ProtocolError("bad_request",
                            f"unknown keys {sorted(map(repr, unknown))}; a request has keys {sorted(REQUEST_KEYS)}")
    kind = message.get("type", "infer")
    if kind not in REQUEST_TYPES:
        raise ProtocolError("bad_request", f"type must be one of {list(REQUEST_TYPES)}, got {kind!r}")
    if kind != "infer":
        if "observation" in message or "options" in message:
            raise ProtocolError("bad_request", f"a {kind!r} request carries no observation or options")
        return kind, request_id, None
    if "observation" not in message:
        raise ProtocolError("bad_request", "an infer request needs the key 'observation'")
    obs = message["observation"]
    if named:
        keys = [str(key) for key in layout]
        if not isinstance(obs, dict):
            raise ProtocolError("bad_request", f"this policy reads named observations: observation must be a map "
                                               f"{{key: ndarray}} with keys {keys}, got {type(obs).__name__}")
        missing, extra = [k for k in keys if k not in obs], sorted(map(repr, set(obs) - set(keys)))
        if missing or extra:
            raise ProtocolError("bad_request", f"observation map must have exactly the keys {keys}; missing "
                                               f"{missing}, unknown {extra}")
        entries = [(key, f"observation[{key!r}]", obs[key]) for key in layout]
    else:
        entries = [(None, "observation", obs)]
    arrays, batch = {}, None
    for key, name, value in entries:
        shape, dtype = layout[key]
        array, entry_batch = _parse_array(name, value, shape, dtype)
        if batch is not None and entry_batch != batch:
            raise ProtocolError("bad_shape", f"every observation entry must have the same batch: {name} has "
                                             f"{entry_batch}, the others {batch} (None: unbatched)")
        batch, arrays[key] = entry_batch, array
    obs = arrays if named else arrays[None]
    batched, batch_size = batch is not None, 1 if batch is None else batch
    options = message.get("options") or {}
    if not isinstance(options, dict) or set(options) - OPTION_KEYS:
        raise ProtocolError("bad_request", f"options must be a map with keys among {sorted(OPTION_KEYS)}, got {options!r}")
    deterministic = options.get("deterministic")
    if deterministic is not None and not isinstance(deterministic, bool):
        raise ProtocolError("bad_request", f"options.deterministic must be a bool or nil, got {deterministic!r}")
    num_samples = options.get("num_samples")
    if num_samples is not None and (type(num_samples) is not int or num_samples < 1):
        raise ProtocolError("bad_request", f"options.num_samples must be an int >= 1 or nil, got {num_samples!r}")
    request = InferRequest(obs, batched, deterministic, num_samples, request_id, batch_size)
    if request.rows > max_batch:
        raise ProtocolError("batch_too_large", f"request asks for {request.rows} actions (batch {batch_size} x "
                                               f"num_samples {num_samples or 1}), more than max_batch={max_batch}")
    return kind, request_id, request


def _parse_array(name: str, value, shape: tuple[int, ...], dtype: str) -> tuple[np.ndarray, int | None]:
    """One observation entry checked against its shape and dtype: ``([batch, *shape] array, batch or None)``."""
    if not isinstance(value, np.ndarray):
        raise ProtocolError("bad_request", f"{name} must be an ndarray map, got {type(value).__name__}")
    if dtype == "uint8":
        if value.dtype != np.uint8:
            raise ProtocolError("bad_dtype", f"{name} must be uint8 (an image), got {value.dtype}")
    elif value.dtype.kind not in _FLOAT_KINDS:
        raise ProtocolError("bad_dtype", f"{name} must be float16/float32/float64, got {value.dtype}")
    if value.shape == tuple(shape):
        batch = None
    elif value.ndim == len(shape) + 1 and value.shape[1:] == tuple(shape):
        batch = value.shape[0]
    else:
        raise ProtocolError("bad_shape", f"{name} must have shape {list(shape)} or [batch, "
                                         f"{', '.join(map(str, shape))}], got {list(value.shape)}")
    if batch == 0:
        raise ProtocolError("bad_shape", f"{name}: observation batch is empty")
    if dtype == "uint8":
        return value.reshape((-1, *shape)), batch
    with np.errstate(over="ignore"):  # float64 beyond float32's range becomes inf, refused below
        array = value.astype(np.float32).reshape((-1, *shape))
    if not np.isfinite(array).all():
        raise ProtocolError("non_finite", f"{name} holds NaN or infinite values (after conversion to float32)")
    return array, batch
