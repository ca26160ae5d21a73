"""Build the MuJoCo scene with `mujoco.MjSpec`: arm + hand, table, target region, cup, lights, cameras.

The arm's model file is the one the supervisor's Pinocchio model reads (franky-sim's
FR3), with its joint ranges overwritten from the robot config. Actuation is
replaced with what the drivers expect:

- arm: position servos (the model's gains) driven with velocity feed-forward
  (`ctrl = q_d + kv/kp * dq_d`), plus ideal gravity compensation, which is what
  the FR3's joint impedance controller gives on hardware;
- gripper: a position servo on the finger tendon with a squeezing gain, because the
  stock actuator grasps with under 1 N (see FACTS.md).
"""

from __future__ import annotations

import mujoco
import numpy as np

from vlaconf.sim.assets import ArmAsset
from vlaconf.sim.geometry import tilt_deg
from vlaconf.sim.scene_handles import SceneHandles
from vlaconf.sim.task_base import Task
from vlaconf.sim.task_config import BaseTaskConfig, CamerasConfig

__all__ = ["SceneHandles", "build_scene", "tilt_deg"]

PHYSICS_DT = 0.002  # [s] the design's physics step
ARM_PREFIX = ""  # the arm keeps its own names in the world
GRIPPER_ACTUATOR = "gripper"
GRIPPER_TENDON = "split"
# Finger tendon length is the mean finger opening [m]: 0.04 is fully open (80 mm).
GRIPPER_KP = 1000.0  # [N/m] squeezes a 60 mm cup with about 20 N per finger
GRIPPER_KV = 30.0
GRIPPER_CLOSED_TARGET = -0.01  # [m] below zero width so a closed hand keeps squeezing
TCP_SITE = "tcp"
SCENE_CAMERA = "scene"
WRIST_CAMERA = "wrist"


def pose_for_render(model: mujoco.MjModel, data: mujoco.MjData) -> None:
    """Compute what a renderer reads from a `data` whose qpos was copied in: body poses
    (`mj_kinematics`), flex vertex positions (`mj_flex`: a flex such as the towel is drawn
    from `flexvert_xpos`, which `mj_kinematics` leaves untouched, so without it the towel
    was invisible in every camera frame before 2026-12-21) and camera and light poses."""
    mujoco.mj_kinematics(model, data)
    if model.nflex:
        mujoco.mj_flex(model, data)
    mujoco.mj_camlight(model, data)


def look_at_xyaxes(pos: list[float], lookat: list[float]) -> list[float]:
    """MuJoCo `xyaxes` for a camera at `pos` looking at `lookat`, image up towards +z."""
    forward = np.asarray(lookat, dtype=float) - np.asarray(pos, dtype=float)
    forward /= np.linalg.norm(forward)
    right = np.cross(forward, [0.0, 0.0, 1.0])
    if np.linalg.norm(right) < 1e-6:  # looking straight down: image up is +x
        right = np.cross(forward, [1.0, 0.0, 0.0])
    right /= np.linalg.norm(right)
    up = np.cross(right, forward)
    return [*right.tolist(), *up.tolist()]


def _load_arm(arm: ArmAsset) -> mujoco.MjSpec:
    spec = mujoco.MjSpec.from_file(str(arm.model))
    if arm.mesh_dir is not None:
        spec.meshdir = str(arm.mesh_dir)
    return spec


def _configure_arm(spec: mujoco.MjSpec, arm: ArmAsset) -> tuple[str, ...]:
    """Joint ranges from the robot config, gravity compensation, servo actuators."""
    for name, lo, hi in zip(arm.joints, arm.q_min, arm.q_max, strict=True):
        joint = spec.joint(name)
        if joint is None:
            raise ValueError(f"robot model {arm.model} has no joint {name!r}")
        joint.range = [float(lo), float(hi)]
    for body in spec.bodies:
        body.gravcomp = 1.0
    names: list[str] = []
    for act in list(spec.actuators):
        if act.target in arm.joints:
            act.ctrllimited = mujoco.mjtLimited.mjLIMITED_FALSE
            act.inheritrange = 0.0
            names.append(act.name)
        else:
            spec.delete(act)
    if len(names) != len(arm.joints):
        raise ValueError(f"robot model {arm.model} lacks a position actuator per arm joint")
    return tuple(names)


ROBOT_VISUAL_GROUP = 2
ROBOT_COLLISION_GROUP = 3


def _tint_collision_geoms(spec: mujoco.MjSpec) -> None:
    """The robot's collision meshes get the FR3's colours, so cameras may draw them instead."""
    for geom in spec.geoms:
        if geom.group == ROBOT_COLLISION_GROUP:
            geom.rgba = [0.92, 0.92, 0.92, 1.0]


def _add_gripper(spec: mujoco.MjSpec, arm: ArmAsset) -> tuple[str, ...]:
    hand = spec.body(arm.hand_body)
    if hand is None:
        raise ValueError(f"robot model {arm.model} has no hand body {arm.hand_body!r}")
    hand.add_site(name=TCP_SITE, pos=[0, 0, arm.tcp_offset], size=[0.004, 0, 0],
                  rgba=[1, 0, 0, 0.0], group=4)
    act = spec.add_actuator(name=GRIPPER_ACTUATOR, target=GRIPPER_TENDON,
                            trntype=mujoco.mjtTrn.mjTRN_TENDON)
    act.set_to_position(kp=GRIPPER_KP, kv=GRIPPER_KV)
    act.ctrllimited = mujoco.mjtLimited.mjLIMITED_TRUE
    act.ctrlrange = [GRIPPER_CLOSED_TARGET, arm.gripper_max_width / 2]
    act.forcelimited = mujoco.mjtLimited.mjLIMITED_TRUE
    # The tendon splits its force over two fingers; 2 x max force keeps each at the hand's.
    act.forcerange = [-2 * arm.gripper_max_force, 2 * arm.gripper_max_force]
    fingers = tuple(b.name for b in hand.bodies)
    for geom in spec.geoms:
        if geom.parent.name in fingers and geom.contype != 0:
            geom.friction = [1.5, 0.02, 0.001]
            geom.condim = 4
            geom.priority = 2
    return fingers


_INTEGRATORS = {"implicitfast": mujoco.mjtIntegrator.mjINT_IMPLICITFAST,
                "implicit": mujoco.mjtIntegrator.mjINT_IMPLICIT,
                "Euler": mujoco.mjtIntegrator.mjINT_EULER, "RK4": mujoco.mjtIntegrator.mjINT_RK4}
_SOLVERS = {"Newton": mujoco.mjtSolver.mjSOL_NEWTON, "CG": mujoco.mjtSolver.mjSOL_CG,
            "PGS": mujoco.mjtSolver.mjSOL_PGS}
_CONES = {"elliptic": mujoco.mjtCone.mjCONE_ELLIPTIC, "pyramidal": mujoco.mjtCone.mjCONE_PYRAMIDAL}


def _add_environment(spec: mujoco.MjSpec, task: BaseTaskConfig) -> None:
    world = spec.worldbody
    ph = task.physics
    spec.option.timestep = ph.timestep
    spec.option.integrator = _INTEGRATORS[ph.integrator]
    spec.option.solver = _SOLVERS[ph.solver]
    spec.option.iterations = ph.iterations
    spec.option.tolerance = ph.tolerance
    spec.option.cone = _CONES[ph.cone]
    spec.option.impratio = ph.impratio
    spec.visual.global_.offwidth = 1920
    spec.visual.global_.offheight = 1080
    spec.visual.quality.shadowsize = 0  # shadows cost 5x per frame on llvmpipe (FACTS.md)
    spec.visual.quality.offsamples = 0  # 4x MSAA costs a third of a CPU frame
    spec.visual.map.znear = 0.01
    li = task.lighting
    world.add_light(name="key", pos=[0.8, -0.6, 2.0], dir=[-0.3, 0.3, -1.0],
                    diffuse=[li.key_diffuse] * 3, castshadow=False)
    world.add_light(name="fill", pos=[-0.5, 0.8, 2.0], dir=[0.3, -0.3, -1.0],
                    diffuse=[li.fill_diffuse] * 3, castshadow=False)
    world.add_geom(name="floor", type=mujoco.mjtGeom.mjGEOM_PLANE, size=[3, 3, 0.1],
                   pos=[0, 0, -0.76], rgba=[0.35, 0.36, 0.38, 1])
    t = task.table
    table = world.add_geom(name="table", type=mujoco.mjtGeom.mjGEOM_BOX,
                           size=[t.half_size[0], t.half_size[1], 0.02],
                           pos=[t.center[0], t.center[1], -0.02], rgba=t.rgba,
                           friction=[0.8, 0.01, 0.001])
    if t.checker:
        # A checker pattern shifts the table's texture (suite "background"); tinted per episode.
        spec.add_texture(name="table_checker", type=mujoco.mjtTexture.mjTEXTURE_2D,
                         builtin=mujoco.mjtBuiltin.mjBUILTIN_CHECKER, width=256, height=256,
                         rgb1=[0.9, 0.9, 0.9], rgb2=[0.45, 0.45, 0.45])
        mat = spec.add_material(name="table_mat", rgba=t.rgba, texrepeat=[8, 8])
        mat.textures[mujoco.mjtTextureRole.mjTEXROLE_RGB] = "table_checker"
        table.material = "table_mat"
        table.rgba = [0.5, 0.5, 0.5, 1]  # MuJoCo's default: any other value overrides the material


def _add_cameras(spec: mujoco.MjSpec, cams: CamerasConfig, arm: ArmAsset) -> tuple[str, ...]:
    names = []
    s = cams.scene
    if s.enabled:
        spec.worldbody.add_camera(name=SCENE_CAMERA, pos=s.pos, fovy=s.fovy_deg,
                                  xyaxes=look_at_xyaxes(s.pos, s.lookat))
        names.append(SCENE_CAMERA)
    w = cams.wrist
    if w.enabled:
        hand = spec.body(arm.hand_body)
        # Behind the fingers, looking along the hand's z axis (the approach direction).
        hand.add_camera(name=WRIST_CAMERA, pos=[0.05, 0, 0.04], fovy=w.fovy_deg,
                        xyaxes=[0, -1, 0, 1, 0, 0])
        names.append(WRIST_CAMERA)
    return tuple(names)


def build_scene(arm: ArmAsset, task: Task) -> tuple[mujoco.MjSpec, SceneHandles]:
    """The task's full scene as an `MjSpec` (not compiled) and the names drivers need."""
    spec = _load_arm(arm)
    actuators = _configure_arm(spec, arm)
    _tint_collision_geoms(spec)
    fingers = _add_gripper(spec, arm)
    _add_environment(spec, task.config)
    task.build(spec)
    cameras = _add_cameras(spec, task.config.cameras, arm)
    handles = SceneHandles(
        arm_joints=arm.joints,
        arm_actuators=actuators,
        gripper_actuator=GRIPPER_ACTUATOR,
        gripper_tendon=GRIPPER_TENDON,
        tcp_site=TCP_SITE,
        finger_bodies=fingers,
        cameras=cameras,
    )
    return spec, handles
