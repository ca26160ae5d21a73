"""Diagnostics content shared by the ROS bridge and the MCAP export: levels, keys, errors."""

from __future__ import annotations

import numpy as np
import pytest

from vlaconf.policies.base import Observation
from vlaconf.runtime.ros_status import (
    ERROR,
    OK,
    STALE,
    WARN,
    StepStatus,
    Topics,
    confidence_status,
    supervisor_status,
)
from vlaconf.runtime.sources import ScheduledConfidence, TappedConfidence


def status(**kw: object) -> StepStatus:
    base: dict[str, object] = dict(robot="fr3", episode=2, step=41, t=2.7333, command_source="teleop",
                                   starved=False, gripper_width=0.0312, gripper_command=1.0,
                                   state="teleop", p_success=0.2, tau=0.35, confidence_source="vlaconf")
    base.update(kw)
    return StepStatus(**base)  # type: ignore[arg-type]


@pytest.mark.parametrize(("state", "level"), [("autonomous", OK), ("alert", WARN), ("engaging", WARN),
                                              ("teleop", WARN), ("returning", WARN), ("safe_stop", ERROR),
                                              (None, OK)])
def test_supervisor_levels(state: str | None, level: int) -> None:
    s = supervisor_status(status(state=state))
    assert s.level == level and s.message == (state or "autonomous") and s.name == "vlaconf/fr3/supervisor"


def test_supervisor_values_are_named_and_formatted() -> None:
    values = dict(supervisor_status(status()).values)
    assert values == {"state": "teleop", "command_source": "teleop", "starved": "false", "episode": "2",
                      "step": "41", "t_s": "2.7333", "gripper_width_m": "0.03120", "gripper_command": "1.0000"}
    assert dict(supervisor_status(status(gripper_command=None)).values)["gripper_command"] == "nan"


def test_unknown_supervisor_state_is_an_error_naming_it() -> None:
    with pytest.raises(ValueError, match=r"step 41: unknown supervisor state 'nominal' \(known: autonomous"):
        supervisor_status(status(state="nominal"))


@pytest.mark.parametrize(("p", "tau", "level", "message"), [
    (0.2, 0.35, WARN, "p_success 0.2000 below tau"), (0.35, 0.35, OK, "p_success 0.3500"),
    (0.2, None, OK, "p_success 0.2000"), (None, 0.35, STALE, "no estimate"),
    (float("nan"), 0.35, STALE, "no estimate")])
def test_confidence_levels(p: float | None, tau: float | None, level: int, message: str) -> None:
    s = confidence_status(status(p_success=p, tau=tau))
    assert (s.level, s.message, s.name) == (level, message, "vlaconf/fr3/confidence")
    values = dict(s.values)
    assert values["tau"] == ("nan" if tau is None else f"{tau:.4f}") and values["source"] == "vlaconf"


def test_topic_names() -> None:
    t = Topics(namespace="/vlaconf/fr3", camera="scene")
    assert (t.joint_states, t.joint_commands, t.diagnostics) == (
        "/vlaconf/fr3/joint_states", "/vlaconf/fr3/joint_commands", "/diagnostics")
    assert t.image() == "/vlaconf/fr3/camera/scene/image_raw"
    assert t.image(compressed=True) == "/vlaconf/fr3/camera/scene/image_raw/compressed"
    with pytest.raises(ValueError, match="no camera"):
        Topics(namespace="/x", camera=None).image()


def test_tapped_confidence_keeps_only_the_current_step() -> None:
    tapped = TappedConfidence(ScheduledConfidence([(3, 4)], p_low=0.1))
    assert tapped.name == "schedule"

    def obs(step: int) -> Observation:
        return Observation(q=np.zeros(7), dq=np.zeros(7), gripper_width=0.0, gripper_command=0.0,
                           instruction="", step=step, timestamp=step / 15)

    assert tapped.reading(obs(3)) == 0.1 and tapped.reading_at(3) == 0.1 and tapped.reading_at(2) is None
    assert tapped.reading(obs(5)) is None and tapped.reading_at(5) is None and tapped.reading_at(3) is None
    tapped.reset()
    assert tapped.reading_at(5) is None
