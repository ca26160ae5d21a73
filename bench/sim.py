"""Simulation speed: real-time factor of lockstep episodes with the camera read every step.

    python bench/sim.py [--episodes 3] [--size 128]

Each task's scripted expert runs through the real control loop in lockstep on one
core (the process is pinned to CPU 0, BLAS and torch to one thread); the scene
camera is rendered at policy resolution (`--size`, square) every control step, as a
VLA policy would read it. Prints `sim_realtime_factor_<task>=<x>` (simulated
seconds per wall second; above 1 is faster than real time) and the per-step cost.
"""

from __future__ import annotations

import argparse
import asyncio
import os
import time

os.environ.setdefault("OMP_NUM_THREADS", "1")

from vlaconf.drivers.description import load_robot
from vlaconf.runtime.config import LoopConfig
from vlaconf.runtime.episode import EpisodeSpec
from vlaconf.runtime.loop import ControlLoop
from vlaconf.runtime.sim_stack import build_policy, build_sim_stack
from vlaconf.sim.task_config import load_task
from vlaconf.sim.tasks import task_names


def run(task_name: str, episodes: int, size: int) -> tuple[float, float, int]:
    robot = load_robot("fr3")
    task = load_task(task_name)
    scene = task.cameras.scene.model_copy(update={"width": size, "height": size,
                                                  "render_width": size, "render_height": size})
    task = task.model_copy(update={"cameras": task.cameras.model_copy(update={"scene": scene})})
    cfg = LoopConfig()
    stack = build_sim_stack(robot, task, cfg, realtime=False)
    loop = ControlLoop(arm=stack.arm, gripper=stack.gripper, cameras=stack.cameras,
                       policy=build_policy("scripted", stack, robot), clock=stack.clock,
                       env=stack.env, config=cfg, record_images=True)
    sim_s = wall_s = 0.0
    steps = 0
    try:
        for i in range(episodes):
            spec = EpisodeSpec(index=i, seed=i, task=task.name, instruction=task.instruction,
                               start_pose=robot.home, time_limit_s=task.time_limit_s)
            t0 = time.perf_counter()
            r = asyncio.run(loop.run_episode(spec))
            wall_s += time.perf_counter() - t0
            sim_s += r.sim_duration_s
            steps += r.steps
    finally:
        loop.close()
        stack.close()
    return sim_s, wall_s, steps


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    p.add_argument("--episodes", type=int, default=3)
    p.add_argument("--size", type=int, default=128)
    p.add_argument("--tasks", nargs="*", default=list(task_names()))
    args = p.parse_args()
    if hasattr(os, "sched_setaffinity"):
        os.sched_setaffinity(0, {0})
    for name in args.tasks:
        sim_s, wall_s, steps = run(name, args.episodes, args.size)
        print(f"sim_realtime_factor_{name}={sim_s / wall_s:.2f}")
        print(f"# {name}: {args.episodes} episodes, {sim_s:.1f} s simulated in {wall_s:.1f} s, "
              f"{1e3 * wall_s / max(1, steps):.1f} ms per control step, camera {args.size} px")


if __name__ == "__main__":
    main()
