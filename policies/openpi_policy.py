"""`OpenPIPolicy`: a `Policy` served by an openpi policy server (π0 / π0.5), or by
`vlaconf-policy serve`, over openpi's websocket + msgpack-numpy protocol (docs/openpi.md).

Connection: opened in the constructor (a server that is down fails before anything
moves), metadata frame read and checked against the config. One request at a time; each
`infer` sends one observation map and waits for one reply. Any transport failure
(disconnect, timeout, text error frame, undecodable frame) drops the connection, because
openpi's replies carry no request id and a late reply would be taken for the next one; the
next `infer` reconnects once. Every failure raises a `RemotePolicyError` subclass and
returns nothing: no row of a bad reply is ever executed.

Timing: `infer` blocks for at most `reply_timeout_s` (the first request of the client's
life `first_reply_timeout_s`, since a fresh openpi server compiles its model then) plus
`connect_timeout_s` when it has to reconnect. `last_timing` holds the latest reply's
round-trip and the server's `server_timing` / `policy_timing` fields.
"""

from __future__ import annotations

import http.client
import threading
import time
from typing import Annotated, Any, Literal

import numpy as np
from pydantic import Field, field_validator
from websockets.exceptions import ConnectionClosed, InvalidHandshake, InvalidURI
from websockets.sync.client import ClientConnection, connect

from vlaconf.configs.loader import StrictModel

from .base import Observation, PolicyMetadata, PolicyOutput
from .openpi_mapping import (
    GripperConvention,
    OpenPIKeys,
    joint_targets,
    parse_actions,
    parse_features,
    to_request,
)
from .openpi_wire import (
    MalformedReplyError,
    PolicyConnectionError,
    PolicyServerError,
    PolicyTimeoutError,
    ReplyTiming,
    ServerMismatchError,
    packb,
    reply_timing,
    unpackb,
)

ActionSpace = Literal["joint_position", "joint_velocity"]
# Replies: actions, features (about 80 KiB for 80 tokens x 256 floats) and timing. The bound
# keeps a broken server from making the client buffer without limit.
MAX_REPLY_BYTES = 16 * 2**20


class OpenPIConfig(StrictModel):
    """Where the server is and how its requests and replies map onto the robot. "server" =
    take the value from the server's metadata frame (`vlaconf-policy serve` sends it; a stock
    openpi server does not, so set it: see `OpenPIConfig.droid`)."""

    host: str = "127.0.0.1"
    port: Annotated[int, Field(ge=1, le=65535)] = 8000  # openpi's serve_policy default
    api_key: str | None = None  # sent as "Authorization: Api-Key <key>", as openpi-client does
    connect_timeout_s: Annotated[float, Field(gt=0, le=60)] = 5.0
    # A fresh openpi server compiles its model (XLA) on the first request: tens of seconds.
    # The arm is at rest at the start pose while the loop waits for its first chunk.
    first_reply_timeout_s: Annotated[float, Field(gt=0, le=600)] = 60.0
    # 16 rows at 15 Hz last about 1 s: a reply later than that finds the arm already out of
    # rows (held), so waiting longer only delays the reconnect.
    reply_timeout_s: Annotated[float, Field(gt=0, le=30)] = 1.0
    action_space: ActionSpace | Literal["server"] = "server"
    chunk: Annotated[int, Field(ge=1, le=256)] | None = None  # rows kept per reply; None: server's
    control_hz: Annotated[float, Field(gt=0, le=100)] = 15.0  # DROID's rate
    # DROID: a normalised joint velocity of 1 moves a joint 0.2 rad in one control step.
    velocity_delta_rad: Annotated[float, Field(gt=0, le=1.0)] = 0.2
    # Images: "pad" = openpi's resize_with_pad (DROID clients send 224 x 224), "area" = plain
    # resize (the built-in VLA's training path), "none" = as captured. image_size = (W, H).
    image_mode: Literal["server", "pad", "area", "none"] = "server"
    image_size: tuple[Annotated[int, Field(ge=8, le=4096)], Annotated[int, Field(ge=8, le=4096)]] = (
        224, 224)
    # VLAConf reads the backbone's features; without them only a scripted trigger can run.
    require_features: bool = True
    gripper: GripperConvention = Field(default_factory=GripperConvention)
    keys: OpenPIKeys = Field(default_factory=OpenPIKeys)

    @field_validator("host")
    @classmethod
    def _bare_host(cls, v: str) -> str:
        if not v or "/" in v or " " in v:
            raise ValueError("host must be a host name or IP address (no scheme, no path)")
        return v

    @classmethod
    def droid(cls, **overrides: Any) -> OpenPIConfig:
        """A π0 / π0.5 / π0-FAST DROID server: joint-velocity actions, 224 x 224 padded images,
        10 rows kept (π0-FAST-DROID returns 10, π0.5-DROID 15)."""
        base: dict[str, Any] = {"action_space": "joint_velocity", "chunk": 10, "image_mode": "pad",
                                "image_size": (224, 224)}
        return cls.model_validate({**base, **overrides})


def check_health(host: str, port: int, timeout_s: float = 2.0) -> None:
    """GET /healthz (openpi's health check); raises PolicyConnectionError unless 200."""
    conn = http.client.HTTPConnection(host, port, timeout=timeout_s)
    try:
        conn.request("GET", "/healthz")
        status = conn.getresponse().status
    except OSError as exc:
        raise PolicyConnectionError(f"health check http://{host}:{port}/healthz: {exc}") from exc
    finally:
        conn.close()
    if status != 200:
        raise PolicyConnectionError(f"health check http://{host}:{port}/healthz: HTTP {status}")


class _Resolved(StrictModel):
    """What the connection settled: every "server" choice replaced by the metadata's value."""

    action_space: ActionSpace
    chunk: int
    image_mode: Literal["pad", "area", "none"]
    image_size: tuple[int, int]
    name: str


def _from_server(md: dict[str, Any], key: str, setting: str, hint: str) -> Any:
    if key not in md:
        raise ServerMismatchError(f"server metadata has no {key!r} (keys: {sorted(map(str, md))}): "
                                  f"set {setting} in the openpi config ({hint})")
    return md[key]


def resolve(cfg: OpenPIConfig, md: dict[str, Any]) -> _Resolved:
    """Check the metadata frame against the config; fill "server" settings from it."""
    space = cfg.action_space
    if space == "server":
        space = _from_server(md, "action_space", "action_space",
                             "joint_velocity for π0/π0.5 DROID servers")
    if md.get("action_space", space) != space:
        raise ServerMismatchError(f"server sends {md['action_space']!r} actions, config says "
                                  f"action_space: {space}")
    chunk = cfg.chunk if cfg.chunk is not None else _from_server(
        md, "chunk", "chunk", "rows to keep from each reply, e.g. 10 for DROID servers")
    if "chunk" in md and isinstance(md["chunk"], int) and md["chunk"] < chunk:
        raise ServerMismatchError(f"config chunk {chunk} exceeds the server's {md['chunk']} rows")
    hz = md.get("control_hz", cfg.control_hz)
    if not isinstance(hz, int | float) or abs(float(hz) - cfg.control_hz) > 1e-6:
        raise ServerMismatchError(f"server rows are for {hz!r} Hz, config control_hz is "
                                  f"{cfg.control_hz}")
    key = md.get("features_key", cfg.keys.features)
    if cfg.require_features and key != cfg.keys.features:
        raise ServerMismatchError(f"server sends features under {key!r}, config keys.features "
                                  f"is {cfg.keys.features!r}")
    mode, size = cfg.image_mode, cfg.image_size
    if mode == "server":
        mode = _from_server(md, "image_mode", "image_mode", "pad for DROID servers")
        size = _from_server(md, "image_size", "image_size", "[W, H], e.g. [224, 224]")
    try:
        return _Resolved(action_space=space, chunk=chunk, image_mode=mode, image_size=size,
                         name=str(md.get("policy", f"{cfg.host}:{cfg.port}")))
    except ValueError as exc:  # pydantic's ValidationError: a wrong type or value in the frame
        raise ServerMismatchError(f"server metadata has unusable values: {exc}") from exc


class OpenPIPolicy:
    """A `Policy` whose `infer` is one request to an openpi-protocol server."""

    def __init__(self, cfg: OpenPIConfig):
        self.cfg = cfg
        self.uri = f"ws://{cfg.host}:{cfg.port}"
        self.last_timing: ReplyTiming | None = None
        self.server_metadata: dict[str, Any] = {}
        self._lock = threading.Lock()
        self._ws: ClientConnection | None = None
        self._replies = 0
        self._seed, self._new_episode = 0, True
        self._ws = self._connect()
        try:
            self._settings = resolve(cfg, self.server_metadata)
        except ServerMismatchError:
            self._drop()
            raise

    @property
    def metadata(self) -> PolicyMetadata:
        s = self._settings
        return PolicyMetadata(name=f"openpi:{s.name}", chunk=s.chunk, control_hz=self.cfg.control_hz,
                              uses_images=bool(self.cfg.keys.images))

    def reset(self, *, instruction: str, seed: int) -> None:
        """No network traffic: the next request carries the seed and a new-episode flag (the
        instruction travels with every request, as openpi's "prompt")."""
        with self._lock:
            self._seed, self._new_episode = int(seed), True

    def infer(self, obs: Observation) -> PolicyOutput:
        """One request, one reply -> PolicyOutput(actions (chunk, 8) absolute joint targets
        [rad] and closure in [0, 1], features). Raises a RemotePolicyError subclass instead."""
        with self._lock:
            s = self._settings
            req = to_request(obs, self.cfg.keys, self.cfg.gripper, image_mode=s.image_mode,
                             image_size=s.image_size, seed=self._seed, new_episode=self._new_episode)
            reply, rtt_ms = self._exchange(packb(req))
            actions = parse_actions(reply, self.cfg.keys.actions, s.chunk)
            features = parse_features(reply, self.cfg.keys.features, self.cfg.require_features)
            targets = joint_targets(actions, np.asarray(obs.q, np.float64), s.action_space,
                                    self.cfg.velocity_delta_rad)
            self.last_timing = reply_timing(reply, rtt_ms)
            self._new_episode = False
            return PolicyOutput(actions=targets, features=features)

    def health(self) -> None:
        check_health(self.cfg.host, self.cfg.port, self.cfg.connect_timeout_s)

    def close(self) -> None:
        with self._lock:
            self._drop()

    def __enter__(self) -> OpenPIPolicy:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # --- transport ----------------------------------------------------------------

    def _connect(self) -> ClientConnection:
        headers = {"Authorization": f"Api-Key {self.cfg.api_key}"} if self.cfg.api_key else None
        try:
            # Entered as a context manager, the way websockets >= 17.1 wants it; `_drop` closes.
            ws = connect(self.uri, open_timeout=self.cfg.connect_timeout_s, compression=None,
                         max_size=MAX_REPLY_BYTES, additional_headers=headers,
                         close_timeout=0.5).__enter__()
        except (OSError, TimeoutError, InvalidHandshake, InvalidURI) as exc:
            raise PolicyConnectionError(f"cannot connect to {self.uri}: {type(exc).__name__}: {exc}"
                                        ) from exc
        try:
            md = self._read(ws, self.cfg.connect_timeout_s, "metadata frame")
        except BaseException:
            ws.close()
            raise
        if self.server_metadata and resolve(self.cfg, md) != self._settings:
            ws.close()
            raise ServerMismatchError(f"{self.uri} came back with other metadata: {md}")
        self.server_metadata = md
        return ws

    def _read(self, ws: ClientConnection, timeout: float, what: str) -> dict[str, Any]:
        """One binary frame decoded to a map; every failure typed (the caller drops `ws`)."""
        try:
            raw = ws.recv(timeout=timeout)
        except TimeoutError as exc:
            raise PolicyTimeoutError(f"no {what} from {self.uri} within {timeout} s") from exc
        except ConnectionClosed as exc:
            code = exc.rcvd.code if exc.rcvd is not None else "none"
            reason = exc.rcvd.reason if exc.rcvd is not None else ""
            raise PolicyConnectionError(f"{self.uri} closed the connection before the {what} "
                                        f"(close code {code} {reason!r})") from exc
        if isinstance(raw, str):
            raise PolicyServerError(f"{self.uri} answered with an error instead of the {what}:\n{raw}")
        try:
            msg = unpackb(raw)
        except ValueError as exc:
            raise MalformedReplyError(f"{what} from {self.uri}: {exc}") from exc
        if not isinstance(msg, dict):
            raise MalformedReplyError(f"{what} from {self.uri}: expected a map, got "
                                      f"{type(msg).__name__}")
        return msg

    def _exchange(self, data: bytes) -> tuple[dict[str, Any], float]:
        if self._ws is None:
            self._ws = self._connect()
        ws = self._ws
        timeout = self.cfg.first_reply_timeout_s if self._replies == 0 else self.cfg.reply_timeout_s
        t0 = time.perf_counter()
        try:
            ws.send(data)
            reply = self._read(ws, timeout, "reply")
        except ConnectionClosed as exc:
            self._drop()
            raise PolicyConnectionError(f"{self.uri} closed the connection while sending "
                                        f"({exc})") from exc
        except BaseException:
            self._drop()  # the stream may hold a late reply: never read it as the next one
            raise
        self._replies += 1
        return reply, (time.perf_counter() - t0) * 1e3

    def _drop(self) -> None:
        ws, self._ws = self._ws, None
        if ws is not None:
            ws.close()
