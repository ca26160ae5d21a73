"""Per-cycle timing figures: overhead percentiles, overruns, starved cycles."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np


@dataclass
class CycleStats:
    """Collected per episode (or over a benchmark run). Times in ms."""

    overhead_ms: list[float] = field(default_factory=list)  # loop work, no physics, no policy
    observe_ms: list[float] = field(default_factory=list)  # state + camera read
    inference_ms: list[float] = field(default_factory=list)  # policy latency (off the loop)
    starved: int = 0  # cycles with no action row ready
    holds: int = 0  # cycles the arm was told to hold
    stale_frames: int = 0
    rejected: int = 0  # commands the driver refused
    policy_errors: int = 0  # remote policy replies dropped (disconnect, timeout, malformed)

    def add(self, other: CycleStats) -> None:
        self.overhead_ms += other.overhead_ms
        self.observe_ms += other.observe_ms
        self.inference_ms += other.inference_ms
        self.starved += other.starved
        self.holds += other.holds
        self.stale_frames += other.stale_frames
        self.rejected += other.rejected
        self.policy_errors += other.policy_errors

    @staticmethod
    def pct(values: list[float], q: float) -> float:
        return float(np.percentile(values, q)) if values else float("nan")

    def summary(self) -> dict[str, float]:
        return {
            "overhead_p50_ms": self.pct(self.overhead_ms, 50),
            "overhead_p99_ms": self.pct(self.overhead_ms, 99),
            "observe_p50_ms": self.pct(self.observe_ms, 50),
            "observe_p99_ms": self.pct(self.observe_ms, 99),
            "inference_p50_ms": self.pct(self.inference_ms, 50),
            "inference_p99_ms": self.pct(self.inference_ms, 99),
            "starved_cycles": float(self.starved),
            "hold_cycles": float(self.holds),
            "stale_frames": float(self.stale_frames),
            "rejected_commands": float(self.rejected),
        }
