"""Robot descriptions: files resolve, limits match the FCI table and the URDF, and the
Pinocchio and MuJoCo models of each robot agree on joints and forward kinematics."""

from __future__ import annotations

import copy
from pathlib import Path
from typing import Any

import mujoco
import numpy as np
import pinocchio as pin
import pytest
import yaml

from vlaconf.configs.loader import ConfigError
from vlaconf.drivers.description import RobotDescription, load_robot
from vlaconf.sim.task_config import load_task
from vlaconf.sim.world import SimWorld

# The FCI limits table (/work/shared/reference/FACTS.md), typed in independently of the configs.
FCI_Q_MAX = {
    "fr3": [2.9007, 1.8361, 2.9007, -0.1169, 2.8763, 4.6216, 3.0508],
    "panda": [2.8973, 1.7628, 2.8973, -0.0698, 2.8973, 3.7525, 2.8973],
}
FCI_Q_MIN = {
    "fr3": [-2.9007, -1.8361, -2.9007, -3.0770, -2.8763, 0.4398, -3.0508],
    "panda": [-2.8973, -1.7628, -2.8973, -3.0718, -2.8973, -0.0175, -2.8973],
}
FCI_DDQ_MAX = {"fr3": [10.0] * 7, "panda": [15, 7.5, 10, 12.5, 15, 20, 20]}
FCI_JERK_MAX = {"fr3": [5000.0] * 7, "panda": [7500, 3750, 5000, 6250, 7500, 10000, 10000]}
# FR3: the rectangular safe velocity set; Panda: the (constant) velocity limits.
FCI_DQ_MAX = {"fr3": [2, 1, 1.5, 1.25, 3, 1.5, 3], "panda": [2.175] * 4 + [2.61] * 3}
FCI_TAU_MAX = [87.0] * 4 + [12.0] * 3

N_CONFIGS = 50
FK_TOL = 1e-6
FR3_YAML = Path(__file__).resolve().parents[2] / "configs" / "robots" / "fr3.yaml"


@pytest.fixture(scope="module")
def fr3() -> RobotDescription:
    return load_robot("fr3")


@pytest.fixture(scope="module")
def panda() -> RobotDescription:
    return load_robot("panda")


@pytest.fixture(scope="module")
def fr3_world(fr3: RobotDescription) -> SimWorld:
    return SimWorld(fr3.sim_asset(), load_task("cup_on_table"))


def random_configs(robot: RobotDescription, n: int = N_CONFIGS, seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    return rng.uniform(robot.limits.q_min, robot.limits.q_max, size=(n, 7))


def assert_pose_close(name: str, q: np.ndarray, pos_a: np.ndarray, rot_a: np.ndarray,
                      pos_b: np.ndarray, rot_b: np.ndarray) -> None:
    err_p = np.max(np.abs(pos_a - pos_b))
    err_r = np.max(np.abs(rot_a - rot_b))
    assert err_p < FK_TOL and err_r < FK_TOL, (
        f"{name} at q={np.round(q, 4).tolist()}: position error {err_p:.2e}, rotation {err_r:.2e}"
    )


# --- files and limits -------------------------------------------------------------


@pytest.mark.parametrize("name", ["fr3", "panda"])
def test_load_robot_resolves_existing_files(name: str) -> None:
    robot = load_robot(name)
    assert robot.name == name
    assert robot.urdf.is_file() and robot.urdf.suffix == ".urdf"
    assert robot.package_dir.is_dir()
    assert robot.config_path.is_file()
    for optional in (robot.mjcf, robot.srdf):
        assert optional is None or optional.is_file()
    assert robot.mesh_dir is None or robot.mesh_dir.is_dir()
    if name == "fr3":
        assert robot.mjcf is not None and robot.mesh_dir is not None
    else:
        assert robot.srdf is not None and robot.srdf.suffix == ".srdf"
    assert len(robot.joints) == 7 and len(set(robot.joints)) == 7


@pytest.mark.parametrize("name", ["fr3", "panda"])
def test_limits_equal_fci_table(name: str) -> None:
    lim = load_robot(name).limits
    np.testing.assert_array_equal(lim.q_min, FCI_Q_MIN[name])
    np.testing.assert_array_equal(lim.q_max, FCI_Q_MAX[name])
    np.testing.assert_array_equal(lim.dq_max, FCI_DQ_MAX[name])
    np.testing.assert_array_equal(lim.ddq_max, FCI_DDQ_MAX[name])
    np.testing.assert_array_equal(lim.jerk_max, FCI_JERK_MAX[name])
    np.testing.assert_array_equal(lim.tau_max, FCI_TAU_MAX)


@pytest.mark.parametrize("name", ["fr3", "panda"])
def test_limits_equal_urdf_position_limits(name: str) -> None:
    robot = load_robot(name)
    model = robot.build_pinocchio()
    assert model.nq == 7
    assert tuple(model.names[i] for i in range(1, model.njoints)) == robot.joints
    np.testing.assert_allclose(model.lowerPositionLimit, robot.limits.q_min, rtol=0, atol=1e-12)
    np.testing.assert_allclose(model.upperPositionLimit, robot.limits.q_max, rtol=0, atol=1e-12)
    assert model.existFrame(robot.tcp_frame)


def test_scaled_limits_scale_dynamics_only(fr3: RobotDescription) -> None:
    s = fr3.limits.scaled(0.25)
    np.testing.assert_array_equal(s.q_min, fr3.limits.q_min)
    np.testing.assert_array_equal(s.q_max, fr3.limits.q_max)
    np.testing.assert_allclose(s.dq_max, 0.25 * fr3.limits.dq_max)
    np.testing.assert_allclose(s.ddq_max, 0.25 * fr3.limits.ddq_max)
    np.testing.assert_allclose(s.jerk_max, 0.25 * fr3.limits.jerk_max)
    np.testing.assert_array_equal(s.tau_max, fr3.limits.tau_max)


# --- model agreement: FR3 (the scene's MuJoCo model) --------------------------------


def test_fr3_mujoco_joint_order_and_ranges(fr3: RobotDescription, fr3_world: SimWorld) -> None:
    m = fr3_world.model
    pm = fr3.build_pinocchio()
    assert fr3.mjcf_joints == fr3.joints
    # The arm joints are MuJoCo's first seven hinges, in the project's order.
    hinges = [m.joint(j).name for j in range(m.njnt) if m.jnt_type[j] == mujoco.mjtJoint.mjJNT_HINGE]
    assert tuple(hinges[:7]) == fr3.joints
    ids = [m.joint(name).id for name in fr3.mjcf_joints]
    assert list(fr3_world.arm_qpos) == [m.jnt_qposadr[i] for i in ids]
    assert list(fr3_world.arm_qpos) == sorted(fr3_world.arm_qpos)
    ranges = m.jnt_range[ids]
    np.testing.assert_allclose(ranges[:, 0], pm.lowerPositionLimit, rtol=0, atol=1e-12)
    np.testing.assert_allclose(ranges[:, 1], pm.upperPositionLimit, rtol=0, atol=1e-12)
    assert np.all(m.jnt_limited[ids])


def test_fr3_forward_kinematics_agree(fr3: RobotDescription, fr3_world: SimWorld) -> None:
    pm = fr3.build_pinocchio()
    pd = pm.createData()
    m, d = fr3_world.model, mujoco.MjData(fr3_world.model)
    links = [f"fr3_link{i}" for i in range(1, 8)]
    frame_ids = [pm.getFrameId(n) for n in links]
    body_ids = [m.body(n).id for n in links]
    tcp_fid = pm.getFrameId(fr3.tcp_frame)
    tcp_sid = m.site(fr3_world.handles.tcp_site).id
    for q in random_configs(fr3):
        d.qpos[fr3_world.arm_qpos] = q
        mujoco.mj_kinematics(m, d)
        pin.framesForwardKinematics(pm, pd, q)
        for name, fid, bid in zip(links, frame_ids, body_ids, strict=True):
            f = pd.oMf[fid]
            assert_pose_close(name, q, f.translation, f.rotation, d.xpos[bid],
                              d.xmat[bid].reshape(3, 3))
        f = pd.oMf[tcp_fid]
        assert_pose_close("tcp", q, f.translation, f.rotation, d.site_xpos[tcp_sid],
                          d.site_xmat[tcp_sid].reshape(3, 3))


def test_fr3_tcp_is_offset_along_hand_z(fr3: RobotDescription, fr3_world: SimWorld) -> None:
    """The TCP site sits `tcp_offset` along the hand's z axis (not, say, at the flange)."""
    m, d = fr3_world.model, mujoco.MjData(fr3_world.model)
    d.qpos[fr3_world.arm_qpos] = fr3.home
    mujoco.mj_kinematics(m, d)
    hand = m.body(fr3.mjcf_hand_body).id
    tcp = m.site(fr3_world.handles.tcp_site).id
    expected = d.xpos[hand] + d.xmat[hand].reshape(3, 3)[:, 2] * fr3.tcp_offset
    np.testing.assert_allclose(d.site_xpos[tcp], expected, atol=1e-9)


# --- model agreement: Panda (MuJoCo compiles its URDF) ------------------------------


def compile_panda_urdf(robot: RobotDescription) -> mujoco.MjModel:
    """The Panda URDF compiled by MuJoCo.

    MuJoCo 4 does not resolve `package://` URIs (it collapses them to a relative
    `package:/...` path, so `spec.meshdir` alone cannot fix them): each mesh file is
    rewritten to `package_dir/<rest of the URI>`, which is what `package_dirs` does for
    Pinocchio. URDF import drops visual (.dae) geoms by default, so only the STL
    collision meshes load. `fusestatic` is off so the fixed links (hand, TCP) stay bodies.
    """
    spec = mujoco.MjSpec.from_file(str(robot.urdf))
    prefix = "package://"
    for mesh in spec.meshes:
        assert mesh.file.startswith(prefix), mesh.file
        mesh.file = str(robot.package_dir / mesh.file[len(prefix):])
    spec.compiler.fusestatic = False
    return spec.compile()


@pytest.fixture(scope="module")
def panda_mj(panda: RobotDescription) -> mujoco.MjModel:
    return compile_panda_urdf(panda)


def test_panda_mujoco_joint_order_and_ranges(panda: RobotDescription,
                                             panda_mj: mujoco.MjModel) -> None:
    m = panda_mj
    assert m.nmesh > 0  # meshes really loaded, not stripped
    names = tuple(m.joint(j).name for j in range(7))
    assert names == panda.joints == panda.mjcf_joints
    pm = panda.build_pinocchio()
    np.testing.assert_allclose(m.jnt_range[:7, 0], pm.lowerPositionLimit, rtol=0, atol=1e-12)
    np.testing.assert_allclose(m.jnt_range[:7, 1], pm.upperPositionLimit, rtol=0, atol=1e-12)
    np.testing.assert_allclose(m.jnt_range[:7, 0], FCI_Q_MIN["panda"], rtol=0, atol=1e-12)


def test_panda_forward_kinematics_agree(panda: RobotDescription,
                                        panda_mj: mujoco.MjModel) -> None:
    pm = panda.build_pinocchio()
    pd = pm.createData()
    m = panda_mj
    d = mujoco.MjData(m)
    qadr = [m.jnt_qposadr[m.joint(j).id] for j in panda.joints]
    frames = [f"panda_link{i}" for i in range(1, 8)] + ["panda_hand", panda.tcp_frame]
    for q in random_configs(panda, seed=1):
        d.qpos[qadr] = q
        mujoco.mj_kinematics(m, d)
        pin.framesForwardKinematics(pm, pd, q)
        for name in frames:
            f = pd.oMf[pm.getFrameId(name)]
            bid = m.body(name).id
            assert_pose_close(name, q, f.translation, f.rotation, d.xpos[bid],
                              d.xmat[bid].reshape(3, 3))


# --- bad robot configs ----------------------------------------------------------------


def write_variant(tmp_path: Path, change: Any) -> Path:
    data = copy.deepcopy(yaml.safe_load(FR3_YAML.read_text()))
    change(data)
    path = tmp_path / "robot_variant.yaml"
    path.write_text(yaml.safe_dump(data))
    return path


def test_unchanged_copy_loads(tmp_path: Path, fr3: RobotDescription) -> None:
    """The variants below fail because of their one change, not because of the copy."""
    robot = load_robot(write_variant(tmp_path, lambda d: None))
    np.testing.assert_array_equal(robot.limits.q_max, fr3.limits.q_max)
    assert robot.urdf == fr3.urdf


def _set(*keys: str | int, value: Any) -> Any:
    def change(d: Any) -> None:
        for k in keys[:-1]:
            d = d[k]
        d[keys[-1]] = value
    return change


@pytest.mark.parametrize(
    ("change", "key", "fragment"),
    [
        (_set("gripper_speed", value=0.1), "gripper_speed", "unknown key"),
        (_set("limits", "dq_limit", value=[1.0] * 7), "limits.dq_limit", "unknown key"),
        (_set("dynamics_factor", value="fast"), "dynamics_factor", "valid number"),
        (_set("limits", "dq_max", value="2.0"), "limits.dq_max", "list"),
        (_set("tcp_offset", value=0.5), "tcp_offset", "0.3"),
        (_set("limits", "q_min", 3, value=-0.1169), "limits", "q_min[3]"),
        (_set("limits", "q_min", 0, value=3.0), "limits", "q_min[0]"),
        (_set("model", "urdf", value="franky_sim:assets/no_such_robot.urdf"), "model.urdf",
         "does not exist"),
        (_set("model", "mesh_dir", value="/nonexistent/meshes"), "model.mesh_dir",
         "does not exist"),
        (_set("model", "mjcf", value="no_such_package_xyz:fr3.xml"), "model.mjcf",
         "not installed"),
    ],
    ids=["unknown-key", "unknown-nested-key", "wrong-type", "wrong-type-list", "out-of-range",
         "q_min-equals-q_max", "q_min-above-q_max", "missing-urdf", "missing-mesh-dir",
         "missing-package"],
)
def test_bad_robot_config_names_file_and_key(tmp_path: Path, change: Any, key: str,
                                             fragment: str) -> None:
    path = write_variant(tmp_path, change)
    with pytest.raises(ConfigError) as info:
        load_robot(path)
    err = info.value
    assert err.key == key
    assert err.path == str(path)
    assert str(path) in str(err) and f": {key}:" in str(err)
    assert fragment in str(err)
