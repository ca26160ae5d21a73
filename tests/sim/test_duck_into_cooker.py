"""duck_into_cooker: config errors, seeded determinism, the success predicate on constructed
states, and the closed lid blocking the duck."""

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
from vlaconf.sim.duck_into_cooker import DuckIntoCooker, DuckIntoCookerConfig
from vlaconf.sim.task_config import load_task
from vlaconf.sim.world import SimWorld

TASK_YAML = Path(__file__).resolve().parents[2] / "configs" / "tasks" / "duck_into_cooker.yaml"


@pytest.fixture(scope="module")
def robot() -> RobotDescription:
    return load_robot("fr3")


@pytest.fixture(scope="module")
def task() -> DuckIntoCookerConfig:
    cfg = load_task("duck_into_cooker")
    assert isinstance(cfg, DuckIntoCookerConfig)
    return cfg


@pytest.fixture(scope="module")
def world(robot: RobotDescription, task: DuckIntoCookerConfig) -> SimWorld:
    return SimWorld(robot.sim_asset(), task)


def duck_task(world: SimWorld) -> DuckIntoCooker:
    assert isinstance(world.task, DuckIntoCooker)
    return world.task


def duck_qpos(world: SimWorld) -> np.ndarray:
    a = world.model.jnt_qposadr[world.model.joint("duck_free").id]
    return world.data.qpos[a:a + 7].copy()


def lid_qpos(world: SimWorld) -> int:
    return int(world.model.jnt_qposadr[world.model.joint("lid_hinge").id])


def place_duck(world: SimWorld, local: list[float], lid: float = 0.0) -> None:
    """Duck upright at `local` [m] in the pot frame, at rest; lid at `lid` [rad]."""
    pot, rot = duck_task(world).pot_pose(world.data)
    a = world.model.jnt_qposadr[world.model.joint("duck_free").id]
    world.data.qpos[a:a + 3] = pot + rot @ np.asarray(local)
    world.data.qpos[a + 3:a + 7] = [1.0, 0.0, 0.0, 0.0]
    world.data.qvel[:] = 0.0
    world.data.qpos[lid_qpos(world)] = lid
    mujoco.mj_forward(world.model, world.data)


def run_physics(world: SimWorld, steps: int) -> np.ndarray:
    world.step(steps)
    return np.concatenate([world.data.qpos, world.data.qvel, [world.time]])


# --- randomisation -----------------------------------------------------------------------

def test_same_seed_same_episode(world: SimWorld, robot: RobotDescription,
                                task: DuckIntoCookerConfig) -> None:
    world.reset(7)
    pose, mocap = duck_qpos(world), world.data.mocap_pos.copy()
    colour = duck_task(world).color_index
    state = run_physics(world, 200)
    world.reset(3)
    run_physics(world, 50)
    world.reset(7)
    np.testing.assert_array_equal(duck_qpos(world), pose)
    np.testing.assert_array_equal(world.data.mocap_pos, mocap)
    assert duck_task(world).color_index == colour
    np.testing.assert_array_equal(run_physics(world, 200), state)
    other = SimWorld(robot.sim_asset(), task)
    other.reset(7)
    np.testing.assert_array_equal(run_physics(other, 200), state)


def test_seeds_vary_inside_ranges(world: SimWorld, task: DuckIntoCookerConfig) -> None:
    d, c = task.duck, task.cooker
    poses, pots, colours = [], [], set()
    for seed in range(30):
        world.reset(seed)
        q = duck_qpos(world)
        assert d.x_range[0] <= q[0] <= d.x_range[1] and d.y_range[0] <= q[1] <= d.y_range[1]
        pot = world.data.mocap_pos[0]
        assert c.x_range[0] <= pot[0] <= c.x_range[1] and c.y_range[0] <= pot[1] <= c.y_range[1]
        w, z = world.data.mocap_quat[0][[0, 3]]
        assert c.yaw_range[0] - 1e-9 <= 2 * np.arctan2(z, w) <= c.yaw_range[1] + 1e-9
        assert world.data.qpos[lid_qpos(world)] == 0.0
        s = world.status()
        assert not s.success and not s.inside and s.released
        poses.append(q[:2])
        pots.append(pot[:2].copy())
        colours.add(duck_task(world).color_index)
    assert len({tuple(p) for p in np.round(poses, 6)}) == 30
    assert len({tuple(p) for p in np.round(pots, 6)}) == 30
    assert len(colours) > 1


# --- success predicate ---------------------------------------------------------------------

def test_success_when_resting_in_pot(world: SimWorld, task: DuckIntoCookerConfig) -> None:
    world.reset(0)
    z = task.cooker.floor_thickness + task.duck.body_half_size[2] + 1e-4
    place_duck(world, [0.0, 0.0, z], lid=1.9)
    s = world.status()
    assert s.success and s.inside and s.released and s.resting
    world.step(250)
    assert world.status().success
    off = task.cooker.inner_half_size - task.duck.body_half_size[0] - 0.005
    place_duck(world, [off, -off, z], lid=1.9)  # in a corner
    assert world.status().success


@pytest.mark.parametrize(
    ("local", "lid", "why"),
    [
        ([0.0, 0.3, 0.02], 1.9, "on the table beside the pot"),
        ([0.0, 0.0, 0.14], 1.9, "above the pot, over the rim"),
        ([0.1, 0.0, 0.02], 1.9, "just outside the back wall"),
    ],
)
def test_not_success_outside(world: SimWorld, local: list[float], lid: float, why: str) -> None:
    world.reset(0)
    place_duck(world, local, lid)
    s = world.status()
    assert not s.inside and not s.success, why


def test_not_success_while_moving(world: SimWorld, task: DuckIntoCookerConfig) -> None:
    world.reset(0)
    place_duck(world, [0.0, 0.0, 0.05], lid=1.9)
    a = world.model.jnt_dofadr[world.model.joint("duck_free").id]
    world.data.qvel[a + 2] = -0.5  # falling in
    s = world.status()
    assert s.inside and not s.resting and not s.success


def test_closed_lid_blocks_the_duck(world: SimWorld, task: DuckIntoCookerConfig) -> None:
    """Dropped onto the closed lid, the duck stays on top: not inside. Lid open: it falls in."""
    world.reset(0)
    place_duck(world, [0.0, 0.0, 0.16], lid=0.0)
    world.step(600)
    s = world.status()
    rim = task.cooker.floor_thickness + task.cooker.wall_height
    assert duck_task(world).duck_in_pot_frame(world.data)[2] > rim
    assert abs(s.lid_angle) < 0.01 and not s.inside and not s.success
    place_duck(world, [0.0, 0.0, 0.16], lid=1.9)
    world.step(600)
    assert world.status().success


def test_not_success_while_fingers_hold_duck(robot: RobotDescription,
                                            task: DuckIntoCookerConfig) -> None:
    """Duck in the open pot but squeezed by the closed hand: not released; success once the
    hand has opened and risen."""
    world = SimWorld(robot.sim_asset(), task)
    arm = MujocoArm(world, robot.limits, dynamics_factor=robot.dynamics_factor,
                    command_timeout=100.0)
    grip = MujocoGripper(world, max_width=robot.gripper_max_width,
                         max_speed=robot.gripper_max_speed)
    ik = PoseIK(robot.build_pinocchio(), robot.tcp_frame, rest=robot.home)
    _, down = ik.fk(robot.home)
    world.reset(0)
    pot, _ = duck_task(world).pot_pose(world.data)
    z = task.cooker.floor_thickness + task.duck.body_half_size[2] + 0.002
    grasp = pot + np.array([0.0, 0.0, z])
    q = ik.solve(robot.home, grasp, down)
    world.reset(0, start_pose=q)  # the arm holds at q, fingers open around the duck
    place_duck(world, [0.0, 0.0, z], lid=1.9)  # body frame: x along the pot's x, pinched on y
    asyncio.run(grip.command(1.0))
    world.advance(1.5)
    s = world.status()
    assert s.inside and not s.released and not s.success
    asyncio.run(grip.command(0.0))
    world.advance(1.5)
    asyncio.run(arm.command(ik.solve(q, grasp + np.array([0.0, 0.0, 0.15]), down)))
    world.advance(1.5)
    assert world.status().success


def test_privileged_state(world: SimWorld) -> None:
    world.reset(4)
    ps = world.privileged_state()
    assert {"duck_pos", "duck_rot", "lid_angle", "knob_pos", "hinge_pos", "hinge_axis",
            "pot_pos", "pot_rot"} <= set(ps)
    assert ps["duck_rot"].shape == (9,) and ps["lid_angle"].shape == (1,)
    assert np.linalg.norm(ps["hinge_axis"]) == pytest.approx(1.0)
    # Closed: the knob is over the pot's front half, the hinge on its back edge.
    rot = ps["pot_rot"].reshape(3, 3)
    knob = rot.T @ (ps["knob_pos"] - ps["pot_pos"])
    hinge = rot.T @ (ps["hinge_pos"] - ps["pot_pos"])
    assert knob[0] < 0 < hinge[0]
    ps["duck_pos"][0] = 99.0  # a copy: the world is untouched
    assert world.privileged_state()["duck_pos"][0] != 99.0


def test_layout_variant_opens_the_lid_within_its_stop(world: SimWorld,
                                                      task: DuckIntoCookerConfig) -> None:
    stop = np.radians(task.cooker.lid_max_open_deg)
    angles = []
    for seed in range(8):
        world.reset(seed)
        before = world.privileged_state()
        world.vary_layout(np.random.default_rng(seed))
        after = world.privileged_state()
        angles.append(float(after["lid_angle"][0]))
        np.testing.assert_array_equal(after["duck_pos"], before["duck_pos"])
        # The knob is where the hinge puts it (mj_forward ran): on the arc about the hinge.
        r0 = np.linalg.norm(before["knob_pos"] - before["hinge_pos"])
        r1 = np.linalg.norm(after["knob_pos"] - after["hinge_pos"])
        assert r1 == pytest.approx(r0, abs=1e-6)
    assert min(angles) >= 0.0 and max(angles) <= stop and max(angles) - min(angles) > 0.5
    world.reset(0)
    assert world.privileged_state()["lid_angle"][0] == 0.0  # a reset closes it again


# --- config errors -------------------------------------------------------------------------

def write_variant(tmp_path: Path, change: Any) -> Path:
    data = copy.deepcopy(yaml.safe_load(TASK_YAML.read_text()))
    change(data)
    path = tmp_path / "duck_variant.yaml"
    path.write_text(yaml.safe_dump(data))
    return path


def _set(*keys: str, value: Any) -> Any:
    def change(d: Any) -> None:
        for k in keys[:-1]:
            d = d[k]
        d[keys[-1]] = value
    return change


def test_unchanged_copy_loads(tmp_path: Path, task: DuckIntoCookerConfig) -> None:
    assert load_task(write_variant(tmp_path, lambda d: None)) == task


@pytest.mark.parametrize(
    ("change", "key", "fragment"),
    [
        (_set("duck", "wings", value=2), "duck.wings", "unknown key"),
        (_set("duck", "body_half_size", value=[0.03, 0.04, 0.02]), "duck", "70 mm"),
        (_set("duck", "x_range", value=[0.6, 0.4]), "duck.x_range", "low <= high"),
        (_set("cooker", "yaw_range", value=[0.3, -0.3]), "cooker.yaw_range", "low <= high"),
        (_set("cooker", "lid_max_open_deg", value=80), "cooker.lid_max_open_deg", "90"),
        (_set("cooker", "y_range", value=[0.1, 0.2]), "", "overlap"),
        (_set("success", "max_speed", value=0), "success.max_speed", "greater than 0"),
        (_set("name", value="duck"), "name", "unknown task"),
    ],
    ids=["unknown-nested", "duck-too-wide", "reversed-range", "reversed-yaw", "lid-stop",
         "overlap", "speed", "name"],
)
def test_bad_config_names_file_and_key(tmp_path: Path, change: Any, key: str,
                                       fragment: str) -> None:
    path = write_variant(tmp_path, change)
    with pytest.raises(ConfigError) as info:
        load_task(path)
    err = info.value
    assert err.key == key and err.path == str(path) and str(path) in str(err)
    assert fragment in str(err)
