"""What ROS 2 telemetry says, shared by the live bridge (`ros_bridge.py`) and the MCAP export.

Nothing here imports ROS: this module fixes the topic names and turns a step's
supervisor state and confidence into `diagnostic_msgs/DiagnosticStatus` content
(level, name, message, key/value pairs), so the live topics and an exported
episode read the same in Foxglove or `rqt_robot_monitor`. docs/ros2.md lists it.

Levels (`diagnostic_msgs/DiagnosticStatus`): OK 0, WARN 1, ERROR 2, STALE 3.
Supervisor: `autonomous` is OK; `alert`, `engaging`, `teleop` and `returning`
are WARN (a human is asked for or in control, or the arm is being handed back);
`safe_stop` is ERROR. Confidence: OK at or above tau (or with no tau), WARN
below tau, STALE when there is no estimate this step.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

from vlaconf.supervisor.handoff import State

OK, WARN, ERROR, STALE = 0, 1, 2, 3
LEVEL_NAMES = {OK: "OK", WARN: "WARN", ERROR: "ERROR", STALE: "STALE"}
SUPERVISOR_LEVEL: dict[State, int] = {
    State.AUTONOMOUS: OK, State.ALERT: WARN, State.ENGAGING: WARN, State.TELEOP: WARN,
    State.RETURNING: WARN, State.SAFE_STOP: ERROR,
}
DIAGNOSTICS_TOPIC = "/diagnostics"  # where diagnostic_aggregator and rqt_robot_monitor listen


def default_namespace(robot: str) -> str:
    """`/vlaconf/<robot>`: the same prefix as the zenoh key space `vlaconf/<robot>/...`."""
    return f"/vlaconf/{robot}"


@dataclass(frozen=True, kw_only=True)
class Topics:
    """Absolute topic names under one namespace (e.g. `/vlaconf/fr3`)."""

    namespace: str
    camera: str | None
    diagnostics: str = DIAGNOSTICS_TOPIC

    @property
    def joint_states(self) -> str:
        return f"{self.namespace}/joint_states"

    @property
    def joint_commands(self) -> str:
        return f"{self.namespace}/joint_commands"

    def image(self, compressed: bool = False) -> str:
        """`<ns>/camera/<camera>/image_raw` (or `.../image_raw/compressed`, image_transport's name)."""
        if self.camera is None:
            raise ValueError("no camera configured, so there is no image topic")
        base = f"{self.namespace}/camera/{self.camera}/image_raw"
        return f"{base}/compressed" if compressed else base


@dataclass(frozen=True, kw_only=True)
class Status:
    """The content of one `diagnostic_msgs/DiagnosticStatus`; values are its KeyValue pairs."""

    level: int
    name: str
    message: str
    hardware_id: str
    values: tuple[tuple[str, str], ...]


@dataclass(frozen=True, kw_only=True)
class StepStatus:
    """What one control step reports: supervisor state (None: no supervisor feed) and confidence."""

    robot: str
    episode: int
    step: int
    t: float  # [s] since the episode's first control step, robot clock
    command_source: str
    starved: bool
    gripper_width: float  # [m]
    gripper_command: float | None  # closure in [0, 1], None when nothing was commanded
    state: str | None
    p_success: float | None
    tau: float | None
    confidence_source: str | None


def supervisor_status(s: StepStatus) -> Status:
    """`<robot>/supervisor`: level from the handoff state, the state as message.

    Keys: state, command_source, starved, episode, step, t_s, gripper_width_m, gripper_command.
    An unknown state name is an error (it would otherwise show as a wrong level).
    """
    state = "autonomous" if s.state is None else s.state
    try:
        level = SUPERVISOR_LEVEL[State(state)]
    except ValueError:
        known = ", ".join(x.value for x in State)
        raise ValueError(f"step {s.step}: unknown supervisor state {state!r} (known: {known})") from None
    grip = "nan" if s.gripper_command is None else f"{s.gripper_command:.4f}"
    values = (("state", state), ("command_source", s.command_source),
              ("starved", str(s.starved).lower()), ("episode", str(s.episode)), ("step", str(s.step)),
              ("t_s", f"{s.t:.4f}"), ("gripper_width_m", f"{s.gripper_width:.5f}"),
              ("gripper_command", grip))
    return Status(level=level, name=f"vlaconf/{s.robot}/supervisor", message=state,
                  hardware_id=s.robot, values=values)


def confidence_status(s: StepStatus) -> Status:
    """`<robot>/confidence`: calibrated p(success | prefix) against the trigger's tau.

    Keys: p_success ("nan" when none), tau ("nan" when none), source, episode, step.
    """
    p = s.p_success
    if p is None or not math.isfinite(p):
        level, message, p_text = STALE, "no estimate", "nan"
    else:
        p_text = f"{p:.4f}"
        below = s.tau is not None and p < s.tau
        level, message = (WARN, f"p_success {p_text} below tau") if below else (OK, f"p_success {p_text}")
    values = (("p_success", p_text), ("tau", "nan" if s.tau is None else f"{s.tau:.4f}"),
              ("source", s.confidence_source or "none"), ("episode", str(s.episode)),
              ("step", str(s.step)))
    return Status(level=level, name=f"vlaconf/{s.robot}/confidence", message=message,
                  hardware_id=s.robot, values=values)


def step_statuses(s: StepStatus) -> tuple[Status, ...]:
    """The statuses of one step's `DiagnosticArray`: supervisor, then confidence."""
    return supervisor_status(s), confidence_status(s)


@dataclass(frozen=True, kw_only=True)
class StatusFeed:
    """Where per-step supervisor state and confidence come from (read on the control thread).

    state_at: step -> handoff state name (`AssistHook.state_at`); confidence_at: step ->
    p_success (`TappedConfidence.reading_at`, runtime/assist.py); tau: the trigger's
    threshold; source: the confidence source's name ("vlaconf", "schedule").
    """

    state_at: Callable[[int], str | None] | None = None
    confidence_at: Callable[[int], float | None] | None = None
    tau: float | None = None
    source: str | None = None
