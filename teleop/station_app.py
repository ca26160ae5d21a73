"""The operator station: keys to claims, releases and e-stops; the leader stream; what changed.

`StationApp` sits on a `StationClient` (runtime/station.py: the wire side) and a
`StationDevice` (a GELLO, or the simulated jog device). Three threads of its own:

- the verb worker sends claim, release and resume one at a time, in key order, each a
  zenoh query of up to `reply_timeout_s`; an e-stop never queues behind them (its own
  thread, sent at once);
- the streamer asks the device for a reading every `device.period_s` while a claim is
  pending or held and sends each new one (so a GELLO streams at its own read rate); a
  stale or faulted device sends nothing and says so once, and the robot, which judges
  staleness on its own clock, ends the handoff (RETURNING, or SAFE_STOP mid-teleop);
- the watcher (`poll_s`, 10 Hz) turns telemetry into event lines (alerts, supervisor
  states, holder, episodes) and ends the hold when the robot gives control back (a
  newer `teleop/holder` naming someone else) or leaves the network (its liveliness
  token goes: a clean exit at once, a crash after zenoh's lease).

The station never decides for the operator: nothing is claimed or released without a
key, except the release on quit (`close`), so a station that exits leaves no claim.
The key map is `station_keys.KEYS`; docs/teleop.md has the pedal note.

The wire modules it uses (`runtime/station.py`, `telemetry_codec.py`, `fleet.py`) import
nothing of the control loop: a station host needs no simulator or policy.
"""

from __future__ import annotations

import logging
import queue
import threading
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
import zenoh

from vlaconf.runtime.station import RobotView, StationClient, StationError
from vlaconf.runtime.telemetry_codec import ControlReply, WireError
from vlaconf.teleop.leader import LeaderError, LeaderReading, LeaderStaleError
from vlaconf.teleop.station_device import StationDevice
from vlaconf.teleop.station_events import EventReporter, RobotPresence
from vlaconf.teleop.station_keys import JOG_ACTIONS, action_of, key_list
from vlaconf.teleop.station_sim_device import SimJogDevice
from vlaconf.teleop.station_view import Counters, StationStatus

log = logging.getLogger(__name__)


@dataclass(frozen=True, kw_only=True)
class AppConfig:
    station: str
    robot: str | None = None  # only this robot (None: every robot heard)
    poll_s: float = 0.1  # [s] watcher period: event lines and hold checks
    settle_s: float = 1.0  # [s] on quit, how long to keep streaming after the release is accepted
    log_lines: int = 200  # event lines kept for the view


class StationApp:
    def __init__(self, client: StationClient, device: StationDevice, config: AppConfig, *,
                 presence: RobotPresence | None = None, out: Callable[[str], None] | None = None):
        """out: called with each event line (line mode prints them); every line is also kept
        for the view's log panel."""
        self.client, self.device, self.config = client, device, config
        self.presence, self.out = presence, out
        self.counters = Counters()
        self.quit_requested = threading.Event()
        self._lock = threading.RLock()
        self._log: deque[str] = deque(maxlen=config.log_lines)
        self._views: dict[str, RobotView] = {}
        self._alive: dict[str, bool] = {}
        self._events = EventReporter(self.emit)
        self._focus: str | None = config.robot
        self._streaming: str | None = None  # claim pending or held: readings go here
        self._holding: str | None = None  # granted
        self._holder_base = float("-inf")  # [robot's Unix s] HolderMsg.wall at the grant
        self._device_note: str | None = None  # the device's newest complaint, for the view
        self._told = False  # that complaint was logged while streaming
        self._last_reading: LeaderReading | None = None
        self._joint = 1
        self._verbs: queue.Queue[Callable[[], None] | None] = queue.Queue()
        self._stop = threading.Event()
        self._threads = [threading.Thread(target=fn, name=f"station-{n}", daemon=True)
                         for n, fn in (("verbs", self._verb_worker), ("stream", self._streamer),
                                       ("watch", self._watcher))]

    def start(self) -> None:
        self.device.start()
        self.client.discover()  # a station that starts mid-alert sees the alert
        self.poll()
        for t in self._threads:
            t.start()
        self.emit(f"station {self.config.station} up, device {self.device.name}"
                  + (" (SIMULATED: no leader arm, no person)" if self.device.simulated else ""))

    # --- event lines ----------------------------------------------------------------

    def emit(self, line: str) -> None:
        with self._lock:
            self._log.append(f"{time.strftime('%H:%M:%S')} {line}")
        if self.out is not None:
            self.out(line)

    # --- keys -----------------------------------------------------------------------

    def key(self, key: str) -> None:
        """One key press (from the terminal, a pedal sending keys, or a line of stdin)."""
        action = action_of(key)
        robot = self._focus
        if action is None:
            self.emit(f"key {key!r} does nothing (keys: {key_list()}, space, tab)")
        elif action == "quit":
            self.quit_requested.set()
        elif action == "next":
            self._next_focus()
        elif action in JOG_ACTIONS:
            self._jog_key(action, key)
        elif action == "status":
            return None  # the CLI prints the view
        elif robot is None:
            self.emit(f"{action}: no robot in view yet")
        elif action == "estop":
            threading.Thread(target=self._estop, args=(robot,), name="station-estop", daemon=True).start()
        elif action == "resume":
            self._verbs.put(lambda: self._resume(robot))
        elif action == "release" or (action == "pedal" and self._streaming is not None):
            self._verbs.put(self._release)
        else:
            self._claim_key(robot, unasked=action == "take")
        return None

    def _claim_key(self, robot: str, *, unasked: bool) -> None:
        view = self._views.get(robot)
        alert = None if view is None or view.alert is None else view.alert.id
        if alert is None and not unasked:
            self.emit(f"claim {robot}: no open alert (C takes control unasked)")
            return
        self._verbs.put(lambda: self._claim(robot, alert))

    def _jog_key(self, action: str, key: str) -> None:
        dev = self.device
        if not isinstance(dev, SimJogDevice):
            self.emit(f"{action}: jog keys drive the simulated device only (this is {dev.name})")
            return
        try:
            if action == "joint":
                self._joint = int(key)
            elif action == "zero":
                dev.zero()
            elif action == "gripper":
                self.emit(f"sim gripper -> {'closed' if dev.toggle_gripper() >= 0.5 else 'open'}")
            else:
                target = dev.jog(self._joint - 1, 1 if action == "jog+" else -1)
                self.emit(f"sim jog joint {self._joint} -> {target:+.2f} rad")
        except LeaderError as exc:
            self.emit(str(exc))

    def _next_focus(self) -> None:
        if self.config.robot is not None:
            return
        names = sorted(self._views.keys() | self._alive.keys())
        if names:
            i = names.index(self._focus) + 1 if self._focus in names else 0
            self._focus = names[i % len(names)]
            self.emit(f"focus {self._focus}")

    # --- verbs (worker thread; e-stop on its own) -------------------------------------

    def _verb_worker(self) -> None:
        while (job := self._verbs.get()) is not None:
            try:
                job()
            except Exception:  # a bug in one verb must not stop the station taking the next
                log.exception("station verb failed")
            finally:
                self._verbs.task_done()
        self._verbs.task_done()

    def idle(self, timeout_s: float = 10.0) -> bool:
        """Wait until every queued verb has its answer (tests, quitting); True when done."""
        deadline = time.monotonic() + timeout_s
        while self._verbs.unfinished_tasks and time.monotonic() < deadline:
            time.sleep(0.005)
        return not self._verbs.unfinished_tasks

    def _ask(self, verb: str, robot: str, call: Callable[[], ControlReply]) -> ControlReply | None:
        try:
            reply = call()
        except (StationError, zenoh.ZError, WireError) as exc:
            self.counters.no_answer += 1
            self.emit(f"{verb} {robot}: {exc}")
            return None
        holder = f" (holder {reply.holder})" if reply.holder else ""
        self.emit(f"{verb} {robot}: {'ok' if reply.ok else 'refused'}: {reply.reason}{holder}")
        return reply

    def _claim(self, robot: str, alert: str | None) -> None:
        if self._streaming is not None:
            self.emit(f"claim {robot}: already streaming to {self._streaming} (release it first)")
            return
        view = self._views.get(robot)
        if view is not None and view.state is not None:
            self.device.track(view.state.q, view.state.gripper_command, view.seen)
        try:
            self.device.hold(True)
        except LeaderError as exc:
            self.emit(f"claim {robot}: not sent: {exc}")
            return
        with self._lock:
            self._streaming = robot  # the stream is live before the grant: the robot engages at once
        reply = self._ask("claim", robot, lambda: self.client.claim(robot, alert))
        with self._lock:
            if reply is not None and reply.ok:
                self.counters.granted += 1
                fresh = self.client.view(robot)
                self._holding = robot
                self._holder_base = float("-inf") if fresh is None or fresh.holder is None \
                    else fresh.holder.wall
                self.emit(f"streaming {self.device.name} to {robot} every {self.device.period_s * 1e3:.0f} ms")
                return
            if reply is not None:
                self.counters.denied += 1
            self._stop_stream()

    def _release(self) -> None:
        robot = self._holding or self._streaming
        if robot is None:
            self.emit("release: this station holds no robot")
            return
        self._ask("release", robot, lambda: self.client.release(robot))
        # The stream goes on until the robot gives control back (RETURNING does not read it).

    def _resume(self, robot: str) -> None:
        self._ask("resume", robot, lambda: self.client.resume(robot))

    def _estop(self, robot: str) -> None:
        self._ask("estop", robot, lambda: self.client.estop(robot, f"key at station {self.config.station}"))

    def _stop_stream(self, why: str | None = None) -> None:
        with self._lock:
            was = self._streaming
            self._streaming = self._holding = None
        if was is None:
            return
        try:
            self.device.hold(False)
        except LeaderError as exc:
            self.emit(f"device: {exc}")
        if why is not None:
            self.emit(f"stopped streaming to {was}: {why}")

    # --- streamer -------------------------------------------------------------------

    def _streamer(self) -> None:
        last_stamp, last_state = None, None
        while not self._stop.is_set():
            t0 = time.monotonic()
            target = self._streaming
            robot = target or self._focus
            view = self.client.view(robot) if robot is not None else None
            if view is not None and view.state is not None and (key := (view.state.episode, view.state.step)) \
                    != last_state:
                last_state = key
                self.device.track(view.state.q, view.state.gripper_command, view.seen)
            reading = self._read_device()
            if target is not None and reading is not None and reading.timestamp != last_stamp:
                last_stamp = reading.timestamp
                self._send(target, reading)
            self._stop.wait(max(0.0, self.device.period_s - (time.monotonic() - t0)))

    def _read_device(self) -> LeaderReading | None:
        try:
            reading = self.device.read()
        except LeaderStaleError as exc:
            self._complain(exc, stale=True)
            return None
        except LeaderError as exc:
            self._complain(exc, stale=False)
            return None
        with self._lock:
            self._last_reading = reading
            self._device_note = None
            if self._told:
                self._told = False
                self.emit("device: readings are fresh again")
        return reading

    def _complain(self, exc: LeaderError, *, stale: bool) -> None:
        streaming = self._streaming is not None
        if streaming:
            if stale:
                self.counters.stale += 1
            else:
                self.counters.faults += 1
        with self._lock:
            self._device_note = str(exc)  # the view shows each tick's message (a stale age grows)
            tell = streaming and not self._told  # once until fresh again, and only when a robot waits
            self._told = self._told or tell
        if tell:
            self.emit(f"device: {exc}; nothing is sent (the robot ends the handoff on a stale leader)")

    def _send(self, robot: str, reading: LeaderReading) -> None:
        try:
            self.client.send_leader(robot, reading.q, reading.gripper)
            self.counters.sent += 1
        except (zenoh.ZError, WireError) as exc:
            self.counters.send_errors += 1
            if self.counters.send_errors == 1:
                self.emit(f"leader reading not sent to {robot}: {exc}")

    # --- watcher --------------------------------------------------------------------

    def _watcher(self) -> None:
        while not self._stop.wait(self.config.poll_s):
            self.poll()

    def poll(self) -> None:
        """Read the client's views, report what changed, end a hold the robot ended."""
        views = self.client.robots()
        alive = self.presence.snapshot() if self.presence is not None else {}
        only = self.config.robot
        if only is not None:
            views = {k: v for k, v in views.items() if k == only}
            alive = {k: v for k, v in alive.items() if k == only}
        with self._lock:
            self._views, self._alive = views, alive
        for robot in sorted(views.keys() | alive.keys()):
            raised = self._events.report(robot, views.get(robot), alive.get(robot))
            if raised and self._streaming is None and self.config.robot is None and self._focus != robot:
                self._focus = robot  # an operator with free hands looks where help is asked
                self.emit(f"focus {robot}")
        self._check_hold(views, alive)
        if self._focus is None and (views or alive):
            self._focus = sorted(views.keys() | alive.keys())[0]

    def _check_hold(self, views: dict[str, RobotView], alive: dict[str, bool]) -> None:
        robot = self._holding
        if robot is None:
            return
        if alive.get(robot) is False:
            self._stop_stream("the robot left the network")
            return
        v = views.get(robot)
        h = None if v is None else v.holder
        if h is not None and h.wall > self._holder_base and h.holder != self.config.station:
            self._stop_stream(f"control is back with {'the robot' if h.holder is None else h.holder}")

    # --- the view's data --------------------------------------------------------------

    def views(self) -> dict[str, RobotView]:
        with self._lock:
            return dict(self._views)

    def status(self) -> StationStatus:
        now = time.monotonic()
        with self._lock:
            views, focus = dict(self._views), self._focus
            alerts = self._events.alert_ages(views, now)
            reading = self._last_reading
            dev = self.device
            fv = views.get(focus or "")
            gap = None
            if reading is not None and fv is not None and fv.state is not None:
                gap = float(np.max(np.abs(reading.q - fv.state.q)))
            return StationStatus(
                station=self.config.station, device=dev.name, simulated=dev.simulated, focus=focus,
                holding=self._holding, streaming=self._streaming, device_note=self._device_note,
                joint=self._joint, gap_rad=gap, counters=Counters(**vars(self.counters)),
                offsets=[round(float(x), 3) for x in dev.offsets()]
                if isinstance(dev, SimJogDevice) and dev.holding else None,
                malformed=self.client.malformed, alive=dict(self._alive), alert_age_s=alerts,
                silent_s={r: now - v.seen for r, v in views.items()}, log=list(self._log))

    # --- shutdown -------------------------------------------------------------------

    def close(self) -> None:
        """Release any claim (streaming on until the robot accepts it, at most `settle_s`
        more), then stop the threads and the device. Safe to call twice."""
        if self._stop.is_set():
            return
        self.idle(timeout_s=3.0)
        robot = self._holding or self._streaming
        if robot is not None:
            reply = self._ask("release", robot, lambda: self.client.release(robot))
            deadline = time.monotonic() + (self.config.settle_s if reply is not None and reply.ok else 0.0)
            while self._holding is not None and time.monotonic() < deadline:
                time.sleep(0.02)  # the watcher sees the robot give control back
        self._stop.set()
        self._verbs.put(None)
        for t in self._threads:
            if t.is_alive():
                t.join(timeout=2.0)  # the verb worker may be inside one reply timeout
        self._stop_stream()
        self.device.close()
        if self.presence is not None:
            self.presence.close()
