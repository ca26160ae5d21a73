"""The scripted cup expert: chunk format and limits, IK round trip, full episodes and
mid-episode takeover by a fresh expert instance."""

from __future__ import annotations

import asyncio
import dataclasses
from typing import Any

import numpy as np
import pytest

from vlaconf.drivers.description import RobotDescription, load_robot
from vlaconf.drivers.mujoco_arm import MujocoArm
from vlaconf.drivers.mujoco_gripper import MujocoGripper
from vlaconf.policies.base import Observation, Policy
from vlaconf.policies.ik import IKError, PoseIK
from vlaconf.policies.motion import (
    GOVERNOR_CUT,
    GOVERNOR_HIGH,
    GOVERNOR_RECOVER,
    SLOW_FLOOR,
    SpeedGovernor,
    speed_scale,
)
from vlaconf.policies.scripted_cup import ScriptedCupExpert
from vlaconf.sim.task_config import load_task
from vlaconf.sim.world import SimWorld

CONTROL_DT = 1 / 15
EXECUTE = 8  # re-infer every 8 steps, as the runtime does
MAX_STEPS = 450  # the task's 30 s limit at 15 Hz
# The working tree's Observation may carry privileged sim state for scripted experts.
HAS_SIM_STATE = "sim_state" in {f.name for f in dataclasses.fields(Observation)}


class Rig:
    """World, drivers and an expert in a minimal lockstep loop (no runtime)."""

    def __init__(self, robot: RobotDescription) -> None:
        self.robot = robot
        self.world = SimWorld(robot.sim_asset(), load_task("cup_on_table"))
        self.arm = MujocoArm(self.world, robot.limits, dynamics_factor=robot.dynamics_factor)
        self.gripper = MujocoGripper(self.world, max_width=robot.gripper_max_width,
                                     max_speed=robot.gripper_max_speed)
        self.pin_model = robot.build_pinocchio()
        self.chunks: list[np.ndarray] = []
        self.phases: list[str] = []

    def expert(self) -> ScriptedCupExpert:
        return ScriptedCupExpert(self.world, self.pin_model, self.robot.tcp_frame)

    async def observe(self, k: int) -> Observation:
        s = await self.arm.state()
        g = await self.gripper.state()
        extra: dict[str, Any] = {}
        if HAS_SIM_STATE:
            extra["sim_state"] = self.world.privileged_state()
        return Observation(q=s.q, dq=s.dq, gripper_width=g.width, gripper_command=g.command,
                           instruction="", step=k, timestamp=s.timestamp, **extra)

    async def _run(self, pol: ScriptedCupExpert, k_start: int, steps: int,
                   stop_phase: str | None) -> int | None:
        chunk = None
        k0 = k_start
        for k in range(k_start, k_start + steps):
            if chunk is None or k - k0 >= EXECUTE:
                chunk = pol.infer(await self.observe(k)).actions
                k0 = k
                self.chunks.append(chunk)
                self.phases.append(pol.phase)
                if stop_phase is not None and pol.phase == stop_phase:
                    return k
            row = chunk[k - k0]
            await self.arm.command(row[:7])
            await self.gripper.command(float(row[7]))
            self.world.advance(CONTROL_DT)
            if stop_phase is None and self.world.status().success:
                return k
        return None

    def run(self, pol: ScriptedCupExpert, *, k_start: int = 0, steps: int = MAX_STEPS,
            stop_phase: str | None = None) -> int | None:
        """Success step (or the step `stop_phase` was first planned); None if neither."""
        return asyncio.run(self._run(pol, k_start, steps, stop_phase))


@pytest.fixture(scope="module")
def robot() -> RobotDescription:
    return load_robot("fr3")


@pytest.fixture(scope="module")
def rig(robot: RobotDescription) -> Rig:
    return Rig(robot)


@pytest.fixture(scope="module")
def episode(rig: Rig) -> tuple[int | None, list[np.ndarray], list[str], int]:
    rig.world.reset(0)
    rig.chunks, rig.phases = [], []
    trips0 = rig.arm.watchdog_trips
    done = rig.run(rig.expert())
    return done, list(rig.chunks), list(rig.phases), rig.arm.watchdog_trips - trips0


def test_protocol_and_metadata(rig: Rig) -> None:
    pol = rig.expert()
    assert isinstance(pol, Policy)
    md = pol.metadata
    assert md.chunk == 16 and md.control_hz == 15.0 and not md.uses_images


def test_full_episode_succeeds(episode: tuple[int | None, list[np.ndarray], list[str], int],
                               rig: Rig) -> None:
    done, _, phases, trips = episode
    assert done is not None, f"no success in {MAX_STEPS} steps; phases {phases}"
    assert done * CONTROL_DT < 20.0  # "about 10 s" scripted
    assert trips == 0
    # The expert really went through the pick and place.
    for phase in ("reach", "descend", "squeeze", "lift", "carry", "lower", "release"):
        assert phase in phases, phases
    assert phases.index("descend") < phases.index("lift") < phases.index("carry")


def test_chunks_shape_finite_and_inside_limits(
        episode: tuple[int | None, list[np.ndarray], list[str], int],
        robot: RobotDescription) -> None:
    _, chunks, _, _ = episode
    assert len(chunks) > 10
    lim = robot.limits
    for c in chunks:
        assert c.shape == (16, 8)
        assert np.all(np.isfinite(c))
        assert np.all(c[:, :7] >= lim.q_min) and np.all(c[:, :7] <= lim.q_max)
        assert np.all((c[:, 7] >= 0.0) & (c[:, 7] <= 1.0))
        # Consecutive rows are 1/15 s apart: within the robot's velocity limits.
        step = np.abs(np.diff(c[:, :7], axis=0))
        assert np.all(step <= lim.dq_max * CONTROL_DT), (step / (lim.dq_max * CONTROL_DT)).max()


def test_chunks_inside_scaled_velocity_limits(
        episode: tuple[int | None, list[np.ndarray], list[str], int],
        robot: RobotDescription) -> None:
    _, chunks, _, _ = episode
    per_step = robot.limits.scaled(robot.dynamics_factor).dq_max * CONTROL_DT
    worst = max(float((np.abs(np.diff(c[:, :7], axis=0)) / per_step).max()) for c in chunks)
    assert worst <= 1.0, worst


@pytest.mark.parametrize("joint", [1, 3, 5])
def test_reach_from_a_tilted_hand_makes_progress(rig: Rig, robot: RobotDescription,
                                                 joint: int) -> None:
    """A start 0.05 rad off home in a pitch joint tilts the hand off pointing down: every
    row's IK must turn it back, more joint motion than one row allows at any step length.
    The chunk still moves towards the cup inside the per-row speeds (it used to hold the
    start in every row, so the arm stalled mid-reach for good)."""
    q = robot.home.astype(np.float64).copy()
    q[joint] += 0.05
    cup = np.array([0.419, 0.109, 0.045])
    obs = Observation(q=q, dq=np.zeros(7), gripper_width=0.08, gripper_command=0.0,
                      instruction="", step=0, timestamp=0.0, sim_state={"cup_pos": cup},
                      commanded_q=q)
    pol = rig.expert()
    rows = pol.infer(obs).actions
    assert pol.phase == "reach"
    per_step = robot.limits.scaled(robot.dynamics_factor).dq_max * CONTROL_DT
    assert np.all(np.abs(np.diff(rows[:, :7], axis=0)) <= per_step)
    ik = PoseIK(rig.pin_model, robot.tcp_frame, rest=robot.home)
    (start, _), (end, _) = ik.fk(rows[0, :7]), ik.fk(rows[-1, :7])
    above = np.array([cup[0], cup[1], pol.config.approach_height + 0.55 * task_height(rig)])
    assert np.linalg.norm(above - end) < np.linalg.norm(above - start) - 0.05


@pytest.fixture(scope="module")
def ik(robot: RobotDescription) -> PoseIK:
    return PoseIK(robot.build_pinocchio(), robot.tcp_frame, rest=robot.home)


def test_ik_round_trip(ik: PoseIK, robot: RobotDescription) -> None:
    rng = np.random.default_rng(0)
    # Configurations around the working posture (60 damped iterations from a 0.1 rad warm
    # start; near singular corners of the joint box they need more).
    lo, hi = robot.limits.q_min + 0.1, robot.limits.q_max - 0.1
    for _ in range(30):
        q_true = np.clip(robot.home + rng.uniform(-0.6, 0.6, 7), lo, hi)
        pos, rot = ik.fk(q_true)
        q0 = np.clip(q_true + rng.uniform(-0.1, 0.1, 7), lo, hi)
        q = ik.solve(q0, pos, rot)
        p2, r2 = ik.fk(q)
        assert np.max(np.abs(p2 - pos)) < 1e-4
        assert np.max(np.abs(r2 - rot)) < 1e-3
        assert np.all(q >= robot.limits.q_min) and np.all(q <= robot.limits.q_max)


def test_ik_round_trip_workspace_poses(ik: PoseIK, robot: RobotDescription) -> None:
    """Hand-down poses over the table, from home, as the expert asks for them."""
    _, down = ik.fk(robot.home)
    for pos in ([0.5, 0.2, 0.05], [0.4, 0.05, 0.2], [0.62, 0.3, 0.1], [0.5, -0.25, 0.05]):
        q = ik.solve(robot.home, np.array(pos), down)
        p2, r2 = ik.fk(q)
        np.testing.assert_allclose(p2, pos, atol=1e-4)
        np.testing.assert_allclose(r2, down, atol=1e-3)


def test_ik_unreachable_raises(ik: PoseIK, robot: RobotDescription) -> None:
    _, down = ik.fk(robot.home)
    with pytest.raises(IKError):
        ik.solve(robot.home, np.array([2.0, 0.0, 0.5]), down)


def test_ik_step_is_local_and_inside_its_joint_bound(ik: PoseIK, robot: RobotDescription) -> None:
    """`PoseIK.step`: one bounded least-squares step closes part of a pose error (8 cm and
    a 0.2 rad tilt), no joint moving more than `max_dq`; repeated, it converges."""
    home = robot.home.astype(np.float64)
    pos, down = ik.fk(home)
    goal = pos + np.array([0.05, 0.04, -0.05])
    tilted = home.copy()
    tilted[5] += 0.2
    max_dq = np.full(7, 0.02)
    q = tilted
    errors = []
    for _ in range(60):
        nxt = ik.step(q, goal, down, max_dq)
        assert np.all(np.abs(nxt - q) <= max_dq + 1e-12)
        q = nxt
        p, r = ik.fk(q)
        errors.append(np.linalg.norm(goal - p) + np.linalg.norm(r - down))
    assert errors[0] < np.linalg.norm(goal - ik.fk(tilted)[0]) + np.linalg.norm(ik.fk(tilted)[1] - down)
    assert errors[-1] < 0.002


def test_ik_fk_matches_simulator_tcp(rig: Rig, ik: PoseIK) -> None:
    rig.world.reset(0)
    q = np.asarray(asyncio.run(rig.arm.state()).q)
    pos, rot = rig.world.tcp_pose()
    p2, r2 = ik.fk(q)
    np.testing.assert_allclose(p2, pos, atol=1e-6)
    np.testing.assert_allclose(r2, rot, atol=1e-6)


@pytest.mark.parametrize("handoff", ["descend", "squeeze", "lift", "carry", "lower"])
def test_fresh_expert_takes_over_mid_episode(rig: Rig, handoff: str) -> None:
    rig.world.reset(1)
    rig.chunks, rig.phases = [], []
    k = rig.run(rig.expert(), stop_phase=handoff)
    assert k is not None, f"first expert never reached {handoff!r}: {rig.phases}"
    if handoff in ("lift", "carry", "lower"):
        status = rig.world.status()
        assert not status.released  # the cup is in the closed hand
    # A new instance, knowing nothing of the episode so far, continues from the state.
    rig.phases = []
    done = rig.run(rig.expert(), k_start=k, steps=MAX_STEPS - k)
    assert done is not None, f"takeover at {handoff!r} did not succeed: {rig.phases}"
    assert rig.world.status().success


def test_takeover_with_cup_held_above_table(rig: Rig, robot: RobotDescription) -> None:
    """Run until the cup is carried, then hand off after a pause (the first expert stops
    commanding, the watchdog holds the arm with the cup in the closed hand)."""
    rig.world.reset(2)
    k = rig.run(rig.expert(), stop_phase="carry")
    assert k is not None
    trips0 = rig.arm.watchdog_trips
    rig.world.advance(1.0)  # no commands: the arm holds, the gripper keeps squeezing
    assert rig.arm.watchdog_trips == trips0 + 1
    status = rig.world.status()
    assert status.cup_pos[2] > task_height(rig) / 2 + 0.02 and not status.released
    done = rig.run(rig.expert(), k_start=k + 15, steps=MAX_STEPS)
    assert done is not None and rig.world.status().success


def task_height(rig: Rig) -> float:
    return rig.world.task_config.cup.height


@pytest.mark.slow
@pytest.mark.parametrize("seed", range(3, 13))
def test_expert_succeeds_across_seeds(rig: Rig, seed: int) -> None:
    rig.world.reset(seed)
    assert rig.run(rig.expert()) is not None


def test_a_lagging_arm_slows_the_next_chunk(rig: Rig, robot: RobotDescription) -> None:
    """The commanded state 0.15 rad ahead of the measured one (an arm slower than the plan,
    as franky-sim below real time): the reach chunk covers less ground than when the arm
    keeps up, so the gap stops growing before plans restart from the measured posture."""
    cup = np.array([0.419, 0.109, 0.045])
    ik = PoseIK(rig.pin_model, robot.tcp_frame, rest=robot.home)
    q = robot.home.astype(np.float64).copy()

    def travel(measured: np.ndarray) -> float:
        obs = Observation(q=measured, dq=np.zeros(7), gripper_width=0.08, gripper_command=0.0,
                          instruction="", step=0, timestamp=0.0, sim_state={"cup_pos": cup},
                          commanded_q=q)
        rows = rig.expert().infer(obs).actions
        return float(np.linalg.norm(ik.fk(rows[-1, :7])[0] - ik.fk(rows[0, :7])[0]))

    lagging = q.copy()
    lagging[5] -= 0.15
    assert travel(lagging) < 0.7 * travel(q)
    assert speed_scale(dataclasses.replace(_obs_at(q), commanded_q=q)) == 1.0
    assert speed_scale(dataclasses.replace(_obs_at(lagging), commanded_q=q)) < 0.5
    assert speed_scale(_obs_at(q)) == 1.0  # nothing commanded yet


def _obs_at(q: np.ndarray) -> Observation:
    return Observation(q=q, dq=np.zeros(7), gripper_width=0.08, gripper_command=0.0,
                       instruction="", step=0, timestamp=0.0)


def test_the_speed_governor_remembers_a_lagging_arm() -> None:
    """An arm that keeps lagging a little past the band is slowed chunk after chunk (where the
    memoryless scale would stay near 1), recovers once it keeps up, and starts each episode
    at full speed."""
    q = np.zeros(7)
    lag = q.copy()
    lag[1] = GOVERNOR_HIGH + 0.005
    lagging = dataclasses.replace(_obs_at(lag), commanded_q=q)
    gov = SpeedGovernor()
    scales = [gov.update(lagging) for _ in range(4)]
    assert speed_scale(lagging) == 1.0  # inside FULL_SPEED_GAP: no memoryless slow-down
    assert scales == sorted(scales, reverse=True) and scales[-1] == pytest.approx(GOVERNOR_CUT ** 4)
    for _ in range(30):
        gov.update(lagging)
    assert gov.scale == SLOW_FLOOR
    keeping_up = dataclasses.replace(_obs_at(q), commanded_q=q)
    assert gov.update(keeping_up) == pytest.approx(SLOW_FLOOR * GOVERNOR_RECOVER)
    gov.reset()
    assert gov.update(lagging) == pytest.approx(GOVERNOR_CUT)


def test_rows_whose_ik_does_not_converge_take_the_local_step(
        rig: Rig, robot: RobotDescription, monkeypatch: pytest.MonkeyPatch) -> None:
    """An IKError on a row (CI: 3 mm short after the solver's iterations) no longer ends the
    episode: the row takes the local least-squares step, inside the per-row speeds, and the
    chunk still heads for the cup."""
    pol = rig.expert()
    ik = pol._ik

    def never(*_: object) -> np.ndarray:
        raise IKError("stalled")

    monkeypatch.setattr(ik, "solve", never)
    q = robot.home.astype(np.float64).copy()
    cup = np.array([0.419, 0.109, 0.045])
    obs = Observation(q=q, dq=np.zeros(7), gripper_width=0.08, gripper_command=0.0,
                      instruction="", step=0, timestamp=0.0, sim_state={"cup_pos": cup},
                      commanded_q=q)
    rows = pol.infer(obs).actions
    per_step = robot.limits.scaled(robot.dynamics_factor).dq_max * CONTROL_DT
    assert np.isfinite(rows).all() and np.all(np.abs(np.diff(rows[:, :7], axis=0)) <= per_step)
    (start, _), (end, _) = ik.fk(rows[0, :7]), ik.fk(rows[-1, :7])
    assert np.linalg.norm(cup[:2] - end[:2]) < np.linalg.norm(cup[:2] - start[:2]) - 0.02
