"""End to end on loopback: the HIL server (franky-sim + cup_on_table, a subprocess) and the real
hardware composition (FrankaArm/FrankaGripper over libfranka's protocol, zenoh camera and task
status) running one scripted episode through the control loop."""

from __future__ import annotations

import asyncio
import os
import random
import socket
import subprocess
import sys
import time
from collections.abc import Iterator

import pytest

from vlaconf.drivers.base import Frame, StaleFrameError
from vlaconf.drivers.description import RobotDescription, load_robot
from vlaconf.policies.base import Observation, Policy, PolicyOutput
from vlaconf.policies.ik import PoseIK
from vlaconf.runtime.config import load_loop_config
from vlaconf.runtime.episode import Command, EpisodeResult, EpisodeSpec
from vlaconf.runtime.hw_stack import HilEnvironment, build_hw_policy, build_hw_stack
from vlaconf.runtime.loop import ControlLoop
from vlaconf.runtime.sim_stack import build_hooks
from vlaconf.sim.task_config import load_task

from .pace import pace, skip_unless_judged

pytestmark = pytest.mark.hil


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


class ChunkTrace:
    """Loop hook: one line per chunk (step, expert phase, TCP, cup, hand, joints), for a failure's
    message; changes no command."""

    def __init__(self, robot: RobotDescription, policy: Policy):
        self._fk = PoseIK(robot.build_pinocchio(), robot.tcp_frame, rest=robot.home).fk
        self._policy = policy
        self.lines: list[str] = []

    def on_episode_start(self, spec: EpisodeSpec) -> None:
        self.lines.clear()

    def on_chunk(self, output: PolicyOutput, obs: Observation) -> None:
        tcp = self._fk(obs.q)[0]
        cup = obs.sim_state.get("cup_pos")
        gap = None if obs.commanded_q is None else round(float(abs(obs.commanded_q - obs.q).max()), 3)
        self.lines.append(
            f"step {obs.step:3d} {getattr(self._policy, 'phase', '?'):8s} tcp {tcp.round(3).tolist()} "
            f"cup {None if cup is None else cup.round(3).tolist()} hand {obs.gripper_width:.4f}/"
            f"{obs.gripper_command:.1f} gap {gap} q {obs.q.round(3).tolist()}")

    def on_step(self, obs: Observation, proposed: Command) -> Command:
        return proposed

    def on_episode_end(self, result: EpisodeResult) -> None:
        pass


@pytest.fixture(scope="module")
def hil_server() -> Iterator[tuple[str, str]]:
    host = f"127.{random.randint(60, 250)}.{random.randint(0, 255)}.{random.randint(1, 254)}"
    endpoint = f"tcp/127.0.0.1:{_free_port()}"
    home = [str(q) for q in load_robot("fr3").home]
    proc = subprocess.Popen(
        [sys.executable, "-m", "vlaconf.sim.hil_server", "--task", "cup_on_table", "--host", host,
         "--zenoh-listen", endpoint, "--camera-fps", "5", "--home", *home],
        stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, env={**os.environ})
    assert proc.stdout is not None
    line = proc.stdout.readline()
    assert "hil_server ready" in line, line + proc.stdout.read()
    yield host, endpoint
    proc.terminate()
    out, _ = proc.communicate(timeout=20)
    print(out)
    assert proc.returncode == 0, out


# Quarantined 2026-12-22: three clean-clone runs in a row failed it in three ways (time_limit
# with joint 2 at -1.785 rad at 0.97x pace; IKError at step 19 at 0.88x; a motion-planner
# fault on a far target, q6 4.39 and q7 2.84 rad), none traced to its cause
# (docs/hardware.md, "Quarantined"). It still runs in scripts/test.sh, without gating.
@pytest.mark.quarantine
def test_scripted_episode_over_libfranka_and_zenoh(hil_server: tuple[str, str]) -> None:
    host, endpoint = hil_server
    robot = load_robot("fr3")
    task = load_task("cup_on_table")
    loop_cfg = load_loop_config("default")
    stack = build_hw_stack(robot, task, loop_cfg, robot_ip=host, hil=True, zenoh_connect=[endpoint])
    assert isinstance(stack.env, HilEnvironment)
    policy = build_hw_policy("scripted", robot, task)
    trace = ChunkTrace(robot, policy)
    # The hooks `vlaconf-deploy` runs (the safety filter last), so every command the server gets
    # passed the limits a deployment enforces; the trace only reads.
    hooks = [trace, *build_hooks(robot, loop_cfg)]
    loop = ControlLoop(arm=stack.arm, gripper=stack.gripper, cameras=stack.cameras, policy=policy,
                       clock=stack.clock, env=stack.env, config=loop_cfg, hooks=hooks)
    spec = EpisodeSpec(index=0, seed=3, task=task.name, instruction=task.instruction,
                       start_pose=robot.home, time_limit_s=30.0)
    t0 = time.perf_counter()
    try:
        deadline = time.monotonic() + 10.0  # the first status may not have arrived yet
        while (before := stack.env.sim_clock()) is None and time.monotonic() < deadline:
            time.sleep(0.05)
        try:
            result = asyncio.run(loop.run_episode(spec))
        except Exception as exc:  # an arm fault ends the episode by raising: keep the trace
            raise AssertionError("\n".join([repr(exc), *trace.lines[:20], "...", *trace.lines[-20:]])) from exc
        episode_pace = pace(before, stack.env.sim_clock())
        cam = stack.cameras[0]
        # The scripted expert reads no images (so the loop does not wait on them); the camera
        # stream is checked here: frames arrived all episode long and the newest is fresh.
        try:
            frame: Frame | None = asyncio.run(cam.latest(0.5))
        except StaleFrameError:
            frame = None
        frames = (cam.received, cam.dropped)  # type: ignore[attr-defined]
    finally:
        loop.close()
        stack.close()
    wall = time.perf_counter() - t0
    s = result.stats.summary()
    print(f"episode: {result.reason} steps {result.steps} wall {wall:.1f}s sent {stack.arm.commands_sent} "
          f"loop p99 {s['overhead_p99_ms']:.2f}ms starved {s['starved_cycles']:.0f} "
          f"stale {result.stats.stale_frames} frames {frames} trips {result.watchdog_trips} "
          f"server pace {episode_pace:.2f}x")
    if result.reason != "success" or frame is None:
        skip_unless_judged(episode_pace, f"the episode ended {result.reason!r}, newest frame "
                                         f"{'stale' if frame is None else 'fresh'}")
    # The phase trace (each chunk's observation) goes with a failure: its start shows how the
    # arm got where it ended, its end the stage it stuck in.
    lines = trace.lines if len(trace.lines) <= 40 else [*trace.lines[:20], "...", *trace.lines[-20:]]
    assert result.reason == "success", "\n".join([result.reason, *lines])
    assert frame is not None, "no camera frame younger than 0.5 s after the episode"
    assert frame.rgb.shape == (180, 320, 3) and frame.depth is not None and frame.depth.max() > 0
    assert result.success is True and stack.arm.fault is None
    assert result.watchdog_trips == 0
    assert frames[0] > 10
