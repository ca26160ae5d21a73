"""The simulated L515: intrinsics, Z16, noise statistics, dropout, latency and cadence."""

from __future__ import annotations

import asyncio

import numpy as np
import pytest

from vlaconf.drivers.description import load_robot
from vlaconf.drivers.mujoco_camera import MujocoCamera
from vlaconf.sim.l515_model import DEPTH_SCALE, NoiseModel, apply_noise, pinhole, resize_depth
from vlaconf.sim.scene import SCENE_CAMERA
from vlaconf.sim.task_config import load_task
from vlaconf.sim.world import SimWorld


def test_pinhole_intrinsics_of_the_l515_colour_stream() -> None:
    k = pinhole(1280, 720, 43.0)
    assert (k.width, k.height, k.ppx, k.ppy) == (1280, 720, 640.0, 360.0)
    # f = (H / 2) / tan(fovy / 2): 43 deg vertical over 720 rows
    assert k.fx == k.fy == pytest.approx(360 / np.tan(np.radians(21.5)))
    assert k.model == "none"


def test_depth_noise_matches_its_model() -> None:
    rng = np.random.default_rng(0)
    depth = np.full((400, 400), 1.0)
    noise = NoiseModel(depth_std_m=0.001, depth_std_rel=0.0015)
    _, z16 = apply_noise(np.zeros((400, 400, 3), np.uint8), depth, noise, rng)
    assert z16 is not None
    metres = z16.astype(np.float64) * DEPTH_SCALE
    assert metres.mean() == pytest.approx(1.0, abs=2e-4)
    assert metres.std() == pytest.approx(0.0025, rel=0.05)  # 1 mm + 1.5 mm/m at 1 m


def test_dropout_fraction_and_min_range() -> None:
    rng = np.random.default_rng(1)
    depth = np.full((300, 300), 0.8)
    depth[:10] = 0.2  # closer than the L515's 0.25 m: no return
    _, z16 = apply_noise(np.zeros((300, 300, 3), np.uint8), depth, NoiseModel(dropout=0.05), rng)
    assert z16 is not None
    assert np.all(z16[:10] == 0)
    assert np.mean(z16[10:] == 0) == pytest.approx(0.05, abs=0.01)


def test_rgb_noise_is_bounded_and_has_its_std() -> None:
    rgb = np.full((200, 200, 3), 128, np.uint8)
    out, none = apply_noise(rgb, None, NoiseModel(rgb_std=4.0), np.random.default_rng(2))
    assert none is None and out.dtype == np.uint8
    assert out.astype(float).std() == pytest.approx(4.0, rel=0.05)


def test_depth_resize_never_blends_surfaces() -> None:
    d = np.array([[0.5, 2.0], [0.5, 2.0]], np.float32)
    up = resize_depth(d, 8, 8)
    assert set(np.unique(up)) <= {0.5, 2.0}


@pytest.fixture(scope="module")
def world() -> SimWorld:
    return SimWorld(load_robot("fr3").sim_asset(), load_task("cup_on_table"))


def latest(cam: MujocoCamera, max_age: float = 1.0):  # type: ignore[no-untyped-def]
    return asyncio.run(cam.latest(max_age))


def test_latency_cadence_and_replay(world: SimWorld) -> None:
    noise = NoiseModel(rgb_std=3.0, depth_std_m=0.001, dropout=0.01)
    cam = MujocoCamera(world, SCENE_CAMERA, width=64, height=36, fps=30.0, depth=True,
                       realtime=False, render_size=(32, 18), latency=0.035, noise=noise)
    world.reset(5)
    world.advance(0.02)
    with pytest.raises(Exception, match="newest frame"):
        latest(cam)  # slot 0 is captured but not out before 35 ms
    world.advance(0.02)  # t = 0.04
    f0 = latest(cam)
    assert f0.timestamp == 0.0 and f0.rgb.shape == (36, 64, 3) and f0.depth is not None
    assert f0.intrinsics is not None and f0.intrinsics.width == 64
    world.advance(1 / 15)  # t ~ 0.107: newest available slot captured at 2/30 s
    f2 = latest(cam)
    assert f2.index == f0.index + 2 and f2.timestamp == pytest.approx(2 / 30, abs=world.dt)
    world.reset(5)  # same seed: same noise on the same frame
    world.advance(0.04)
    again = latest(cam)
    np.testing.assert_array_equal(again.rgb, f0.rgb)
    np.testing.assert_array_equal(again.depth, f0.depth)
    assert again.index > f2.index  # the device counter keeps counting
