"""Real-time control-loop overhead: 60 s of the loop at 15 Hz with the scripted policy.

    python bench/loop.py [--seconds 60]

Physics runs on its own thread paced by the wall clock and the camera renders on
its own thread (as on hardware, the loop never waits for a frame: the camera is
read every cycle here, as a VLA policy would), and the safety filter checks every
command as in `vlaconf-deploy`. `loop_overhead` is the loop's own work per cycle
(observe, schedule, decide including the safety filter, command, record),
excluding physics and policy inference. Prints `loop_overhead_p50_ms=`, `loop_overhead_p99_ms=`,
`loop_overhead_p99_fraction_of_cycle=`, `starved_cycles=`, `overruns=`.
"""

from __future__ import annotations

import argparse
import asyncio
import time

import numpy as np
from rich.progress import Progress

from vlaconf.drivers.description import load_robot
from vlaconf.runtime.config import LoopConfig
from vlaconf.runtime.episode import EpisodeSpec
from vlaconf.runtime.loop import ControlLoop
from vlaconf.runtime.sim_stack import build_hooks, build_policy, build_sim_stack
from vlaconf.runtime.timing import CycleStats
from vlaconf.sim.task_config import load_task


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    p.add_argument("--seconds", type=float, default=60.0)
    args = p.parse_args()
    robot, task = load_robot("fr3"), load_task("cup_on_table")
    cfg = LoopConfig()
    stack = build_sim_stack(robot, task, cfg, realtime=True)
    loop = ControlLoop(arm=stack.arm, gripper=stack.gripper, cameras=stack.cameras,
                       policy=build_policy("scripted", stack, robot), clock=stack.clock,
                       env=stack.env, config=cfg, hooks=build_hooks(robot, cfg),
                       record_images=True)
    total, overruns, sim_s, wall_s, episodes = CycleStats(), 0, 0.0, 0.0, 0
    reasons: list[str] = []
    t_end = time.perf_counter() + args.seconds
    try:
        with Progress(transient=True) as bar:
            job = bar.add_task("real-time loop", total=args.seconds)
            while time.perf_counter() < t_end:
                left = t_end - time.perf_counter()
                spec = EpisodeSpec(index=episodes, seed=episodes, task=task.name,
                                   instruction=task.instruction, start_pose=robot.home,
                                   time_limit_s=max(1.0, min(task.time_limit_s, left)))
                result = asyncio.run(loop.run_episode(spec))
                total.add(result.stats)
                reasons.append(result.reason)
                overruns += stack.clock.overruns
                sim_s += result.sim_duration_s
                wall_s += result.wall_duration_s
                episodes += 1
                bar.update(job, completed=args.seconds - max(0.0, t_end - time.perf_counter()))
    finally:
        loop.close()
        stack.close()
    period_ms = 1e3 * cfg.period
    p50 = float(np.percentile(total.overhead_ms, 50))
    p99 = float(np.percentile(total.overhead_ms, 99))
    print(f"loop_overhead_p50_ms={p50:.3f}")
    print(f"loop_overhead_p99_ms={p99:.3f}")
    print(f"loop_overhead_p99_fraction_of_cycle={p99 / period_ms:.4f}")
    print(f"observe_p99_ms={np.percentile(total.observe_ms, 99):.3f}")
    print(f"starved_cycles={total.starved}")
    print(f"overruns={overruns}")
    print(f"stale_frames={total.stale_frames}")
    print(f"# episode outcomes: {', '.join(reasons)}")
    print(f"# {len(total.overhead_ms)} cycles at {cfg.control_hz:g} Hz over {episodes} episodes, "
          f"{wall_s:.1f} s wall / {sim_s:.1f} s sim, slips {stack.env.runner.slips if stack.env.runner else 0}")


if __name__ == "__main__":
    main()
