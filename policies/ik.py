"""Damped least-squares inverse kinematics on a Pinocchio model (scripted experts).

Solves for joint positions that put `frame` at a world pose, starting from a
warm start, with joint limits enforced and a small pull towards a rest posture in
the Jacobian's null space (keeps the elbow from drifting across a long episode).
Positions in m, rotations as 3x3 matrices, joints in rad.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import numpy.typing as npt
import pinocchio as pin

FloatArray = npt.NDArray[np.float64]


class IKError(RuntimeError):
    """No joint solution within tolerance from the warm start."""


class PoseIK:
    def __init__(self, model: Any, frame: str, *, rest: FloatArray, damping: float = 1e-4,
                 max_iters: int = 60, tol_pos: float = 1e-4, tol_rot: float = 1e-3):
        self.model = model
        self.data = model.createData()
        if not model.existFrame(frame):
            raise ValueError(f"Pinocchio model has no frame {frame!r}")
        self.frame_id = model.getFrameId(frame)
        self.rest = np.asarray(rest, dtype=np.float64)
        self.damping = damping
        self.max_iters = max_iters
        self.tol_pos = tol_pos
        self.tol_rot = tol_rot
        # Stay a little inside the limits so a later safety margin never rejects the result.
        margin = 0.02
        self.q_min = model.lowerPositionLimit + margin
        self.q_max = model.upperPositionLimit - margin

    def fk(self, q: FloatArray) -> tuple[FloatArray, FloatArray]:
        pin.framesForwardKinematics(self.model, self.data, q)
        pose = self.data.oMf[self.frame_id]
        return pose.translation.copy(), pose.rotation.copy()

    def _error(self, q: FloatArray, target: Any) -> FloatArray:
        """Pose error at `q` in the world-aligned frame at the TCP: [position; rotation]."""
        pin.framesForwardKinematics(self.model, self.data, q)
        current = self.data.oMf[self.frame_id]
        err: FloatArray = np.concatenate([target.translation - current.translation,
                                          pin.log3(target.rotation @ current.rotation.T)])
        return err

    def _jacobian(self, q: FloatArray) -> tuple[FloatArray, FloatArray]:
        """The TCP Jacobian (world-aligned) and its damped J J^T."""
        jac: FloatArray = pin.computeFrameJacobian(self.model, self.data, q, self.frame_id,
                                                   pin.ReferenceFrame.LOCAL_WORLD_ALIGNED)
        return jac, jac @ jac.T + self.damping * np.eye(6)

    def solve(self, q0: FloatArray, pos: FloatArray, rot: FloatArray) -> FloatArray:
        target = pin.SE3(rot, np.asarray(pos, dtype=np.float64))
        q = np.clip(np.asarray(q0, dtype=np.float64), self.q_min, self.q_max)
        for _ in range(self.max_iters):
            err = self._error(q, target)
            if np.linalg.norm(err[:3]) < self.tol_pos and np.linalg.norm(err[3:]) < self.tol_rot:
                return q
            jac, jjt = self._jacobian(q)
            dq = jac.T @ np.linalg.solve(jjt, err)
            null = np.eye(q.size) - jac.T @ np.linalg.solve(jjt, jac)
            dq += 0.05 * null @ (self.rest - q)
            q = np.clip(q + dq, self.q_min, self.q_max)
        raise IKError(f"IK did not converge to {np.round(pos, 4).tolist()} (residual {err.round(4)})")

    def step(self, q: FloatArray, pos: FloatArray, rot: FloatArray, max_dq: FloatArray) -> FloatArray:
        """One damped least-squares step from `q` towards the pose (world frame, m), scaled
        so that no joint moves more than `max_dq` [rad]: a local move that closes part of
        the position and orientation error and never lands on another IK branch."""
        err = self._error(q, pin.SE3(rot, np.asarray(pos, dtype=np.float64)))
        jac, jjt = self._jacobian(q)
        dq = jac.T @ np.linalg.solve(jjt, err)
        ratio = float(np.max(np.abs(dq) / max_dq))
        if ratio > 1.0:
            dq = dq / ratio
        out: FloatArray = np.clip(q + dq, self.q_min, self.q_max)
        return out
