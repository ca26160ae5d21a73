"""What the station tells the operator changed: event lines from successive robot views, and presence.

`EventReporter.report` compares a robot's newest `RobotView` (runtime/station.py) with
what it last reported and emits one line per change, in a fixed, greppable form that
line mode prints and the view's event panel shows:

    robot fr3 online | robot fr3 gone
    alert fr3 raised <id> step 30 p 0.00 tau 0.50 | alert fr3 closed <id>
    state fr3 autonomous -> alert step 30
    holder fr3 desk-1 | holder fr3 nobody
    episode fr3 0 start task cup_on_table seed 0
    episode fr3 0 end success True steps 171 handoffs 1 teleop_steps 32 reason success

It also notes when each alert was first seen, on this host's monotonic clock, so an
alert's age needs no agreement between robot and station clocks.
`RobotPresence` follows the robots' liveliness tokens (`vlaconf/<r>/alive`): a robot
that exits cleanly is gone at once, one that crashes after zenoh's lease.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import zenoh

from vlaconf.runtime.station import RobotView
from vlaconf.runtime.telemetry_codec import WireError, split_key


@dataclass
class _Seen:
    """The last values reported for one robot."""

    state: str | None = None
    alert: str | None = None
    holder: str | None = None
    episode: tuple[int, str] | None = None
    alive: bool | None = None


class EventReporter:
    def __init__(self, emit: Callable[[str], None]):
        self.emit = emit
        self._seen: dict[str, _Seen] = {}
        self._alert_since: dict[str, tuple[str, float]] = {}  # robot -> (alert id, first seen)

    def report(self, robot: str, v: RobotView | None, alive: bool | None) -> bool:
        """Emit what changed for `robot`; True when a new alert was raised on it."""
        seen = self._seen.setdefault(robot, _Seen())
        if alive is not None and alive != seen.alive:
            self.emit(f"robot {robot} {'online' if alive else 'gone'}")
            seen.alive = alive
        if v is None:
            return False
        raised = self._alert(robot, v, seen)
        sup, status = v.supervisor, v.status
        state = sup.state if sup is not None else (status.state if status is not None else None)
        if state is not None and state != seen.state:
            self.emit(f"state {robot} {seen.state or '-'} -> {state} step {sup.step if sup else '?'}")
            seen.state = state
        if v.holder is not None and v.holder.holder != seen.holder:
            self.emit(f"holder {robot} {v.holder.holder or 'nobody'}")
            seen.holder = v.holder.holder
        if v.episode is not None and (v.episode.episode, v.episode.kind) != seen.episode:
            seen.episode = (v.episode.episode, v.episode.kind)
            self.emit(episode_line(robot, v))
        return raised

    def _alert(self, robot: str, v: RobotView, seen: _Seen) -> bool:
        a = v.alert
        if (a.id if a is not None else None) == seen.alert:
            return False
        if a is None:
            self.emit(f"alert {robot} closed {seen.alert}")
            seen.alert = None
            return False
        self._alert_since[robot] = (a.id, time.monotonic())
        self.emit(f"alert {robot} raised {a.id} step {a.step} p {_num(a.p)} tau {_num(a.tau)}")
        seen.alert = a.id
        return True

    def alert_ages(self, views: dict[str, RobotView], now: float) -> dict[str, float]:
        """[s] how long each robot's open alert has been open, by this station's clock."""
        out = {}
        for robot, (aid, since) in self._alert_since.items():
            a = views[robot].alert if robot in views else None
            if a is not None and a.id == aid:
                out[robot] = now - since
        return out


def episode_line(robot: str, v: RobotView) -> str:
    e = v.episode
    assert e is not None
    if e.kind == "start":
        return f"episode {robot} {e.episode} start task {e.task} seed {e.seed}"
    s = e.summary
    return (f"episode {robot} {e.episode} end success {e.success} steps {e.steps} "
            f"handoffs {s.get('handoffs', '-')} teleop_steps {s.get('teleop_steps', '-')} reason {e.reason}")


def _num(x: float | None) -> str:
    return "-" if x is None else f"{x:.2f}"


class RobotPresence:
    """Which robots are on the network now, from their liveliness tokens."""

    def __init__(self, session: zenoh.Session):
        self._lock = threading.Lock()
        self._alive: dict[str, bool] = {}
        self._sub: Any = session.liveliness().declare_subscriber("vlaconf/*/alive", self._on, history=True)

    def _on(self, sample: zenoh.Sample) -> None:
        try:
            robot = split_key(str(sample.key_expr))[0]
        except WireError:
            return
        with self._lock:
            self._alive[robot] = sample.kind == zenoh.SampleKind.PUT

    def snapshot(self) -> dict[str, bool]:
        with self._lock:
            return dict(self._alive)

    def close(self) -> None:
        self._sub.undeclare()
