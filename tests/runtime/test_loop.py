"""Closed-loop episodes through the real control loop, MuJoCo world and drivers (lockstep)."""

from __future__ import annotations

import asyncio
from collections.abc import Iterator
from dataclasses import dataclass, field, replace

import numpy as np
import pytest

from vlaconf.drivers.description import RobotDescription, load_robot
from vlaconf.policies.base import Observation, Policy, PolicyMetadata, PolicyOutput, RemotePolicyError
from vlaconf.runtime.config import LoopConfig
from vlaconf.runtime.episode import Command, EpisodeResult, EpisodeSpec, StepRecord
from vlaconf.runtime.loop import ControlLoop
from vlaconf.runtime.sim_stack import SimStack, build_policy, build_sim_stack
from vlaconf.sim.task_config import TaskConfig, load_task

SEEDS = (0, 1, 2)


@pytest.fixture(scope="module")
def robot() -> RobotDescription:
    return load_robot("fr3")


@pytest.fixture(scope="module")
def task() -> TaskConfig:
    return load_task("cup_on_table")


@pytest.fixture(scope="module")
def stack(robot: RobotDescription, task: TaskConfig) -> Iterator[SimStack]:
    s = build_sim_stack(robot, task, LoopConfig(), realtime=False)
    yield s
    s.close()


@dataclass
class Collect:
    """A step sink keeping every record (the recorder's place in the loop)."""

    records: list[StepRecord] = field(default_factory=list)
    results: list[EpisodeResult] = field(default_factory=list)

    def start_episode(self, spec: EpisodeSpec) -> None:
        self.records.clear()

    def step(self, record: StepRecord) -> None:
        self.records.append(record)

    def end_episode(self, result: EpisodeResult) -> None:
        self.results.append(result)


class Wrapped:
    """Wraps a real policy and changes one thing about its output (named per test)."""

    def __init__(self, inner: Policy, *, rows: int | None = None, nan_at_call: int | None = None,
                 fail_at_call: int | None = None, uses_images: bool | None = None,
                 remote_fail_at: set[int] | None = None):
        self.inner, self.rows, self.nan_at, self.fail_at = inner, rows, nan_at_call, fail_at_call
        self.uses_images = uses_images
        self.remote_fail_at = remote_fail_at or set()
        self.calls = 0

    @property
    def metadata(self) -> PolicyMetadata:
        m = self.inner.metadata
        return m if self.uses_images is None else replace(m, uses_images=self.uses_images)

    def reset(self, *, instruction: str, seed: int) -> None:
        self.calls = 0
        self.inner.reset(instruction=instruction, seed=seed)

    def infer(self, obs: Observation) -> PolicyOutput:
        self.calls += 1
        if self.fail_at == self.calls:
            raise RuntimeError("policy server went away")
        if self.calls in self.remote_fail_at:
            raise RemotePolicyError("reply timed out")
        out = self.inner.infer(obs)
        actions = out.actions[: self.rows] if self.rows else out.actions.copy()
        if self.nan_at == self.calls:
            actions = actions.copy()
            actions[:, 3] = np.nan
        return PolicyOutput(actions=actions, features=out.features)


def spec(robot: RobotDescription, task: TaskConfig, seed: int, **kw: object) -> EpisodeSpec:
    args: dict[str, object] = dict(index=0, seed=seed, task=task.name, instruction=task.instruction,
                                   start_pose=robot.home, time_limit_s=task.time_limit_s)
    args.update(kw)
    return EpisodeSpec(**args)  # type: ignore[arg-type]


def run(stack: SimStack, policy: Policy, ep: EpisodeSpec, config: LoopConfig | None = None,
        sink: Collect | None = None) -> EpisodeResult:
    loop = ControlLoop(arm=stack.arm, gripper=stack.gripper, cameras=stack.cameras, policy=policy,
                       clock=stack.clock, env=stack.env, config=config or LoopConfig(),
                       sinks=[sink] if sink else [])
    try:
        return asyncio.run(loop.run_episode(ep))
    finally:
        loop.close()


def at_rest(stack: SimStack) -> bool:
    return float(np.max(np.abs(asyncio.run(stack.arm.state()).dq))) < 0.02


@pytest.mark.parametrize("seed", SEEDS)
def test_scripted_expert_succeeds_closed_loop(stack: SimStack, robot: RobotDescription,
                                              task: TaskConfig, seed: int) -> None:
    result = run(stack, build_policy("scripted", stack, robot), spec(robot, task, seed))
    assert result.success is True, result.reason
    assert result.reason == "success"
    assert result.first_success_step == result.steps
    assert result.stats.starved == 0 and result.watchdog_trips == 0
    assert at_rest(stack)


def test_same_seed_same_episode(stack: SimStack, robot: RobotDescription, task: TaskConfig) -> None:
    trajectories = []
    for _ in range(2):
        sink = Collect()
        run(stack, build_policy("scripted", stack, robot), spec(robot, task, 7), sink=sink)
        trajectories.append(np.stack([r.obs.q for r in sink.records]))
    assert trajectories[0].shape == trajectories[1].shape
    np.testing.assert_array_equal(trajectories[0], trajectories[1])


def test_chunk_boundaries_never_pause_or_jump(stack: SimStack, robot: RobotDescription,
                                              task: TaskConfig) -> None:
    sink = Collect()
    run(stack, build_policy("scripted", stack, robot), spec(robot, task, 3), sink=sink)
    sent = np.stack([r.command.q for r in sink.records if r.command.q is not None])
    # Every cycle had a policy target; only the judged last observation holds.
    assert len(sent) == len(sink.records) - 1 and sink.records[-1].command.source == "hold"
    step = np.abs(np.diff(sent, axis=0)).max(axis=1)
    # One expert row moves a joint by at most about 0.035 rad; a chunk arriving after
    # `lockstep_inference_steps` (2) skips the rows of elapsed steps, so the largest change
    # between two cycles is three rows' worth. A misaligned chunk (replayed from row 0, or a
    # plan restarted from the lagging measured state) jumps back by 0.1-0.3 rad.
    assert step.max() < 0.11
    assert np.median(step) < 0.04


def test_start_guard_moves_to_start_pose_first(stack: SimStack, robot: RobotDescription,
                                               task: TaskConfig) -> None:
    start = robot.home + np.array([0.25, 0.1, 0.0, 0.15, 0.0, -0.1, 0.0])
    sink = Collect()
    run(stack, build_policy("scripted", stack, robot), spec(robot, task, 4, start_pose=start),
        sink=sink)
    first = sink.records[0].obs
    assert np.max(np.abs(first.q - start)) < LoopConfig().start_tolerance_rad


def test_short_chunks_starve_hold_and_abort(stack: SimStack, robot: RobotDescription,
                                            task: TaskConfig) -> None:
    policy = Wrapped(build_policy("scripted", stack, robot), rows=3)
    cfg = LoopConfig(execute_steps=8, lockstep_inference_steps=6, abort_after_s=1.0)
    sink = Collect()
    result = run(stack, policy, spec(robot, task, 5), cfg, sink)
    # Three rows arriving six steps late are all stale: nothing to run, the arm holds.
    assert result.reason.startswith("aborted: no action for 1.0 s")
    assert result.stats.starved >= 15
    assert result.stats.holds >= result.stats.starved - 1  # the last one aborts instead
    assert all(r.command.source == "hold" for r in sink.records if r.starved)
    assert at_rest(stack)


def test_policy_failure_aborts_with_arm_at_rest(stack: SimStack, robot: RobotDescription,
                                                task: TaskConfig) -> None:
    policy = Wrapped(build_policy("scripted", stack, robot), fail_at_call=4)
    result = run(stack, policy, spec(robot, task, 6))
    assert result.reason.startswith("aborted: policy failed: RuntimeError")
    assert result.success is None
    assert at_rest(stack)


class Errors:
    """A hook that hears of dropped remote replies (the alert path)."""

    def __init__(self) -> None:
        self.seen: list[tuple[str, int]] = []

    def on_episode_start(self, spec: EpisodeSpec) -> None: ...

    def on_chunk(self, output: PolicyOutput, obs: Observation) -> None: ...

    def on_step(self, obs: Observation, proposed: Command) -> Command:
        return proposed

    def on_episode_end(self, result: EpisodeResult) -> None: ...

    def on_policy_error(self, exc: Exception, step: int) -> None:
        self.seen.append((type(exc).__name__, step))


def test_remote_policy_errors_drop_the_reply_and_hold(stack: SimStack, robot: RobotDescription,
                                                       task: TaskConfig) -> None:
    """A bad remote reply mid-episode is dropped (hooks hear of it), the queued rows run out,
    the arm holds while the loop asks again, and the episode goes on."""
    policy = Wrapped(build_policy("scripted", stack, robot), remote_fail_at=set(range(3, 11)))
    errors, sink = Errors(), Collect()
    cfg = LoopConfig(abort_after_s=5.0)
    loop = ControlLoop(arm=stack.arm, gripper=stack.gripper, cameras=stack.cameras, policy=policy,
                       clock=stack.clock, env=stack.env, config=cfg, sinks=[sink], hooks=[errors])
    try:
        result = asyncio.run(loop.run_episode(spec(robot, task, 7, time_limit_s=4.0)))
    finally:
        loop.close()
    assert result.stats.policy_errors == 8 and [n for n, _ in errors.seen] == ["RemotePolicyError"] * 8
    # the last good chunk's spare rows ran out: the arm held, no row of a bad reply ran
    assert result.stats.starved > 0 and result.reason == "time_limit"
    assert all(r.command.source == "hold" for r in sink.records if r.starved)
    assert policy.calls > 11  # it kept asking and got chunks again
    assert not result.reason.startswith("aborted")


def test_remote_policy_error_before_any_chunk_aborts(stack: SimStack, robot: RobotDescription,
                                                    task: TaskConfig) -> None:
    policy = Wrapped(build_policy("scripted", stack, robot), remote_fail_at={1})
    result = run(stack, policy, spec(robot, task, 8))
    assert result.reason.startswith("aborted: policy failed: RemotePolicyError")
    assert at_rest(stack)


def test_invalid_rows_are_refused_and_the_arm_holds(stack: SimStack, robot: RobotDescription,
                                                    task: TaskConfig) -> None:
    policy = Wrapped(build_policy("scripted", stack, robot), nan_at_call=2)
    sink = Collect()
    result = run(stack, policy, spec(robot, task, 8, time_limit_s=4.0), sink=sink)
    assert result.stats.rejected > 0
    qs = np.stack([r.obs.q for r in sink.records])
    assert np.all(np.isfinite(qs))
    assert any(r.command.source == "hold" for r in sink.records)


def test_stale_camera_holds_and_aborts(robot: RobotDescription, task: TaskConfig) -> None:
    cams = task.cameras.model_copy(update={"scene": task.cameras.scene.model_copy(
        update={"fps": 1.0, "width": 32, "height": 24})})
    slow_cam_task = task.model_copy(update={"cameras": cams})
    s = build_sim_stack(robot, slow_cam_task, LoopConfig(), realtime=False)
    try:
        policy = Wrapped(build_policy("scripted", s, robot), uses_images=True)
        result = run(s, policy, spec(robot, task, 9), LoopConfig(abort_after_s=0.5))
        assert result.stats.stale_frames > 0
        assert result.reason.startswith("aborted: camera 'scene'")
        assert at_rest(s)
    finally:
        s.close()


@pytest.mark.slow
def test_realtime_episode_succeeds(robot: RobotDescription, task: TaskConfig) -> None:
    s = build_sim_stack(robot, task, LoopConfig(), realtime=True)
    try:
        result = run(s, build_policy("scripted", s, robot), spec(robot, task, 0))
        assert result.success is True
        assert result.stats.starved == 0
        assert 0.8 < result.wall_duration_s / result.sim_duration_s < 1.5
    finally:
        s.close()
