"""Task key points: the world positions of the objects a task is about, as one fixed vector.

Recorded with sim demos as `observation.environment_state` (LeRobot's name for
privileged low-dimensional state) so the built-in VLA can learn to localise objects
with an auxiliary loss during training; it never sees them at inference. Up to
`MAX_POINTS` points, (x, y, z) [m] in the world frame, flattened; missing points are
NaN. Order per task:
  cup_on_table: cup centre;
  duck_into_cooker: duck, lid knob, pot;
  fold_towel: the four grid corners 00, 0n, n0, nn.
"""

from __future__ import annotations

from collections.abc import Mapping

import numpy as np
import numpy.typing as npt

MAX_POINTS = 4
# Each task's points by name, in the order they fill the vector (the list above).
POINT_NAMES = {"cup_on_table": ("cup",), "duck_into_cooker": ("duck", "knob", "pot"),
               "fold_towel": ("corner00", "corner0n", "cornern0", "cornernn")}
SIZE = 3 * MAX_POINTS
# Privileged-state keys in the order they fill the vector; each holds (3,) or (k, 3).
_FIELDS = ("cup_pos", "duck_pos", "knob_pos", "pot_pos", "towel_corners")


def environment_state(privileged: Mapping[str, npt.ArrayLike]) -> npt.NDArray[np.float32]:
    """(SIZE,) float32 key points from a task's `privileged()` dict (NaN-padded)."""
    points = [np.asarray(privileged[k], dtype=np.float64).reshape(-1, 3)
              for k in _FIELDS if k in privileged]
    out = np.full((MAX_POINTS, 3), np.nan, dtype=np.float32)
    if points:
        stacked = np.concatenate(points)
        if len(stacked) > MAX_POINTS:
            raise ValueError(f"{len(stacked)} key points from {sorted(privileged)}; "
                             f"at most {MAX_POINTS} fit observation.environment_state")
        out[: len(stacked)] = stacked
    return out.reshape(SIZE)
