"""Action-chunk scheduling: when to ask for the next chunk and which row to execute.

A chunk's row i is meant for control step `origin + i`, where `origin` is the step
whose observation produced it. The loop executes `execute` (n) of a chunk's H rows
and asks for the next chunk early enough that it arrives before those n run out:
`lead` steps ahead, from the measured inference latency. When a chunk arrives at
step t, the rows for steps that elapsed during inference (`t - origin`) are skipped,
so execution continues from the row for *now*: no pause, no jump back in time.

Pure bookkeeping, no I/O; the loop owns the futures.
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt


@dataclass
class ActiveChunk:
    actions: npt.NDArray[np.float64]
    origin: int  # step of the observation the chunk was inferred from
    received: int  # step at which it was installed


class ChunkSchedule:
    """Which row to run now and when to request the next chunk.

    execute: rows of each chunk to run before the next one replaces it (n of H).
    latency_window: how many recent inference latencies set the lead time.
    """

    def __init__(self, *, period: float, execute: int, latency_window: int = 20):
        if execute < 1:
            raise ValueError(f"execute must be >= 1, got {execute}")
        self.period = period
        self.execute = execute
        self._latencies: deque[float] = deque(maxlen=latency_window)
        self.chunk: ActiveChunk | None = None
        self.late_chunks = 0  # chunks that arrived with no row left for now
        self.skipped_rows = 0  # rows skipped because they were meant for elapsed steps

    def record_latency(self, seconds: float) -> None:
        self._latencies.append(seconds)

    @property
    def lead_steps(self) -> int:
        """Steps ahead of exhaustion to request: worst recent latency plus one step of margin."""
        if not self._latencies:
            return 1
        return math.ceil(max(self._latencies) / self.period - 1e-9) + 1

    def should_request(self, step: int, pending: bool) -> bool:
        if pending:
            return False
        if self.chunk is None:
            return True
        runs_out = self.chunk.origin + min(self.execute, len(self.chunk.actions))
        return runs_out - step <= self.lead_steps

    def install(self, actions: npt.NDArray[np.float64], origin: int, step: int) -> bool:
        """Install a chunk inferred at `origin`, arriving at `step`; False if it is already stale."""
        if step - origin >= len(actions):
            self.late_chunks += 1
            return False
        self.skipped_rows += step - origin
        self.chunk = ActiveChunk(actions=actions, origin=origin, received=step)
        return True

    def row(self, step: int) -> npt.NDArray[np.float64] | None:
        """The action row meant for `step`, or None when the chunk has run out (starved)."""
        if self.chunk is None:
            return None
        i = step - self.chunk.origin
        if 0 <= i < len(self.chunk.actions):
            row: npt.NDArray[np.float64] = self.chunk.actions[i]
            return row
        return None

    def reset(self) -> None:
        self.chunk = None
        self.late_chunks = 0
        self.skipped_rows = 0
