"""One lockstep cup episode with the real assist stack (sim, AssistHook on a scheduled
confidence dip at steps 40-45, the simulated operator, the safety filter), for tests whose
sinks watch it: telemetry, the live view."""

from __future__ import annotations

import asyncio
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

from vlaconf.drivers.description import load_robot
from vlaconf.policies.experts import build_expert
from vlaconf.runtime.assist import AssistHook
from vlaconf.runtime.config import LoopConfig
from vlaconf.runtime.episode import EpisodeResult, EpisodeSpec
from vlaconf.runtime.loop import ControlLoop
from vlaconf.runtime.sim_stack import build_policy, build_sim_stack
from vlaconf.runtime.sources import ScheduledConfidence, TappedConfidence
from vlaconf.sim.task_config import load_task
from vlaconf.supervisor.config import load_supervisor_config
from vlaconf.supervisor.safety import SafetyFilter, SafetyFilterHook
from vlaconf.teleop.sim_leader import SimLeader, SimLeaderConfig


@dataclass(frozen=True)
class AssistParts:
    assist: AssistHook
    confidence: TappedConfidence
    safety: SafetyFilter


def run_assisted_episode(sinks: Callable[[AssistParts], Sequence[Any]]) -> EpisodeResult:
    """Run seed 0 of cup_on_table with `sinks(parts)` as the loop's sinks; returns its result."""
    robot, task, loop_cfg = load_robot("fr3"), load_task("cup_on_table"), LoopConfig()
    stack = build_sim_stack(robot, task, loop_cfg, realtime=False)
    cfg = load_supervisor_config()
    leader = SimLeader(build_expert(stack.world, robot.build_pinocchio(), robot.tcp_frame),
                       SimLeaderConfig(reaction_delay_s=0.5))
    safety = SafetyFilter(robot, cfg.safety, period_s=loop_cfg.period)
    conf = TappedConfidence(ScheduledConfidence.parse("40-45"))
    assist = AssistHook(cfg, robot.limits, leader, conf, period_s=loop_cfg.period, safety=safety)
    loop = ControlLoop(arm=stack.arm, gripper=stack.gripper, cameras=stack.cameras,
                       policy=build_policy("scripted", stack, robot), clock=stack.clock, env=stack.env,
                       config=loop_cfg, hooks=[assist, SafetyFilterHook(safety)],
                       sinks=list(sinks(AssistParts(assist, conf, safety))))
    spec = EpisodeSpec(index=0, seed=0, task=task.name, instruction=task.instruction_for(0),
                       start_pose=robot.home, time_limit_s=task.time_limit_s)
    try:
        return asyncio.run(loop.run_episode(spec))
    finally:
        loop.close()
        stack.close()
