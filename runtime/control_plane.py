"""The robot's control plane over zenoh: claim, release, e-stop and resume from teleop stations.

Three layers decide whether a station's message can matter (docs/telemetry.md):
1. transport: the robot's session listens on loopback only by default, and its ACL
   (`fleet.robot_acl`) admits control keys (`vlaconf/<r>/teleop/*/*`) only over `lo`, or
   from TLS certificates it names; in a fleet the router's ACL binds each station's
   certificate to its own `teleop/<station>/...` keys. What zenoh denies never arrives.
2. application: the station name (from the key) must be in `ControlPlaneConfig.stations`
   when that list is given; the payload must decode (`ControlRequest`, `LEADER_V1`).
   Anything else is dropped, counted in `counts()`, answered with an error naming why,
   and changes nothing.
3. arbitration: `ClaimArbiter` gives control to one station at a time; only the holder's
   leader readings ever reach the supervisor (`RemoteLeader`), and the supervisor's own
   checks (engage distance, the safety filter) still apply to them.

E-stop is accepted from any admitted station; while latched, `ControlPlaneHook` turns
every command into a hold (from the next control step) and tells the assist hook, so the
handoff table records SAFE_STOP. This is a software stop next to, never instead of, the
robot's hardware stop. Resume clears the latch; `wait_resumed` holds the next episode.
"""

from __future__ import annotations

import asyncio
import logging
import threading
import time
from collections import Counter
from collections.abc import Callable
from dataclasses import dataclass
from typing import Annotated, Any

import zenoh
from pydantic import Field

from vlaconf.configs.loader import StrictModel
from vlaconf.policies.base import Observation, PolicyOutput
from vlaconf.runtime.episode import Command, EpisodeResult, EpisodeSpec
from vlaconf.runtime.fleet import Decision, Name
from vlaconf.runtime.telemetry import RobotTelemetry
from vlaconf.runtime.telemetry_codec import (
    VERBS,
    ControlReply,
    ControlRequest,
    LeaderMsg,
    WireError,
    decode_json,
    decode_leader,
    parse_teleop_key,
)
from vlaconf.teleop.leader import LeaderError, LeaderReading, LeaderStaleError

log = logging.getLogger(__name__)
HOLD = Command(q=None, gripper=None, source="hold")


class ControlPlaneConfig(StrictModel):
    # Station names allowed to send control messages. None: any station the transport admits
    # (loopback only by default; the certificates the ACL names with TLS).
    stations: tuple[Name, ...] | None = None
    # A leader reading older than this is stale [s]: the supervisor's leader_stale_s (GELLO's 0.5 s).
    leader_stale_s: Annotated[float, Field(gt=0, le=5.0)] = 0.5
    # Stations whose newest leader reading is kept: bounds memory when many stations stream.
    max_stations: Annotated[int, Field(ge=1, le=1024)] = 32


class EStopLatched(RuntimeError):
    """An episode cannot start while a station's e-stop is latched (resume it first)."""


@dataclass(frozen=True)
class _Leader:
    msg: LeaderMsg
    arrival: float  # [s] time.monotonic() on the robot when it arrived


class ControlPlane:
    """Robot side: queryables for the four verbs, the leader subscriber, counters."""

    def __init__(self, telemetry: RobotTelemetry, config: ControlPlaneConfig | None = None):
        self.t, self.config = telemetry, config or ControlPlaneConfig()
        self.arbiter = telemetry.arbiter
        self.accept_claims = False  # a RemoteLeader turns it on: without a handoff, a claim means nothing
        self._lock = threading.Lock()
        self._counts: Counter[str] = Counter()
        self._leaders: dict[str, _Leader] = {}
        self._estop_listeners: list[Callable[[str], None]] = []
        self._warned: set[str] = set()
        s, k = telemetry.session, telemetry.keys
        self._decl: list[Any] = [s.declare_queryable(k.any_station(v), self._on_query) for v in VERBS]
        self._decl.append(s.declare_subscriber(k.any_station("leader"), self._on_leader))

    # --- bookkeeping ------------------------------------------------------------------

    def counts(self) -> dict[str, int]:
        """Accepted, denied, malformed and unauthorised messages by kind, since start."""
        with self._lock:
            return dict(self._counts)

    def _count(self, what: str) -> None:
        with self._lock:
            self._counts[what] += 1

    def _warn_once(self, tag: str, msg: str, *args: object) -> None:
        if tag not in self._warned and len(self._warned) < 256:
            self._warned.add(tag)
            log.warning(msg, *args)

    def on_estop(self, listener: Callable[[str], None]) -> None:
        """Call `listener(station)` (from a zenoh thread) when an e-stop is accepted."""
        self._estop_listeners.append(listener)

    def _allowed(self, station: str) -> bool:
        return self.config.stations is None or station in self.config.stations

    # --- control verbs --------------------------------------------------------------

    def _on_query(self, query: zenoh.Query) -> None:
        with query:  # leaving it sends the final reply at once (the station stops waiting)
            self._answer(query)

    def _answer(self, query: zenoh.Query) -> None:
        key = str(query.key_expr)
        try:
            robot, station, verb = parse_teleop_key(key)
            if robot != self.t.robot or verb not in VERBS:
                raise WireError(f"key {key!r} is not a control verb of robot {self.t.robot}")
            payload = b"{}" if query.payload is None else query.payload.to_bytes()
            request = decode_json(ControlRequest, payload or b"{}")
        except WireError as exc:
            self._count("malformed")
            self._warn_once(f"malformed:{key}", "control message dropped: %s", exc)
            query.reply_err(f"malformed: {exc}".encode())
            return
        if not self._allowed(station):
            self._count("unauthorised")
            self._warn_once(f"station:{station}", "control message from unconfigured station %r dropped",
                            station)
            query.reply_err(f"station {station!r} is not configured on robot {self.t.robot}".encode())
            return
        d = self._decide(verb, station, request)
        self._count(f"{verb}.{'accepted' if d.ok else 'denied'}")
        log.info("%s from %s: %s (%s)", verb, station, "ok" if d.ok else "denied", d.reason)
        reply = ControlReply.model_validate({"verb": verb, "ok": d.ok, "reason": d.reason[:256],
                                             "holder": d.holder, "alert": d.alert, "state": self.arbiter.state})
        query.reply(query.key_expr, reply.encode())

    def _decide(self, verb: str, station: str, request: ControlRequest) -> Decision:
        a = self.arbiter
        if verb == "claim":
            if not self.accept_claims:
                return Decision(False, "no teleop handoff runs on this robot", None, None)
            d = a.claim(station, request.alert)
            if d.ok and d.reason == "granted":
                if request.alert is not None:
                    self.t.clear_alert(f"claimed by {station}")
                self.t.publish_holder()
            return d
        if verb == "release":
            return a.release(station)
        if verb == "estop":
            d = a.estop(station)
            log.warning("E-STOP from station %s%s", station, f": {request.note}" if request.note else "")
            for listener in self._estop_listeners:
                listener(station)
            return d
        return a.resume(station)

    # --- leader stream --------------------------------------------------------------

    def _on_leader(self, sample: zenoh.Sample) -> None:
        key = str(sample.key_expr)
        try:
            _, station, _ = parse_teleop_key(key)
            msg = decode_leader(sample.payload.to_bytes())
        except WireError as exc:
            self._count("leader.malformed")
            self._warn_once(f"leader:{key}", "leader reading dropped: %s", exc)
            return
        if not self._allowed(station):
            self._count("leader.unauthorised")
            self._warn_once(f"leader-station:{station}", "leader stream of unconfigured station %r dropped",
                            station)
            return
        now = time.monotonic()
        with self._lock:
            prev = self._leaders.get(station)
            if prev is not None and msg.stream == prev.msg.stream and msg.seq <= prev.msg.seq:
                self._counts["leader.out_of_order"] += 1
                return
            if prev is None and len(self._leaders) >= self.config.max_stations:
                self._counts["leader.too_many_stations"] += 1
                return
            self._leaders[station] = _Leader(msg, now)
            self._counts["leader.received"] += 1

    def leader(self, station: str) -> _Leader | None:
        with self._lock:
            return self._leaders.get(station)

    # --- the supervisor's side --------------------------------------------------------

    def notify(self, state: str, step: int) -> None:
        """The supervisor's state this step. Back in AUTONOMOUS or in SAFE_STOP: control
        returns from the holder (an old claim never takes the next alert by itself)."""
        a = self.arbiter
        prev, a.state = a.state, state
        if state != prev and state in ("autonomous", "safe_stop") and a.holder is not None:
            was = a.end_control()
            log.info("control back from %s at step %d (%s)", was, step, state)
            self.t.publish_holder()

    async def wait_resumed(self, poll_s: float = 0.1) -> None:
        """Return once no e-stop is latched (call before each episode)."""
        while self.arbiter.estopped_by is not None:
            await asyncio.sleep(poll_s)

    def close(self) -> None:
        for obj in self._decl:
            obj.undeclare()
        self._decl.clear()


class RemoteLeader:
    """`Leader` over the control plane: the holding station's leader arm (teleop/leader.py)."""

    name = "remote"

    def __init__(self, control: ControlPlane):
        self.control = control
        control.accept_claims = True

    def read(self) -> LeaderReading:
        holder = self.control.arbiter.holder
        if holder is None:
            raise LeaderError("no station holds the robot")
        got = self.control.leader(holder)
        if got is None:
            raise LeaderError(f"station {holder!r} holds the robot but has sent no leader reading")
        age, limit = time.monotonic() - got.arrival, self.control.config.leader_stale_s
        if age > limit:
            raise LeaderStaleError(f"{self.name}:{holder}", age, limit)
        return LeaderReading(q=got.msg.q.copy(), gripper=got.msg.gripper, timestamp=got.arrival)

    @property
    def claimed(self) -> bool:
        """The holder's claim, once its leader stream is live: the supervisor engages only with a
        fresh reading to follow (a grant whose stream never starts lets the alert time out)."""
        a = self.control.arbiter
        holder = a.holder
        if holder is None or a.released:
            return False
        got = self.control.leader(holder)
        return got is not None and time.monotonic() - got.arrival <= self.control.config.leader_stale_s

    @property
    def released(self) -> bool:
        return self.control.arbiter.released

    def notify(self, state: str, step: int) -> None:
        self.control.notify(state, step)

    def observe(self, obs: Observation) -> None:
        return None  # the operator looks at the robot (and at the state topic)

    def close(self) -> None:
        return None  # the control plane's owner closes it


class ControlPlaneHook:
    """`LoopHook` after `AssistHook`, before the safety filter: holds while an e-stop is latched.

    `request_estop`: the assist hook's, so its table goes to SAFE_STOP (and brakes with Ruckig)
    while this hook's holds make sure nothing moves whatever the source.
    """

    def __init__(self, control: ControlPlane, request_estop: Callable[[], None] | None = None):
        self.control, self.request_estop = control, request_estop
        self._forwarded = False
        self.held_steps = 0

    def on_episode_start(self, spec: EpisodeSpec) -> None:
        by = self.control.arbiter.estopped_by
        if by is not None:
            raise EStopLatched(f"e-stop from station {by} is latched: resume it before episode {spec.index}")
        self.held_steps = 0

    def on_chunk(self, output: PolicyOutput, obs: Observation) -> None:
        return None

    def on_step(self, obs: Observation, proposed: Command) -> Command:
        if self.control.arbiter.estopped_by is None:
            self._forwarded = False
            return proposed
        if not self._forwarded and self.request_estop is not None:
            self.request_estop()
        self._forwarded = True
        self.held_steps += 1
        return HOLD

    def on_episode_end(self, result: EpisodeResult) -> None:
        result.notes["control_plane"] = {"counts": self.control.counts(), "estop_held_steps": self.held_steps}
