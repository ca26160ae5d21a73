"""FrankaArm / FrankaGripper over franky-control against a real franky-sim server on loopback.

Each server binds a random 127.x.y.z address (all of 127/8 is loopback on Linux), so
runs never collide on libfranka's fixed ports 1337/1338. franky-sim never reports
reflex errors (its error flags are hard-coded false), so the fault path is driven
by a real libfranka error instead: the server freezes (no state packets), libfranka's
UDP receive times out in franky's motion thread and franky raises at the next poll.
"""

from __future__ import annotations

import asyncio
import random
import time
from collections.abc import Iterator

import franky
import numpy as np
import pytest

from vlaconf.drivers.base import DriverError, InvalidCommandError
from vlaconf.drivers.description import RobotDescription, load_robot
from vlaconf.drivers.franka import ArmFaultError, FrankaArm, FrankaGripper, error_names
from vlaconf.sim.hil_server import HilServer

from ..hil.pace import pace, skip_unless_judged

pytestmark = pytest.mark.hil


def _host() -> str:
    return f"127.{random.randint(60, 250)}.{random.randint(0, 255)}.{random.randint(1, 254)}"


@pytest.fixture(scope="module")
def robot() -> RobotDescription:
    return load_robot("fr3")


def _server(robot: RobotDescription) -> HilServer:
    srv = HilServer(host=_host(), initial_q=robot.home.tolist())
    srv.start()
    return srv


@pytest.fixture
def server(robot: RobotDescription) -> Iterator[HilServer]:
    srv = _server(robot)
    yield srv
    srv.stop()


@pytest.fixture
def arm(server: HilServer, robot: RobotDescription) -> Iterator[FrankaArm]:
    a = FrankaArm(server.host, robot.limits, dynamics_factor=robot.dynamics_factor,
                  command_timeout=0.2, realtime="ignore")
    yield a
    asyncio.run(a.hold())
    a.close()


async def _stream(arm: FrankaArm, targets: np.ndarray, hz: float = 15.0) -> list[np.ndarray]:
    measured = []
    for q in targets:
        await arm.command(q)
        await asyncio.sleep(1.0 / hz)
        measured.append((await arm.state()).q)
    return measured


def test_connection_failure_is_a_clear_driver_error(robot: RobotDescription) -> None:
    host = _host()  # nothing listens there
    with pytest.raises(DriverError, match=rf"cannot connect to the Franka at {host}: NetworkException"):
        FrankaArm(host, robot.limits, dynamics_factor=0.4, realtime="ignore")
    with pytest.raises(DriverError, match=rf"Franka Hand at {host}"):
        FrankaGripper(host, max_width=0.08, speed=0.05, force=40.0)


def test_reads_state_and_tracks_a_streamed_trajectory(arm: FrankaArm, server: HilServer,
                                                       robot: RobotDescription) -> None:
    assert arm._robot.relative_dynamics_factor.velocity == pytest.approx(robot.dynamics_factor)
    start = asyncio.run(arm.state())
    assert start.q.shape == (7,) and np.max(np.abs(start.q - robot.home)) < 0.02
    hz, n = 15.0, 45
    t = np.arange(n) / hz
    targets = np.tile(robot.home, (n, 1))
    targets[:, 0] += 0.25 * np.sin(2 * np.pi * 0.4 * t)
    targets[:, 3] += 0.15 * (1 - np.cos(2 * np.pi * 0.4 * t))
    before = (server.sim_time, time.monotonic())
    measured = np.array(asyncio.run(_stream(arm, targets, hz)))
    stream_pace = pace(before, (server.sim_time, time.monotonic()))
    assert arm.commands_sent == n and arm.fault is None and arm.watchdog_trips == 0
    # franky-sim's joint controller has no velocity feed-forward: it lags about 0.1 s
    # (FACTS.md). The measurement after each command follows the previous target.
    # Peak speed is 0.63 rad/s, so 0.1 s of lag is 0.06 rad; the bound leaves room for a
    # loaded CI machine (the 2-core box here measured 0.06-0.10 rad).
    err = np.abs(measured[3:, [0, 3]] - targets[2:-1, [0, 3]])
    print(f"tracking error vs the previous target: max {err.max():.3f} rad, mean {err.mean():.3f} rad, "
          f"server pace {stream_pace:.2f}x")
    if float(err.max()) >= 0.15:
        skip_unless_judged(stream_pace, f"tracked the stream {err.max():.3f} rad off")
    assert float(err.max()) < 0.15, err.max()
    assert np.ptp(measured[:, 0]) > 0.35  # it really moved


def test_invalid_targets_are_refused_and_nothing_moves(arm: FrankaArm, robot: RobotDescription) -> None:
    for bad in (np.full(7, np.nan), robot.home[:6], robot.limits.q_max + 0.1):
        with pytest.raises(InvalidCommandError):
            asyncio.run(arm.command(bad))
    assert arm.commands_sent == 0


def test_hold_brings_the_arm_to_rest(arm: FrankaArm, robot: RobotDescription) -> None:
    async def run() -> tuple[float, float]:
        q0 = (await arm.state()).q
        for i in range(1, 8):  # accelerate joint 1 away
            await arm.command(q0 + np.array([0.05 * i, 0, 0, 0, 0, 0, 0]))
            await asyncio.sleep(1 / 15)
        await arm.hold()
        await asyncio.sleep(1.0)
        s1 = await arm.state()
        await asyncio.sleep(0.3)
        s2 = await arm.state()
        return float(np.max(np.abs(s2.dq))), float(np.max(np.abs(s2.q - s1.q)))

    dq, drift = asyncio.run(run())
    assert dq < 0.02 and drift < 0.005


def test_watchdog_holds_when_targets_stop(arm: FrankaArm, robot: RobotDescription) -> None:
    async def run() -> float:
        q0 = (await arm.state()).q
        for i in range(1, 6):
            await arm.command(q0 + np.array([0, 0, 0, 0, 0.04 * i, 0, 0]))
            await asyncio.sleep(1 / 15)
        await asyncio.sleep(1.2)  # no target for far longer than command_timeout
        return float(np.max(np.abs((await arm.state()).dq)))

    assert asyncio.run(run()) < 0.02
    assert arm.watchdog_trips == 1


def test_libfranka_error_faults_the_arm_until_explicit_recovery(robot: RobotDescription) -> None:
    srv = _server(robot)
    arm = FrankaArm(srv.host, robot.limits, dynamics_factor=robot.dynamics_factor, realtime="ignore")
    try:
        async def run() -> None:
            q0 = (await arm.state()).q
            await arm.command(q0 + 0.05)
            await asyncio.sleep(0.3)  # the motion is running
            srv.freeze(2.0)  # the robot stops answering: libfranka's UDP receive times out
            await asyncio.sleep(2.3)
            with pytest.raises(ArmFaultError, match="NetworkException: libfranka: UDP receive: Timeout"):
                await arm.command(q0)
            assert arm.fault is not None and "UDP receive" in arm.fault
            await arm.hold()  # nothing to send; must not clear or raise
            with pytest.raises(ArmFaultError):  # still refused: no automatic recovery
                await arm.command(q0)
            await arm.recover()  # the operator's call: reconnects and recovers
            assert arm.fault is None
            await arm.command(q0)
            await asyncio.sleep(1.0)
            assert np.max(np.abs((await arm.state()).q - q0)) < 0.02

        asyncio.run(run())
    finally:
        arm.close()
        srv.stop()


def test_error_flags_are_reported_by_libfranka_name() -> None:
    errors = franky.Errors()
    assert error_names(errors) == []
    flags = list(errors.__getstate__())
    named = set()
    for i in range(len(flags)):
        one = [False] * len(flags)
        one[i] = True
        e = franky.Errors.__new__(franky.Errors)  # how pickle rebuilds one: the flags as state
        e.__setstate__(tuple(one))
        names = error_names(e)
        assert len(names) == 1
        named.add(names[0])
    assert {"joint_reflex", "cartesian_reflex", "joint_motion_generator_velocity_discontinuity"} <= named
    assert len(named) == len(flags)


def test_gripper_grasps_and_opens(server: HilServer, arm: FrankaArm) -> None:
    # franky-sim serves the hand (port 1338) once a robot client has connected (as a real FR3's
    # hand is only reachable while the robot is up): the arm connects first, as in hw_stack.
    g = FrankaGripper(server.host, max_width=0.08, speed=0.05, force=40.0, grasp_width=0.02,
                      epsilon_inner=0.005, epsilon_outer=0.045)

    async def run() -> None:
        with pytest.raises(InvalidCommandError):
            await g.command(float("nan"))
        w0 = (await g.state()).width
        await g.command(0.9)
        s = await g.state()
        assert s.command == pytest.approx(0.9) and s.width == pytest.approx(w0)  # in flight
        await g.command(1.0)  # same decision: nothing new is sent
        assert g.commands_sent == 1
        assert g.wait(3.0)
        assert (await g.state()).width < 0.025 and g.grasped is True  # nothing in the hand:
        await g.command(0.0)  # the fingers close to 0.02 m, inside the epsilon window
        assert g.wait(3.0)
        assert (await g.state()).width > 0.075
        assert g.commands_sent == 2

    try:
        asyncio.run(run())
    finally:
        g.close()
