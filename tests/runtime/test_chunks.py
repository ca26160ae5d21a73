"""Chunk scheduling: request lead from latency, alignment to elapsed steps, starvation."""

import numpy as np
import pytest

from vlaconf.runtime.chunks import ChunkSchedule


def chunk(h: int = 16, base: float = 0.0) -> np.ndarray:
    a = np.zeros((h, 8))
    a[:, 0] = base + np.arange(h)  # row i carries its own index
    return a


def test_first_request_and_rows_follow_origin() -> None:
    s = ChunkSchedule(period=1 / 15, execute=8)
    assert s.should_request(0, pending=False)
    assert not s.should_request(0, pending=True)
    assert s.install(chunk(), origin=0, step=0)
    for step in range(16):
        row = s.row(step)
        assert row is not None and row[0] == step
    assert s.row(16) is None  # ran out: the loop counts a starved cycle


def test_alignment_skips_rows_of_elapsed_steps() -> None:
    s = ChunkSchedule(period=1 / 15, execute=8)
    s.install(chunk(), origin=0, step=0)
    # Inferred from the observation at step 5, arrived at step 7: row for step 7 is index 2.
    assert s.install(chunk(base=100), origin=5, step=7)
    row = s.row(7)
    assert row is not None and row[0] == 102
    assert s.skipped_rows == 2


def test_stale_chunk_is_refused() -> None:
    s = ChunkSchedule(period=1 / 15, execute=8)
    assert not s.install(chunk(4), origin=0, step=4)
    assert s.late_chunks == 1 and s.chunk is None


@pytest.mark.parametrize(("latency", "lead"), [(0.0, 2), (0.05, 2), (0.2, 3), (0.25, 4), (0.5, 6)])
def test_lead_follows_worst_recent_latency(latency: float, lead: int) -> None:
    s = ChunkSchedule(period=0.1, execute=8)
    assert s.lead_steps == 1  # nothing measured yet
    s.record_latency(0.001)
    s.record_latency(latency)
    assert s.lead_steps == lead


def test_request_timing_from_latency() -> None:
    s = ChunkSchedule(period=0.1, execute=8)
    s.install(chunk(), origin=0, step=0)
    s.record_latency(0.25)  # 3 steps of latency -> lead 4
    asked = [step for step in range(9) if s.should_request(step, pending=False)]
    assert asked[0] == 8 - 4


def test_execute_must_be_positive() -> None:
    with pytest.raises(ValueError, match="execute"):
        ChunkSchedule(period=0.1, execute=0)
