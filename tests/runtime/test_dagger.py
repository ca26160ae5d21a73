"""Expert agreement: the judged policy's deviation and the trigger it drives."""

from __future__ import annotations

import numpy as np
import pytest

from vlaconf.policies.base import Observation, PolicyMetadata, PolicyOutput
from vlaconf.runtime.dagger import ExpertAgreement, JudgedOutput, JudgedPolicy


class ChunkPolicy:
    """A deterministic policy: the same (H, 8) chunk offset from the observed q."""

    def __init__(self, offset: float, grip: float = 0.0, chunk: int = 16):
        self.offset, self.grip, self.chunk, self.resets = offset, grip, chunk, 0

    @property
    def metadata(self) -> PolicyMetadata:
        return PolicyMetadata(name="chunk", chunk=self.chunk, control_hz=15.0, uses_images=False)

    def reset(self, *, instruction: str, seed: int) -> None:
        self.resets += 1

    def infer(self, obs: Observation) -> PolicyOutput:
        rows = np.zeros((self.chunk, 8))
        rows[:, :7] = obs.q + self.offset * np.arange(1, self.chunk + 1)[:, None] / self.chunk
        rows[:, 7] = self.grip
        return PolicyOutput(actions=rows)


def _obs(step: int = 0) -> Observation:
    return Observation(q=np.zeros(7), dq=np.zeros(7), gripper_width=0.08, gripper_command=0.0,
                       instruction="", step=step, timestamp=0.0)


def test_deviation_over_the_executed_rows_only() -> None:
    judged = JudgedPolicy(ChunkPolicy(0.16), ChunkPolicy(0.0), rows=8)
    out = judged.infer(_obs())
    assert isinstance(out, JudgedOutput)
    assert out.deviation_rad == pytest.approx(0.08)  # row 8 of 16, not the chunk's end
    assert not out.gripper_disagrees
    np.testing.assert_array_equal(out.actions, ChunkPolicy(0.16).infer(_obs()).actions)
    judged.reset(instruction="x", seed=1)
    assert judged.policy.resets == judged.judge.resets == 1  # type: ignore[attr-defined]


def test_trigger_fires_on_deviation_or_gripper_disagreement() -> None:
    src = ExpertAgreement(0.05)
    src.on_chunk(JudgedPolicy(ChunkPolicy(0.16), ChunkPolicy(0.0)).infer(_obs()))
    assert src.reading(_obs()) == 0.0
    src.on_chunk(JudgedPolicy(ChunkPolicy(0.01), ChunkPolicy(0.0)).infer(_obs()))
    assert src.reading(_obs()) is None  # close enough: no reading, never a fake "high"
    src.on_chunk(JudgedPolicy(ChunkPolicy(0.0, grip=1.0), ChunkPolicy(0.0)).infer(_obs()))
    assert src.reading(_obs()) == 0.0
    src.reset()
    assert src.reading(_obs()) is None
    lax = ExpertAgreement(0.05, gripper=False)
    lax.on_chunk(JudgedPolicy(ChunkPolicy(0.0, grip=1.0), ChunkPolicy(0.0)).infer(_obs()))
    assert lax.reading(_obs()) is None


def test_misuse_is_an_error() -> None:
    with pytest.raises(TypeError, match="JudgedPolicy"):
        ExpertAgreement().on_chunk(ChunkPolicy(0.0).infer(_obs()))
    with pytest.raises(ValueError, match="threshold"):
        ExpertAgreement(0.0)
    with pytest.raises(ValueError, match="rows"):
        JudgedPolicy(ChunkPolicy(0.0), ChunkPolicy(0.0), rows=17)


class FirstJointArm:
    """A stand-in TCP at 0.6 m reach on joint 1 alone (the chunks here move every joint)."""

    def poses(self, q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        q = np.asarray(q).reshape(-1, 7)
        pos = np.stack([0.6 * np.cos(q[:, 0]), 0.6 * np.sin(q[:, 0]), np.zeros(len(q))], axis=1)
        return pos, np.tile(np.eye(3), (len(q), 1, 1))


def test_tcp_distance_fires_where_the_joint_threshold_does_not() -> None:
    judged = JudgedPolicy(ChunkPolicy(0.08), ChunkPolicy(0.0), rows=8, kinematics=FirstJointArm())
    out = judged.infer(_obs())
    assert out.deviation_rad == pytest.approx(0.04)
    assert out.deviation_m == pytest.approx(2 * 0.6 * np.sin(0.02))  # the chord of 0.04 rad
    coarse = ExpertAgreement(0.12)
    coarse.on_chunk(out)
    assert coarse.reading(_obs()) is None  # 0.04 rad < 0.12: the joint test does not see 2.4 cm
    fine = ExpertAgreement(0.12, threshold_m=0.01)
    fine.on_chunk(out)
    assert fine.reading(_obs()) == 0.0
    fine.on_chunk(JudgedPolicy(ChunkPolicy(0.01), ChunkPolicy(0.0), kinematics=FirstJointArm()).infer(_obs()))
    assert fine.reading(_obs()) is None  # 3 mm apart


def test_tcp_threshold_needs_a_judge_with_fk() -> None:
    assert JudgedPolicy(ChunkPolicy(0.0), ChunkPolicy(0.0)).infer(_obs()).deviation_m is None
    with pytest.raises(TypeError, match="kinematics"):
        ExpertAgreement(0.12, threshold_m=0.01).on_chunk(
            JudgedPolicy(ChunkPolicy(0.0), ChunkPolicy(0.0)).infer(_obs()))
    with pytest.raises(ValueError, match="threshold_m"):
        ExpertAgreement(0.12, threshold_m=0.0)


def test_the_cli_judge_measures_the_simulated_tcp() -> None:
    """`--expert-trigger-m` gives the judge the robot's FK, in the frame the simulator's TCP
    is in: FK of the reset pose equals MuJoCo's TCP position."""
    from vlaconf.drivers.description import load_robot
    from vlaconf.policies.experts import build_expert
    from vlaconf.runtime.assist_profile import apply_defaults
    from vlaconf.runtime.cli import _judged
    from vlaconf.runtime.cli_args import parser
    from vlaconf.runtime.config import LoopConfig
    from vlaconf.runtime.sim_stack import build_sim_stack
    from vlaconf.sim.task_config import load_task

    robot, task = load_robot("fr3"), load_task("cup_on_table")
    stack = build_sim_stack(robot, task, LoopConfig(), realtime=False)
    try:
        expert = build_expert(stack.world, robot.build_pinocchio(), robot.tcp_frame)
        for extra, measured in (((), False), (("--expert-trigger-m", "0.02"), True)):
            args = parser().parse_args(["--task", "cup_on_table", "--assist",
                                        "--expert-trigger", "0.5", *extra])
            apply_defaults(args)
            judged = _judged(args, stack, robot, expert)
            assert isinstance(judged, JudgedPolicy) and (judged.kinematics is not None) == measured
        assert judged.kinematics is not None
        home = np.asarray(robot.home, np.float64)
        stack.world.reset(0, start_pose=home)
        pos, _ = judged.kinematics.poses(home[None])
        np.testing.assert_allclose(pos[0], stack.world.tcp_pose()[0], atol=1e-4)
    finally:
        stack.close()


@pytest.mark.parametrize(("flags", "message"), [
    (("--expert-trigger-m", "0.01"), "--expert-trigger-m needs --expert-trigger"),
    (("--assist", "--expert-trigger", "0.12", "--expert-trigger-m", "-0.01"), "must be > 0 metres"),
    (("--assist", "--expert-trigger", "0.12", "--expert-trigger-m", "nan"), "must be > 0 metres"),
])
def test_tcp_trigger_flags_are_checked(flags: tuple[str, ...], message: str) -> None:
    from vlaconf.runtime.assist_profile import apply_defaults
    from vlaconf.runtime.cli_args import check, parser

    def checked(*argv: str) -> str | None:
        args = parser().parse_args(["--task", "fold_towel", *argv])
        apply_defaults(args)  # as the CLI does before `check`
        return check(args)

    problem = checked(*flags)
    assert problem is not None and message in problem
    assert checked("--assist", "--expert-trigger", "0.12", "--expert-trigger-m", "0.01") is None
