"""Robot telemetry over zenoh: a non-blocking publisher, alerts, status, and the loop's `TelemetrySink`.

`RobotTelemetry` is the robot's presence on zenoh (keys in `runtime/telemetry_codec.py`):
a liveliness token `vlaconf/<r>/alive` (a second runtime with the same robot name is
refused at start), the `vlaconf/<r>/status` queryable, the alert lifecycle and the
`ClaimArbiter` the control plane decides claims with. Publishing never blocks the
control loop: the loop thread snapshots and enqueues (a bounded queue; a full queue
drops and counts); one thread encodes and owns every `put`.

`TelemetrySink` is a `StepSink`: after each cycle's command is sent it publishes the
state (q, dq, gripper, commanded target, source), the confidence reading of that step
(through a `TappedConfidence` around the assist hook's source), the supervisor's state
on change and every `heartbeat_steps`, alerts when the supervisor enters and leaves
ALERT, and episode start and end. `publish_us` holds its per-step cost on the loop thread.
"""

from __future__ import annotations

import contextlib
import logging
import queue
import secrets
import threading
import time
from typing import Any, Protocol

import numpy as np
import zenoh

from vlaconf.runtime.episode import EpisodeResult, EpisodeSpec, StepRecord
from vlaconf.runtime.fleet import ClaimArbiter
from vlaconf.runtime.sources import TappedConfidence
from vlaconf.runtime.telemetry_codec import (
    TOPICS,
    AlertMsg,
    ConfidenceMsg,
    EpisodeMsg,
    HolderMsg,
    Keys,
    Msg,
    StateMsg,
    StatusMsg,
    SupervisorMsg,
    WireError,
    encode_state,
)
from vlaconf.supervisor.handoff import Handoff, State
from vlaconf.supervisor.trigger import Trigger

log = logging.getLogger(__name__)
# The state stream may drop under congestion (the next cycle replaces it); the confidence trace
# and events must not (the publishing thread waits for them, never the loop).
_STREAMS = {"state"}


class TelemetryError(RuntimeError):
    """The robot cannot join zenoh as configured (name taken, session closed)."""


Payload = bytes | Msg | StateMsg


def _encode(payload: Payload) -> bytes:
    if isinstance(payload, bytes):
        return payload
    return encode_state(payload) if isinstance(payload, StateMsg) else payload.encode()


class RobotTelemetry:
    """One robot's zenoh presence; every method is safe from any thread and never blocks on zenoh."""

    def __init__(self, session: zenoh.Session, robot: str, *, queue_size: int = 1024,
                 unique_timeout_s: float = 0.5):
        """queue_size: messages buffered for the publishing thread (about 20 s at 15 Hz);
        unique_timeout_s: how long to look for another runtime holding this robot name."""
        self.session, self.keys = session, Keys(robot)
        self.robot = robot
        self.run = secrets.token_hex(4)  # alert ids embed it: none repeats across restarts
        self.arbiter = ClaimArbiter()
        self.dropped = 0  # messages the full queue refused
        self.errors = 0  # puts zenoh refused
        self.episode: int | None = None
        self.step: int | None = None
        self._lock = threading.Lock()
        # One item per call: a cycle's messages travel together (one wake-up of the thread).
        self._queue: queue.Queue[list[tuple[str, Payload]] | None] = queue.Queue(maxsize=queue_size)
        self._pubs: dict[str, Any] = {}
        self._check_unique(unique_timeout_s)
        # Any, as `_pubs`: zenoh's stubs leave `undeclare` untyped on every declared object.
        self._token: Any = session.liveliness().declare_token(self.keys.topic("alive"))
        self._status: Any = session.declare_queryable(self.keys.topic("status"), self._on_status)
        for topic in (*TOPICS, "teleop/holder"):  # declared up front: routes exist before the first put
            self._publisher(topic)
        self._thread = threading.Thread(target=self._drain, name=f"telemetry-{robot}", daemon=True)
        self._thread.start()

    def _check_unique(self, timeout_s: float) -> None:
        key = self.keys.topic("alive")
        replies = self.session.liveliness().get(key, timeout=timeout_s)
        if any(r.ok is not None for r in replies):
            raise TelemetryError(f"robot name {self.robot!r} is already live on this zenoh network "
                                 f"({key}): another runtime would arbitrate its claims")

    # --- publishing -------------------------------------------------------------------

    def publish(self, topic: str, payload: Payload) -> None:
        """Queue `payload` for `vlaconf/<robot>/<topic>`; never blocks (drops and counts when full)."""
        self.publish_many([(topic, payload)])

    def publish_many(self, items: list[tuple[str, Payload]]) -> None:
        """Queue several messages as one item, in order; never blocks. Messages are encoded on
        the publishing thread: pass nothing a caller will change afterwards."""
        try:
            self._queue.put_nowait(items)
        except queue.Full:
            self.dropped += len(items)
            if self.dropped == 1:
                log.warning("telemetry queue full: dropping messages (is the network down?)")

    def watched(self, topic: str) -> bool:
        """Whether any subscriber matches `vlaconf/<robot>/<topic>` now (zenoh's matching status)."""
        return bool(self._publisher(topic).matching_status)

    def _publisher(self, topic: str) -> Any:
        with self._lock:
            return self._pubs.get(topic) or self._declare(topic)

    def _declare(self, topic: str) -> Any:
        stream = topic in _STREAMS
        pub = self.session.declare_publisher(
            self.keys.topic(topic),
            congestion_control=zenoh.CongestionControl.DROP if stream else zenoh.CongestionControl.BLOCK,
            priority=zenoh.Priority.DATA if stream else zenoh.Priority.INTERACTIVE_HIGH,
            express=True)
        self._pubs[topic] = pub
        return pub

    def _drain(self) -> None:
        while (batch := self._queue.get()) is not None:
            for topic, payload in batch:
                try:
                    self._publisher(topic).put(_encode(payload))
                except (zenoh.ZError, WireError) as exc:
                    self.errors += 1
                    if self.errors == 1:
                        log.warning("telemetry put on %s failed: %s", topic, exc)

    def flush(self, timeout_s: float = 2.0) -> bool:
        """Wait until the queue is empty (tests, shutdown); True when it emptied in time."""
        deadline = time.monotonic() + timeout_s
        while not self._queue.empty() and time.monotonic() < deadline:
            time.sleep(0.001)
        return self._queue.empty()

    # --- alerts, holder, status -----------------------------------------------------

    def raise_alert(self, *, step: int, p: float | None, tau: float | None) -> AlertMsg:
        """Open an alert (the arbiter knows it before any station can see it) and publish it."""
        episode = self.episode if self.episode is not None else -1
        alert = AlertMsg(kind="raised", id=f"{self.run}-{episode}-{step}", robot=self.robot,
                         episode=episode, step=step, p=p, tau=tau, reason="low_confidence", wall=time.time())
        self.arbiter.open_alert(alert)
        self.publish("alert", alert)
        return alert

    def clear_alert(self, reason: str, step: int | None = None) -> AlertMsg | None:
        """Close the open alert, once, whoever calls first (a claim, the supervisor, episode end)."""
        alert = self.arbiter.close_alert()
        if alert is None:
            return None
        cleared = alert.model_copy(update={"kind": "cleared", "reason": reason, "wall": time.time(),
                                           "step": alert.step if step is None else step})
        self.publish("alert", cleared)
        return cleared

    def publish_holder(self) -> None:
        holder = self.arbiter.holder
        alert = self.arbiter.holder_alert
        self.publish("teleop/holder", HolderMsg(holder=holder, alert=alert, wall=time.time()))

    def status(self) -> StatusMsg:
        a = self.arbiter
        return StatusMsg(robot=self.robot, run=self.run, state=a.state, alert=a.alert, holder=a.holder,
                         estopped=a.estopped_by is not None, episode=self.episode, step=self.step)

    def _on_status(self, query: zenoh.Query) -> None:
        with query:  # leaving it sends the final reply at once
            query.reply(self.keys.topic("status"), self.status().encode())

    def close(self) -> None:
        """Send what is queued, stop the thread, undeclare (the session is the caller's)."""
        if not self.flush():
            log.warning("telemetry: %d queued messages not sent at close", self._queue.qsize())
            with contextlib.suppress(queue.Empty):  # make room for the stop mark; the rest is lost
                while True:
                    self._queue.get_nowait()
        self._queue.put(None)
        self._thread.join(timeout=2.0)
        self._status.undeclare()
        self._token.undeclare()
        for pub in self._pubs.values():
            pub.undeclare()
        self._pubs.clear()


class SupervisorProbe(Protocol):
    """What telemetry reads of the supervisor (an `AssistHook` is one)."""

    @property
    def handoff(self) -> Handoff: ...

    @property
    def trigger(self) -> Trigger: ...


class TelemetrySink:
    """`StepSink` publishing each cycle; put it after the recorder (it never raises into the loop)."""

    def __init__(self, telemetry: RobotTelemetry, *, supervisor: SupervisorProbe | None = None,
                 confidence: TappedConfidence | None = None, heartbeat_steps: int = 15):
        """heartbeat_steps: supervisor state is re-sent this often even unchanged (15 = 1 s at
        15 Hz), so a station that joins late learns it without asking."""
        if heartbeat_steps < 1:
            raise ValueError(f"heartbeat_steps must be >= 1, got {heartbeat_steps}")
        self.t, self.supervisor, self.confidence = telemetry, supervisor, confidence
        self.heartbeat_steps = heartbeat_steps
        self.publish_us: list[float] = []  # loop-thread cost of each step() [us], this episode
        self._last_state: str | None = None
        self._last_sent = -heartbeat_steps
        self._spec: EpisodeSpec | None = None

    def close(self) -> None:
        """Nothing of its own to close: the `RobotTelemetry` it publishes through has an owner."""

    def start_episode(self, spec: EpisodeSpec) -> None:
        self._spec, self._last_state, self._last_sent = spec, None, -self.heartbeat_steps
        self.publish_us = []
        self.t.episode, self.t.step = spec.index, None
        self.t.publish("episode", EpisodeMsg(kind="start", episode=spec.index, seed=spec.seed, task=spec.task,
                                             instruction=spec.instruction))

    def step(self, record: StepRecord) -> None:
        t0 = time.perf_counter()
        try:
            self._step(record)
        except Exception as exc:  # telemetry must never stop the robot's loop
            self.t.errors += 1
            log.warning("telemetry step %d not published: %s: %s", record.step, type(exc).__name__, exc)
        self.publish_us.append((time.perf_counter() - t0) * 1e6)

    def _step(self, record: StepRecord) -> None:
        obs, cmd, step = record.obs, record.command, record.step
        episode = self._spec.index if self._spec is not None else -1
        self.t.step = step
        # Copies: the publishing thread encodes them later, after the loop has moved on.
        out: list[tuple[str, Payload]] = [("state", StateMsg(
            episode=episode, step=step, source=cmd.source, starved=record.starved, success=record.success,
            t=record.t, wall=time.time(), q=obs.q.copy(), dq=obs.dq.copy(), gripper_width=obs.gripper_width,
            gripper_command=obs.gripper_command, target=None if cmd.q is None else cmd.q.copy(),
            gripper_target=cmd.gripper, cycle_ms=record.cycle_ms))]
        tau = None if self.supervisor is None else float(self.supervisor.trigger.tau)
        p = None if self.confidence is None else self.confidence.reading_at(obs.step)
        if p is not None and self.confidence is not None and np.isfinite(p):
            p = min(max(p, 0.0), 1.0)
            out.append(("confidence", ConfidenceMsg(episode=episode, step=step, t=record.t, p=p, tau=tau,
                                                    source=self.confidence.name)))
        state = None if self.supervisor is None else str(self.supervisor.handoff.state.value)
        if self.supervisor is not None:
            self._alerts(state, obs.step, p, tau)
            self.t.arbiter.state = state
        if state != self._last_state or step - self._last_sent >= self.heartbeat_steps:
            out.append(("supervisor", self._supervisor_msg(episode, step, state, cmd.source, tau)))
        self._last_state = state
        self.t.publish_many(out)

    def _alerts(self, state: str | None, step: int, p: float | None, tau: float | None) -> None:
        prev = self._last_state
        if state == State.ALERT.value and prev != State.ALERT.value:
            self.t.raise_alert(step=step, p=p, tau=tau)
        elif prev == State.ALERT.value and state != State.ALERT.value:
            assert self.supervisor is not None
            hist = self.supervisor.handoff.history
            self.t.clear_alert(hist[-1][1].value if hist else str(state), step)

    def _supervisor_msg(self, episode: int, step: int, state: str | None, source: str,
                        tau: float | None) -> SupervisorMsg:
        handoffs = 0 if self.supervisor is None else sum(
            1 for h in self.supervisor.handoff.history if h[2] is State.ENGAGING)
        a = self.t.arbiter
        self._last_sent = step
        return SupervisorMsg(episode=episode, step=step, state=state, source=source, holder=a.holder,
                             estopped=a.estopped_by is not None, handoffs=handoffs, tau=tau, wall=time.time())

    def end_episode(self, result: EpisodeResult) -> None:
        self.t.clear_alert("episode ended")
        summary: dict[str, object] = {k: result.notes[k] for k in ("safety_counts", "control_plane")
                                      if k in result.notes}
        assist = result.notes.get("assist")
        if isinstance(assist, dict):
            summary.update({k: assist[k] for k in ("handoffs", "teleop_steps", "safe_stopped") if k in assist})
        if self.publish_us:
            us = np.asarray(self.publish_us)
            summary["telemetry"] = {"publish_p50_us": round(float(np.percentile(us, 50)), 1),
                                    "publish_p99_us": round(float(np.percentile(us, 99)), 1),
                                    "dropped": self.t.dropped}
        spec = result.spec
        self.t.publish("episode", EpisodeMsg(
            kind="end", episode=spec.index, seed=spec.seed, task=spec.task, instruction=spec.instruction,
            success=result.success, steps=result.steps, reason=result.reason[:256], summary=summary))
        self._spec = None
