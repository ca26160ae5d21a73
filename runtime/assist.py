"""The assisted loop: confidence -> trigger -> handoff state machine -> leader, with Ruckig at every switch.

`AssistHook` is a `LoopHook` placed before `SafetyFilterHook` (which stays last and
sees every command, whatever its source). Each control step it:

1. shows the follower's observation to the leader (a simulated operator reacts to it);
2. reads confidence from a `ConfidenceSource` (runtime/sources.py): the VLAConf `Estimator` on the policy's
   features (`EstimatorConfidence`), or, only for tests and demos of the scripted policy
   (which has no features), `ScheduledConfidence`: an injected low reading in named step
   windows, recorded as source "schedule", never passed off as an estimate;
3. turns it, the help budget, the leader and the timers into one `Event` of the
   supervisor's table and fires it;
4. commands by state: AUTONOMOUS and ALERT pass the policy's command; ENGAGING chases
   the leader with Ruckig (limits capped so no joint moves more than
   `converge_rad_per_step` a step; refused while any joint is more than
   `engage_max_rad` away: the arm holds); TELEOP sends the leader ("teleop") for at
   most K chunks; RETURNING chases the policy's target with Ruckig until within
   `aligned_rad`; SAFE_STOP brakes along Ruckig's velocity interface, then holds.
   Transition commands have source "transition" and leave the gripper where it is.

Transitions start from the last commanded target and its velocity (the command
stream the safety filter judges), not the measured state, which lags the target by
the driver's interpolation: starting there would step the targets backwards.
Every step's supervisor state, command source and confidence go into
`EpisodeResult.notes["assist"]` (see `docs/teleop.md`).
"""

from __future__ import annotations

import dataclasses
import logging

import numpy as np

from vlaconf.drivers.description import JointLimits
from vlaconf.policies.base import Observation, PolicyOutput
from vlaconf.runtime.episode import Command, EpisodeResult, EpisodeSpec, FloatArray
from vlaconf.runtime.sources import ConfidenceSource
from vlaconf.supervisor.config import SupervisorConfig
from vlaconf.supervisor.handoff import Event, Handoff, State
from vlaconf.supervisor.safety import SafetyFilter
from vlaconf.supervisor.transitions import TransitionError, TransitionPlan, TransitionPlanner
from vlaconf.supervisor.trigger import Trigger
from vlaconf.teleop.leader import Leader, LeaderError, LeaderReading

log = logging.getLogger(__name__)
HELPED = (State.ALERT, State.ENGAGING, State.TELEOP)  # a human is asked for or in control


@dataclasses.dataclass
class _Cmd:
    """The last commanded target and its derivatives [rad, rad/s, rad/s^2]."""

    q: FloatArray
    dq: FloatArray
    ddq: FloatArray


class AssistHook:
    """`LoopHook` running the supervisor's handoff with a leader; put it before the safety filter."""

    def __init__(self, config: SupervisorConfig, limits: JointLimits, leader: Leader,
                 source: ConfidenceSource, *, period_s: float, tau: float | None = None,
                 safety: SafetyFilter | None = None):
        self.config, self.leader, self.source, self.dt = config, leader, source, period_s
        self.trigger = Trigger(config.trigger, tau)
        self.safety = safety  # its safe stop becomes the SAFETY_VIOLATION event
        t = config.transitions
        self.stop_planner = TransitionPlanner(limits, t.dynamics_factor)
        # Chases (engage, return) are capped at converge_rad_per_step per control step.
        cap = config.handoff.converge_rad_per_step / period_s / t.dynamics_factor
        self.chase_planner = TransitionPlanner(
            dataclasses.replace(limits, dq_max=np.minimum(limits.dq_max, cap)), t.dynamics_factor)
        self.handoff = Handoff(config.handoff)
        self._estop = False
        self._start_episode()

    def _start_episode(self) -> None:
        self.handoff = Handoff(self.config.handoff)
        self._since = 0.0  # [s] time the current state began
        self._cmd: _Cmd | None = None
        self._stop_plan: TransitionPlan | None = None
        self._stop_t = 0.0
        self._events: list[tuple[int, str, str, str]] = []
        self._log: dict[str, list[object]] = {"step": [], "state": [], "source": [], "p": []}
        self._refused = 0
        self._violated = False
        self._next: _Cmd | None = None  # the state a transition command leaves the arm in
        self._transition_failed = False

    def request_estop(self) -> None:
        """An e-stop from the operator station: SAFE_STOP at the next step."""
        self._estop = True

    # --- LoopHook -------------------------------------------------------------------

    def on_episode_start(self, spec: EpisodeSpec) -> None:
        # A new episode is a reset scene: in sim that is the operator reset of a safe stop.
        self._start_episode()
        self.trigger.start_episode()
        self.source.reset()
        self._estop = False

    def on_chunk(self, output: PolicyOutput, obs: Observation) -> None:
        self.source.on_chunk(output)

    def on_step(self, obs: Observation, proposed: Command) -> Command:
        h, now = self.handoff, obs.timestamp
        self.leader.observe(obs)
        p = self.source.reading(obs)
        self.trigger.count_step(helped=h.state in HELPED)
        reading, leader_error = self._read_leader()
        event = self._event(obs, p, reading, leader_error)
        if event is not None:
            self._fire(event, obs.step, now)
        if reading is None and h.state in (State.ENGAGING, State.TELEOP):
            reading, leader_error = self._read_leader()  # just claimed: the leader's first reading
        after: Event | None
        if leader_error is not None and h.state in (State.ENGAGING, State.TELEOP):
            out, after = Command(q=None, gripper=None, source="hold"), Event.LEADER_STALE
        else:
            out, after = self._command(obs, proposed, reading)
        self._remember(out)
        self._log["step"].append(obs.step)
        self._log["state"].append(h.state.value)
        self._log["source"].append(out.source)
        self._log["p"].append(None if p is None else round(float(p), 4))
        if after is not None:
            self._fire(after, obs.step, now)
        self.leader.notify(h.state.value, obs.step)
        return out

    def on_episode_end(self, result: EpisodeResult) -> None:
        result.notes["assist"] = self.report()
        self.leader.notify(State.AUTONOMOUS.value, result.steps)

    # --- events ---------------------------------------------------------------------

    def _read_leader(self) -> tuple[LeaderReading | None, LeaderError | None]:
        if self.handoff.state not in (State.ENGAGING, State.TELEOP):
            return None, None  # nobody reads the leader outside a handoff
        try:
            return self.leader.read(), None
        except LeaderError as exc:
            return None, exc

    def _event(self, obs: Observation, p: float | None, reading: LeaderReading | None,
               leader_error: LeaderError | None) -> Event | None:
        """The one event this step brings before the command is chosen (None: nothing new)."""
        h, c, now = self.handoff, self.config.handoff, obs.timestamp
        if self._estop:
            self._estop = False
            return Event.ESTOP
        if self._transition_failed:
            self._transition_failed = False
            return Event.SAFETY_VIOLATION
        if self.safety is not None and self.safety.safe_stopped and not self._violated:
            self._violated = True
            return Event.SAFETY_VIOLATION
        s = h.state
        if s is State.AUTONOMOUS:
            if self.leader.claimed:
                return Event.CLAIM
            return Event.LOW_CONFIDENCE if self.trigger.should_alert(p, obs.step) else None
        if s is State.ALERT:
            if self.leader.claimed:
                return Event.CLAIM
            if self.trigger.budget_exhausted:
                return Event.HELP_BUDGET_EXHAUSTED
            if p is not None and p >= self.trigger.tau:
                return Event.CONFIDENT
            return Event.TIMEOUT if now - self._since >= c.alert_timeout_s else None
        if s in (State.ENGAGING, State.TELEOP):
            if leader_error is not None:
                log.warning("leader lost in %s: %s", s.value, leader_error)
                return Event.LEADER_STALE
            if self.leader.released:
                return Event.RELEASE
        if s in (State.ENGAGING, State.RETURNING) and now - self._since >= c.engage_timeout_s:
            return Event.TIMEOUT
        return None

    def _fire(self, event: Event, step: int, now: float) -> None:
        before = self.handoff.state
        after = self.handoff.fire(event)
        if after is not before:
            self._since = now
            self._events.append((step, before.value, event.value, after.value))
            log.info("supervisor %s -(%s)-> %s at step %d", before.value, event.value, after.value, step)
            if after is State.SAFE_STOP:
                self._plan_safe_stop()

    # --- commands -------------------------------------------------------------------

    def _command(self, obs: Observation, proposed: Command,
                 reading: LeaderReading | None) -> tuple[Command, Event | None]:
        """This step's command by state, and the event its outcome brings (aligned, budget used...)."""
        s, c = self.handoff.state, self.config.handoff
        if s in (State.AUTONOMOUS, State.ALERT):
            return proposed, None
        if s is State.SAFE_STOP:
            return self._safe_stop_step(), None
        start = self._start(obs)
        if s is State.ENGAGING:
            assert reading is not None
            target, _ = self.handoff.engage_target(reading.q, start.q)
            if target is None:  # refused: the leader is too far away; hold until it comes closer
                self._refused += 1
                return Command(q=None, gripper=None, source="hold"), None
            cmd, gap = self._chase(start, reading.q)
            return cmd, (Event.ALIGNED if gap <= c.aligned_rad else None)
        if s is State.TELEOP:
            assert reading is not None
            done = self.handoff.teleop_step()
            out = Command(q=reading.q.copy(), gripper=reading.gripper, source="teleop")
            return out, (Event.CHUNK_BUDGET_USED if done else None)
        # RETURNING: to the policy's target (or to rest where we are while the policy holds)
        target = proposed.q if proposed.q is not None else start.q
        cmd, gap = self._chase(start, target)
        return cmd, (Event.RETURNED if gap <= c.aligned_rad else None)

    def _start(self, obs: Observation) -> _Cmd:
        if self._cmd is not None:
            return self._cmd
        return _Cmd(q=np.asarray(obs.q, dtype=np.float64), dq=np.asarray(obs.dq, dtype=np.float64),
                    ddq=np.zeros(7))

    def _chase(self, start: _Cmd, target: FloatArray) -> tuple[Command, float]:
        """One control period of a Ruckig move from the commanded state towards `target`."""
        tgt = np.asarray(target, dtype=np.float64)
        try:
            plan = self.chase_planner.to_target(start.q, start.dq, tgt, kind="chase", ddq=start.ddq)
        except TransitionError as exc:
            log.error("transition refused (%s): holding, safe stop next step", exc)
            self._transition_failed = True
            return Command(q=None, gripper=None, source="hold"), float("inf")
        q, dq, ddq = plan.at(self.dt)
        self._next = _Cmd(q=q.copy(), dq=dq.copy(), ddq=ddq.copy())
        return Command(q=q.copy(), gripper=None, source="transition"), float(np.max(np.abs(tgt - q)))

    def _plan_safe_stop(self) -> None:
        start = self._cmd
        self._stop_plan, self._stop_t = None, 0.0
        if start is None:
            return  # already holding: the driver's hold brings the arm to rest
        try:
            self._stop_plan = self.stop_planner.safe_stop(start.q, start.dq, start.ddq)
        except TransitionError as exc:
            log.error("safe stop cannot be planned (%s): the driver holds", exc)

    def _safe_stop_step(self) -> Command:
        plan = self._stop_plan
        if plan is None or self._stop_t >= plan.duration:
            return Command(q=None, gripper=None, source="hold")
        self._stop_t += self.dt
        q, dq, ddq = plan.at(self._stop_t)
        self._next = _Cmd(q=q.copy(), dq=dq.copy(), ddq=ddq.copy())
        return Command(q=q.copy(), gripper=None, source="transition")

    def _remember(self, out: Command) -> None:
        """Keep the commanded state the next transition starts from (None after a hold)."""
        if out.q is None:
            self._cmd = None
        elif out.source == "transition":
            self._cmd = self._next
        else:  # policy or leader targets: velocity by finite difference, acceleration unknown
            prev = self._cmd
            dq = np.zeros(7) if prev is None else (out.q - prev.q) / self.dt
            self._cmd = _Cmd(q=np.asarray(out.q, dtype=np.float64).copy(), dq=dq, ddq=np.zeros(7))

    # --- reporting ------------------------------------------------------------------

    def report(self) -> dict[str, object]:
        """JSON-able episode summary and per-step arrays (aligned on `step`)."""
        states = self._log["state"]
        return {
            "confidence_source": self.source.name,
            "tau": self.trigger.tau,
            "handoffs": sum(1 for e in self._events if e[3] == State.ENGAGING.value),
            "teleop_steps": states.count(State.TELEOP.value),
            "transition_steps": self._log["source"].count("transition"),
            "engage_refused_steps": self._refused,
            "safe_stopped": self.handoff.state is State.SAFE_STOP,
            "help_steps_session": self.trigger.help_steps,
            "session_steps": self.trigger.session_steps,
            "events": [list(e) for e in self._events],
            **{k: list(v) for k, v in self._log.items()},
        }

    def state_at(self, step: int) -> str | None:
        """The supervisor state of control step `step` this episode (for a recorder column)."""
        steps = self._log["step"]
        for i in range(len(steps) - 1, -1, -1):
            if steps[i] == step:
                return str(self._log["state"][i])
        return None
