"""What the live terminal view costs the control loop.

    python bench/live_view.py [--hz 15] [--seconds 20]

A paced loop at `--hz` runs, per cycle, the real safety filter's check (Python and numpy work
the view's refresh thread competes with for the GIL), a scheduled confidence reading and the
real handoff table (an alert, claim, teleop and return every 90 steps), then `LiveView.step`.
Two phases of `--seconds` each, on one core: the view off a terminal (never draws), then on a
terminal (output to /dev/null) with `rich.live.Live` redrawing at its default 4 Hz. Prints:
`live_view_step_p50_us`, `live_view_step_p99_us` (step() on the loop thread, drawing),
`live_view_step_p99_us_not_drawing`, `safety_check_p99_us_view_off`, `safety_check_p99_us_view_on`
(the same loop work with and without the refresh thread), `live_view_frames` (drawn in the
second phase), `live_view_frame_p50_ms`, `live_view_frame_p99_ms` (one frame, built and
written, on the refresh thread).

    python bench/live_view.py --loop-seconds 60

also runs the real-time loop of `bench/loop.py` (cup, scripted policy, camera read and safety
filter every cycle; all cores, as there) for about that long, episodes taking turns with and without a drawing
view (so load drift on a shared machine hits both alike), and prints
`loop_overhead_p99_ms_view_on`, `loop_overhead_p99_ms_view_off` (and p50s).
"""

from __future__ import annotations

import argparse
import os
import time

import numpy as np
from rich.console import Console

from vlaconf.drivers.description import load_robot
from vlaconf.policies.base import Observation
from vlaconf.runtime.episode import Command, EpisodeResult, EpisodeSpec, StepRecord
from vlaconf.runtime.live_view import LiveView
from vlaconf.runtime.sources import ScheduledConfidence, TappedConfidence
from vlaconf.supervisor.config import load_supervisor_config
from vlaconf.supervisor.handoff import Event, Handoff
from vlaconf.supervisor.safety import SafetyFilter
from vlaconf.supervisor.trigger import Trigger

CYCLE = {10: Event.LOW_CONFIDENCE, 20: Event.CLAIM, 25: Event.ALIGNED, 60: Event.RELEASE, 70: Event.RETURNED}


class Supervisor:
    def __init__(self) -> None:
        cfg = load_supervisor_config()
        self.handoff, self.trigger = Handoff(cfg.handoff), Trigger(cfg.trigger, tau=0.3)


def phase(console: Console, hz: float, seconds: float) -> tuple[LiveView, np.ndarray, np.ndarray]:
    """(view, step() times [s], safety check times [s]) of one paced run."""
    robot = load_robot("fr3")
    safety = SafetyFilter(robot, load_supervisor_config().safety, period_s=1 / 15)
    sup, conf = Supervisor(), TappedConfidence(ScheduledConfidence.parse("0-100000", p_low=0.2))
    view = LiveView(console, episodes=1, supervisor=sup, confidence=conf, safety=safety)
    n = round(hz * seconds)
    spec = EpisodeSpec(index=0, seed=0, task="cup_on_table", instruction="put the cup on the table",
                       start_pose=robot.home, time_limit_s=n / 15)
    targets = robot.home + 0.1 * np.sin(2 * np.pi * 0.3 * np.arange(n)[:, None] / 15 + np.arange(7))
    step_s, check_s = np.empty(n), np.empty(n)
    view.start_episode(spec)
    safety.reset()
    next_t = time.perf_counter()
    for k in range(n):
        obs = Observation(q=targets[k], dq=np.zeros(7), gripper_width=0.03, gripper_command=0.0,
                          instruction=spec.instruction, step=k, timestamp=k / 15)
        t0 = time.perf_counter()
        safety.check(targets[k], 0.5, measured_q=targets[k], measured_dq=np.zeros(7), step=k)
        t1 = time.perf_counter()
        conf.reading(obs)
        if (event := CYCLE.get(k % 90)) is not None:
            sup.handoff.fire(event)
        record = StepRecord(step=k, t=k / 15, obs=obs, action=np.zeros(8),
                            command=Command(q=targets[k], gripper=0.5, source="policy"), starved=False,
                            cycle_ms=1.0, success=False)
        t2 = time.perf_counter()
        view.step(record)
        step_s[k], check_s[k] = time.perf_counter() - t2, t1 - t0
        next_t += 1 / hz
        time.sleep(max(0.0, next_t - time.perf_counter()))
    view.end_episode(EpisodeResult(spec=spec, success=True, first_success_step=n - 1, steps=n - 1,
                                   sim_duration_s=n / 15, wall_duration_s=seconds, reason="success"))
    view.close()
    assert view.errors == 0 and view.render_errors == 0, (view.errors, view.render_errors)
    return view, step_s, check_s


def frame_times(view: LiveView, console: Console, n: int = 200) -> np.ndarray:
    out = np.empty(n)
    for i in range(n):
        t0 = time.perf_counter()
        console.print(view)
        out[i] = time.perf_counter() - t0
    return out


def loop_ab(seconds: float) -> None:
    """Real-time loop overhead with and without a drawing LiveView, episodes taking turns."""
    import asyncio

    from vlaconf.runtime.config import LoopConfig
    from vlaconf.runtime.loop import ControlLoop
    from vlaconf.runtime.sim_stack import build_hooks, build_policy, build_sim_stack
    from vlaconf.runtime.timing import CycleStats
    from vlaconf.sim.task_config import load_task

    robot, task, cfg = load_robot("fr3"), load_task("cup_on_table"), LoopConfig()
    stack = build_sim_stack(robot, task, cfg, realtime=True)
    loop = ControlLoop(arm=stack.arm, gripper=stack.gripper, cameras=stack.cameras,
                       policy=build_policy("scripted", stack, robot), clock=stack.clock, env=stack.env,
                       config=cfg, hooks=build_hooks(robot, cfg), record_images=True)
    stats = {True: CycleStats(), False: CycleStats()}
    frames, t_end, k = 0, time.perf_counter() + seconds, 0
    with open(os.devnull, "w") as null:
        try:
            while time.perf_counter() < t_end:
                on = k % 2 == 0
                view = LiveView(Console(file=null, force_terminal=True, width=120, height=40), episodes=None)
                loop.sinks = [view] if on else []
                spec = EpisodeSpec(index=k, seed=k // 2, task=task.name, instruction=task.instruction,
                                   start_pose=robot.home, time_limit_s=task.time_limit_s)
                try:
                    stats[on].add(asyncio.run(loop.run_episode(spec)).stats)
                finally:
                    view.close()
                frames += view.frames
                k += 1
        finally:
            loop.close()
            stack.close()
    for on, name in ((True, "on"), (False, "off")):
        ms = np.asarray(stats[on].overhead_ms)
        print(f"loop_overhead_p50_ms_view_{name}={np.percentile(ms, 50):.3f}")
        print(f"loop_overhead_p99_ms_view_{name}={np.percentile(ms, 99):.3f}")
        print(f"loop_cycles_view_{name}={ms.size}")
    print(f"loop_episodes={k} live_view_frames_in_loop={frames}")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--hz", type=float, default=15.0, help="loop rate [Hz] (15: vlaconf-deploy's)")
    ap.add_argument("--seconds", type=float, default=20.0, help="length of each phase [s]")
    ap.add_argument("--loop-seconds", type=float, default=0.0,
                    help="also the real-time loop with and without the view, for about this long [s]")
    args = ap.parse_args()
    cores = os.sched_getaffinity(0)
    os.sched_setaffinity(0, {sorted(cores)[-1]})  # one core: the GIL and the CPU shared
    with open(os.devnull, "w") as null:
        _, off_step, off_check = phase(Console(file=null, width=120), args.hz, args.seconds)
        term = Console(file=null, force_terminal=True, width=120, height=40)
        view, on_step, on_check = phase(term, args.hz, args.seconds)
        frames = view.frames
        frame = frame_times(view, term)
    us = 1e6
    print(f"live_view_step_p50_us={np.percentile(on_step, 50) * us:.2f}")
    print(f"live_view_step_p99_us={np.percentile(on_step, 99) * us:.2f}")
    print(f"live_view_step_max_us={on_step.max() * us:.1f}")
    print(f"live_view_step_p99_us_not_drawing={np.percentile(off_step, 99) * us:.2f}")
    print(f"safety_check_p99_us_view_off={np.percentile(off_check, 99) * us:.1f}")
    print(f"safety_check_p99_us_view_on={np.percentile(on_check, 99) * us:.1f}")
    print(f"live_view_frames={frames}")
    print(f"live_view_frame_p50_ms={np.percentile(frame, 50) * 1e3:.2f}")
    print(f"live_view_frame_p99_ms={np.percentile(frame, 99) * 1e3:.2f}")
    print(f"steps_per_phase={on_step.size}")
    if args.loop_seconds > 0:
        os.sched_setaffinity(0, cores)  # as bench/loop.py: physics and camera threads on any core
        loop_ab(args.loop_seconds)


if __name__ == "__main__":
    main()
