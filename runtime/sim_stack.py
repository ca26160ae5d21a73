"""Composition of the simulated robot: world, drivers, environment, clock and policy.

The loop sees only the `Arm`/`Gripper`/`Camera` protocols, a `Clock`, an
`Environment` and a `Policy`; this module is where the sim versions are chosen.
The hardware composition (franky, pyrealsense2) lives beside it.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from vlaconf.drivers.base import Camera
from vlaconf.drivers.description import RobotDescription
from vlaconf.drivers.mujoco_arm import MujocoArm
from vlaconf.drivers.mujoco_camera import MujocoCamera
from vlaconf.drivers.mujoco_gripper import MujocoGripper
from vlaconf.policies.base import Policy
from vlaconf.policies.experts import build_expert, expert_tasks
from vlaconf.policies.noisy_expert import ExpertNoise, NoisyExpert
from vlaconf.runtime.assist import AssistHook
from vlaconf.runtime.clock import Clock, LockstepClock, RealtimeClock
from vlaconf.runtime.config import LoopConfig
from vlaconf.runtime.episode import LoopHook
from vlaconf.runtime.sources import ConfidenceSource
from vlaconf.sim.scene import SCENE_CAMERA, WRIST_CAMERA
from vlaconf.sim.task_config import StreamConfig, TaskConfig
from vlaconf.sim.world import RealtimeRunner, SimWorld
from vlaconf.supervisor.config import load_supervisor_config
from vlaconf.supervisor.safety import SafetyFilter, SafetyFilterHook
from vlaconf.teleop.leader import Leader
from vlaconf.teleop.sim_leader import SimLeader

POLICIES = ("scripted", "noisy", "builtin")


class SimEnvironment:
    """Resets the world per episode and judges success with the task's predicate."""

    def __init__(self, world: SimWorld, runner: RealtimeRunner | None):
        self.world = world
        self.runner = runner

    async def reset(self, seed: int) -> None:
        # Physics must not step while the world is reset, and the runner's time base restarts.
        if self.runner is not None:
            self.runner.stop()
        self.world.reset(seed)
        if self.runner is not None:
            self.runner.start()

    def success(self) -> bool | None:
        return self.world.status().success

    def privileged(self) -> dict[str, np.ndarray]:
        return self.world.privileged_state()

    def close(self) -> None:
        if self.runner is not None:
            self.runner.stop()


@dataclass
class SimStack:
    world: SimWorld
    arm: MujocoArm
    gripper: MujocoGripper
    cameras: list[Camera]
    clock: Clock
    env: SimEnvironment

    def close(self) -> None:
        self.env.close()
        for cam in self.cameras:
            cam.stop()


def build_sim_stack(robot: RobotDescription, task: TaskConfig, loop: LoopConfig, *,
                    realtime: bool) -> SimStack:
    world = SimWorld(robot.sim_asset(), task)
    arm = MujocoArm(world, robot.limits, dynamics_factor=robot.dynamics_factor,
                    command_timeout=loop.watchdog_timeout_s)
    gripper = MujocoGripper(world, max_width=robot.gripper_max_width,
                            max_speed=robot.gripper_max_speed)
    cameras: list[Camera] = []
    configs: tuple[tuple[str, StreamConfig], ...] = (
        (SCENE_CAMERA, task.cameras.scene), (WRIST_CAMERA, task.cameras.wrist))
    for name, cfg in configs:
        if cfg.enabled:
            cameras.append(_camera(world, name, cfg, realtime))
    runner = RealtimeRunner(world) if realtime else None
    clock: Clock
    if realtime:
        clock = RealtimeClock(loop.period, now=lambda: world.time)
    else:
        clock = LockstepClock(loop.period, world.advance, lambda: world.time)
    for cam in cameras:
        cam.start()
    return SimStack(world=world, arm=arm, gripper=gripper, cameras=cameras, clock=clock,
                    env=SimEnvironment(world, runner))


def _camera(world: SimWorld, name: str, cam: StreamConfig,
            realtime: bool) -> MujocoCamera:
    return MujocoCamera.from_config(world, name, cam, realtime=realtime)


def build_hooks(robot: RobotDescription, loop: LoopConfig, supervisor_config: str | None = None,
                assist: AssistSpec | None = None) -> list[LoopHook]:
    """The loop's hooks, in order: the assisted handoff (when asked for), then the safety
    filter, last, so it sees every command that would be sent, whatever its source."""
    cfg = load_supervisor_config(supervisor_config)
    safety = SafetyFilter(robot, cfg.safety, period_s=loop.period)
    hooks: list[LoopHook] = []
    if assist is not None:
        hooks.append(AssistHook(cfg, robot.limits, assist.leader, assist.source,
                                period_s=loop.period, safety=safety))
    hooks.append(SafetyFilterHook(safety))
    return hooks


@dataclass
class AssistSpec:
    """What `--assist` needs: the teleoperator's leader and where confidence comes from."""

    leader: Leader
    source: ConfidenceSource


def sim_leader(stack: SimStack, robot: RobotDescription) -> Leader:
    """The simulated teleoperator: the task's scripted expert moving a leader arm."""
    return SimLeader(build_expert(stack.world, robot.build_pinocchio(), robot.tcp_frame))


def build_policy(name: str, stack: SimStack, robot: RobotDescription,
                 checkpoint: Path | None = None, noise_scale: float = 0.0,
                 expert_noise: ExpertNoise | None = None) -> Policy:
    """`scripted`: the task's expert; `noisy`: the expert with injected joint noise and a
    key-point feature tap (`NoisyExpert`, `expert_noise`); `builtin`: the built-in VLA from
    `checkpoint`, its flow started from `noise_scale` times the trained noise (BuiltinVLA)."""
    if name == "builtin":
        if checkpoint is None:
            raise ValueError("--policy builtin needs --checkpoint PATH (vlaconf-policy train)")
        from vlaconf.policies.builtin_vla import BuiltinVLA

        return BuiltinVLA(checkpoint, flow_steps=10, threads=1, noise_scale=noise_scale)
    if name == "scripted":
        return build_expert(stack.world, robot.build_pinocchio(), robot.tcp_frame)
    if name == "noisy":
        return NoisyExpert(build_expert(stack.world, robot.build_pinocchio(), robot.tcp_frame),
                           task=stack.world.task_config.name, tasks=expert_tasks(),
                           noise=expert_noise)
    raise ValueError(f"unknown policy {name!r} (known: {', '.join(POLICIES)})")
