"""The built-in VLA's TCP action space: joint states <-> TCP poses, with Pinocchio.

Why: the scripted demos move the TCP on straight lines (hand down, yaw about world z),
so in TCP coordinates a chunk is a short line and "descend 4 cm" is the same vector
everywhere on the table; in joint coordinates it is a different 7-vector at every
pose, which a small model must learn as an implicit inverse Jacobian from a few
thousand demo frames (v2: joint deltas, 0-6 % on the cup). The measured TCP pose is
also a proprio input, so heights are read directly instead of through learned FK.

Conventions (world frame, metres, radians):
  base: the joint target in force when step i is observed (`Observation.commanded_q`, as
    the scripted experts start their chunks: `motion.plan_start`), else the measured q;
  state features (20,): q1..q7, gripper width, TCP position (3), TCP rotation as its
    first two columns (6; continuous, unlike Euler angles), and the base TCP position
    minus the measured one (3: how far the arm lags its command, a velocity proxy);
  chunk target row k (7,): p_{i+k} - b_i (3), rotation vector of R_{i+k} B_i^T (3), and
    the gripper closure in [0, 1], where p, R is the TCP pose of row k's joints and
    b, B that of the base.
Why the base and not the measured pose: the arm trails its command by 1-2 cm in motion.
Chunks relative to the measured pose restart behind the command at every chunk switch
(the v3 first run: each new chunk pulled the target back toward the arm, which crawled
and closed its hand short of the cup); relative to the base they continue the command.
Inference maps a predicted chunk back to joint targets with damped least-squares IK
(`PoseIK`), row by row from the base, so each row warm-starts from the last.
"""

from __future__ import annotations

import contextlib
from typing import Any

import numpy as np
import numpy.typing as npt
import pinocchio as pin
from scipy.spatial.transform import Rotation

from .ik import IKError, PoseIK

F64 = npt.NDArray[np.float64]
TCP_STATE_DIM = 20
# Columns of `state_features` holding the measured TCP position [m, base frame].
TCP_POSITION = slice(8, 11)
TCP_ACTION_DIM = 7


class TcpKinematics:
    """FK/IK of one arm's TCP frame. `model`: its Pinocchio model; `rest`: IK rest posture."""

    def __init__(self, model: Any, tcp_frame: str, *, rest: F64):
        self.ik = PoseIK(model, tcp_frame, rest=np.asarray(rest, np.float64))

    def poses(self, q: npt.ArrayLike) -> tuple[F64, F64]:
        """q (N, 7) -> positions (N, 3) [m] and rotations (N, 3, 3) of the TCP."""
        qs = np.asarray(q, np.float64).reshape(-1, 7)
        pos = np.empty((len(qs), 3))
        rot = np.empty((len(qs), 3, 3))
        for i, qi in enumerate(qs):
            pos[i], rot[i] = self.ik.fk(qi)
        return pos, rot

    @staticmethod
    def state_features(state: npt.ArrayLike, pos: F64, rot: F64, base_pos: F64
                       ) -> npt.NDArray[np.float32]:
        """state (N, 8) with its TCP poses and the base TCP positions (N, 3) -> (N, 20)
        features (see the module docstring)."""
        s = np.asarray(state, np.float32).reshape(-1, 8)
        cols = rot[:, :, :2].transpose(0, 2, 1).reshape(-1, 6)
        lag = np.asarray(base_pos).reshape(-1, 3) - pos
        return np.concatenate([s, pos, cols, lag], axis=1).astype(np.float32)

    @staticmethod
    def chunk_targets(pos: F64, rot: F64, chunk_pos: F64, chunk_rot: F64,
                      gripper: npt.ArrayLike) -> npt.NDArray[np.float32]:
        """Base poses (N, 3), (N, 3, 3); chunk row poses (N, H, 3), (N, H, 3, 3); gripper
        (N, H) -> (N, H, 7) targets relative to the base pose."""
        n, h = chunk_pos.shape[:2]
        dp = chunk_pos - pos[:, None, :]
        rel = chunk_rot @ np.swapaxes(rot, -1, -2)[:, None]
        rv = Rotation.from_matrix(rel.reshape(-1, 3, 3)).as_rotvec().reshape(n, h, 3)
        g = np.asarray(gripper, np.float64)[..., None]
        return np.concatenate([dp, rv, g], axis=-1).astype(np.float32)

    def to_joints(self, q: npt.ArrayLike, target: npt.ArrayLike) -> F64:
        """Base joints q (7,) and a chunk target (H, 7) -> (H, 8) joint targets [rad] and
        closure. A row IK cannot reach within tolerance repeats the last reachable row
        (the arm holds there); the caller's safety filter still checks every row."""
        q0 = np.asarray(q, np.float64)
        t = np.asarray(target, np.float64)
        p0, r0 = self.ik.fk(q0)
        out = np.empty((len(t), 8))
        last = q0
        for k, row in enumerate(t):
            pos = p0 + row[:3]
            rot = pin.exp3(row[3:6]) @ r0
            with contextlib.suppress(IKError):  # unreachable: hold at the last reachable row
                last = self.ik.solve(last, pos, rot)
            out[k, :7] = last
            out[k, 7] = row[6]
        return out


def kinematics(robot: str) -> TcpKinematics:
    """The TCP kinematics of a robot config name (the checkpoint's `robot`)."""
    from vlaconf.drivers.description import load_robot

    desc = load_robot(robot)
    return TcpKinematics(desc.build_pinocchio(), desc.tcp_frame, rest=np.asarray(desc.home))


def proprio_features(kin: TcpKinematics | None, state: npt.ArrayLike, base: npt.ArrayLike
                     ) -> npt.NDArray[np.float32]:
    """The model's proprio input: states (N, 8) [rad x7, m] and the targets in force (N, 7)
    -> (N, 8) as recorded (joint_delta, `kin` None) or (N, 20) with the TCP pose and lag."""
    s = np.asarray(state, np.float32).reshape(-1, 8)
    if kin is None:
        return s
    pos, rot = kin.poses(s[:, :7])
    base_pos, _ = kin.poses(base)
    return kin.state_features(s, pos, rot, base_pos)
