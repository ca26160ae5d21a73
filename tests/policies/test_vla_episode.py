"""A built-in VLA checkpoint loads from disk and acts in a lockstep sim episode through the
real control loop (random tiny weights: this checks the plumbing, not the skill)."""

from __future__ import annotations

import asyncio
from pathlib import Path

import numpy as np
import pytest
import torch

from vlaconf.policies.base import Observation, PolicyOutput
from vlaconf.policies.builtin_vla import BuiltinVLA
from vlaconf.policies.vla_checkpoint import save
from vlaconf.tests.policies.test_vla_policy import tiny_checkpoint


class Recording(BuiltinVLA):
    """Keeps what the loop handed in and got back."""

    def __init__(self, path: Path) -> None:
        super().__init__(path, flow_steps=3, threads=1)
        self.seen: list[tuple[Observation, PolicyOutput]] = []

    def infer(self, obs: Observation) -> PolicyOutput:
        out = super().infer(obs)
        self.seen.append((obs, out))
        return out


@pytest.mark.slow
def test_checkpoint_acts_in_a_lockstep_episode(tmp_path: Path) -> None:
    from vlaconf.drivers.description import load_robot
    from vlaconf.runtime.config import LoopConfig
    from vlaconf.runtime.episode import EpisodeSpec
    from vlaconf.runtime.loop import ControlLoop
    from vlaconf.runtime.sim_stack import build_sim_stack
    from vlaconf.sim.task_config import load_task

    torch.set_num_threads(1)
    ck = tiny_checkpoint()
    robot, task = load_robot("fr3"), load_task("cup_on_table")
    # Clip to a small box around home so random weights cannot command a wild motion.
    home = np.asarray(robot.home, np.float32)
    ck.norm.action_low[:7], ck.norm.action_high[:7] = home - 0.05, home + 0.05
    save(ck, tmp_path / "m.safetensors")
    cfg = LoopConfig()
    stack = build_sim_stack(robot, task, cfg, realtime=False)
    policy = Recording(tmp_path / "m.safetensors")
    loop = ControlLoop(arm=stack.arm, gripper=stack.gripper, cameras=stack.cameras,
                       policy=policy, clock=stack.clock, env=stack.env, config=cfg)
    try:
        spec = EpisodeSpec(index=0, seed=0, task=task.name, instruction=task.instruction,
                           start_pose=robot.home, time_limit_s=2.0)
        result = asyncio.run(loop.run_episode(spec))
    finally:
        loop.close()
        stack.close()
    assert result.reason == "time_limit" and result.steps >= 25
    assert len(policy.seen) >= 3  # a chunk every 8 steps
    obs, out = policy.seen[-1]
    assert obs.images["scene"].shape[2] == 3
    assert out.actions.shape == (16, 8) and np.isfinite(out.actions).all()
    assert out.features.visual is not None and out.features.visual.shape == (4, 32)
    assert out.features.language_mask is not None and out.features.language_mask.any()
