"""The hardware-in-the-loop scene: a task's table, objects and camera grafted into franky-sim.

The scene is the task's `build(spec)` run on an empty `MjSpec`, exported with
`MjSpec.to_xml()` and grafted into franky-sim's worldbody (franky-sim builds its scene as
MJCF XML, not as an `MjSpec`). franky-sim's ground plane is moved down to the floor height
of the in-process scene, so the table box is the surface the objects rest on, as there.
Shadows, MSAA and reflections are off (5-20x cheaper on llvmpipe). `sim/hil_server.py`
runs it.
"""

from __future__ import annotations

import xml.etree.ElementTree as ET
from typing import Any

import mujoco

from vlaconf.sim.hil_protocol import SCENE_CAMERA
from vlaconf.sim.scene import look_at_xyaxes
from vlaconf.sim.scene_handles import SceneHandles
from vlaconf.sim.task_base import Task

FLOOR_Z = -0.76  # [m] the in-process scene's floor; the table top is z = 0
ROBOT_PREFIX = "robot0_"


def task_scene_xml(task: Task) -> ET.Element:
    """The task's table, objects and scene camera as an MJCF `<mujoco>` element (via `MjSpec`)."""
    cfg = task.config
    spec = mujoco.MjSpec()
    t = cfg.table
    spec.worldbody.add_geom(name="table", type=mujoco.mjtGeom.mjGEOM_BOX,
                            size=[t.half_size[0], t.half_size[1], 0.02],
                            pos=[t.center[0], t.center[1], -0.02], rgba=t.rgba,
                            friction=[0.8, 0.01, 0.001])
    task.build(spec)
    s = cfg.cameras.scene
    if s.enabled:
        spec.worldbody.add_camera(name=SCENE_CAMERA, pos=s.pos, fovy=s.fovy_deg,
                                  xyaxes=look_at_xyaxes(s.pos, s.lookat))
    spec.compile()
    return ET.fromstring(spec.to_xml())


def attach_task(sim: Any, task: Task) -> None:
    """Graft the task's scene into a franky-sim `MujocoSimulator` before `init()`.

    Every section of the task's MJCF goes over, not only its bodies: the towel is a flex
    in `<deformable>` held together by an `<equality>`, and the duck's cooker needs its
    `<contact>` exclusion; a graft of `worldbody` and `asset` alone left the HIL towel out
    of the scene (`tests/sim/test_hil_scene.py`).
    """
    scene = task_scene_xml(task)
    compiler = scene.find("compiler")
    ours = sim.scene.find("compiler")
    angle = (ours.get("angle", "degree") if ours is not None else "degree")
    if compiler is not None and compiler.get("angle", "degree") != angle:
        raise ValueError(f"{task.config.name}: the task's MJCF uses angle="
                         f"{compiler.get('angle')!r}, franky-sim's {angle!r}")
    for section in scene:
        if section.tag == "compiler" or not len(section):
            continue
        target = sim.worldbody if section.tag == "worldbody" else sim.scene.find(section.tag)
        if target is None:
            target = ET.SubElement(sim.scene, section.tag)
        for child in list(section):
            target.append(child)
    for geom in sim.worldbody.findall("geom"):
        if geom.get("name") == "ground":
            geom.set("pos", f"0 0 {FLOOR_Z}")
    visual = sim.scene.find("visual")
    quality = visual.find("quality")
    quality.set("shadowsize", "0")
    quality.set("offsamples", "0")
    ET.SubElement(visual, "global", offwidth="1920", offheight="1080")
    ET.SubElement(visual, "map", znear="0.01")
    for light in sim.worldbody.iter("light"):
        light.set("castshadow", "false")
    for mat in sim.scene.iter("material"):
        if "reflectance" in mat.attrib:
            mat.set("reflectance", "0")


def franky_handles(model: mujoco.MjModel, cameras: tuple[str, ...]) -> SceneHandles:
    """The scene handles of franky-sim's FR3 (its `robot0_` names) and the task's cameras."""
    fingers = tuple(f"{ROBOT_PREFIX}{n}" for n in ("left_finger", "right_finger"))
    return SceneHandles(
        arm_joints=tuple(f"{ROBOT_PREFIX}fr3_joint{i}" for i in range(1, 8)),
        arm_actuators=tuple(f"{ROBOT_PREFIX}fr3_joint{i}" for i in range(1, 8)),
        gripper_actuator=f"{ROBOT_PREFIX}hand", gripper_tendon="", tcp_site="",
        finger_bodies=fingers, cameras=cameras)
