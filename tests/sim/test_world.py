"""SimWorld: seeded, deterministic resets; the cup's randomisation ranges; the success
predicate; task config errors."""

from __future__ import annotations

import asyncio
import copy
from pathlib import Path
from typing import Any

import mujoco
import numpy as np
import pytest
import yaml

from vlaconf.configs.loader import ConfigError
from vlaconf.drivers.description import RobotDescription, load_robot
from vlaconf.drivers.mujoco_arm import MujocoArm
from vlaconf.drivers.mujoco_gripper import MujocoGripper
from vlaconf.policies.ik import PoseIK
from vlaconf.sim.scene import pose_for_render
from vlaconf.sim.task_config import TaskConfig, load_task
from vlaconf.sim.world import SimWorld

TASK_YAML = Path(__file__).resolve().parents[2] / "configs" / "tasks" / "cup_on_table.yaml"


@pytest.fixture(scope="module")
def robot() -> RobotDescription:
    return load_robot("fr3")


@pytest.fixture(scope="module")
def task() -> TaskConfig:
    return load_task("cup_on_table")


@pytest.fixture(scope="module")
def world(robot: RobotDescription, task: TaskConfig) -> SimWorld:
    return SimWorld(robot.sim_asset(), task)


def cup_qpos(world: SimWorld) -> np.ndarray:
    a = world.model.jnt_qposadr[world.model.joint("cup_free").id]
    return world.data.qpos[a:a + 7].copy()


def cup_rgba(world: SimWorld) -> np.ndarray:
    return world.model.geom_rgba[world.model.geom("cup_body").id].copy()


def run_scripted(world: SimWorld, steps: int) -> np.ndarray:
    """Physics with the arm servo held at its reset target and the gripper closing."""
    world.data.ctrl[world.gripper_act] = 0.0
    world.step(steps)
    return np.concatenate([world.data.qpos, world.data.qvel, [world.time]])


def test_same_seed_same_episode(world: SimWorld, robot: RobotDescription,
                                task: TaskConfig) -> None:
    world.reset(11)
    pose, rgba, idx = cup_qpos(world), cup_rgba(world), world.task.color_index
    state = run_scripted(world, 200)
    world.reset(3)  # something else in between
    run_scripted(world, 50)
    world.reset(11)
    np.testing.assert_array_equal(cup_qpos(world), pose)
    np.testing.assert_array_equal(cup_rgba(world), rgba)
    assert world.task.color_index == idx and world.time == 0.0
    np.testing.assert_array_equal(run_scripted(world, 200), state)
    # A second world built from the same files gives the same episode too.
    other = SimWorld(robot.sim_asset(), task)
    other.reset(11)
    np.testing.assert_array_equal(cup_qpos(other), pose)
    np.testing.assert_array_equal(run_scripted(other, 200), state)


def test_different_seeds_differ(world: SimWorld) -> None:
    poses = []
    colours = set()
    for seed in range(20):
        world.reset(seed)
        poses.append(cup_qpos(world))
        colours.add(world.task.color_index)
    poses_arr = np.array(poses)
    for i in range(len(poses)):
        for j in range(i):
            assert np.linalg.norm(poses_arr[i, :2] - poses_arr[j, :2]) > 1e-6, (i, j)
    assert len(colours) > 1


def test_cup_starts_inside_configured_ranges(world: SimWorld, task: TaskConfig) -> None:
    c = task.cup
    for seed in range(50):
        world.reset(seed)
        q = cup_qpos(world)
        assert c.x_range[0] <= q[0] <= c.x_range[1]
        assert c.y_range[0] <= q[1] <= c.y_range[1]
        assert q[2] == pytest.approx(c.height / 2, abs=1e-3)
        w, x, y, z = q[3:]
        assert x == 0.0 and y == 0.0 and w * w + z * z == pytest.approx(1.0)
        yaw = 2 * np.arctan2(z, w)
        assert c.yaw_range[0] - 1e-9 <= yaw <= c.yaw_range[1] + 1e-9
        assert list(cup_rgba(world)) == c.colors[world.task.color_index]
        s = world.status()
        assert s.upright and s.released and not s.inside and not s.success


def place_cup(world: SimWorld, xyz: list[float], quat: list[float] | None = None) -> None:
    a = world.model.jnt_qposadr[world.model.joint("cup_free").id]
    world.data.qpos[a:a + 3] = xyz
    world.data.qpos[a + 3:a + 7] = quat if quat is not None else [1.0, 0.0, 0.0, 0.0]
    mujoco.mj_forward(world.model, world.data)


def quat_about_x(deg: float) -> list[float]:
    h = np.radians(deg) / 2
    return [float(np.cos(h)), float(np.sin(h)), 0.0, 0.0]


def test_success_when_placed_upright_in_region(world: SimWorld, task: TaskConfig) -> None:
    world.reset(0)
    cx, cy = task.region.center
    z = task.cup.height / 2 + 1e-4
    place_cup(world, [cx, cy, z])
    s = world.status()
    assert s.success and s.upright and s.released and s.inside
    world.step(100)  # and it stays a success once physics settles it
    assert world.status().success
    hx, hy = task.region.half_size
    place_cup(world, [cx + hx - 0.005, cy - hy + 0.005, z], quat_about_x(10))  # corner, 10 deg
    assert world.status().success


@pytest.mark.parametrize(
    ("where", "quat", "expect"),
    [
        ("centre", quat_about_x(90), "tipped"),
        ("centre", quat_about_x(20), "tipped"),
        ("centre", quat_about_x(180), "tipped"),
        ("outside_x", None, "outside"),
        ("outside_y", None, "outside"),
        ("start_area", None, "outside"),
        ("lifted", None, "lifted"),
    ],
)
def test_not_success(world: SimWorld, task: TaskConfig, where: str, quat: list[float] | None,
                     expect: str) -> None:
    world.reset(0)
    cx, cy = task.region.center
    hx, hy = task.region.half_size
    h, r = task.cup.height, task.cup.radius
    z = h / 2 + 1e-4
    xyz = {
        "centre": [cx, cy, r + 1e-4 if quat == quat_about_x(90) else z],
        "outside_x": [cx + hx + 0.01, cy, z],
        "outside_y": [cx, cy - hy - 0.01, z],
        "start_area": [0.5, 0.2, z],
        "lifted": [cx, cy, z + 0.05],
    }[where]
    place_cup(world, xyz, quat)
    s = world.status()
    assert not s.success
    if expect == "tipped":
        assert not s.upright and s.inside
    elif expect == "outside":
        assert not s.inside and s.upright and s.released
    else:
        assert not s.released and s.upright and s.inside


def test_not_success_while_fingers_hold_cup(robot: RobotDescription, task: TaskConfig) -> None:
    """Cup upright on the region, but squeezed by the closed hand: not released; success
    once the hand has opened and risen."""
    world = SimWorld(robot.sim_asset(), task)
    arm = MujocoArm(world, robot.limits, dynamics_factor=robot.dynamics_factor,
                    command_timeout=100.0)
    grip = MujocoGripper(world, max_width=robot.gripper_max_width,
                         max_speed=robot.gripper_max_speed)
    ik = PoseIK(robot.build_pinocchio(), robot.tcp_frame, rest=robot.home)
    _, down = ik.fk(robot.home)
    cx, cy = task.region.center
    grasp = np.array([cx, cy, task.cup.height * 0.55])
    q = ik.solve(robot.home, grasp, down)
    world.reset(0, start_pose=q)  # the arm holds at q, fingers open around the cup
    place_cup(world, [cx, cy, task.cup.height / 2 + 1e-4])
    assert world.status().success  # open fingers around it do not touch it
    asyncio.run(grip.command(1.0))
    world.advance(1.5)
    s = world.status()
    assert asyncio.run(grip.state()).width == pytest.approx(2 * task.cup.radius, abs=0.01)
    assert s.inside and s.upright and not s.released and not s.success
    asyncio.run(grip.command(0.0))
    world.advance(1.5)
    asyncio.run(arm.command(ik.solve(q, grasp + np.array([0.0, 0.0, 0.12]), down)))
    world.advance(1.5)
    assert world.status().success


# --- task config errors ----------------------------------------------------------------


def write_variant(tmp_path: Path, change: Any) -> Path:
    data = copy.deepcopy(yaml.safe_load(TASK_YAML.read_text()))
    change(data)
    path = tmp_path / "task_variant.yaml"
    path.write_text(yaml.safe_dump(data))
    return path


def test_unchanged_task_copy_loads(tmp_path: Path, task: TaskConfig) -> None:
    assert load_task(write_variant(tmp_path, lambda d: None)) == task


def _set(*keys: str | int, value: Any) -> Any:
    def change(d: Any) -> None:
        for k in keys[:-1]:
            d = d[k]
        d[keys[-1]] = value
    return change


def _delete(*keys: str) -> Any:
    def change(d: Any) -> None:
        for k in keys[:-1]:
            d = d[k]
        del d[keys[-1]]
    return change


@pytest.mark.parametrize(
    ("change", "key", "fragment"),
    [
        (_set("difficulty", value="hard"), "difficulty", "unknown key"),
        (_set("cup", "handle", value=True), "cup.handle", "unknown key"),
        (_set("cup", "radius", value=0.5), "cup.radius", "0.038"),
        (_set("cup", "radius", value="wide"), "cup.radius", "valid number"),
        (_set("time_limit_s", value=-1.0), "time_limit_s", "greater than 0"),
        (_set("region", "half_size", value=[0.1]), "region.half_size", "2"),
        (_set("cup", "x_range", value=[0.6, 0.4]), "cup.x_range", "low <= high"),
        (_set("cameras", "scene", "fps", value=500), "cameras.scene.fps", "120"),
        (_delete("region",), "region", "required"),
    ],
    ids=["unknown", "unknown-nested", "radius-too-big", "radius-type", "negative-time",
         "short-vector", "reversed-range", "camera-fps", "missing-section"],
)
def test_bad_task_config_names_file_and_key(tmp_path: Path, change: Any, key: str,
                                            fragment: str) -> None:
    path = write_variant(tmp_path, change)
    with pytest.raises(ConfigError) as info:
        load_task(path)
    err = info.value
    assert err.key == key and err.path == str(path)
    assert str(path) in str(err) and f": {key}:" in str(err)
    assert fragment in str(err)


def test_pose_for_render_places_the_flex_vertices_as_forward_does() -> None:
    """A renderer's copy of the state gets the towel's vertices (`mj_flex`), not only bodies."""
    world = SimWorld(load_robot("fr3").sim_asset(), load_task("fold_towel"))
    world.reset(5)
    copy = mujoco.MjData(world.model)
    copy.qpos[:] = world.data.qpos
    mujoco.mj_kinematics(world.model, copy)
    assert not np.allclose(copy.flexvert_xpos, world.data.flexvert_xpos)  # what the bug drew
    pose_for_render(world.model, copy)
    np.testing.assert_allclose(copy.flexvert_xpos, world.data.flexvert_xpos, atol=1e-9)
    np.testing.assert_allclose(copy.cam_xpos, world.data.cam_xpos, atol=1e-9)


@pytest.mark.parametrize("task_name", ["cup_on_table", "duck_into_cooker", "fold_towel"])
def test_point_names_match_the_key_points_a_task_fills(task_name: str) -> None:
    from vlaconf.sim.key_points import POINT_NAMES, environment_state

    world = SimWorld(load_robot("fr3").sim_asset(), load_task(task_name))
    world.reset(0)
    filled = np.isfinite(environment_state(world.privileged_state()).reshape(-1, 3)).all(1)
    assert int(filled.sum()) == len(POINT_NAMES[task_name]) and filled[: len(POINT_NAMES[task_name])].all()
