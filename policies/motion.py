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


# Tracking gap [rad] (largest joint, commanded minus measured) up to which a plan runs at
# full speed, and at which it has slowed to SLOW_FLOOR of it. franky-sim's servo lags up to
# about 0.09 rad on a fast move; an arm slower than the plan assumes (a simulator running
# below real time, a heavy payload) falls further behind every chunk, and past
# MAX_START_GAP the plan restarts from a measured posture off its path.
FULL_SPEED_GAP = 0.10
SLOW_GAP = 0.17
SLOW_FLOOR = 0.2


def speed_scale(obs: Observation) -> float:
    """Factor in [SLOW_FLOOR, 1] for a new chunk's speed: 1 while the arm keeps up with the
    commanded state, falling linearly as the gap grows from FULL_SPEED_GAP to SLOW_GAP."""
    if obs.commanded_q is None:
        return 1.0
    gap = float(np.max(np.abs(obs.commanded_q - obs.q)))
    frac = (gap - FULL_SPEED_GAP) / (SLOW_GAP - FULL_SPEED_GAP)
    return float(np.clip(1.0 - frac * (1.0 - SLOW_FLOOR), SLOW_FLOOR, 1.0))


# The governor's band [rad]: a chunk's gap above GOVERNOR_HIGH cuts the remembered speed,
# one below GOVERNOR_LOW lets it recover. speed_scale alone is memoryless: an arm that
# delivers 40 % of the plan's speed (a HIL simulator at 0.4x real time) settles where the gap
# buys a 0.4 scale, about 0.15 rad, and a servo that far behind cuts across the Cartesian
# line in joint space (the hand dipped 5 cm below a reach and the expert turned to "clear").
# Remembering the cut holds the gap inside the band at any delivered speed.
GOVERNOR_HIGH = 0.09
GOVERNOR_LOW = 0.05
GOVERNOR_CUT = 0.7  # per chunk above the band
GOVERNOR_RECOVER = 1.15  # per chunk below it


class SpeedGovernor:
    """Chunk speed factor in [SLOW_FLOOR, 1] with memory: cut by GOVERNOR_CUT for every chunk
    whose start finds the arm more than GOVERNOR_HIGH [rad] behind its commanded state,
    raised by GOVERNOR_RECOVER for every chunk under GOVERNOR_LOW, and never above the
    memoryless `speed_scale` of the same observation. One per policy; `reset` per episode."""

    def __init__(self) -> None:
        self.scale = 1.0

    def reset(self) -> None:
        self.scale = 1.0

    def update(self, obs: Observation) -> float:
        """The factor for the chunk planned from `obs` (call once per chunk)."""
        if obs.commanded_q is None:
            return self.scale
        gap = float(np.max(np.abs(obs.commanded_q - obs.q)))
        if gap > GOVERNOR_HIGH:
            self.scale = max(SLOW_FLOOR, self.scale * GOVERNOR_CUT)
        elif gap < GOVERNOR_LOW:
            self.scale = min(1.0, self.scale * GOVERNOR_RECOVER)
        return min(self.scale, speed_scale(obs))

