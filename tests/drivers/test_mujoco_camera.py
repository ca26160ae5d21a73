"""The simulated L515: frame shape, Z16 depth in 0.25 mm counts against geometry, lockstep
cadence and staleness, and the Z16 conversion."""

from __future__ import annotations

import asyncio

import mujoco
import numpy as np
import pytest

import vlaconf.sim  # noqa: F401  (selects MUJOCO_GL=egl before rendering)
from vlaconf.drivers.base import Camera, DriverError, Frame, StaleFrameError
from vlaconf.drivers.description import load_robot
from vlaconf.drivers.mujoco_camera import DEPTH_SCALE, MIN_RANGE, MujocoCamera, to_z16
from vlaconf.sim.duck_assets import COOKER_BODY
from vlaconf.sim.scene import SCENE_CAMERA
from vlaconf.sim.task_config import TaskConfig, load_task
from vlaconf.sim.world import SimWorld


@pytest.fixture(scope="module")
def task() -> TaskConfig:
    return load_task("cup_on_table")


@pytest.fixture(scope="module")
def world(task: TaskConfig) -> SimWorld:
    w = SimWorld(load_robot("fr3").sim_asset(), task)
    w.reset(0)
    return w


@pytest.fixture(scope="module")
def camera(world: SimWorld, task: TaskConfig) -> MujocoCamera:
    """The scene camera exactly as configured (lockstep)."""
    s = task.cameras.scene
    cam = MujocoCamera(world, SCENE_CAMERA, width=s.width, height=s.height, fps=s.fps,
                       depth=s.depth, realtime=False)
    yield cam
    cam.stop()


@pytest.fixture(scope="module")
def slow_camera(world: SimWorld) -> MujocoCamera:
    """2 fps, RGB only, tiny: a new frame slot only every 0.5 s of simulation time."""
    cam = MujocoCamera(world, SCENE_CAMERA, width=32, height=24, fps=2.0, depth=False,
                       realtime=False)
    yield cam
    cam.stop()


def latest(cam: MujocoCamera, max_age: float) -> Frame:
    return asyncio.run(cam.latest(max_age))


def test_frame_matches_config(camera: MujocoCamera, world: SimWorld, task: TaskConfig) -> None:
    world.reset(0)
    assert isinstance(camera, Camera) and camera.name == SCENE_CAMERA
    f = latest(camera, 0.07)
    s = task.cameras.scene
    assert f.camera == SCENE_CAMERA
    assert f.rgb.shape == (s.height, s.width, 3) and f.rgb.dtype == np.uint8
    assert f.depth is not None
    assert f.depth.shape == (s.height, s.width) and f.depth.dtype == np.uint16
    assert f.depth_scale == 0.00025 == DEPTH_SCALE
    assert f.timestamp == world.time
    assert f.rgb.std() > 5  # a real image, not a blank buffer
    assert np.count_nonzero(f.depth) > 0.5 * f.depth.size  # 0 only where the sky is


def pixel_depth(world: SimWorld, i: int, j: int, height: int, width: int) -> float:
    """z-depth [m] of the table top (z = 0) seen through pixel (row i, column j)'s centre."""
    cid = world.model.camera(SCENE_CAMERA).id
    pos = world.data.cam_xpos[cid]  # set by reset's mj_forward
    rot = world.data.cam_xmat[cid].reshape(3, 3)  # columns: camera x (right), y (up), z (back)
    assert np.isfinite(pos).all() and np.isfinite(rot).all()
    f = (height / 2) / np.tan(np.radians(world.model.cam_fovy[cid]) / 2)
    ray_cam = np.array([(j + 0.5 - width / 2) / f, -(i + 0.5 - height / 2) / f, -1.0])
    ray = rot @ ray_cam
    # z-depth s: the point is pos + s * ray, its distance along the optical axis is s.
    return float(-pos[2] / ray[2])


def test_depth_of_table_matches_geometry(camera: MujocoCamera, world: SimWorld,
                                         task: TaskConfig) -> None:
    """Image centre and two corners of the table (the cup and arm are elsewhere).

    Tolerance 1 mm: Z16 rounding is 0.125 mm and the depth buffer's precision at
    1.2 m is about 3 um; one pixel row changes the table's depth by ~10 mm (it is
    seen at 34 deg elevation), and reporting Euclidean range instead of z-depth
    would be off by 4-70 mm away from the centre.
    """
    world.reset(0)
    f = latest(camera, 0.07)
    s = task.cameras.scene
    assert f.depth is not None
    pixels = [(s.height // 2, s.width // 2), (s.height // 2 - 1, s.width // 2 - 1),
              (int(0.83 * s.height), int(0.06 * s.width)),
              (int(0.94 * s.height), int(0.94 * s.width))]
    for i, j in pixels:
        expected = pixel_depth(world, i, j, s.height, s.width)
        measured = float(f.depth[i, j]) * f.depth_scale
        assert measured == pytest.approx(expected, abs=1e-3), (i, j)
    centre = pixel_depth(world, s.height // 2, s.width // 2, s.height, s.width)
    assert 1.0 < centre < 1.4  # the camera is 1.17 m from the table point it looks at


def test_lockstep_renders_on_frame_slots(camera: MujocoCamera, world: SimWorld,
                                         task: TaskConfig) -> None:
    world.reset(0)
    slot = round(1.0 / task.cameras.scene.fps / world.dt)  # physics steps per frame slot
    f0 = latest(camera, 1.0)
    assert latest(camera, 1.0) is f0  # same slot: no re-render
    world.step(slot - 1)  # just before the next slot
    assert latest(camera, 1.0) is f0
    world.step(1)  # the next slot is due
    f1 = latest(camera, 1.0)
    assert f1.index == f0.index + 1 and f1.timestamp == pytest.approx(world.time)


def test_stale_frame_raises(slow_camera: MujocoCamera, world: SimWorld) -> None:
    world.reset(0)
    f0 = latest(slow_camera, 0.07)
    assert f0.timestamp == 0.0
    world.advance(0.2)  # past max_age, before the next 0.5 s slot
    with pytest.raises(StaleFrameError) as info:
        latest(slow_camera, 0.07)
    assert info.value.age_s == pytest.approx(0.2)
    assert info.value.max_age_s == 0.07 and info.value.camera == SCENE_CAMERA
    assert isinstance(info.value, DriverError)
    assert latest(slow_camera, 0.25) is f0  # a looser caller still gets it
    world.advance(0.3)  # t = 0.5: new slot, fresh frame
    f1 = latest(slow_camera, 0.07)
    assert f1.index > f0.index and f1.timestamp == pytest.approx(0.5)


def test_reset_drops_old_frame(slow_camera: MujocoCamera, world: SimWorld) -> None:
    world.reset(0)
    world.advance(0.6)
    f_old = latest(slow_camera, 0.2)  # captured on the 2 fps grid at t = 0.5
    assert f_old.timestamp == pytest.approx(0.5)
    world.reset(1)  # time back to 0: the old frame (t = 0.5) must not be served
    f_new = latest(slow_camera, 0.07)
    assert f_new.index > f_old.index and f_new.timestamp == 0.0


def test_realtime_camera_not_started_has_no_frame(world: SimWorld) -> None:
    cam = MujocoCamera(world, SCENE_CAMERA, width=16, height=16, fps=30, depth=False,
                       realtime=True)
    with pytest.raises(StaleFrameError):
        latest(cam, 10.0)


def test_unknown_camera_refused(world: SimWorld) -> None:
    with pytest.raises(DriverError, match="wrist"):
        MujocoCamera(world, "wrist", width=16, height=16, fps=30, depth=False, realtime=False)


def test_to_z16() -> None:
    depth = np.array([[0.0, 0.1, 0.2499], [MIN_RANGE, 1.0, 1.00013],
                      [65535 * DEPTH_SCALE, 16.39, 30.0]])
    z = to_z16(depth)
    assert z.dtype == np.uint16 and z.shape == depth.shape
    np.testing.assert_array_equal(z, [[0, 0, 0], [1000, 4000, 4001], [65535, 0, 0]])
    assert MIN_RANGE == 0.25


def test_camera_module_imported_first_can_render() -> None:
    """A user importing the camera driver first (MUJOCO_GL unset) must still render."""
    import os
    import subprocess
    import sys

    code = (
        "import asyncio\n"
        "from vlaconf.drivers.mujoco_camera import MujocoCamera\n"
        "from vlaconf.drivers.description import load_robot\n"
        "from vlaconf.sim.task_config import load_task\n"
        "from vlaconf.sim.world import SimWorld\n"
        "w = SimWorld(load_robot('fr3').sim_asset(), load_task('cup_on_table'))\n"
        "w.reset(0)\n"
        "c = MujocoCamera(w, 'scene', width=16, height=16, fps=30, depth=False,"
        " realtime=False)\n"
        "assert asyncio.run(c.latest(1.0)).rgb.shape == (16, 16, 3)\n"
    )
    env = {k: v for k, v in os.environ.items() if k != "MUJOCO_GL"}
    proc = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True,
                          text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr[-2000:]


def test_a_flex_towel_is_in_the_frame() -> None:
    """The towel is a flex, drawn from `flexvert_xpos`; the camera renders a copy of the state
    on which `mj_kinematics` alone leaves those at the origin: before the fix no frame of
    fold_towel showed the towel (every recorded towel demo before 2026-12-21)."""
    task = load_task("fold_towel")
    world = SimWorld(load_robot("fr3").sim_asset(), task)
    world.reset(3)
    s = task.cameras.scene
    cam = MujocoCamera(world, SCENE_CAMERA, width=s.render_width, height=s.render_height,
                       fps=s.fps, depth=True, realtime=False)
    try:
        shown = latest(cam, 1.0)
        flex = 0
        world.reset(3)  # the same state (the reset sets the towel's colour) ...
        world.model.flex_rgba[flex, 3] = 0.0  # ... with the towel not drawn
        hidden = latest(cam, 1.0)
        world.reset(3)
    finally:
        cam.stop()
    changed = np.abs(shown.rgb.astype(int) - hidden.rgb.astype(int)).max(axis=2) > 30
    assert changed.mean() > 0.01, f"the towel covers {changed.mean():.4f} of the frame"


def test_a_mocap_cooker_is_drawn_where_the_task_put_it() -> None:
    """The duck's cooker is a mocap body, posed by `mocap_pos`, which the render copy did not
    carry: every frame drew it at its default pose (all duck demos before 2026-12-21), so
    moving it changed no pixel. Two seeds that place it differently must render it where
    each put it: the frames differ, and the copy's cooker is where the world's is."""
    task = load_task("duck_into_cooker")
    world = SimWorld(load_robot("fr3").sim_asset(), task)
    s = task.cameras.scene
    cam = MujocoCamera(world, SCENE_CAMERA, width=s.render_width, height=s.render_height,
                       fps=s.fps, depth=False, realtime=False)
    cooker = world.model.body(COOKER_BODY).id
    try:
        world.reset(3)
        before = cam.render_current()
        world.data.mocap_pos[world.model.body_mocapid[cooker]] += [0.0, 0.15, 0.0]
        mujoco.mj_forward(world.model, world.data)
        moved = cam.render_current()
        np.testing.assert_allclose(cam._shadow.xpos[cooker], world.data.xpos[cooker], atol=1e-9)
    finally:
        cam.stop()
    changed = np.abs(before.rgb.astype(int) - moved.rgb.astype(int)).max(axis=2) > 30
    assert changed.mean() > 0.002, f"moving the cooker 15 cm changed {changed.mean():.4f} of the frame"


def test_render_current_is_refused_on_a_realtime_camera(world: SimWorld) -> None:
    """A realtime camera renders on its own thread at its own cadence; a frame rendered beside
    that, of a state nobody holds still, would be a frame of no defined time."""
    cam = MujocoCamera(world, SCENE_CAMERA, width=32, height=24, fps=5.0, depth=False,
                       realtime=True)
    try:
        with pytest.raises(DriverError, match="render_current is for lockstep worlds"):
            cam.render_current()
    finally:
        cam.stop()
