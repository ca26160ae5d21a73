"""Composition of a real robot (`--robot fr3 --robot-ip IP`): franky drivers, zenoh camera, wall clock.

The loop sees the same `Arm`/`Gripper`/`Camera`/`Clock`/`Environment` as in sim:
- arm and hand: `FrankaArm`/`FrankaGripper` over libfranka's protocol (a real FR3,
  or franky-sim behind `python -m vlaconf.sim.hil_server`); a loopback `robot_ip`
  means a simulator, so libfranka's real-time kernel check is relaxed only there;
- camera (`camera_source`): `"zenoh"` (the HIL default) takes frames over zenoh
  (`vlaconf/<robot>/sim/camera/<name>` from the HIL server); `"l515"` opens the
  RealSense L515 on this host (`drivers/l515.py`, config `L515Config`) as the scene camera;
- environment: with a HIL server (`hil=True`), reset and success come from the
  server's own task over zenoh (`HilEnvironment`); on hardware nobody judges
  success in-process, so episodes are unlabelled (`UnlabelledEnvironment`).
"""

from __future__ import annotations

import json
import logging
import threading
import time
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any, Literal

import numpy as np
import zenoh

from vlaconf.drivers.base import Camera, DriverError
from vlaconf.drivers.description import RobotDescription
from vlaconf.drivers.franka import FrankaArm, FrankaGripper, is_loopback
from vlaconf.drivers.zenoh_camera import ZenohCamera
from vlaconf.policies.base import Policy
from vlaconf.policies.experts import build_expert
from vlaconf.runtime.clock import RealtimeClock
from vlaconf.runtime.config import LoopConfig
from vlaconf.sim.hil_protocol import SCENE_CAMERA, STATUS_VERSION, sim_key, zenoh_config
from vlaconf.sim.task_config import BaseTaskConfig
from vlaconf.sim.world import SimWorld

if TYPE_CHECKING:
    from vlaconf.drivers.l515 import L515Config

log = logging.getLogger(__name__)
CameraSource = Literal["zenoh", "l515"]
CAMERA_SOURCES: tuple[CameraSource, ...] = ("zenoh", "l515")
DEFAULT_ZENOH = "tcp/127.0.0.1:7447"
STATUS_MAX_AGE_S = 0.5  # older task status than this is no judgement (success() -> None)


class UnlabelledEnvironment:
    """Hardware without a judge: nothing to reset in software, success unknown (an operator labels it)."""

    async def reset(self, seed: int) -> None:
        return None

    def success(self) -> bool | None:
        return None

    def privileged(self) -> dict[str, np.ndarray]:
        return {}


class HilEnvironment:
    """Reset and success from the HIL server's task over zenoh (`vlaconf/<robot>/sim/{reset,status}`)."""

    def __init__(self, session: zenoh.Session, robot: str, *, timeout: float = 3.0):
        self._session = session
        self._robot = robot
        self._timeout = timeout
        self._lock = threading.Lock()
        self._status: dict[str, Any] | None = None
        self._received = 0.0
        self._sub = session.declare_subscriber(sim_key(robot, "status"), self._on_status)

    def _on_status(self, sample: zenoh.Sample) -> None:
        try:
            msg = json.loads(sample.payload.to_bytes())
        except ValueError:
            return
        if isinstance(msg, dict) and msg.get("v") == STATUS_VERSION:
            with self._lock:
                self._status, self._received = msg, time.monotonic()

    async def reset(self, seed: int) -> None:
        t_req = time.time()
        replies = list(self._session.get(sim_key(self._robot, "reset"), payload=json.dumps({"seed": seed}),
                                         timeout=self._timeout))
        oks = [r.ok for r in replies if r.ok is not None]
        if not oks:
            raise DriverError(f"HIL server for {self._robot!r} did not answer the reset query "
                              f"on {sim_key(self._robot, 'reset')} (is it running and reachable?)")
        answer = json.loads(oks[0].payload.to_bytes())
        if not answer.get("ok"):
            raise DriverError(f"HIL server refused the reset: {answer}")
        deadline = time.monotonic() + self._timeout
        while time.monotonic() < deadline:  # the first status judged after the reset
            with self._lock:
                st = self._status
            if st is not None and st.get("seed") == seed and st.get("wall_time", 0.0) > t_req:
                return
            time.sleep(0.01)
        raise DriverError(f"no task status from the HIL server within {self._timeout} s of the reset")

    def _fresh(self) -> dict[str, Any] | None:
        with self._lock:
            if self._status is None or time.monotonic() - self._received > STATUS_MAX_AGE_S:
                return None
            return self._status

    def success(self) -> bool | None:
        st = self._fresh()
        return None if st is None else bool(st["success"])

    def sim_clock(self) -> tuple[float, float] | None:
        """(sim_time of the newest status however old, time.monotonic() now) [s]; None before
        any status. Two samples give the server's pace, sim seconds per wall second (1.0 on a
        host that keeps up; a server that stalled has published nothing new, which counts)."""
        with self._lock:
            st = self._status
        if st is None:
            return None
        return float(st["sim_time"]), time.monotonic()

    def privileged(self) -> dict[str, np.ndarray]:
        st = self._fresh()
        if st is None:
            return {}
        return {k: np.asarray(v, dtype=np.float64) for k, v in st["privileged"].items()}

    def close(self) -> None:
        self._sub.undeclare()  # type: ignore[no-untyped-call]


@dataclass
class HwStack:
    arm: FrankaArm
    gripper: FrankaGripper
    cameras: list[Camera]
    clock: RealtimeClock
    env: HilEnvironment | UnlabelledEnvironment
    session: zenoh.Session | None = None
    _closers: list[Any] = field(default_factory=list)

    def close(self) -> None:
        for cam in self.cameras:
            cam.stop()
        if isinstance(self.env, HilEnvironment):
            self.env.close()
        self.gripper.close()
        self.arm.close()
        if self.session is not None:
            self.session.close()  # type: ignore[no-untyped-call]


def build_hw_stack(robot: RobotDescription, task: BaseTaskConfig, loop: LoopConfig, *, robot_ip: str,
                   hil: bool, zenoh_connect: list[str] | None = None, robot_key: str | None = None,
                   camera: bool = True, camera_source: CameraSource = "zenoh",
                   l515: L515Config | None = None) -> HwStack:
    """Connect to the robot at `robot_ip` (arm first: the hand is served once the robot is up).

    camera_source: where the scene camera's frames come from (module docstring); `l515`: its
    config (default `L515Config()`). Cameras are started here: a camera that cannot start
    (no L515, wrong serial) closes what was opened and raises its `DriverError`.
    """
    if camera_source not in CAMERA_SOURCES:
        raise ValueError(f"camera_source must be one of {CAMERA_SOURCES}, got {camera_source!r}")
    realtime = "ignore" if is_loopback(robot_ip) else "enforce"
    arm = FrankaArm(robot_ip, robot.limits, dynamics_factor=robot.dynamics_factor,
                    command_timeout=loop.watchdog_timeout_s, realtime=realtime)
    gripper: FrankaGripper | None = None
    session: zenoh.Session | None = None
    cameras: list[Camera] = []
    env: HilEnvironment | UnlabelledEnvironment = UnlabelledEnvironment()
    try:
        gripper = FrankaGripper(robot_ip, max_width=robot.gripper_max_width,
                                speed=robot.gripper_max_speed, force=min(40.0, robot.gripper_max_force))
        key = robot_key or robot.name
        if hil or (camera and camera_source == "zenoh"):
            session = zenoh.open(zenoh_config(connect=zenoh_connect or [DEFAULT_ZENOH]))
        if camera and task.cameras.scene.enabled:
            cameras.append(_scene_camera(camera_source, session, key, l515))
        if session is not None and hil:
            env = HilEnvironment(session, key)
        for cam in cameras:
            cam.start()
    except BaseException:
        _close_partial(cameras, env, session, gripper)
        arm.close()
        raise
    return HwStack(arm=arm, gripper=gripper, cameras=cameras, clock=RealtimeClock(loop.period), env=env,
                   session=session)


def _scene_camera(source: CameraSource, session: zenoh.Session | None, key: str,
                  l515: L515Config | None) -> Camera:
    if source == "l515":  # imported here: pyrealsense2 is the `realsense` extra
        from vlaconf.drivers.l515 import L515Camera, L515Config

        return L515Camera(l515 or L515Config(), name=SCENE_CAMERA)
    assert session is not None
    return ZenohCamera(session, sim_key(key, "camera", SCENE_CAMERA), name=SCENE_CAMERA)


def _close_partial(cameras: list[Camera], env: HilEnvironment | UnlabelledEnvironment,
                   session: zenoh.Session | None, gripper: FrankaGripper | None) -> None:
    """Undo a half-built stack (the arm is closed by the caller)."""
    for cam in cameras:
        cam.stop()
    if isinstance(env, HilEnvironment):
        env.close()
    if session is not None:
        session.close()  # type: ignore[no-untyped-call]
    if gripper is not None:
        gripper.close()


def build_hw_policy(name: str, robot: RobotDescription, task: BaseTaskConfig) -> Policy:
    """`scripted`: the task's expert. Its `SimWorld` only supplies the task config and home pose
    (never stepped); the object state it plans from is `Observation.sim_state`, which
    `HilEnvironment.privileged()` fills from the HIL server (so scripted runs need `hil`)."""
    if name == "scripted":
        return build_expert(SimWorld(robot.sim_asset(), task), robot.build_pinocchio(), robot.tcp_frame)
    raise ValueError(f"unknown policy {name!r} for --robot (known: scripted)")
