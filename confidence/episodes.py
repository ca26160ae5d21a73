"""In-memory episodes: what the estimator, the baselines and the protocols consume.

An episode holds per-step pooled features and proprio, its outcome and its
first-success step. Steps are 1-based (step k is row k-1).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from .train import StepSamples

F32 = npt.NDArray[np.float32]


@dataclass(frozen=True, kw_only=True)
class Episode:
    """One recorded episode.

    uid: stable id (hash input of the CFN codes); task: task name; success: the
    episode-level outcome; first_success_step: 1-based step of first success, or
    None; visual (T, D_v), language (T, D_l), proprio (T, D_p) float32.
    """

    uid: str
    task: str
    success: bool
    first_success_step: int | None
    visual: F32
    language: F32
    proprio: F32

    def __post_init__(self) -> None:
        t = self.proprio.shape[0]
        for name in ("visual", "language", "proprio"):
            arr = getattr(self, name)
            if arr.ndim != 2 or arr.shape[0] != t:
                raise ValueError(f"Episode {self.uid}: {name} must be (T={t}, D), got {arr.shape}")
        if t == 0:
            raise ValueError(f"Episode {self.uid} has no steps")
        fs = self.first_success_step
        if fs is not None and not 1 <= fs <= t:
            raise ValueError(f"Episode {self.uid}: first_success_step {fs} outside 1..{t}")

    @property
    def length(self) -> int:
        return int(self.proprio.shape[0])

    @property
    def steps(self) -> npt.NDArray[np.int64]:
        """(T,) 1-based step indices."""
        return np.arange(1, self.length + 1, dtype=np.int64)

    @property
    def progress_end(self) -> int:
        """The step that normalises progress: first success for successes, else T."""
        if self.success and self.first_success_step is not None:
            return self.first_success_step
        return self.length

    def pooled(self) -> F32:
        """(T, D_v + D_l + D_p) concatenated features (for the feature baselines)."""
        return np.concatenate([self.visual, self.language, self.proprio], axis=1)


def step_samples(episodes: Sequence[Episode], *, successes_only: bool = True) -> StepSamples:
    """Every step of (successful) episodes as CFN training samples."""
    chosen = [e for e in episodes if e.success or not successes_only]
    if not chosen:
        raise ValueError("no successful episodes to train on")
    return StepSamples(
        visual=np.concatenate([e.visual for e in chosen]).astype(np.float32),
        language=np.concatenate([e.language for e in chosen]).astype(np.float32),
        proprio=np.concatenate([e.proprio for e in chosen]).astype(np.float32),
        steps=np.concatenate([e.steps for e in chosen]),
        episode_ids=[e.uid for e in chosen for _ in range(e.length)],
    )


def dims(episodes: Sequence[Episode]) -> tuple[int, int, int]:
    """(D_v, D_l, D_p) shared by all episodes; raises if they disagree."""
    shapes = {(e.visual.shape[1], e.language.shape[1], e.proprio.shape[1]) for e in episodes}
    if len(shapes) != 1:
        raise ValueError(f"episodes disagree on feature widths: {sorted(shapes)}")
    return next(iter(shapes))
