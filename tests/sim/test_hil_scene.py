"""The HIL scene: the task's table, objects and camera grafted into franky-sim's MJCF."""

from __future__ import annotations

import xml.etree.ElementTree as ET

import mujoco
import numpy as np
import pytest

from vlaconf.configs.loader import builtin_path
from vlaconf.sim.hil_protocol import SCENE_CAMERA
from vlaconf.sim.hil_scene import FLOOR_Z, attach_task, franky_handles, task_scene_xml
from vlaconf.sim.task_base import Task
from vlaconf.sim.tasks import load_task_config, make_task

TASKS = ("cup_on_table", "duck_into_cooker", "fold_towel")


def _task(name: str, **cameras: object) -> Task:
    cfg = load_task_config(builtin_path("tasks", name))
    if cameras:
        scene = cfg.cameras.scene.model_copy(update=cameras)
        cfg = cfg.model_copy(update={"cameras": cfg.cameras.model_copy(update={"scene": scene})})
    return make_task(cfg)


@pytest.mark.parametrize("name", TASKS)
def test_scene_holds_table_camera_and_objects(name: str) -> None:
    xml = task_scene_xml(_task(name))
    world = xml.find("worldbody")
    assert world is not None
    geoms = {g.get("name") for g in world.iter("geom")}
    assert "table" in geoms
    assert [c.get("name") for c in world.iter("camera")] == [SCENE_CAMERA]
    assert len(list(world)) > 2  # the task's own bodies beside the table and camera


def test_disabled_scene_camera_is_left_out() -> None:
    world = task_scene_xml(_task("cup_on_table", enabled=False)).find("worldbody")
    assert world is not None
    assert list(world.iter("camera")) == []


@pytest.mark.parametrize("name", TASKS)
def test_attached_scene_compiles_in_franky_sim(name: str) -> None:
    from franky_sim.mujoco_simulator import MujocoSimulator

    task = _task(name)
    alone = mujoco.MjModel.from_xml_string(ET.tostring(task_scene_xml(task), encoding="unicode"))
    sim = MujocoSimulator()
    sim.add_robot()
    robot = mujoco.MjModel.from_xml_string(ET.tostring(sim.scene, encoding="unicode"))
    attach_task(sim, task)
    # franky-sim compiles its scene element so when it starts (without binding sockets here)
    model = mujoco.MjModel.from_xml_string(ET.tostring(sim.scene, encoding="unicode"))
    # every part of the task's scene is there, not only its bodies: the towel's flex and
    # its equality, the cooker's contact exclusion
    for count in ("nbody", "ngeom", "nflex", "neq", "nexclude", "ncam", "nmocap"):
        assert getattr(model, count) == getattr(robot, count) + getattr(alone, count) - (
            1 if count == "nbody" else 0), count  # one world body
    ground = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_GEOM, "ground")
    assert ground >= 0 and model.geom_pos[ground][2] == pytest.approx(FLOOR_Z)
    assert mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_GEOM, "table") >= 0
    assert mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_CAMERA, SCENE_CAMERA) >= 0
    assert not np.any(model.light_castshadow)  # shadows off: 5-20x cheaper on llvmpipe
    assert model.vis.quality.offsamples == 0
    task.bind(model, franky_handles(model, (SCENE_CAMERA,)))  # every handle resolves


def test_graft_refuses_a_different_angle_unit() -> None:
    from franky_sim.mujoco_simulator import MujocoSimulator

    sim = MujocoSimulator()
    sim.add_robot()
    compiler = sim.scene.find("compiler")
    assert compiler is not None
    compiler.set("angle", "degree")  # the task's MJCF is in radians: its rotations would change
    with pytest.raises(ValueError, match="cup_on_table: the task's MJCF uses angle='radian'"):
        attach_task(sim, _task("cup_on_table"))
