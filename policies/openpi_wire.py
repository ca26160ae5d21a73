"""The openpi policy-server wire format: msgpack frames with numpy arrays, and its errors.

openpi's protocol (`openpi_client.websocket_client_policy`, openpi's
`serving/websocket_policy_server.py`), spoken here without importing openpi-client (it
declares numpy<2; the tests check every frame against its `msgpack_numpy`):

- one websocket connection; the server first sends a binary msgpack *metadata* map;
- the client then sends one binary msgpack request (the observation map) at a time and
  reads exactly one reply; a binary reply is the action map, a *text* reply is the server's
  error message (openpi sends its traceback, then closes with 1011);
- an HTTP `GET /healthz` on the same port answers 200 "OK".

Arrays travel as msgpack maps {b"__ndarray__": True, b"data": raw bytes, b"dtype":
numpy dtype string such as "<f4", b"shape": [dims]}; numpy scalars as {b"__npgeneric__":
True, b"data": value, b"dtype": ...}. Object, void and complex arrays are refused, as
openpi refuses them (no pickle ever crosses the wire).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import msgpack
import numpy as np

from vlaconf.policies.base import RemotePolicyError

_ND, _NG = b"__ndarray__", b"__npgeneric__"
_REFUSED_KINDS = ("V", "O", "c")


class PolicyConnectionError(RemotePolicyError):
    """The server could not be reached, refused the handshake, or the connection dropped."""


class PolicyTimeoutError(RemotePolicyError):
    """No reply within the configured time; the connection is dropped (a late reply would
    otherwise be read as the answer to the next request)."""


class PolicyServerError(RemotePolicyError):
    """The server answered with a text frame: its error message (openpi: a traceback)."""


class MalformedReplyError(RemotePolicyError):
    """The reply is not a msgpack map, or a key in it has the wrong type, shape or values."""


class MissingFeaturesError(MalformedReplyError):
    """The reply has valid actions but no feature key, and features are required."""


class ServerMismatchError(RemotePolicyError):
    """The server's metadata frame contradicts the client's configuration (found at connect)."""


class RequestError(ValueError):
    """A request the server cannot turn into an `Observation`; the message names the key."""


def _encode(obj: Any) -> Any:
    """msgpack `default` hook: numpy arrays and scalars to openpi's tagged maps."""
    if isinstance(obj, np.ndarray | np.generic) and obj.dtype.kind in _REFUSED_KINDS:
        raise TypeError(f"cannot send a numpy array of dtype {obj.dtype} (object/void/complex)")
    if isinstance(obj, np.ndarray):
        return {_ND: True, b"data": np.ascontiguousarray(obj).tobytes(), b"dtype": obj.dtype.str,
                b"shape": list(obj.shape)}
    if isinstance(obj, np.generic):
        return {_NG: True, b"data": obj.item(), b"dtype": obj.dtype.str}
    raise TypeError(f"cannot send an object of type {type(obj).__name__}")


def _decode(obj: dict[Any, Any]) -> Any:
    """msgpack `object_hook`: openpi's tagged maps back to numpy (writable copies)."""
    if _ND in obj:
        try:
            dtype = np.dtype(obj[b"dtype"])
            shape = tuple(int(d) for d in obj[b"shape"])
            if dtype.kind in _REFUSED_KINDS:
                raise ValueError(f"dtype {dtype} is refused")
            return np.frombuffer(obj[b"data"], dtype=dtype).reshape(shape).copy()
        except (KeyError, TypeError, ValueError) as exc:
            raise ValueError(f"bad ndarray frame: {exc}") from exc
    if _NG in obj:
        try:
            return np.dtype(obj[b"dtype"]).type(obj[b"data"])
        except (KeyError, TypeError, ValueError) as exc:
            raise ValueError(f"bad numpy scalar frame: {exc}") from exc
    return obj


def packb(obj: Any) -> bytes:
    """One frame: maps, lists, str, numbers, bool, None, numpy arrays and scalars."""
    out: bytes = msgpack.packb(obj, default=_encode, use_bin_type=True)
    return out


def unpackb(data: bytes) -> Any:
    """Decode one frame; raises ValueError for anything that is not a valid frame."""
    try:
        return msgpack.unpackb(data, object_hook=_decode, raw=False)
    except Exception as exc:  # msgpack raises ExtraData, FormatError, StackError, ...
        raise ValueError(f"not a msgpack-numpy frame ({type(exc).__name__}: {exc})") from exc


@dataclass(frozen=True, kw_only=True)
class ReplyTiming:
    """Timing of one request [ms]. round_trip: measured by the client from send to decoded
    reply. server_infer / server_prev_total: openpi's `server_timing` (`infer_ms`, and the
    previous request's handling + send time); policy_infer: `policy_timing.infer_ms` (the
    model alone). None where the server sent no such field."""

    round_trip_ms: float
    server_infer_ms: float | None = None
    server_prev_total_ms: float | None = None
    policy_infer_ms: float | None = None


def _number(section: Any, key: str) -> float | None:
    value = section.get(key) if isinstance(section, dict) else None
    if isinstance(value, bool) or not isinstance(value, int | float | np.number):
        return None
    return float(value)


def reply_timing(reply: dict[str, Any], round_trip_ms: float) -> ReplyTiming:
    """Timing fields are informational: a missing or odd one is None, never an error."""
    server, policy = reply.get("server_timing"), reply.get("policy_timing")
    return ReplyTiming(round_trip_ms=round_trip_ms, server_infer_ms=_number(server, "infer_ms"),
                       server_prev_total_ms=_number(server, "prev_total_ms"),
                       policy_infer_ms=_number(policy, "infer_ms"))
