"""The simulated Franka Hand: closure in [0, 1] to a squeezing position servo, speed limited.

The servo's setpoint moves towards the commanded opening at the hand's maximum
finger speed (Franka Hand: 0.1 m/s total, 0.05 m/s per finger), so open/close
takes as long as on hardware. Closure 1 drives the setpoint below zero width, so a
grasped object is squeezed (with at most the hand's continuous force) instead of
merely touched.
"""

from __future__ import annotations

import math

import numpy as np

from vlaconf.drivers.base import GripperState, InvalidCommandError
from vlaconf.sim.scene import GRIPPER_CLOSED_TARGET
from vlaconf.sim.world import SimWorld


class MujocoGripper:
    def __init__(self, world: SimWorld, *, max_width: float, max_speed: float):
        self._world = world
        self._open = max_width / 2  # tendon length = mean finger travel [m]
        self._rate = max_speed / 2  # per finger [m/s]
        self._closure = 0.0
        self._setpoint = self._open
        world.add_pre_step(self._physics_step)
        world.add_reset_hook(self._reset)

    def _reset(self) -> None:
        self._closure = 0.0
        self._setpoint = self._open

    def _goal(self) -> float:
        return self._open + self._closure * (GRIPPER_CLOSED_TARGET - self._open)

    async def state(self) -> GripperState:
        w = self._world
        with w.lock:
            width = 2.0 * float(w.data.ten_length[w.gripper_tendon])
            return GripperState(width=width, command=self._closure, timestamp=w.time)

    async def command(self, closure: float) -> None:
        value = float(closure)
        if not math.isfinite(value):
            raise InvalidCommandError(f"gripper: non-finite closure {closure!r}")
        with self._world.lock:
            # Policies emit continuous closure; anything outside [0, 1] saturates.
            self._closure = float(np.clip(value, 0.0, 1.0))

    def _physics_step(self, model: object, data: object) -> None:
        w = self._world
        step = self._rate * w.dt
        goal = self._goal()
        self._setpoint += float(np.clip(goal - self._setpoint, -step, step))
        w.data.ctrl[w.gripper_act] = self._setpoint
