"""The simulated arm: reaches targets within the scaled limits, refuses bad targets,
holds on the watchdog and on `hold()`, and tracks a streamed trajectory."""

from __future__ import annotations

import asyncio
from collections.abc import Iterator

import numpy as np
import pytest

from vlaconf.drivers.base import Arm, InvalidCommandError
from vlaconf.drivers.description import JointLimits, RobotDescription, load_robot
from vlaconf.drivers.mujoco_arm import MujocoArm
from vlaconf.sim.task_config import load_task
from vlaconf.sim.world import SimWorld

# A target far enough from home that the motion lasts well over a second at dynamics 0.4.
DELTA = np.array([0.4, -0.3, 0.3, 0.3, -0.4, 0.3, 0.5])
# Measured joint velocity may exceed the planner's (which is exactly at the scaled limit
# on the limiting joint) by the position servo's tracking error: measured up to 3.2 %
# on joint 2 (0.013 rad/s over 0.4 rad/s). 5 % still fails for an unscaled (x2.5) limit.
SERVO_VEL_MARGIN = 1.05


@pytest.fixture(scope="module")
def robot() -> RobotDescription:
    return load_robot("fr3")


@pytest.fixture(scope="module")
def world(robot: RobotDescription) -> SimWorld:
    return SimWorld(robot.sim_asset(), load_task("cup_on_table"))


@pytest.fixture(scope="module")
def arm(world: SimWorld, robot: RobotDescription) -> MujocoArm:
    return MujocoArm(world, robot.limits, dynamics_factor=robot.dynamics_factor,
                     command_timeout=0.2)


@pytest.fixture
def fresh(world: SimWorld, arm: MujocoArm) -> Iterator[MujocoArm]:
    """Reset world and arm; restore the watchdog timeout afterwards."""
    world.reset(0)
    arm.command_timeout = 0.2
    yield arm
    arm.command_timeout = 0.2


@pytest.fixture(scope="module")
def scaled(robot: RobotDescription) -> JointLimits:
    return robot.limits.scaled(robot.dynamics_factor)


def q_of(world: SimWorld) -> np.ndarray:
    return world.data.qpos[world.arm_qpos].copy()


def dq_of(world: SimWorld) -> np.ndarray:
    return world.data.qvel[world.arm_dof].copy()


def cmd(arm: MujocoArm, q: object) -> None:
    asyncio.run(arm.command(q))  # type: ignore[arg-type]


def braking_bound(dq: np.ndarray, lim: JointLimits) -> np.ndarray:
    """Upper bound [rad] on each joint's travel while braking from `dq` to rest.

    The hold brakes all joints together (phase-synchronised, as franky's motions do),
    so it lasts as long as the slowest joint needs: T = max(v / a + a / j). Decelerating
    monotonically, joint i travels at most v_i * T; 5 mrad on top for the servo's lag.
    """
    v = np.abs(dq)
    t_stop = float(np.max(v / lim.ddq_max + lim.ddq_max / lim.jerk_max))
    return v * t_stop + 5e-3


def test_protocol(arm: MujocoArm, robot: RobotDescription) -> None:
    assert isinstance(arm, Arm)
    assert arm.limits is robot.limits


def test_state_reports_world(fresh: MujocoArm, world: SimWorld, robot: RobotDescription) -> None:
    s = asyncio.run(fresh.state())
    np.testing.assert_allclose(s.q, robot.home, atol=1e-12)
    assert s.q.shape == s.dq.shape == (7,)
    assert s.timestamp == world.time == 0.0
    world.step(5)
    assert asyncio.run(fresh.state()).timestamp == pytest.approx(5 * world.dt)


def test_reaches_target_within_scaled_velocity_limits(
        fresh: MujocoArm, world: SimWorld, robot: RobotDescription, scaled: JointLimits) -> None:
    fresh.command_timeout = 100.0  # one command, no watchdog
    target = robot.home + DELTA
    cmd(fresh, target)
    max_ratio = np.zeros(7)
    for _ in range(1500):  # 3 s
        world.step(1)
        max_ratio = np.maximum(max_ratio, np.abs(dq_of(world)) / scaled.dq_max)
    assert np.max(np.abs(q_of(world) - target)) < 1e-3
    assert np.max(np.abs(dq_of(world))) < 1e-3
    assert np.all(max_ratio <= SERVO_VEL_MARGIN), max_ratio
    # The move is limit-bound: the planner really uses (almost all of) the scaled velocity.
    assert np.max(max_ratio) > 0.9
    assert fresh.watchdog_trips == 0


@pytest.mark.parametrize(
    "bad",
    [
        np.full(7, np.nan),
        np.array([0.0, -0.7854, 0.0, -2.3562, np.inf, 1.5708, 0.7854]),
        np.array([0.0, -0.7854, 0.0, -2.3562, 0.0, 1.5708, -np.inf]),
        np.zeros(6),
        np.zeros(8),
        np.zeros((7, 1)),
        np.array([0.0, -0.7854, 0.0, 0.0, 0.0, 1.5708, 0.7854]),  # J4 above its -0.1169 max
        np.array([0.0, -0.7854, 0.0, -2.3562, 0.0, 0.2, 0.7854]),  # J6 below its 0.4398 min
        np.array([3.0, -0.7854, 0.0, -2.3562, 0.0, 1.5708, 0.7854]),
    ],
    ids=["nan", "inf", "-inf", "short", "long", "column", "j4-high", "j6-low", "j1-high"],
)
def test_invalid_target_refused_and_previous_target_kept(
        bad: np.ndarray, world: SimWorld, fresh: MujocoArm, robot: RobotDescription) -> None:
    arm = fresh
    arm.command_timeout = 100.0
    target = robot.home + 0.5 * DELTA
    # Reference run: one good command.
    world.reset(0)
    cmd(arm, target)
    world.step(100)
    q_ref = q_of(world)
    # Same run with bad commands interleaved: bit-identical motion.
    world.reset(0)
    cmd(arm, target)
    for _ in range(4):
        with pytest.raises(InvalidCommandError):
            cmd(arm, bad)
        world.step(25)
    np.testing.assert_array_equal(q_of(world), q_ref)


def test_invalid_target_does_not_move_resting_arm(fresh: MujocoArm, world: SimWorld,
                                                  robot: RobotDescription) -> None:
    with pytest.raises(InvalidCommandError, match="joint 4"):
        cmd(fresh, np.array([0.0, -0.7854, 0.0, 0.5, 0.0, 1.5708, 0.7854]))
    world.step(250)
    assert np.max(np.abs(q_of(world) - robot.home)) < 1e-4
    assert np.max(np.abs(dq_of(world))) < 1e-3


def test_invalid_commands_do_not_feed_the_watchdog(fresh: MujocoArm, world: SimWorld,
                                                   robot: RobotDescription) -> None:
    trips0 = fresh.watchdog_trips
    cmd(fresh, robot.home + DELTA)
    for _ in range(20):  # 0.4 s of refused commands
        with pytest.raises(InvalidCommandError):
            cmd(fresh, np.full(7, np.nan))
        world.step(10)
    assert fresh.watchdog_trips == trips0 + 1


def test_watchdog_trips_and_arm_comes_to_rest(fresh: MujocoArm, world: SimWorld,
                                              robot: RobotDescription, scaled: JointLimits) -> None:
    target = robot.home + DELTA
    trips0 = fresh.watchdog_trips
    cmd(fresh, target)
    t_cmd = world.time
    t_trip = q_trip = None
    for _ in range(500):  # 1 s: the commanded move would last longer than that
        world.step(1)
        if t_trip is None and fresh.watchdog_trips > trips0:
            t_trip, q_trip, dq_trip = world.time, q_of(world), dq_of(world)
            assert np.max(np.abs(dq_trip)) > 0.1  # it was moving when it tripped
    assert t_trip is not None and q_trip is not None
    assert fresh.watchdog_trips == trips0 + 1  # once, not every step
    assert fresh.command_timeout < t_trip - t_cmd <= fresh.command_timeout + 2 * world.dt
    world.step(500)
    assert np.max(np.abs(dq_of(world))) < 1e-3
    q_rest = q_of(world)
    assert np.all(np.abs(q_rest - q_trip) < braking_bound(dq_trip, scaled))
    assert np.min(np.abs(q_rest - target)[np.abs(DELTA) > 0]) > 0.1  # it did not go on
    # It stays there.
    world.step(250)
    assert np.max(np.abs(q_of(world) - q_rest)) < 1e-4


def test_streaming_commands_do_not_trip_watchdog(fresh: MujocoArm, world: SimWorld,
                                                 robot: RobotDescription) -> None:
    trips0 = fresh.watchdog_trips
    for k in range(45):  # 3 s at 15 Hz, holding the same target
        cmd(fresh, robot.home + 0.2 * DELTA * min(1.0, k / 10))
        world.advance(1 / 15)
    assert fresh.watchdog_trips == trips0
    assert np.max(np.abs(q_of(world) - (robot.home + 0.2 * DELTA))) < 1e-3


def test_new_command_after_watchdog_resumes(fresh: MujocoArm, world: SimWorld,
                                            robot: RobotDescription) -> None:
    trips0 = fresh.watchdog_trips
    cmd(fresh, robot.home + 0.3 * DELTA)
    world.step(300)
    assert fresh.watchdog_trips == trips0 + 1
    fresh.command_timeout = 100.0
    target = robot.home + 0.3 * DELTA
    cmd(fresh, target)
    world.step(1000)
    assert np.max(np.abs(q_of(world) - target)) < 1e-3


def test_hold_brings_moving_arm_to_rest(fresh: MujocoArm, world: SimWorld,
                                        robot: RobotDescription, scaled: JointLimits) -> None:
    fresh.command_timeout = 100.0
    trips0 = fresh.watchdog_trips
    target = robot.home + DELTA
    cmd(fresh, target)
    world.step(200)  # 0.4 s: at cruise velocity
    dq_hold = dq_of(world)
    assert np.max(np.abs(dq_hold)) > 0.2
    q_hold = q_of(world)
    asyncio.run(fresh.hold())
    world.step(500)
    assert np.max(np.abs(dq_of(world))) < 1e-3
    q_rest = q_of(world)
    assert np.all(np.abs(q_rest - q_hold) < braking_bound(dq_hold, scaled))
    assert np.min(np.abs(q_rest - target)[np.abs(DELTA) > 0]) > 0.05
    assert fresh.watchdog_trips == trips0  # an explicit hold is not a watchdog trip
    world.step(250)
    assert np.max(np.abs(q_of(world) - q_rest)) < 1e-4


def test_streamed_smooth_trajectory_is_tracked(fresh: MujocoArm, world: SimWorld,
                                               robot: RobotDescription,
                                               scaled: JointLimits) -> None:
    """A 0.25 Hz sine per joint, streamed at 15 Hz, each target meant for the next tick.

    Peak velocity is at most 0.47 of the scaled limit and acceleration 0.19. The
    planner arrives at each target exactly one tick later with the finite-difference
    velocity, so the error is the jerk-limited segment's deviation from the sine
    between ticks (~ a*w^2*T^2/8 = 4e-4 rad) plus the servo's lag (< 8e-4 rad
    measured): 7.8e-4 rad measured after a 0.5 s start (the first target has no
    feed-forward). A one-tick lag would be amp * w * T = 0.03 rad; bound: 2e-3 rad.
    """
    amp = np.array([0.15, 0.1, 0.15, 0.15, 0.2, 0.15, 0.3])
    w = 2 * np.pi * 0.25
    assert np.all(amp * w < 0.5 * scaled.dq_max)
    assert np.all(amp * w**2 < 0.5 * scaled.ddq_max)

    def ref(t: float) -> np.ndarray:
        return robot.home + amp * np.sin(w * t)

    trips0 = fresh.watchdog_trips
    n = round(1 / 15 / world.dt)
    errs = []
    for _ in range(60):  # 4 s
        cmd(fresh, ref(world.time + n * world.dt))
        for _ in range(n):
            world.step(1)
            errs.append(np.max(np.abs(q_of(world) - ref(world.time))))
    settled = np.array(errs)[round(0.5 / world.dt):]
    assert settled.max() < 2e-3, settled.max()
    assert fresh.watchdog_trips == trips0
