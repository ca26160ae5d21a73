"""bench/vla_ensemble.py: overlapping chunks' joint targets averaged, the closure the newest's."""

from __future__ import annotations

import dataclasses
import sys
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from vlaconf.policies.base import PolicyOutput
from vlaconf.tests.policies.test_vla_policy import observation

sys.path.insert(0, str(Path(__file__).resolve().parents[2] / "bench"))
from vla_ensemble import Ensembled


class _StepChunks:
    """Stands in for the VLA: every joint target of the chunk inferred at step s is s."""

    metadata = None

    def reset(self, *, instruction: str, seed: int) -> None:
        pass

    def infer(self, obs: Any) -> PolicyOutput:
        rows = np.full((16, 8), float(obs.step))
        rows[:, 7] = float(obs.step > 0)  # open in the first chunk, closed after
        return PolicyOutput(actions=rows)


def _at(policy: Ensembled, step: int) -> np.ndarray:
    return policy.infer(dataclasses.replace(observation(), step=step)).actions


def test_rows_average_the_chunks_that_cover_their_step() -> None:
    policy = Ensembled(_StepChunks(), 0.0)  # type: ignore[arg-type]
    policy.reset(instruction="x", seed=0)
    np.testing.assert_array_equal(_at(policy, 0)[:, :7], 0.0)
    rows = _at(policy, 2)
    np.testing.assert_array_equal(rows[:14, :7], 1.0)  # steps 2-15: chunks 0 and 2
    np.testing.assert_array_equal(rows[14:, :7], 2.0)  # steps 16-17: chunk 2 alone
    np.testing.assert_array_equal(rows[:, 7], 1.0)  # the newest chunk's closure, not 0.5
    rows = _at(policy, 16)  # chunk 0 covered steps 0-15 only
    np.testing.assert_array_equal(rows[:2, :7], 9.0)  # steps 16-17: chunks 2 and 16
    np.testing.assert_array_equal(rows[2:, :7], 16.0)


def test_a_decay_weights_the_oldest_most_and_a_reset_forgets() -> None:
    policy = Ensembled(_StepChunks(), np.log(3.0))  # type: ignore[arg-type]
    _at(policy, 0)
    np.testing.assert_allclose(_at(policy, 2)[0, :7], (0.0 * 1 + 2.0 / 3) / (1 + 1 / 3))
    policy.reset(instruction="x", seed=0)
    np.testing.assert_array_equal(_at(policy, 3)[:, :7], 3.0)
    with pytest.raises(ValueError, match="decay must be >= 0"):
        Ensembled(_StepChunks(), -1.0)  # type: ignore[arg-type]
