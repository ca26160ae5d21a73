"""What each training step draws and at what rate: `StepSampler` (task-balanced, weighted
and correction-share draws of demo steps) and `KeypointStage` (the two-stage schedule of
`TrainConfig.keypoint_share`, each stage with its own warm-up and cosine decay)."""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np
import numpy.typing as npt

from .vla_data import DemoSet

if TYPE_CHECKING:
    from .vla_train import TrainConfig


def _lr(step: int, cfg: TrainConfig, frac: float) -> float:
    """Linear warm-up over `warmup_steps`, then cosine from `lr` to `lr * final_lr_frac`
    over the run's budget (frac = share of the budget used: time or steps)."""
    warm = min(1.0, (step + 1) / max(1, cfg.warmup_steps))
    cos = 0.5 * (1.0 + math.cos(math.pi * min(max(frac, 0.0), 1.0)))
    return cfg.lr * warm * (cfg.final_lr_frac + (1.0 - cfg.final_lr_frac) * cos)


class StepSampler:
    """Draws batches of step indices of a `DemoSet`: uniformly over steps, or (balanced)
    a task uniformly and then a step uniformly among that task's steps. With
    `correction_share` > 0 that share of a task's draws (of all draws, unbalanced) comes
    from its correction steps where it has any, the rest from its other steps."""

    def __init__(self, demos: DemoSet, *, balanced: bool, correction_share: float = 0.0,
                 weights: tuple[tuple[str, float], ...] = ()) -> None:
        step_task = demos.step_tasks()
        self.tasks = sorted(set(demos.tasks))
        self.groups = [np.flatnonzero(step_task == name).astype(np.int64) for name in self.tasks]
        self.balanced = balanced and len(self.tasks) > 1
        self.weights = self._task_weights(weights, balanced)
        self.share = correction_share
        fixed = demos.corrected if demos.corrected is not None else np.zeros(len(demos), bool)
        pools = self.groups if self.balanced else [np.arange(len(demos), dtype=np.int64)]
        # (other steps, correction steps) per pool: a pool without corrections draws as before
        self._pools = [(g[~fixed[g]], g[fixed[g]]) if correction_share > 0 and fixed[g].any()
                       and (~fixed[g]).any() else (g, g[:0]) for g in pools]

    def _task_weights(self, weights: tuple[tuple[str, float], ...], balanced: bool
                      ) -> dict[str, float]:
        """Each task's draw probability under balance ({} = uniform, the draws as before).
        The weights themselves are `TrainConfig.task_weights`, validated there."""
        if not weights:
            return {}
        if not balanced:
            raise ValueError("task weights need task balance (they weigh the per-task draw)")
        given = dict(weights)
        unknown = sorted(set(given) - set(self.tasks))
        if unknown:
            raise ValueError(f"task weights name tasks the demos lack: {unknown} "
                             f"(the demos have {self.tasks})")
        raw = [given.get(t, 1.0) for t in self.tasks]
        return {t: w / sum(raw) for t, w in zip(self.tasks, raw, strict=True)}

    def draw(self, rng: np.random.Generator, n: int) -> npt.NDArray[np.int64]:
        # Without a correction share or task weights the draws are the same as before they
        # existed (seeds of documented runs reproduce them).
        if self.weights and self.balanced:
            which = rng.choice(len(self._pools), size=n, p=[self.weights[t] for t in self.tasks])
        elif len(self._pools) > 1:
            which = rng.integers(0, len(self._pools), size=n)
        else:
            which = np.zeros(n, np.int64)
        fix = rng.random(n) < self.share if self.share > 0 else np.zeros(n, bool)
        out = np.empty(n, np.int64)
        for k, (plain, fixes) in enumerate(self._pools):
            mine = which == k
            to_fix = mine & fix if len(fixes) else np.zeros(n, bool)
            for pool, hit in ((plain, mine & ~to_fix), (fixes, to_fix)):
                if hit.any():
                    out[hit] = pool[rng.integers(0, len(pool), size=int(hit.sum()))]
        return out


@dataclass
class KeypointStage:
    """The two-stage schedule of `TrainConfig.keypoint_share`. Stage one (the keypoint path
    alone) lasts while the run's budget share `frac` < `share` and the path is not frozen;
    `frozen_at` is the step it was frozen at (from the checkpoint on resume, where it stays
    frozen). Each stage has its own warm-up and cosine over its part of the budget."""

    share: float
    frozen_at: int | None = None
    switch_step: int | None = None  # this run's first step of stage two (its warm-up's start)
    switch_frac: float = 0.0

    def stage_one(self, frac: float) -> bool:
        return self.share > 0.0 and self.frozen_at is None and frac < self.share

    def switch(self, step: int, frac: float) -> bool:
        """True once: on the first step of stage two in a run that began in stage one."""
        if self.share <= 0.0 or self.frozen_at is not None or frac < self.share:
            return False
        self.frozen_at, self.switch_step, self.switch_frac = step, step, frac
        return True

    def lr(self, step: int, cfg: TrainConfig, frac: float) -> float:
        if self.stage_one(frac):
            return _lr(step, cfg, frac / self.share)
        if self.switch_step is not None:  # stage two began in this run: warm-up and cosine
            return _lr(step - self.switch_step, cfg,
                       (frac - self.switch_frac) / max(1e-9, 1.0 - self.switch_frac))
        return _lr(step, cfg, frac)
