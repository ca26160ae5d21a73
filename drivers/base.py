"""Device protocols: `Arm`, `Gripper`, `Camera`.

Sim (MuJoCo) and real (franky, pyrealsense2) drivers implement the same async
interface and are chosen by config. Units: joints in rad, rad/s; gripper width in
m; timestamps in s on the driver's clock (simulation time in sim, host monotonic
time on hardware).
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from typing import Protocol, runtime_checkable

import numpy as np
import numpy.typing as npt

from vlaconf.drivers.description import JointLimits
from vlaconf.sim.l515_model import Intrinsics

__all__ = ["Arm", "ArmState", "Camera", "DriverError", "Frame", "Gripper", "GripperState",
           "Intrinsics", "InvalidCommandError", "StaleFrameError"]

FloatArray = npt.NDArray[np.float64]


class DriverError(RuntimeError):
    """A device failed; the message says which and why."""


class InvalidCommandError(ValueError):
    """A command the driver refuses to send (NaN, inf, wrong shape, outside limits).

    Nothing moves on such a command; the arm keeps its previous target.
    """


class StaleFrameError(DriverError):
    """The newest camera frame is older than the caller accepts."""

    def __init__(self, camera: str, age_s: float, max_age_s: float):
        self.camera = camera
        self.age_s = age_s
        self.max_age_s = max_age_s
        super().__init__(
            f"camera {camera!r}: newest frame is {age_s * 1e3:.1f} ms old (limit {max_age_s * 1e3:.1f} ms)"
        )



def fresh(frame: Frame | None, camera: str, max_age: float) -> Frame:
    """`frame` if it was captured at most `max_age` [s] ago on `time.monotonic()` (the
    loop's clock); otherwise `StaleFrameError` (infinitely old when there is none yet)."""
    if frame is None:
        raise StaleFrameError(camera, float("inf"), max_age)
    age = time.monotonic() - frame.timestamp
    if age > max_age:
        raise StaleFrameError(camera, age, max_age)
    return frame

@dataclass(frozen=True, kw_only=True)
class ArmState:
    """Measured joint state. q, dq: (7,) [rad, rad/s]; timestamp [s]."""

    q: FloatArray
    dq: FloatArray
    timestamp: float


@dataclass(frozen=True, kw_only=True)
class GripperState:
    """width: finger opening [m]; command: last commanded closure in [0, 1] (1 = closed)."""

    width: float
    command: float
    timestamp: float


@dataclass(frozen=True, kw_only=True)
class Frame:
    """One camera frame.

    rgb: (H, W, 3) uint8. depth: (H, W) uint16 Z16 counts or None; metres = counts *
    depth_scale. timestamp: capture time [s]; index: capture counter (gaps = drops).
    """

    camera: str
    rgb: npt.NDArray[np.uint8]
    depth: npt.NDArray[np.uint16] | None
    depth_scale: float
    timestamp: float
    index: int
    intrinsics: Intrinsics | None = None  # of the colour stream (depth is aligned to it)


@runtime_checkable
class Arm(Protocol):
    """A 7-DoF arm taking absolute joint targets at the control rate.

    The driver interpolates between targets at its own high rate within `limits`
    (scaled by the dynamics factor), refuses invalid targets with
    `InvalidCommandError`, and holds (decelerates to rest) when no target arrives
    within its watchdog timeout.
    """

    @property
    def limits(self) -> JointLimits: ...

    async def state(self) -> ArmState: ...

    async def command(self, q_target: FloatArray) -> None: ...

    async def hold(self) -> None: ...

    @property
    def watchdog_trips(self) -> int: ...


@runtime_checkable
class Gripper(Protocol):
    """A parallel gripper commanded by closure in [0, 1] (0 = open, 1 = closed and squeezing)."""

    async def state(self) -> GripperState: ...

    async def command(self, closure: float) -> None: ...


@runtime_checkable
class Camera(Protocol):
    """A camera delivering frames on its own cadence; `latest` never blocks for a new one."""

    @property
    def name(self) -> str: ...

    async def latest(self, max_age: float) -> Frame: ...

    def start(self) -> None: ...

    def stop(self) -> None: ...
