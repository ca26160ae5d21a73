"""The scripted duck expert: chunk format, full episodes on fixed seeds, and a fresh expert
taking over mid-episode (lid half open, lid open, duck in the hand)."""

from __future__ import annotations

import asyncio

import numpy as np
import pytest

from vlaconf.drivers.description import RobotDescription, load_robot
from vlaconf.drivers.mujoco_arm import MujocoArm
from vlaconf.drivers.mujoco_gripper import MujocoGripper
from vlaconf.policies.base import Observation, Policy
from vlaconf.policies.experts import build_expert
from vlaconf.policies.retime import Retimed
from vlaconf.policies.scripted_duck import ScriptedDuckExpert, _State
from vlaconf.sim.task_config import load_task
from vlaconf.sim.world import SimWorld

CONTROL_DT = 1 / 15
EXECUTE = 8  # re-infer every 8 steps, as the runtime does
MAX_STEPS = 600  # the task's 40 s limit at 15 Hz


class Rig:
    """World, drivers and an expert in a minimal lockstep loop (no runtime)."""

    def __init__(self, robot: RobotDescription) -> None:
        self.robot = robot
        self.world = SimWorld(robot.sim_asset(), load_task("duck_into_cooker"))
        self.arm = MujocoArm(self.world, robot.limits, dynamics_factor=robot.dynamics_factor)
        self.gripper = MujocoGripper(self.world, max_width=robot.gripper_max_width,
                                     max_speed=robot.gripper_max_speed)
        self.pin_model = robot.build_pinocchio()
        self.chunks: list[np.ndarray] = []
        self.phases: list[str] = []

    def expert(self) -> ScriptedDuckExpert:
        return ScriptedDuckExpert(self.world, self.pin_model, self.robot.tcp_frame)

    async def observe(self, k: int) -> Observation:
        s = await self.arm.state()
        g = await self.gripper.state()
        return Observation(q=s.q, dq=s.dq, gripper_width=g.width, gripper_command=g.command,
                           instruction="", step=k, timestamp=s.timestamp,
                           sim_state=self.world.privileged_state())

    async def _run(self, pol: ScriptedDuckExpert, k_start: int, steps: int,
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

    def run(self, pol: ScriptedDuckExpert, *, k_start: int = 0, steps: int = MAX_STEPS,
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
    pol = rig.expert()
    done = rig.run(pol)
    return done, list(rig.chunks), list(rig.phases), pol.ik_failures


def test_protocol_metadata_and_registry(rig: Rig) -> None:
    pol = rig.expert()
    assert isinstance(pol, Policy)
    md = pol.metadata
    assert md.name == "scripted_duck" and md.chunk == 16 and not md.uses_images
    built = build_expert(rig.world, rig.pin_model, rig.robot.tcp_frame)
    assert isinstance(built, Retimed) and isinstance(built.inner, ScriptedDuckExpert)


def test_needs_privileged_state(rig: Rig) -> None:
    rig.world.reset(0)
    obs = asyncio.run(rig.observe(0))
    bare = Observation(q=obs.q, dq=obs.dq, gripper_width=obs.gripper_width,
                       gripper_command=obs.gripper_command, instruction="", step=0,
                       timestamp=obs.timestamp)
    with pytest.raises(ValueError, match="sim_state"):
        rig.expert().infer(bare)


def test_full_episode_succeeds(episode: tuple[int | None, list[np.ndarray], list[str], int],
                               rig: Rig) -> None:
    done, _, phases, ik_failures = episode
    assert done is not None, f"no success in {MAX_STEPS} steps; phases {phases}"
    assert done * CONTROL_DT < 30.0  # about 20 s scripted, limit 40 s
    assert ik_failures == 0
    for phase in ("reach_knob", "descend_knob", "close_knob", "swing", "release_knob",
                  "leave_knob", "reach_duck", "close_duck", "lift", "carry", "release"):
        assert phase in phases, phases
    assert phases.index("swing") < phases.index("reach_duck") < phases.index("carry")
    assert rig.world.status().lid_angle > np.radians(90)


def test_chunks_shape_finite_and_inside_limits(
        episode: tuple[int | None, list[np.ndarray], list[str], int],
        robot: RobotDescription) -> None:
    _, chunks, _, _ = episode
    lim = robot.limits
    for c in chunks:
        assert c.shape == (16, 8) and np.all(np.isfinite(c))
        assert np.all(c[:, :7] >= lim.q_min) and np.all(c[:, :7] <= lim.q_max)
        assert np.all((c[:, 7] >= 0.0) & (c[:, 7] <= 1.0))
        step = np.abs(np.diff(c[:, :7], axis=0))
        assert np.all(step <= lim.dq_max * CONTROL_DT), (step / (lim.dq_max * CONTROL_DT)).max()


@pytest.mark.parametrize("seed", [1, 2])
def test_fixed_seeds_succeed(rig: Rig, seed: int) -> None:
    rig.world.reset(seed)
    assert rig.run(rig.expert()) is not None


@pytest.mark.parametrize("handoff", ["swing", "reach_duck", "carry", "lower"])
def test_fresh_expert_takes_over_mid_episode(rig: Rig, handoff: str) -> None:
    rig.world.reset(3)
    rig.phases = []
    k = rig.run(rig.expert(), stop_phase=handoff)
    assert k is not None, f"first expert never reached {handoff!r}: {rig.phases}"
    if handoff == "reach_duck":
        assert rig.world.status().lid_angle > np.radians(85)  # the lid is open
    if handoff in ("carry", "lower"):
        status = rig.world.status()
        assert not status.released and not status.success  # the duck is in the closed hand
    if handoff == "lower":  # held over the pot, above the rim: not inside yet
        assert not rig.world.status().inside
    # A new instance, knowing nothing of the episode so far, continues from the state.
    rig.phases = []
    done = rig.run(rig.expert(), k_start=k, steps=MAX_STEPS - k)
    assert done is not None, f"takeover at {handoff!r} did not succeed: {rig.phases}"


def test_takeover_after_a_pause_with_lid_open(rig: Rig) -> None:
    """The first expert stops right after letting go of the knob; the watchdog holds the arm
    for a second, then a fresh expert finishes the task."""
    rig.world.reset(5)
    k = rig.run(rig.expert(), stop_phase="leave_knob")
    assert k is not None
    rig.world.advance(1.0)
    assert rig.world.status().lid_angle > np.radians(85)  # it stays open on its own
    done = rig.run(rig.expert(), k_start=k + 15, steps=MAX_STEPS)
    assert done is not None and rig.world.status().success


@pytest.mark.slow
@pytest.mark.parametrize("seed", range(10, 20))
def test_expert_succeeds_across_seeds(rig: Rig, seed: int) -> None:
    rig.world.reset(seed)
    assert rig.run(rig.expert()) is not None


def test_a_close_blocked_wider_than_the_knob_opens_after_blocked_time(rig: Rig) -> None:
    """Fingers stopped at 41 mm on the knob (22 mm): a finger on the ball's edge or post after
    a pinch off the ball. The expert waits `blocked_time` for them to close, then opens."""
    rig.world.reset(0)
    pol = rig.expert()
    state = rig.world.privileged_state()
    yaw = pol._knob_yaw(_State.read(state))  # the hand at the knob, turned to pinch it
    q = pol._ik.solve(np.asarray(rig.robot.home, dtype=np.float64), state["knob_pos"],
                      pol._rot(yaw))

    def at(t: float) -> Observation:
        return Observation(q=q, dq=np.zeros(7), gripper_width=0.041, gripper_command=1.0,
                           instruction="", step=int(t * 15), timestamp=t, sim_state=state)

    pol.infer(at(0.0))
    assert pol.phase == "close_knob"
    pol.infer(at(pol.config.blocked_time - 0.1))
    assert pol.phase == "close_knob"  # still closing: a clean close takes 0.8 s
    out = pol.infer(at(pol.config.blocked_time + 0.1))
    assert pol.phase == "open" and np.all(out.actions[:, 7] == 0.0)
