"""The telemetry and control-plane wire format, version 1: zenoh keys and payload codecs.

Key space (`<r>` a robot name, `<s>` a station name; both one key chunk of
`[A-Za-z0-9][A-Za-z0-9_.-]*`, at most 64 characters, so no wildcard can hide in them):

| key | from | payload |
|---|---|---|
| `vlaconf/<r>/state` | robot, every control step | binary `STATE_V1` |
| `vlaconf/<r>/confidence` | robot, each step with a reading | JSON `ConfidenceMsg` |
| `vlaconf/<r>/supervisor` | robot, on change and every second | JSON `SupervisorMsg` |
| `vlaconf/<r>/alert` | robot, raised and cleared | JSON `AlertMsg` |
| `vlaconf/<r>/episode` | robot, start and end | JSON `EpisodeMsg` |
| `vlaconf/<r>/status` | robot queryable | JSON `StatusMsg` (discovery, late joiners) |
| `vlaconf/<r>/alive` | robot liveliness token | (none) |
| `vlaconf/<r>/teleop/holder` | robot, on change | JSON `HolderMsg` |
| `vlaconf/<r>/teleop/<s>/leader` | station put, at the leader's rate | binary `LEADER_V1` |
| `vlaconf/<r>/teleop/<s>/<verb>` | station get, robot queryable | JSON `ControlRequest` -> `ControlReply` |

`<verb>` is one of `claim`, `release`, `estop`, `resume`.

The station name sits in the key, not the payload, so zenoh's access control can
bind it to the station's TLS certificate (`runtime/fleet.py`). Small, irregular
messages are JSON (readable with any zenoh tool, no schema compiler); the two
per-cycle arrays are fixed little-endian layouts: exact float64, NaN allowed (JSON
has none), about a third of the bytes of JSON, decodable with `struct` or numpy in
any language, and no extra dependency. The first byte of a binary payload and `"v"`
of a JSON one is the version; a decoder refuses any version it does not know.
"""

from __future__ import annotations

import json
import re
import struct
from dataclasses import dataclass
from typing import Annotated, Any, Literal, TypeVar

import numpy as np
import numpy.typing as npt
from pydantic import BaseModel, ConfigDict, Field, ValidationError

FloatArray = npt.NDArray[np.float64]
WIRE_VERSION = 1
PREFIX = "vlaconf"
VERBS = ("claim", "release", "estop", "resume")
TOPICS = ("state", "confidence", "supervisor", "alert", "episode")
MAX_JSON_BYTES = 8192  # control messages are tiny; a larger one is malformed, not parsed
_NAME = re.compile(r"[A-Za-z0-9][A-Za-z0-9_.-]{0,63}")


class WireError(ValueError):
    """A payload or key that does not follow this format; the message names what is wrong."""


def check_name(kind: str, name: str) -> str:
    """A robot or station name usable as one key chunk (no `/`, `*`, `$`, `?`, `#`)."""
    if not isinstance(name, str) or _NAME.fullmatch(name) is None:
        raise WireError(f"{kind} name {name!r}: use 1-64 of A-Z a-z 0-9 _ . - (starting alphanumeric)")
    return name


@dataclass(frozen=True)
class Keys:
    """Every key of one robot."""

    robot: str

    def __post_init__(self) -> None:
        check_name("robot", self.robot)

    def topic(self, name: str) -> str:
        return f"{PREFIX}/{self.robot}/{name}"

    @property
    def holder(self) -> str:
        return self.topic("teleop/holder")

    def teleop(self, station: str, verb: str) -> str:
        return self.topic(f"teleop/{check_name('station', station)}/{verb}")

    def any_station(self, verb: str) -> str:
        """The robot's subscription/queryable for `verb` from every station."""
        return self.topic(f"teleop/*/{verb}")


def fleet_key(name: str) -> str:
    """A station's subscription to `name` (`state`, `alert`, `teleop/holder`...) of every robot."""
    return f"{PREFIX}/*/{name}"


def split_key(key: str) -> list[str]:
    """`vlaconf/<r>/...` -> its chunks after the prefix; `WireError` for a foreign key."""
    parts = str(key).split("/")
    if len(parts) < 3 or parts[0] != PREFIX:
        raise WireError(f"key {key!r} is not under {PREFIX}/<robot>/")
    return parts[1:]


def parse_teleop_key(key: str) -> tuple[str, str, str]:
    """`vlaconf/<r>/teleop/<s>/<verb>` -> (robot, station, verb)."""
    parts = split_key(key)
    if len(parts) != 4 or parts[1] != "teleop":
        raise WireError(f"key {key!r} is not vlaconf/<robot>/teleop/<station>/<verb>")
    return check_name("robot", parts[0]), check_name("station", parts[2]), parts[3]


# --- binary layouts -------------------------------------------------------------------

SOURCES = ("hold", "policy", "teleop", "transition")  # codes 0..3; 255: another source
# version u8, source u8, flags u8, pad u8, episode u32, step u32, then float64:
# t [s since the episode's first step, robot clock], wall [Unix s when sent], q (7) [rad],
# dq (7) [rad/s], gripper width [m], gripper command [0, 1], target q (7) [rad] (NaN: hold),
# gripper target [0, 1] (NaN: none), cycle_ms [ms of loop work this cycle].
STATE_V1 = struct.Struct("<BBBBII2d7d7d2d7d2d")
FLAG_STARVED, FLAG_SUCCESS = 1, 2
# version u8, pad u8, stream u16 (random per station start: a restarted station's seq counts
# from 0 again), seq u32 (increasing within a stream), float64: stamp [Unix s at the station],
# q (7) [rad], gripper closure [0, 1] (1 = closed).
LEADER_V1 = struct.Struct("<BBHI8dd")


@dataclass(frozen=True, kw_only=True)
class StateMsg:
    """One control step of one robot (`STATE_V1`)."""

    episode: int
    step: int
    source: str
    starved: bool
    success: bool
    t: float
    wall: float
    q: FloatArray
    dq: FloatArray
    gripper_width: float
    gripper_command: float
    target: FloatArray | None
    gripper_target: float | None
    cycle_ms: float


def _vec7(name: str, x: Any) -> FloatArray:
    a = np.asarray(x, dtype=np.float64).reshape(-1)
    if a.shape != (7,):
        raise WireError(f"{name} must have 7 joints, got shape {np.shape(x)}")
    return a


def encode_state(m: StateMsg) -> bytes:
    flags = (FLAG_STARVED if m.starved else 0) | (FLAG_SUCCESS if m.success else 0)
    code = SOURCES.index(m.source) if m.source in SOURCES else 255
    target = np.full(7, np.nan) if m.target is None else _vec7("target", m.target)
    grip = np.nan if m.gripper_target is None else m.gripper_target
    return STATE_V1.pack(WIRE_VERSION, code, flags, 0, m.episode, m.step, m.t, m.wall,
                         *_vec7("q", m.q), *_vec7("dq", m.dq), m.gripper_width, m.gripper_command,
                         *target, grip, m.cycle_ms)


def _check_binary(what: str, layout: struct.Struct, payload: bytes) -> tuple[Any, ...]:
    if len(payload) != layout.size:
        raise WireError(f"{what} payload is {len(payload)} bytes; layout v{WIRE_VERSION} is {layout.size}")
    if payload[0] != WIRE_VERSION:
        raise WireError(f"{what} payload version {payload[0]} is not {WIRE_VERSION}")
    return layout.unpack(payload)


def decode_state(payload: bytes) -> StateMsg:
    f = _check_binary("state", STATE_V1, payload)
    target = np.array(f[24:31])
    grip = f[31]
    return StateMsg(episode=f[4], step=f[5], source=SOURCES[f[1]] if f[1] < len(SOURCES) else "other",
                    starved=bool(f[2] & FLAG_STARVED), success=bool(f[2] & FLAG_SUCCESS), t=f[6],
                    wall=f[7], q=np.array(f[8:15]), dq=np.array(f[15:22]), gripper_width=f[22],
                    gripper_command=f[23], target=None if np.all(np.isnan(target)) else target,
                    gripper_target=None if np.isnan(grip) else grip, cycle_ms=f[32])


@dataclass(frozen=True, kw_only=True)
class LeaderMsg:
    """One leader-arm reading from a station (`LEADER_V1`); validated finite on decode."""

    stream: int
    seq: int
    stamp: float
    q: FloatArray
    gripper: float


def encode_leader(m: LeaderMsg) -> bytes:
    return LEADER_V1.pack(WIRE_VERSION, 0, m.stream, m.seq, m.stamp, *_vec7("q", m.q), m.gripper)


def decode_leader(payload: bytes) -> LeaderMsg:
    f = _check_binary("leader", LEADER_V1, payload)
    q = np.array(f[5:12])
    if not (np.all(np.isfinite(q)) and np.isfinite(f[4]) and np.isfinite(f[12])):
        raise WireError(f"leader reading seq {f[3]} has a non-finite value")
    if not 0.0 <= f[12] <= 1.0:
        raise WireError(f"leader gripper closure {f[12]} outside [0, 1]")
    return LeaderMsg(stream=f[2], seq=f[3], stamp=f[4], q=q, gripper=f[12])


# --- JSON messages --------------------------------------------------------------------


class Msg(BaseModel):
    """A JSON message: frozen, unknown keys refused, `v` first."""

    model_config = ConfigDict(frozen=True, extra="forbid")
    v: Literal[1] = 1  # WIRE_VERSION

    def encode(self) -> bytes:
        return self.model_dump_json().encode()


Name = Annotated[str, Field(pattern=_NAME.pattern)]
Text = Annotated[str, Field(max_length=256)]
AlertId = Annotated[str, Field(min_length=1, max_length=128)]
Probability = Annotated[float, Field(ge=0.0, le=1.0)]


class ConfidenceMsg(Msg):
    episode: int
    step: int
    t: float  # [s] since the episode's first step (robot clock)
    p: Probability  # calibrated p(success | prefix)
    tau: float | None  # the trigger threshold, when a supervisor runs
    source: Text  # "vlaconf", "schedule" (injected, not an estimate), ...


class SupervisorMsg(Msg):
    episode: int
    step: int
    state: Text | None  # the handoff state; None when no supervisor handoff runs
    source: Text  # the command source this step
    holder: Name | None  # the station in control, if any
    estopped: bool
    handoffs: int
    tau: float | None
    wall: float  # [Unix s] when sent


class AlertMsg(Msg):
    kind: Literal["raised", "cleared"]
    id: AlertId
    robot: Name
    episode: int
    step: int
    p: Probability | None
    tau: float | None
    reason: Text  # raised: "low_confidence"; cleared: "claimed by <s>", "timeout", "confident", ...
    wall: float


class EpisodeMsg(Msg):
    kind: Literal["start", "end"]
    episode: int
    seed: int
    task: Text
    instruction: Annotated[str, Field(max_length=2048)]
    success: bool | None = None  # end only; None: unlabelled
    steps: int | None = None
    reason: Text | None = None
    summary: dict[str, Any] = Field(default_factory=dict)  # handoffs, safety counts, control counters


class HolderMsg(Msg):
    holder: Name | None
    alert: AlertId | None
    wall: float


class ControlRequest(Msg):
    alert: AlertId | None = None  # claim: the alert taken (None: take control unasked)
    note: Text = ""  # e-stop: why, for the log


class ControlReply(Msg):
    verb: Literal["claim", "release", "estop", "resume"]
    ok: bool
    reason: Text
    holder: Name | None
    alert: AlertId | None
    state: Text | None


class StatusMsg(Msg):
    robot: Name
    run: Text  # this runtime's start id: alert ids never repeat across restarts
    state: Text | None
    alert: AlertMsg | None  # the open alert
    holder: Name | None
    estopped: bool
    episode: int | None
    step: int | None


M = TypeVar("M", bound=Msg)


def decode_json(model: type[M], payload: bytes) -> M:
    """Parse and validate one JSON message; `WireError` naming the first bad field."""
    if len(payload) > MAX_JSON_BYTES:
        raise WireError(f"{model.__name__} payload of {len(payload)} bytes exceeds {MAX_JSON_BYTES}")
    try:
        data = json.loads(payload)
    except (UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise WireError(f"{model.__name__} payload is not JSON: {exc}") from None
    if not isinstance(data, dict):
        raise WireError(f"{model.__name__} payload is a JSON {type(data).__name__}, not an object")
    try:
        return model.model_validate(data)
    except ValidationError as exc:
        e = exc.errors()[0]
        where = ".".join(str(p) for p in e["loc"]) or "(root)"
        what = "unknown key" if e["type"] == "extra_forbidden" else e["msg"]
        raise WireError(f"{model.__name__}.{where}: {what}") from None
