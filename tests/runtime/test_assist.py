"""Assisted lockstep episodes in the MuJoCo world: the real loop, policy, safety filter and sim leader."""

from __future__ import annotations

import asyncio
import dataclasses
from collections.abc import Iterator
from dataclasses import dataclass, field

import numpy as np
import pytest

from vlaconf.drivers.description import RobotDescription, load_robot
from vlaconf.policies.base import Observation
from vlaconf.policies.experts import build_expert
from vlaconf.runtime.assist import AssistHook
from vlaconf.runtime.config import LoopConfig
from vlaconf.runtime.episode import Command, EpisodeResult, EpisodeSpec, StepRecord
from vlaconf.runtime.loop import ControlLoop
from vlaconf.runtime.sim_stack import SimStack, build_policy, build_sim_stack
from vlaconf.runtime.sources import ScheduledConfidence
from vlaconf.sim.task_config import TaskConfig, load_task
from vlaconf.supervisor.config import SupervisorConfig, load_supervisor_config
from vlaconf.supervisor.safety import SafetyFilter, SafetyFilterHook
from vlaconf.teleop.sim_leader import SimLeader, SimLeaderConfig

LOOP = LoopConfig()


@pytest.fixture(scope="module")
def robot() -> RobotDescription:
    return load_robot("fr3")


@pytest.fixture(scope="module")
def task() -> TaskConfig:
    return load_task("cup_on_table")


@pytest.fixture(scope="module")
def stack(robot: RobotDescription, task: TaskConfig) -> Iterator[SimStack]:
    s = build_sim_stack(robot, task, LOOP, realtime=False)
    yield s
    s.close()


class SeenByFilter(SafetyFilterHook):
    """The real safety filter hook, keeping what it was given and what it let through."""

    def __init__(self, safety: SafetyFilter):
        super().__init__(safety)
        self.seen: list[tuple[int, Command, Command]] = []

    def on_step(self, obs: Observation, proposed: Command) -> Command:  # type: ignore[override]
        out = super().on_step(obs, proposed)
        self.seen.append((obs.step, proposed, out))
        return out


@dataclass
class Records:
    records: list[StepRecord] = field(default_factory=list)

    def start_episode(self, spec: EpisodeSpec) -> None:
        self.records.clear()

    def step(self, record: StepRecord) -> None:
        self.records.append(record)

    def end_episode(self, result: EpisodeResult) -> None:
        return None


@dataclass
class Run:
    result: EpisodeResult
    assist: AssistHook
    safety: SeenByFilter
    records: list[StepRecord]


def run_assisted(stack: SimStack, robot: RobotDescription, task: TaskConfig, *, windows: str,
                 seed: int = 0, config: SupervisorConfig | None = None,
                 leader_config: SimLeaderConfig | None = None, extra_sink: EstopAt | None = None) -> Run:
    cfg = config or load_supervisor_config()
    policy = build_policy("scripted", stack, robot)
    leader = SimLeader(build_expert(stack.world, robot.build_pinocchio(), robot.tcp_frame),
                       leader_config or SimLeaderConfig(reaction_delay_s=0.5))
    safety = SafetyFilter(robot, cfg.safety, period_s=LOOP.period)
    assist = AssistHook(cfg, robot.limits, leader, ScheduledConfidence.parse(windows),
                        period_s=LOOP.period, safety=safety)
    seen = SeenByFilter(safety)
    sink = Records()
    sinks: list[Records | EstopAt] = [sink]
    if extra_sink is not None:
        extra_sink.assist = assist
        sinks.append(extra_sink)
    loop = ControlLoop(arm=stack.arm, gripper=stack.gripper, cameras=stack.cameras, policy=policy,
                       clock=stack.clock, env=stack.env, config=LOOP, hooks=[assist, seen],
                       sinks=sinks)
    spec = EpisodeSpec(index=0, seed=seed, task=task.name, instruction=task.instruction_for(seed),
                       start_pose=robot.home, time_limit_s=task.time_limit_s)
    try:
        result = asyncio.run(loop.run_episode(spec))
    finally:
        loop.close()
    return Run(result, assist, seen, list(sink.records))


def sent_steps(run: Run) -> tuple[np.ndarray, list[str], np.ndarray]:
    """(steps, sources, q) of every command the filter let through with a target."""
    rows = [(s, out.source, out.q) for s, _, out in run.safety.seen if out.q is not None]
    return np.array([r[0] for r in rows]), [r[1] for r in rows], np.array([r[2] for r in rows])


def test_handoff_is_bounded_smooth_and_filtered(stack: SimStack, robot: RobotDescription,
                                                task: TaskConfig) -> None:
    run = run_assisted(stack, robot, task, windows="40-45")
    a = run.result.notes["assist"]
    assert isinstance(a, dict)
    path = [(e[1], e[3]) for e in a["events"]]
    assert path == [("autonomous", "alert"), ("alert", "engaging"), ("engaging", "teleop"),
                    ("teleop", "returning"), ("returning", "autonomous")], a["events"]
    assert a["confidence_source"] == "schedule" and a["handoffs"] == 1
    h = load_supervisor_config().handoff
    assert a["teleop_steps"] == h.teleop_chunks * h.chunk_steps  # K chunks, then hand back
    assert a["events"][0][0] == 40
    # The claim comes after the simulated operator's 0.5 s reaction (8 steps at 15 Hz).
    assert a["events"][1][0] - a["events"][0][0] == 8
    # Every hooked step is in the notes, and every command went through the filter.
    assert a["step"] == [s for s, _, _ in run.safety.seen]
    sources = {p.source for _, p, _ in run.safety.seen}
    assert {"policy", "teleop", "transition"} <= sources
    by_step = {s: out for s, _, out in run.safety.seen}
    for rec in run.records:
        if rec.step in by_step:
            out = by_step[rec.step]
            assert rec.command.source == out.source
            assert (rec.command.q is None) == (out.q is None)
    # No jump at takeover or hand-back: consecutive targets differ by at most what the
    # arm's velocity limit allows in a period, and a chase by at most converge_rad_per_step.
    steps, srcs, q = sent_steps(run)
    consecutive = np.diff(steps) == 1
    dq = np.max(np.abs(np.diff(q, axis=0)), axis=1)[consecutive]
    assert float(np.max(dq)) <= float(np.max(robot.limits.dq_max * robot.dynamics_factor)) * LOOP.period
    switch = [i for i in range(1, len(srcs)) if srcs[i] != srcs[i - 1] and steps[i] == steps[i - 1] + 1]
    assert len(switch) >= 4  # policy->transition->teleop->transition->policy
    for i in switch:
        assert np.max(np.abs(q[i] - q[i - 1])) <= h.converge_rad_per_step + 1e-9, (srcs[i - 1], srcs[i])
    chase = [i for i in range(1, len(srcs)) if srcs[i] == "transition" and steps[i] == steps[i - 1] + 1]
    assert max(np.max(np.abs(q[i] - q[i - 1])) for i in chase) <= h.converge_rad_per_step + 1e-9
    assert not a["safe_stopped"]
    assert run.result.success, "the assisted episode should still put the cup down"


def test_stale_leader_in_teleop_safe_stops(stack: SimStack, robot: RobotDescription,
                                           task: TaskConfig) -> None:
    cfg = load_supervisor_config()
    run = run_assisted(stack, robot, task, windows="40-45",
                       leader_config=SimLeaderConfig(reaction_delay_s=0.0, stale_after_steps=5))
    a = run.result.notes["assist"]
    assert isinstance(a, dict)
    assert ("teleop", "leader_stale", "safe_stop") in [tuple(e[1:]) for e in a["events"]]
    assert a["safe_stopped"]
    assert a["teleop_steps"] < cfg.handoff.teleop_chunks * cfg.handoff.chunk_steps
    # The frozen leader held the follower still for 0.5 s: nothing to brake, holds to the end.
    after = a["source"][a["state"].index("safe_stop"):]
    assert set(after) == {"hold"}


class EstopAt:
    """A step sink pressing the operator station's e-stop at the n-th teleop step."""

    def __init__(self, n: int):
        self.n, self.count = n, 0
        self.assist: AssistHook | None = None

    def start_episode(self, spec: EpisodeSpec) -> None:
        self.count = 0

    def step(self, record: StepRecord) -> None:
        self.count += record.command.source == "teleop"
        if self.count == self.n and self.assist is not None:
            self.assist.request_estop()

    def end_episode(self, result: EpisodeResult) -> None:
        return None


def test_estop_in_teleop_brakes_with_ruckig_then_holds(stack: SimStack, robot: RobotDescription,
                                                       task: TaskConfig) -> None:
    estop = EstopAt(12)
    run = run_assisted(stack, robot, task, windows="40-45", extra_sink=estop)
    a = run.result.notes["assist"]
    assert isinstance(a, dict)
    assert ("teleop", "estop", "safe_stop") in [tuple(e[1:]) for e in a["events"]]
    after = a["source"][a["state"].index("safe_stop"):]
    n = after.count("transition")
    assert n >= 2 and after[:n] == ["transition"] * n and set(after[n:]) == {"hold"}
    _, srcs, q = sent_steps(run)
    brake = np.array([qq for s, qq in zip(srcs, q, strict=True) if s == "transition"])[-n - 1:]
    speed = np.max(np.abs(np.diff(brake, axis=0)), axis=1)
    assert speed[0] > 1e-3, "the arm should be moving when the e-stop comes"
    # Decelerates to rest: the last period covers at most a braking a_max dt^2 / 2 (to v = 0).
    a_max = float(np.max(robot.limits.ddq_max)) * load_supervisor_config().transitions.dynamics_factor
    assert np.all(np.diff(speed) <= 1e-9) and speed[-1] <= a_max * LOOP.period**2 / 2


def test_engage_refused_when_leader_far(stack: SimStack, robot: RobotDescription, task: TaskConfig) -> None:
    base = load_supervisor_config()
    cfg = base.model_copy(update={"handoff": base.handoff.model_copy(update={"engage_timeout_s": 1.0})})
    run = run_assisted(stack, robot, task, windows="40-41", config=cfg,
                       leader_config=SimLeaderConfig(reaction_delay_s=0.0, engage_offset_rad=0.9))
    a = run.result.notes["assist"]
    assert isinstance(a, dict)
    assert "teleop" not in a["state"]
    assert ("engaging", "timeout", "returning") in [tuple(e[1:]) for e in a["events"]]
    # Held (refused) on every ENGAGING step, for the 1 s timeout at 15 Hz (+1 for round-off).
    assert a["engage_refused_steps"] == a["state"].count("engaging") in (15, 16)
    engaging = [src for st, src in zip(a["state"], a["source"], strict=True) if st == "engaging"]
    assert set(engaging) == {"hold"}
    assert a["state"][-1] == "autonomous"


def test_scheduled_confidence_parses_and_is_named() -> None:
    s = ScheduledConfidence.parse("3-5, 10-10", p_low=0.1)
    obs = [dataclasses.replace(_obs(), step=k) for k in range(12)]
    assert [s.reading(o) for o in obs] == [None] * 3 + [0.1] * 3 + [None] * 4 + [0.1, None]
    assert s.name == "schedule"
    with pytest.raises(ValueError, match="windows like"):
        ScheduledConfidence.parse("3..5")


def _obs() -> Observation:
    return Observation(q=np.zeros(7), dq=np.zeros(7), gripper_width=0.08, gripper_command=0.0,
                       instruction="", step=0, timestamp=0.0)
