"""The scripted towel expert: chunk format, refusals, a fold through the real control loop,
and a fresh expert taking over mid-fold."""

from __future__ import annotations

import asyncio

import numpy as np
import pytest

from vlaconf.drivers.description import RobotDescription, load_robot
from vlaconf.drivers.mujoco_arm import MujocoArm
from vlaconf.drivers.mujoco_gripper import MujocoGripper
from vlaconf.policies.base import Observation, Policy
from vlaconf.policies.scripted_towel import ScriptedTowelExpert
from vlaconf.runtime.config import LoopConfig
from vlaconf.runtime.episode import EpisodeSpec
from vlaconf.runtime.loop import ControlLoop
from vlaconf.runtime.sim_stack import build_policy, build_sim_stack
from vlaconf.sim.task_config import load_task
from vlaconf.sim.world import SimWorld

CONTROL_DT = 1 / 15
EXECUTE = 8  # re-infer every 8 steps, as the runtime does


class Rig:
    """World, drivers and an expert in a minimal lockstep loop (no runtime)."""

    def __init__(self, robot: RobotDescription) -> None:
        self.robot = robot
        self.world = SimWorld(robot.sim_asset(), load_task("fold_towel"))
        self.arm = MujocoArm(self.world, robot.limits, dynamics_factor=robot.dynamics_factor)
        self.gripper = MujocoGripper(self.world, max_width=robot.gripper_max_width,
                                     max_speed=robot.gripper_max_speed)
        self.pin_model = robot.build_pinocchio()
        self.phases: list[str] = []

    def expert(self) -> ScriptedTowelExpert:
        return ScriptedTowelExpert(self.world, self.pin_model, self.robot.tcp_frame)

    async def observe(self, k: int) -> Observation:
        s = await self.arm.state()
        g = await self.gripper.state()
        return Observation(q=s.q, dq=s.dq, gripper_width=g.width, gripper_command=g.command,
                           instruction="", step=k, timestamp=s.timestamp,
                           sim_state=self.world.privileged_state())

    async def _run(self, pol: ScriptedTowelExpert, k_start: int, steps: int,
                   stop_phase: str | None) -> int | None:
        chunk = None
        k0 = k_start
        for k in range(k_start, k_start + steps):
            if chunk is None or k - k0 >= EXECUTE:
                chunk = pol.infer(await self.observe(k)).actions
                k0 = k
                self.phases.append(pol.phase)
                if stop_phase is not None and pol.phase == stop_phase:
                    return k
            row = chunk[k - k0]
            await self.arm.command(row[:7])
            await self.gripper.command(float(row[7]))
            self.world.advance(CONTROL_DT)
            if stop_phase is None and self.world.status().success:
                return k
        return None

    def run(self, pol: ScriptedTowelExpert, *, k_start: int = 0, steps: int = 450,
            stop_phase: str | None = None) -> int | None:
        """Success step (or the step `stop_phase` was first planned); None if neither."""
        return asyncio.run(self._run(pol, k_start, steps, stop_phase))


@pytest.fixture(scope="module")
def robot() -> RobotDescription:
    return load_robot("fr3")


@pytest.fixture(scope="module")
def rig(robot: RobotDescription) -> Rig:
    return Rig(robot)


def test_protocol_metadata_and_first_chunk(rig: Rig, robot: RobotDescription) -> None:
    pol = rig.expert()
    assert isinstance(pol, Policy)
    md = pol.metadata
    assert md.chunk == 16 and md.control_hz == 15.0 and not md.uses_images
    rig.world.reset(0)
    rows = pol.infer(asyncio.run(rig.observe(0))).actions
    assert pol.phase == "reach"
    assert rows.shape == (16, 8) and np.all(np.isfinite(rows))
    lim = robot.limits
    assert np.all(rows[:, :7] >= lim.q_min) and np.all(rows[:, :7] <= lim.q_max)
    assert np.all(rows[:, 7] == pol.config.preshape)
    step = np.abs(np.diff(rows[:, :7], axis=0))
    assert np.all(step <= lim.dq_max * CONTROL_DT)


def test_refuses_without_sim_state_or_for_another_task(rig: Rig, robot: RobotDescription) -> None:
    pol = rig.expert()
    rig.world.reset(0)
    obs = asyncio.run(rig.observe(0))
    bare = Observation(q=obs.q, dq=obs.dq, gripper_width=obs.gripper_width,
                       gripper_command=obs.gripper_command, instruction="", step=0,
                       timestamp=obs.timestamp)
    with pytest.raises(ValueError, match="towel_verts"):
        pol.infer(bare)
    cup = SimWorld(robot.sim_asset(), load_task("cup_on_table"))
    with pytest.raises(TypeError, match="fold_towel"):
        ScriptedTowelExpert(cup, rig.pin_model, robot.tcp_frame)


@pytest.mark.slow
def test_folds_through_the_control_loop(robot: RobotDescription) -> None:
    task = load_task("fold_towel")
    cfg = LoopConfig()
    stack = build_sim_stack(robot, task, cfg, realtime=False)
    loop = ControlLoop(arm=stack.arm, gripper=stack.gripper, cameras=stack.cameras,
                       policy=build_policy("scripted", stack, robot), clock=stack.clock,
                       env=stack.env, config=cfg)
    try:
        spec = EpisodeSpec(index=0, seed=5, task=task.name, instruction=task.instruction,
                           start_pose=robot.home, time_limit_s=task.time_limit_s)
        result = asyncio.run(loop.run_episode(spec))
        status = stack.world.status()
    finally:
        loop.close()
        stack.close()
    assert result.success, status


@pytest.mark.slow
@pytest.mark.parametrize("handoff", ["squeeze", "lower"])
def test_fresh_expert_takes_over_mid_fold(rig: Rig, handoff: str) -> None:
    rig.world.reset(2)
    rig.phases = []
    k = rig.run(rig.expert(), stop_phase=handoff)
    assert k is not None, f"first expert never reached {handoff!r}: {rig.phases}"
    if handoff == "lower":
        assert not rig.world.status().released  # the corner is in the closed hand
    rig.phases = []
    done = rig.run(rig.expert(), k_start=k, steps=450 - k)
    assert done is not None, f"takeover at {handoff!r} did not fold: {rig.phases}"
    assert rig.phases[0] == handoff  # the fresh expert read the phase from the state
    assert "release" in rig.phases
