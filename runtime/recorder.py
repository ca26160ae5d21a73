"""`EpisodeRecorder`: the loop's `StepSink` that writes every cycle with `DatasetWriter`.

One dataset row per control step (observation state, the action that was due,
the command source, cycle timing, starvation), one video frame per step and
camera, and per-episode task, instruction, seed, success and first-success step.
With `taps` (a `LatestTap` hook in the loop), each row also holds the pooled features
of the chunk installed at that step and the step they were computed from, so labelled
rollouts of a feature-tapping policy are estimator data as recorded.
The format is documented in docs/dataset.md.
"""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from vlaconf.runtime.config import LoopConfig
from vlaconf.runtime.dataset_schema import SUPERVISOR_STATE, StepSchema, VideoKey, base_schema
from vlaconf.runtime.dataset_writer import DatasetWriter
from vlaconf.runtime.episode import EpisodeResult, EpisodeSpec, StepRecord
from vlaconf.runtime.features import LatestTap, feature_columns


def _fit(rgb: np.ndarray, hw: tuple[int, int]) -> np.ndarray:
    if rgb.shape[:2] == hw:
        return rgb
    out: np.ndarray = cv2.resize(rgb, (hw[1], hw[0]), interpolation=cv2.INTER_AREA)
    return out


def video_key(camera: str) -> str:
    return f"observation.images.{camera}"


class EpisodeRecorder:
    def __init__(self, writer: DatasetWriter, cameras: dict[str, tuple[int, int]],
                 supervisor_state: Callable[[int], str | None] | None = None,
                 taps: LatestTap | None = None):
        """supervisor_state: step -> handoff state (the assist hook's `state_at`); when given,
        the dataset has a `supervisor_state` column. taps: the loop's `LatestTap` hook; when
        given, the dataset has the `features.*` columns."""
        self.writer = writer
        self._cameras = cameras  # name -> recorded (height, width)
        self._state_of = supervisor_state
        self._taps = taps

    @classmethod
    def open(cls, root: Path, *, cameras: dict[str, tuple[int, int]], loop: LoopConfig,
             robot: str, schema: StepSchema | None = None,
             supervisor_state: Callable[[int], str | None] | None = None,
             taps: LatestTap | None = None) -> EpisodeRecorder:
        """cameras: name -> (height, width) [px] of the recorded video; frames of another
        size are resized (area filter) before encoding. taps: see `__init__` (the same
        object must be among the loop's hooks, or every row records missing features)."""
        keys = [VideoKey(name=video_key(n), height=h, width=w) for n, (h, w) in cameras.items()]
        schema = schema or base_schema()
        if supervisor_state is not None:
            schema = schema.with_columns(SUPERVISOR_STATE)
        if taps is not None:
            schema = schema.with_columns(*feature_columns(taps.dims))
        writer = DatasetWriter(root, schema=schema, fps=round(loop.control_hz),
                               robot_type=robot, video_keys=keys)
        return cls(writer, dict(cameras), supervisor_state, taps)

    def start_episode(self, spec: EpisodeSpec) -> None:
        self.writer.start_episode(task=spec.task, instruction=spec.instruction, seed=spec.seed,
                                  extra={"start_pose": spec.start_pose.tolist(),
                                         "time_limit_s": spec.time_limit_s})

    @staticmethod
    def row(record: StepRecord) -> dict[str, Any]:
        """The dataset row of one cycle (every non-bookkeeping column of `base_schema`)."""
        obs, cmd = record.obs, record.command
        if cmd.q is not None:
            action = np.concatenate([cmd.q, [np.nan if cmd.gripper is None else cmd.gripper]])
        else:
            action = record.action  # NaN row: nothing new was sent, the arm held
        return {
            "observation.state": obs.state,
            "action": action.astype(np.float32),
            "elapsed_s": record.t,
            "command_source": cmd.source,
            "cycle_time_ms": record.cycle_ms,
            "starved": record.starved,
            "intervention": cmd.source == "teleop",
        }

    def step(self, record: StepRecord) -> None:
        frames = {video_key(c): _fit(record.obs.images[c], hw)
                  for c, hw in self._cameras.items() if c in record.obs.images}
        row = self.row(record)
        if self._state_of is not None:
            # Hooks run before sinks each cycle, so the state of this step is known here.
            row["supervisor_state"] = self._state_of(record.step) or "autonomous"
        if self._taps is not None:
            # Chunks are installed (and their taps taken) before the sinks run each cycle.
            row.update(self._taps.row())
        self.writer.add_step(row, frames if len(frames) == len(self._cameras) else None)

    def write_episode(self, *, task: str, instruction: str, seed: int,
                      steps: list[tuple[dict[str, Any], dict[str, np.ndarray]]],
                      success: bool | None, first_success_step: int | None,
                      extra: dict[str, Any]) -> None:
        """Write a whole buffered episode: rows and frames (camera name -> (H, W, 3)) per step."""
        self.writer.start_episode(task=task, instruction=instruction, seed=seed)
        for row, frames in steps:
            keyed = {video_key(c): _fit(f, self._cameras[c]) for c, f in frames.items()
                     if c in self._cameras}
            self.writer.add_step(row, keyed if len(keyed) == len(self._cameras) else None)
        self.writer.end_episode(success=success, first_success_step=first_success_step,
                                extra=extra)

    def end_episode(self, result: EpisodeResult) -> None:
        self.writer.end_episode(success=result.success,
                                first_success_step=result.first_success_step,
                                extra={"reason": result.reason, "steps": result.steps,
                                       "watchdog_trips": result.watchdog_trips, **result.notes})

    def close(self) -> None:
        self.writer.close()
