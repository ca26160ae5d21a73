"""The TCP action space: FK features, chunk targets and IK back to joints on the FR3 model."""

from __future__ import annotations

import numpy as np
import pytest

from vlaconf.policies.vla_kinematics import TCP_ACTION_DIM, TCP_STATE_DIM, TcpKinematics, kinematics


@pytest.fixture(scope="module")
def kin() -> TcpKinematics:
    return kinematics("fr3")


def _path(kin: TcpKinematics, n: int = 17) -> np.ndarray:
    """Joint targets of a straight 6 cm TCP line with a 0.2 rad yaw turn, hand down."""
    q0 = kin.ik.rest
    p0, r0 = kin.ik.fk(q0)
    out, q = [], q0
    for s in np.linspace(0.0, 1.0, n):
        c, si = np.cos(0.2 * s), np.sin(0.2 * s)
        rz = np.array([[c, -si, 0.0], [si, c, 0.0], [0.0, 0.0, 1.0]])
        q = kin.ik.solve(q, p0 + s * np.array([0.04, -0.03, -0.03]), rz @ r0)
        out.append(q)
    return np.array(out)


def test_state_features_hold_the_tcp_pose(kin: TcpKinematics) -> None:
    q = _path(kin, 3)
    state = np.concatenate([q, np.full((3, 1), 0.05)], axis=1)
    pos, rot = kin.poses(q)
    base = pos + np.array([0.01, -0.02, 0.005])
    f = kin.state_features(state, pos, rot, base)
    assert f.shape == (3, TCP_STATE_DIM) and f.dtype == np.float32
    np.testing.assert_allclose(f[:, 17:20], np.tile([0.01, -0.02, 0.005], (3, 1)), atol=1e-6)
    np.testing.assert_allclose(f[:, :8], state, atol=1e-6)
    np.testing.assert_allclose(f[:, 8:11], pos, atol=1e-6)
    np.testing.assert_allclose(f[:, 11:14], rot[:, :, 0], atol=1e-6)  # first column
    np.testing.assert_allclose(f[:, 14:17], rot[:, :, 1], atol=1e-6)


def test_chunk_targets_go_back_to_the_demo_joints(kin: TcpKinematics) -> None:
    q = _path(kin)
    pos, rot = kin.poses(q)
    grip = np.linspace(0.0, 1.0, 16)
    t = kin.chunk_targets(pos[:1], rot[:1], pos[None, 1:], rot[None, 1:], grip[None])
    assert t.shape == (1, 16, TCP_ACTION_DIM)
    np.testing.assert_allclose(t[0, -1, :3], [0.04, -0.03, -0.03], atol=2e-4)  # IK tolerance
    np.testing.assert_allclose(t[0, -1, 3:6], [0.0, 0.0, 0.2], atol=2e-3)  # yaw about world z
    joints = kin.to_joints(q[0], t[0])
    assert joints.shape == (16, 8)
    np.testing.assert_allclose(joints[:, 7], grip)
    back, _ = kin.poses(joints[:, :7])
    np.testing.assert_allclose(back, pos[1:], atol=2e-4)  # within IK tolerance (0.1 mm)
    assert np.abs(joints[:, :7] - q[1:]).max() < 0.01  # the same branch, not another solution


def test_an_unreachable_row_holds_the_last_reachable_one(kin: TcpKinematics) -> None:
    q = _path(kin, 3)
    target = np.zeros((4, TCP_ACTION_DIM))
    target[1, :3] = [0.01, 0.0, 0.0]
    target[2, :3] = [5.0, 0.0, 0.0]  # 5 m away: outside the workspace
    target[3, :3] = [0.02, 0.0, 0.0]
    joints = kin.to_joints(q[0], target)
    np.testing.assert_array_equal(joints[2, :7], joints[1, :7])
    p, _ = kin.poses(joints[3, :7])
    p0, _ = kin.ik.fk(q[0])
    np.testing.assert_allclose(p[0], p0 + np.array([0.02, 0.0, 0.0]), atol=2e-4)
