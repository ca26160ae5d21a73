"""A teleop station's side of the wire: watch every robot, claim, release, e-stop, resume, stream a leader.

`StationClient` is what an operator station (a terminal view, a GELLO at a desk, the
simulated operator in tests) is built on. It subscribes to the whole fleet
(`vlaconf/*/...`), keeps one `RobotView` per robot (newest state, a confidence trace,
supervisor state, the open alert, the holder), calls `on_alert` for each alert raised,
sends the four verbs as zenoh queries to the robot's arbiter and returns its
`ControlReply`, and publishes leader readings. Malformed telemetry is dropped and
counted (`malformed`). All callbacks run on zenoh's threads; views are copied out
under a lock.
"""

from __future__ import annotations

import logging
import secrets
import threading
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field, replace
from typing import Any

import numpy as np
import zenoh

from vlaconf.runtime.telemetry_codec import (
    AlertMsg,
    ConfidenceMsg,
    ControlReply,
    ControlRequest,
    EpisodeMsg,
    FloatArray,
    HolderMsg,
    Keys,
    LeaderMsg,
    StateMsg,
    StatusMsg,
    SupervisorMsg,
    WireError,
    check_name,
    decode_json,
    decode_state,
    encode_leader,
    fleet_key,
    split_key,
)

log = logging.getLogger(__name__)


class StationError(RuntimeError):
    """A control request got no usable answer (robot down, unreachable, or refused by its ACL)."""


@dataclass
class RobotView:
    """What the station knows of one robot; `seen` [s] is this host's monotonic time."""

    robot: str
    state: StateMsg | None = None
    confidence: deque[ConfidenceMsg] = field(default_factory=lambda: deque(maxlen=600))
    supervisor: SupervisorMsg | None = None
    alert: AlertMsg | None = None  # the open alert (None once cleared)
    holder: HolderMsg | None = None
    episode: EpisodeMsg | None = None
    status: StatusMsg | None = None
    seen: float = 0.0


class StationClient:
    def __init__(self, session: zenoh.Session, station: str, *, trace_len: int = 600,
                 reply_timeout_s: float = 1.0, on_alert: Callable[[AlertMsg], None] | None = None):
        """trace_len: confidence readings kept per robot (40 s at 15 Hz); reply_timeout_s: how
        long a verb waits for the robot's answer."""
        self.session, self.station = session, check_name("station", station)
        self.trace_len, self.reply_timeout_s, self.on_alert = trace_len, reply_timeout_s, on_alert
        self.malformed = 0
        self._lock = threading.Lock()
        self._views: dict[str, RobotView] = {}
        self._seq: dict[str, int] = {}
        self._stream = secrets.randbelow(1 << 16)  # a restart is a new leader stream
        self._pubs: dict[str, Any] = {}
        handlers: dict[str, Callable[[RobotView, bytes], None]] = {
            "state": self._on_state, "confidence": self._on_confidence, "supervisor": self._on_supervisor,
            "alert": self._on_alert, "episode": self._on_episode, "teleop/holder": self._on_holder}
        self._subs = [session.declare_subscriber(fleet_key(name), self._handler(name, fn))
                      for name, fn in handlers.items()]

    # --- the fleet view ---------------------------------------------------------------

    def robots(self) -> dict[str, RobotView]:
        """A snapshot of every robot heard from (copies; safe to read while callbacks run)."""
        with self._lock:
            return {k: replace(v, confidence=deque(v.confidence, maxlen=self.trace_len))
                    for k, v in self._views.items()}

    def view(self, robot: str) -> RobotView | None:
        return self.robots().get(robot)

    def discover(self, timeout_s: float = 1.0) -> list[StatusMsg]:
        """Ask every robot for its status (a station that starts mid-alert learns of it here)."""
        out = []
        for reply in self.session.get(fleet_key("status"), timeout=timeout_s):
            if reply.ok is None:
                continue
            try:
                st = decode_json(StatusMsg, reply.ok.payload.to_bytes())
            except WireError as exc:
                self._bad("status", exc)
                continue
            out.append(st)
            with self._lock:
                v = self._view(st.robot)
                v.status, v.seen = st, time.monotonic()
                v.alert = st.alert if v.alert is None else v.alert
        return out

    def _view(self, robot: str) -> RobotView:
        v = self._views.get(robot)
        if v is None:
            v = self._views[robot] = RobotView(robot, confidence=deque(maxlen=self.trace_len))
        return v

    def _handler(self, name: str, fn: Callable[[RobotView, bytes], None]) -> Callable[[zenoh.Sample], None]:
        def on_sample(sample: zenoh.Sample) -> None:
            try:
                robot = check_name("robot", split_key(str(sample.key_expr))[0])
                with self._lock:
                    view = self._view(robot)
                    fn(view, sample.payload.to_bytes())
                    view.seen = time.monotonic()
            except WireError as exc:
                self._bad(name, exc)
                return
            alert = view.alert
            if name == "alert" and alert is not None and alert.kind == "raised" and self.on_alert is not None:
                self.on_alert(alert)
        return on_sample

    def _bad(self, what: str, exc: Exception) -> None:
        self.malformed += 1
        if self.malformed == 1:
            log.warning("station %s: dropping malformed %s: %s", self.station, what, exc)

    def _on_state(self, v: RobotView, data: bytes) -> None:
        v.state = decode_state(data)

    def _on_confidence(self, v: RobotView, data: bytes) -> None:
        v.confidence.append(decode_json(ConfidenceMsg, data))

    def _on_supervisor(self, v: RobotView, data: bytes) -> None:
        v.supervisor = decode_json(SupervisorMsg, data)

    def _on_alert(self, v: RobotView, data: bytes) -> None:
        a = decode_json(AlertMsg, data)
        if a.kind == "raised":
            v.alert = a
        elif v.alert is not None and v.alert.id == a.id:
            v.alert = None

    def _on_episode(self, v: RobotView, data: bytes) -> None:
        v.episode = decode_json(EpisodeMsg, data)

    def _on_holder(self, v: RobotView, data: bytes) -> None:
        v.holder = decode_json(HolderMsg, data)

    # --- control ----------------------------------------------------------------------

    def claim(self, robot: str, alert: str | None = None) -> ControlReply:
        """Ask for control (of `alert`, or unasked); `reply.ok` says whether this station won."""
        return self._ask(robot, "claim", ControlRequest(alert=alert))

    def release(self, robot: str) -> ControlReply:
        return self._ask(robot, "release", ControlRequest())

    def estop(self, robot: str, note: str = "") -> ControlReply:
        return self._ask(robot, "estop", ControlRequest(note=note[:256]))

    def resume(self, robot: str) -> ControlReply:
        return self._ask(robot, "resume", ControlRequest())

    def _ask(self, robot: str, verb: str, request: ControlRequest) -> ControlReply:
        key = Keys(robot).teleop(self.station, verb)
        replies = list(self.session.get(key, payload=request.encode(), timeout=self.reply_timeout_s))
        for r in replies:
            if r.ok is not None:
                return decode_json(ControlReply, r.ok.payload.to_bytes())
            if r.err is not None and r.replier_id is not None:  # no replier: zenoh's own timeout
                why = r.err.payload.to_bytes().decode(errors="replace")
                raise StationError(f"robot {robot} refused {verb}: {why}")
        raise StationError(f"no answer from robot {robot} to {verb} within {self.reply_timeout_s} s "
                           "(not running, not reachable, or its access control drops this station)")

    def send_leader(self, robot: str, q: FloatArray, gripper: float) -> None:
        """Publish one leader reading for `robot` (q (7,) [rad], gripper closure [0, 1])."""
        pub = self._pubs.get(robot)
        if pub is None:
            pub = self._pubs[robot] = self.session.declare_publisher(
                Keys(robot).teleop(self.station, "leader"), congestion_control=zenoh.CongestionControl.DROP,
                priority=zenoh.Priority.REAL_TIME, express=True)
        seq = self._seq.get(robot, -1) + 1
        self._seq[robot] = seq
        msg = LeaderMsg(stream=self._stream, seq=seq, stamp=time.time(), q=np.asarray(q, dtype=np.float64),
                        gripper=float(gripper))
        pub.put(encode_leader(msg))

    def close(self) -> None:
        for obj in (*self._subs, *self._pubs.values()):
            obj.undeclare()
        self._subs.clear()
        self._pubs.clear()
