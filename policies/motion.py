"""Helpers shared by the scripted experts' motion planning."""

from __future__ import annotations

import numpy as np
import numpy.typing as npt

from vlaconf.policies.base import Observation

FloatArray = npt.NDArray[np.float64]

# A commanded state this far [rad] from the measured one is not trusted as a plan start
# (a collision or a hold left the arm elsewhere): plan from the measured state instead.
MAX_START_GAP = 0.2


def plan_start(obs: Observation, last_plan: tuple[int, FloatArray] | None) -> FloatArray:
    """Joint positions a new chunk should start from (its row 0).

    The loop's last sent target when it has one, else where the policy's own previous
    chunk commands the arm at this step, else the measured state. Starting from the
    commanded (not the lagging measured) state makes consecutive chunks continue each
    other, with the same elbow posture in the 7th joint's null space.
    """
    measured = obs.q
    if obs.commanded_q is not None and np.max(np.abs(obs.commanded_q - measured)) < MAX_START_GAP:
        return np.array(obs.commanded_q, dtype=np.float64)
    if last_plan is not None:
        origin, rows = last_plan
        i = obs.step - origin
        if 0 <= i < len(rows) and np.max(np.abs(rows[i, :7] - measured)) < MAX_START_GAP:
            return np.array(rows[i, :7], dtype=np.float64)
    return np.array(measured, dtype=np.float64)
