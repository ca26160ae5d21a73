"""What the sim needs to know about a robot, as plain data.

`sim/` imports no other folder of the project, so the robot description of
`drivers/description.py` is handed in as an `ArmAsset` (the driver side builds
it with `RobotDescription.sim_asset()`).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
import numpy.typing as npt


@dataclass(frozen=True, kw_only=True)
class ArmAsset:
    """Model files and joint data of one arm with a parallel gripper.

    model: an MJCF file, or a URDF that MuJoCo compiles itself.
    mesh_dir: where the model's meshes live (MuJoCo resolves mesh files there).
    joints: MuJoCo names of the 7 arm joints, in the project's joint order.
    q_min, q_max: joint ranges [rad] that overwrite the model's own.
    hand_body: MuJoCo body of the hand; the TCP site is placed `tcp_offset` [m] along its z.
    home: the pose the arm is reset to before an episode's randomisation [rad].
    dq_max: (7,) joint speed limits times the dynamics factor [rad/s].
    """

    name: str
    model: Path
    mesh_dir: Path | None
    joints: tuple[str, ...]
    q_min: npt.NDArray[np.float64]
    q_max: npt.NDArray[np.float64]
    hand_body: str
    tcp_offset: float
    home: npt.NDArray[np.float64]
    # Joint speeds the arm driver will deliver [rad/s]: the limits times the dynamics factor.
    # Scripted experts keep their chunks inside them, so what they plan is what happens.
    dq_max: npt.NDArray[np.float64]
    ddq_max: npt.NDArray[np.float64]  # [rad/s^2] likewise
    gripper_max_width: float
    gripper_max_force: float
