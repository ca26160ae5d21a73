"""Small geometric helpers shared by tasks."""

from __future__ import annotations

import math

import numpy as np


def tilt_deg(xmat: np.ndarray) -> float:
    """Angle between a body's z axis (row-major 3x3 `xmat`) and world z [deg]."""
    return math.degrees(math.acos(float(np.clip(xmat.reshape(3, 3)[2, 2], -1.0, 1.0))))
