"""The simulated teleoperator in the MuJoCo world: reaction delay, following the expert, faults."""

from __future__ import annotations

import asyncio
from collections.abc import Iterator

import numpy as np
import pytest

from vlaconf.drivers.description import RobotDescription, load_robot
from vlaconf.policies.base import Observation
from vlaconf.policies.experts import build_expert
from vlaconf.runtime.config import LoopConfig
from vlaconf.runtime.sim_stack import SimStack, build_sim_stack
from vlaconf.sim.task_config import load_task
from vlaconf.teleop.leader import Leader, LeaderError, LeaderStaleError
from vlaconf.teleop.sim_leader import SimLeader, SimLeaderConfig

PERIOD = 1.0 / 15.0


@pytest.fixture(scope="module")
def robot() -> RobotDescription:
    return load_robot("fr3")


@pytest.fixture(scope="module")
def stack(robot: RobotDescription) -> Iterator[SimStack]:
    s = build_sim_stack(robot, load_task("cup_on_table"), LoopConfig(), realtime=False)
    yield s
    s.close()


def make_leader(stack: SimStack, robot: RobotDescription, **kw: object) -> SimLeader:
    expert = build_expert(stack.world, robot.build_pinocchio(), robot.tcp_frame)
    return SimLeader(expert, SimLeaderConfig(**kw))  # type: ignore[arg-type]


async def observe(stack: SimStack, step: int) -> Observation:
    arm, grip = await stack.arm.state(), await stack.gripper.state()
    return Observation(q=arm.q, dq=arm.dq, gripper_width=grip.width, gripper_command=grip.command,
                       instruction="put the cup on the table", step=step, timestamp=arm.timestamp,
                       sim_state=stack.env.privileged())


async def drive(stack: SimStack, leader: SimLeader, states: list[str]) -> list[np.ndarray]:
    """The leader drives the follower directly, one control step per entry of `states`."""
    await stack.env.reset(0)
    stack.clock.start()
    sent = []
    for step, state in enumerate(states):
        obs = await observe(stack, step)
        leader.observe(obs)
        leader.notify(state, step)
        if state == "teleop":
            r = leader.read()
            sent.append(r.q)
            await stack.arm.command(r.q)
            await stack.gripper.command(r.gripper)
        await stack.clock.tick()
    return sent


def test_is_a_leader_and_refuses_to_read_before_observing(stack: SimStack, robot: RobotDescription) -> None:
    leader = make_leader(stack, robot)
    assert isinstance(leader, Leader)
    with pytest.raises(LeaderError, match="no observation"):
        leader.read()


def test_claims_after_the_reaction_delay(stack: SimStack, robot: RobotDescription) -> None:
    leader = make_leader(stack, robot, reaction_delay_s=0.5)
    claimed_at = []

    async def run() -> None:
        await stack.env.reset(0)
        stack.clock.start()
        for step in range(12):
            leader.observe(await observe(stack, step))
            leader.notify("alert" if step >= 2 else "autonomous", step)
            claimed_at.append(leader.claimed)
            await stack.clock.tick()

    asyncio.run(run())
    first = claimed_at.index(True)
    # Alert seen at step 2; 0.5 s at 15 Hz is 7.5 steps, so the claim shows at step 2 + 8.
    assert first == 10
    leader.notify("autonomous", 12)
    assert not leader.claimed  # handing back clears the intent


def test_follows_the_expert_and_completes_the_task(stack: SimStack, robot: RobotDescription) -> None:
    leader = make_leader(stack, robot, reaction_delay_s=0.0)
    states = ["alert", "engaging"] + ["teleop"] * 300
    sent = asyncio.run(drive(stack, leader, states))
    steps = np.abs(np.diff(np.array(sent), axis=0))
    # The expert's rows are shortened to what the driver delivers: dq_max * 0.95 per second.
    per_step = robot.limits.dq_max * robot.dynamics_factor / 15.0
    assert np.all(steps <= per_step + 1e-6)
    assert leader.plans >= 300 // 8
    assert stack.env.success(), "the simulated operator alone should put the cup down"


def test_release_and_stale_leader(stack: SimStack, robot: RobotDescription) -> None:
    leader = make_leader(stack, robot, reaction_delay_s=0.0, release_after_steps=5)
    asyncio.run(drive(stack, leader, ["alert", "engaging"] + ["teleop"] * 6))
    assert leader.released

    dead = make_leader(stack, robot, reaction_delay_s=0.0, stale_after_steps=3)
    with pytest.raises(LeaderStaleError, match="old"):
        asyncio.run(drive(stack, dead, ["alert", "engaging"] + ["teleop"] * 15))


def test_engage_offset_is_applied_at_the_claim(stack: SimStack, robot: RobotDescription) -> None:
    leader = make_leader(stack, robot, reaction_delay_s=0.0, engage_offset_rad=0.3)

    async def run() -> tuple[np.ndarray, np.ndarray]:
        await stack.env.reset(1)
        stack.clock.start()
        obs = await observe(stack, 0)
        leader.observe(obs)
        leader.notify("alert", 0)
        await stack.clock.tick()
        obs = await observe(stack, 1)
        leader.observe(obs)
        return obs.q, leader.read().q

    follower, lead = asyncio.run(run())
    assert leader.claimed
    np.testing.assert_allclose(lead - follower, 0.3)


class _Unreachable:
    """The real expert, except that its IK finds no solution from the 4th chunk on."""

    def __init__(self, inner: object) -> None:
        self.inner, self.calls = inner, 0

    def __getattr__(self, name: str) -> object:
        return getattr(self.inner, name)

    def infer(self, obs: Observation) -> object:
        from vlaconf.policies.ik import IKError

        self.calls += 1
        if self.calls > 3:
            raise IKError("IK did not converge to [0.72, 0.32, 0.11]")
        return self.inner.infer(obs)  # type: ignore[attr-defined]


def test_an_expert_without_an_ik_solution_leaves_the_leader_stale(stack: SimStack,
                                                                  robot: RobotDescription) -> None:
    expert = _Unreachable(build_expert(stack.world, robot.build_pinocchio(), robot.tcp_frame))
    leader = SimLeader(expert, SimLeaderConfig(reaction_delay_s=0.0))  # type: ignore[arg-type]
    # The leader stops where the last plan ended and its reading ages: the supervisor's
    # leader-stale rule (0.5 s) then ends the handoff; nothing raises out of `observe`.
    with pytest.raises(LeaderStaleError, match="old"):
        asyncio.run(drive(stack, leader, ["alert", "engaging"] + ["teleop"] * 60))
    assert leader.expert_failures >= 1 and leader.plans == 3
