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
