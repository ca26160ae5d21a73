"""The control loop's config (`configs/runtime/default.yaml`), validated on load."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

from pydantic import Field, model_validator

from vlaconf.configs.loader import StrictModel, builtin_path, load_model


class LoopConfig(StrictModel):
    # 15 Hz is the DROID/openpi Franka setting; franky interpolates at 1 kHz in between.
    control_hz: Annotated[float, Field(gt=0, le=100)] = 15.0
    # Rows of each H-row chunk to execute before the next chunk replaces it (openpi DROID: 8 of 16).
    execute_steps: Annotated[int, Field(ge=1, le=256)] = 8
    # Lockstep only: the chunk requested at step t is installed at step t + this, whatever the
    # wall-clock latency, so lockstep runs are deterministic.
    lockstep_inference_steps: Annotated[int, Field(ge=0, le=64)] = 2
    # Oldest camera frame the policy may see [s], from its capture time. In real-time sim the
    # render thread renders at most 10 frames/s (CPU rendering), so a frame can be 35 ms
    # latency + 100 ms + its render time old: 0.25 s. On hardware (L515, 30 fps) use 0.1.
    max_frame_age_s: Annotated[float, Field(gt=0, le=2.0)] = 0.25
    # Consecutive stale-frame or starved time after which the episode is aborted [s].
    abort_after_s: Annotated[float, Field(gt=0, le=60)] = 2.0
    # The arm driver holds when no target arrives for this long [s] (3 cycles at 15 Hz).
    watchdog_timeout_s: Annotated[float, Field(gt=0, le=5.0)] = 0.2
    # Start guard: bring the arm to the task's start pose before the policy runs.
    start_tolerance_rad: Annotated[float, Field(gt=0, le=0.2)] = 0.01
    start_timeout_s: Annotated[float, Field(gt=0, le=120)] = 15.0
    # After the episode: let the arm come to rest before the next reset [s].
    settle_s: Annotated[float, Field(ge=0, le=10)] = 0.3

    @property
    def period(self) -> float:
        return 1.0 / self.control_hz

    @model_validator(mode="after")
    def _watchdog_after_period(self) -> LoopConfig:
        if self.watchdog_timeout_s <= 1.0 / self.control_hz:
            raise ValueError("watchdog_timeout_s must exceed one control period")
        return self


def load_loop_config(name_or_path: str | Path = "default") -> LoopConfig:
    path = Path(name_or_path)
    if path.suffix not in (".yaml", ".yml"):
        path = builtin_path("runtime", str(name_or_path))
    return load_model(LoopConfig, path)
