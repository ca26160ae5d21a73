"""Episode-level types shared by the loop, its hooks, recorders and the CLI."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Protocol

import numpy as np
import numpy.typing as npt

from vlaconf.policies.base import Observation, PolicyOutput
from vlaconf.runtime.timing import CycleStats

FloatArray = npt.NDArray[np.float64]


class EpisodeAbort(RuntimeError):
    """The episode cannot go on (stale sensors, a failed policy, a start pose not reached)."""


@dataclass(frozen=True, kw_only=True)
class EpisodeSpec:
    """index: episode number in the run; seed: the world's randomisation seed;
    start_pose: (7,) [rad] the start guard moves to; time_limit_s: episode length limit."""

    index: int
    seed: int
    task: str
    instruction: str
    start_pose: FloatArray
    time_limit_s: float


@dataclass(frozen=True, kw_only=True)
class Command:
    """What the loop sends this cycle. q None = hold (decelerate to rest)."""

    q: FloatArray | None
    gripper: float | None
    source: str  # "policy", "teleop", "transition", "hold"


@dataclass(frozen=True, kw_only=True)
class StepRecord:
    """One control cycle, as the recorder and telemetry see it.

    t: seconds since the episode's first control step (robot clock);
    action: (8,) the row that was due (NaN when starved); sent: the command sent;
    cycle_ms: loop work of this cycle (no physics, no policy).
    """

    step: int
    t: float
    obs: Observation
    action: FloatArray
    command: Command
    starved: bool
    cycle_ms: float
    success: bool


@dataclass(kw_only=True)
class EpisodeResult:
    spec: EpisodeSpec
    success: bool | None  # None: unknown (no judge; an operator labels it)
    first_success_step: int | None
    steps: int
    sim_duration_s: float
    wall_duration_s: float
    reason: str  # "success", "time_limit", "aborted: ..."
    stats: CycleStats = field(default_factory=CycleStats)
    watchdog_trips: int = 0
    # Hooks add their episode summaries here (JSON-able), e.g. the safety filter's counts;
    # the recorder stores them with the episode.
    notes: dict[str, object] = field(default_factory=dict)


class Environment(Protocol):
    """Resets the scene for an episode and judges success (sim), or asks an operator (hardware)."""

    async def reset(self, seed: int) -> None: ...

    def success(self) -> bool | None: ...

    def privileged(self) -> dict[str, FloatArray]:
        """Simulator state for scripted experts (empty on hardware)."""
        ...


class LoopHook(Protocol):
    """Where the estimator and supervisor sit. `on_step` may replace the command."""

    def on_episode_start(self, spec: EpisodeSpec) -> None: ...

    def on_chunk(self, output: PolicyOutput, obs: Observation) -> None: ...

    def on_step(self, obs: Observation, proposed: Command) -> Command: ...

    def on_episode_end(self, result: EpisodeResult) -> None: ...


class StepSink(Protocol):
    """Consumes every cycle (recorder, telemetry)."""

    def start_episode(self, spec: EpisodeSpec) -> None: ...

    def step(self, record: StepRecord) -> None: ...

    def end_episode(self, result: EpisodeResult) -> None: ...
