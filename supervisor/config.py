"""The supervisor's config: safety rules, transitions, handoff and trigger, validated on load.

`load_supervisor_config()` reads `configs/supervisor/default.yaml` (or a user's file)
through `vlaconf.configs.loader`, so an unknown key, a wrong type, an out-of-range
value or a response a rule cannot have is refused once, at load, naming the key.
Units: rad, rad/s, m, s; positions in the world frame of the task (origin at the
robot base on the table top, z up).
"""

from __future__ import annotations

from pathlib import Path
from typing import Annotated, Literal

from pydantic import Field, model_validator

from vlaconf.configs.loader import StrictModel, builtin_path, load_model

Response = Literal["clamp", "reject_and_hold", "safe_stop"]
Vec3 = Annotated[list[float], Field(min_length=3, max_length=3)]
Fraction = Annotated[float, Field(gt=0, le=1.0)]

# Rules whose violation has a nearest admissible target (a box projection); the
# geometric and NaN rules have none, so they may only hold or stop.
CLAMPABLE = frozenset({"position", "jump", "velocity", "acceleration", "gripper"})


class Rule(StrictModel):
    """What to do when the rule's predicate fails."""

    response: Response


class RulesConfig(StrictModel):
    """predicate -> response, one entry per safety predicate (see docs/supervisor.md)."""

    non_finite: Rule = Rule(response="safe_stop")  # NaN/inf or wrong shape in q
    position: Rule = Rule(response="clamp")  # q outside [q_min + margin, q_max - margin]
    jump: Rule = Rule(response="clamp")  # |q - q_prev| > jump_max_rad on any joint
    velocity: Rule = Rule(response="clamp")  # |dq| implied by the step > dq_max * factor
    acceleration: Rule = Rule(response="clamp")  # |ddq| implied by the step > ddq_max * factor
    gripper: Rule = Rule(response="clamp")  # closure outside [0, 1] or not finite
    self_collision: Rule = Rule(response="reject_and_hold")  # along the swept path
    workspace: Rule = Rule(response="reject_and_hold")  # a link corner outside the box
    table: Rule = Rule(response="reject_and_hold")  # a link corner below table_z + margin
    manipulability: Rule = Rule(response="reject_and_hold")  # sqrt(det(J J^T)) < floor

    @model_validator(mode="after")
    def _clamp_only_where_defined(self) -> RulesConfig:
        for name, rule in self:
            if rule.response == "clamp" and name not in CLAMPABLE:
                raise ValueError(f"rule {name!r} cannot clamp (allowed: reject_and_hold, safe_stop)")
        return self


class WorkspaceConfig(StrictModel):
    """Axis-aligned box every moving link must stay inside, and the table plane [m, world frame]."""

    box_min: Vec3
    box_max: Vec3
    table_z: float = 0.0
    table_margin: Annotated[float, Field(ge=0, le=0.2)] = 0.01
    # Links that may touch the table: the fingertips press into cloth and slide under flat
    # objects. Their hulls may reach `contact_depth` [m] below the table plane (the hull is
    # a little larger than the finger); every other link keeps `table_margin` above it.
    contact_links: dict[str, list[str]] = {}  # robot name -> link names
    contact_depth: Annotated[float, Field(ge=0, le=0.03)] = 0.006

    @model_validator(mode="after")
    def _ordered(self) -> WorkspaceConfig:
        for i, (lo, hi) in enumerate(zip(self.box_min, self.box_max, strict=True)):
            if not lo < hi:
                raise ValueError(f"box_min[{i}]={lo} must be below box_max[{i}]={hi}")
        return self


class SafetyConfig(StrictModel):
    position_margin_rad: Annotated[float, Field(ge=0, le=0.3)] = 0.02
    # Fraction of the robot's dq_max / ddq_max the step-implied velocity and acceleration may use.
    dynamics_factor: Fraction = 1.0
    jump_max_rad: Annotated[float, Field(gt=0, le=1.0)] = 0.15
    # Configurations checked between the previous and the new target (the last one is the target).
    swept_points: Annotated[int, Field(ge=1, le=50)] = 5
    manipulability_min: Annotated[float, Field(ge=0)] = 0.01
    workspace: WorkspaceConfig
    # robot name -> disabled collision pairs: "srdf" (the robot's SRDF) or a file under
    # configs/supervisor/ made by `python -m vlaconf.supervisor.gen_disabled_pairs`.
    disabled_pairs: dict[str, str] = {"panda": "srdf", "fr3": "collision/fr3.yaml"}
    rules: RulesConfig = RulesConfig()


class TransitionConfig(StrictModel):
    """Ruckig transitions use the robot's limits scaled by this factor (franky's relative dynamics)."""

    dynamics_factor: Fraction = 0.3
    rate_hz: Annotated[float, Field(gt=0, le=10_000)] = 1000.0


class HandoffConfig(StrictModel):
    teleop_chunks: Annotated[int, Field(ge=1, le=100)] = 4  # K, the paper's setting
    chunk_steps: Annotated[int, Field(ge=1, le=200)] = 8  # control steps per teleop chunk
    engage_max_rad: Annotated[float, Field(gt=0, le=3.0)] = 0.8
    converge_rad_per_step: Annotated[float, Field(gt=0, le=0.5)] = 0.05
    aligned_rad: Annotated[float, Field(gt=0, le=0.5)] = 0.02
    leader_stale_s: Annotated[float, Field(gt=0, le=5.0)] = 0.5
    alert_timeout_s: Annotated[float, Field(gt=0)] = 10.0  # no claim: safe stop
    engage_timeout_s: Annotated[float, Field(gt=0)] = 10.0  # not aligned: safe stop


class TriggerConfig(StrictModel):
    """Trigger when calibrated p_t < tau; tau is set from calibration rollouts (trigger.py)."""

    tau: Annotated[float, Field(ge=0, le=1.0)] = 0.5
    max_handoffs_per_episode: Annotated[int, Field(ge=0)] = 2
    cooldown_steps: Annotated[int, Field(ge=0)] = 30
    session_help_budget: Fraction = 0.2  # fraction of control steps a human may be asked for
    # The budget's denominator never falls below this many steps, so a fresh session can be
    # helped at all: without it the first alert (8 steps of 38) was over budget and closed
    # within 0.5 s. 450 = one 30 s episode at 15 Hz, i.e. 90 help steps (6 s) at 0.2.
    budget_min_steps: Annotated[int, Field(ge=1)] = 450
    min_step: Annotated[int, Field(ge=1)] = 1  # ignore readings before this step


class SupervisorConfig(StrictModel):
    safety: SafetyConfig
    transitions: TransitionConfig = TransitionConfig()
    handoff: HandoffConfig = HandoffConfig()
    trigger: TriggerConfig = TriggerConfig()


def default_config_path() -> Path:
    return builtin_path("supervisor", "default")


def load_supervisor_config(path: str | Path | None = None) -> SupervisorConfig:
    """The shipped default, or the YAML file at `path`; a bad file is a `ConfigError`."""
    return load_model(SupervisorConfig, Path(path) if path is not None else default_config_path())
