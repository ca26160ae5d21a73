"""Scripted expert success rate over seeded lockstep episodes through the real control loop.

    python bench/experts.py [--episodes 50] [--seed 0]

Prints `expert_success_rate=<x>` and `expert_success_rate_<task>=<x>` (one line per task).
"""

from __future__ import annotations

import argparse
import asyncio
import time

from rich.progress import Progress

from vlaconf.drivers.description import load_robot
from vlaconf.runtime.config import LoopConfig
from vlaconf.runtime.episode import EpisodeSpec
from vlaconf.runtime.loop import ControlLoop
from vlaconf.runtime.sim_stack import build_policy, build_sim_stack
from vlaconf.sim.task_config import load_task

TASKS = ("cup_on_table", "duck_into_cooker", "fold_towel")


def run_task(task_name: str, episodes: int, seed: int) -> tuple[float, list[int]]:
    robot, task = load_robot("fr3"), load_task(task_name)
    cfg = LoopConfig()
    stack = build_sim_stack(robot, task, cfg, realtime=False)
    loop = ControlLoop(arm=stack.arm, gripper=stack.gripper, cameras=stack.cameras,
                       policy=build_policy("scripted", stack, robot), clock=stack.clock,
                       env=stack.env, config=cfg)
    failed: list[int] = []
    try:
        with Progress(transient=True) as bar:
            job = bar.add_task(f"{task_name} expert", total=episodes)
            for i in range(episodes):
                spec = EpisodeSpec(index=i, seed=seed + i, task=task.name,
                                   instruction=task.instruction, start_pose=robot.home,
                                   time_limit_s=task.time_limit_s)
                result = asyncio.run(loop.run_episode(spec))
                if not result.success:
                    failed.append(seed + i)
                bar.advance(job)
    finally:
        loop.close()
        stack.close()
    return 1.0 - len(failed) / episodes, failed


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    p.add_argument("--episodes", type=int, default=50)
    p.add_argument("--seed", type=int, default=0)
    args = p.parse_args()
    rates = []
    for name in TASKS:
        t0 = time.perf_counter()
        rate, failed = run_task(name, args.episodes, args.seed)
        rates.append(rate)
        print(f"expert_success_rate_{name}={rate:.3f}")
        print(f"# {name}: {args.episodes} episodes from seed {args.seed} in "
              f"{time.perf_counter() - t0:.1f} s; failed seeds: {failed or 'none'}")
    print(f"expert_success_rate={sum(rates) / len(rates):.3f}")


if __name__ == "__main__":
    main()
