"""Names the drivers and tasks look up in a compiled scene."""

from __future__ import annotations

from dataclasses import dataclass


@dataclass(frozen=True, kw_only=True)
class SceneHandles:
    """Names the drivers and tasks look up in the compiled model."""

    arm_joints: tuple[str, ...]
    arm_actuators: tuple[str, ...]
    gripper_actuator: str
    gripper_tendon: str
    tcp_site: str
    finger_bodies: tuple[str, ...]
    cameras: tuple[str, ...]
