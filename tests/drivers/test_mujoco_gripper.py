"""The simulated Franka Hand: speed-limited close and open, NaN refused, closure saturates."""

from __future__ import annotations

import asyncio

import numpy as np
import pytest

from vlaconf.drivers.base import Gripper, InvalidCommandError
from vlaconf.drivers.description import RobotDescription, load_robot
from vlaconf.drivers.mujoco_arm import MujocoArm
from vlaconf.drivers.mujoco_gripper import MujocoGripper
from vlaconf.sim.task_config import load_task
from vlaconf.sim.world import SimWorld

MAX_WIDTH = 0.08
MAX_SPEED = 0.1  # [m/s] both fingers together: 0.08 m takes 0.8 s


@pytest.fixture(scope="module")
def robot() -> RobotDescription:
    return load_robot("fr3")


@pytest.fixture(scope="module")
def world(robot: RobotDescription) -> SimWorld:
    w = SimWorld(robot.sim_asset(), load_task("cup_on_table"))
    # The arm holds at home, far above the cup: the fingers close on nothing.
    MujocoArm(w, robot.limits, dynamics_factor=robot.dynamics_factor, command_timeout=100.0)
    return w


@pytest.fixture(scope="module")
def gripper(world: SimWorld) -> MujocoGripper:
    return MujocoGripper(world, max_width=MAX_WIDTH, max_speed=MAX_SPEED)


@pytest.fixture
def fresh(world: SimWorld, gripper: MujocoGripper) -> MujocoGripper:
    world.reset(0)
    return gripper


def width(g: MujocoGripper) -> float:
    return asyncio.run(g.state()).width


def run(world: SimWorld, g: MujocoGripper, seconds: float) -> np.ndarray:
    out = []
    for _ in range(round(seconds / world.dt)):
        world.step(1)
        out.append(width(g))
    return np.array(out)


def test_protocol_and_initial_state(fresh: MujocoGripper, world: SimWorld) -> None:
    assert isinstance(fresh, Gripper)
    s = asyncio.run(fresh.state())
    assert s.width == pytest.approx(MAX_WIDTH, abs=1e-6)
    assert s.command == 0.0
    assert s.timestamp == world.time


def test_close_reaches_zero_at_max_speed(fresh: MujocoGripper, world: SimWorld) -> None:
    asyncio.run(fresh.command(1.0))
    assert asyncio.run(fresh.state()).command == 1.0
    widths = run(world, fresh, 1.5)
    t_closed = (np.argmax(widths < 1e-3) + 1) * world.dt
    assert widths.min() < 1e-3
    # 0.08 m at 0.1 m/s: 0.8 s (measured 0.85 s with the servo's lag).
    assert 0.75 <= t_closed <= 1.0, t_closed
    speed = np.abs(np.diff(widths)) / world.dt
    assert speed.max() <= MAX_SPEED * 1.05, speed.max()
    assert abs(widths[-1]) < 1e-3  # stays closed (near zero width; no object)


def test_open_reopens_to_max_width(fresh: MujocoGripper, world: SimWorld) -> None:
    asyncio.run(fresh.command(1.0))
    run(world, fresh, 1.5)
    asyncio.run(fresh.command(0.0))
    widths = run(world, fresh, 2.5)
    speed = np.abs(np.diff(widths)) / world.dt
    assert speed.max() <= MAX_SPEED * 1.05, speed.max()
    # The closed setpoint sits 10 mm below zero width (squeeze), so opening starts after
    # 0.2 s and then takes 0.8 s; measured > 0.078 m at 1.6 s, 0.0795 m at the end
    # (the fingers settle 0.5 mm inside their joint limit).
    t_open = (np.argmax(widths > 0.075) + 1) * world.dt
    assert 0.9 <= t_open <= 1.5, t_open
    assert widths[-1] == pytest.approx(MAX_WIDTH, abs=1e-3)


def test_half_closure_goes_half_way(fresh: MujocoGripper, world: SimWorld) -> None:
    asyncio.run(fresh.command(0.5))
    widths = run(world, fresh, 1.5)
    # closure 0.5: tendon setpoint halfway between 0.04 and -0.01 -> width 0.03 m.
    assert widths[-1] == pytest.approx(0.03, abs=2e-3)


@pytest.mark.parametrize("bad", [float("nan"), float("inf"), -float("inf")])
def test_non_finite_closure_refused(fresh: MujocoGripper, world: SimWorld, bad: float) -> None:
    asyncio.run(fresh.command(0.0))
    with pytest.raises(InvalidCommandError):
        asyncio.run(fresh.command(bad))
    assert asyncio.run(fresh.state()).command == 0.0  # previous command kept
    widths = run(world, fresh, 0.3)
    assert widths.min() > MAX_WIDTH - 1e-3  # did not move


@pytest.mark.parametrize(("value", "saturated"), [(1.7, 1.0), (-0.4, 0.0), (0.25, 0.25)])
def test_closure_saturates_to_unit_interval(fresh: MujocoGripper, value: float,
                                            saturated: float) -> None:
    asyncio.run(fresh.command(value))
    assert asyncio.run(fresh.state()).command == saturated


def test_reset_reopens(fresh: MujocoGripper, world: SimWorld) -> None:
    asyncio.run(fresh.command(1.0))
    run(world, fresh, 1.2)
    world.reset(1)
    s = asyncio.run(fresh.state())
    assert s.command == 0.0 and s.width == pytest.approx(MAX_WIDTH, abs=1e-6)
    widths = run(world, fresh, 0.3)
    assert widths.min() > MAX_WIDTH - 1e-3
