"""Selective assistance with real assisted rollouts: help rate against assisted success.

For each trigger, protocol and budget `triggers.py` gives every test episode a help step
(or none); the episode's outcome is then its passive one when no help comes, else the
outcome of the real assisted rollout of that (task, seed, help step). References: No Help
(the passive outcomes), Always Help (help at the first step of every episode) and
Expert-only (the scripted expert alone on the same seeds).

Intervals are task-stratified percentile bootstraps (episodes resampled with replacement
within each task, the same resamples for the help rate and the success rate). pAUC is the
mean assisted success over actual help rates 0..max_help on the curve No Help -> budget
points -> Always Help (`confidence/selective.py: partial_auc`), which interpolates to the
Always Help reference when the highest realised point falls below max_help, as the paper.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from vlaconf.confidence.selective import Curve, partial_auc

from .triggers import NO_HELP

F64 = npt.NDArray[np.float64]
PROTOCOLS = ("retrospective", "online")
ALWAYS_STEP = 1  # "Always Help": help from the first step the supervisor acts on (min_step)


@dataclass(frozen=True, kw_only=True)
class TestSet:
    """The fixed assisted test episodes (pooled over tasks): ids, passive outcome."""

    tasks: tuple[str, ...]
    seeds: tuple[int, ...]
    success: npt.NDArray[np.bool_]

    def resamples(self, n: int, seed: int = 0) -> npt.NDArray[np.int64]:
        """(n, N) task-stratified bootstrap indices."""
        rng = np.random.default_rng(seed)
        tasks = np.asarray(self.tasks)
        cols = [g[rng.integers(0, len(g), size=(n, len(g)))]
                for g in (np.flatnonzero(tasks == t) for t in sorted(set(self.tasks)))]
        return np.concatenate(cols, axis=1)


Lookup = Callable[[str, int, int], bool]  # (task, seed, help step) -> assisted success


def outcomes(test: TestSet, steps: npt.NDArray[np.int64], assisted: Lookup) -> npt.NDArray[np.bool_]:
    """Per test episode: the assisted outcome where helped, the passive one elsewhere."""
    return np.asarray([assisted(t, s, int(h)) if h != NO_HELP else bool(y)
                       for t, s, h, y in zip(test.tasks, test.seeds, steps, test.success,
                                             strict=True)])


def needed(test: TestSet, steps: npt.NDArray[np.int64]) -> list[tuple[str, int, int]]:
    return [(t, s, int(h)) for t, s, h in zip(test.tasks, test.seeds, steps, strict=True)
            if h != NO_HELP]


@dataclass(frozen=True, kw_only=True)
class Point:
    """One operating point: actual help rate and assisted success rate with 95 % CIs."""

    method: str
    protocol: str
    budget: float | None
    help_rate: float
    help_ci: tuple[float, float]
    success_rate: float
    success_ci: tuple[float, float]
    threshold: float | None = None


def point(method: str, protocol: str, budget: float | None, helped: npt.NDArray[np.bool_],
          success: npt.NDArray[np.bool_], idx: npt.NDArray[np.int64],
          threshold: float | None = None) -> Point:
    hb, sb = helped[idx].mean(axis=1), success[idx].mean(axis=1)
    q = (2.5, 97.5)
    return Point(method=method, protocol=protocol, budget=budget,
                 help_rate=float(helped.mean()), help_ci=tuple(np.percentile(hb, q).tolist()),
                 success_rate=float(success.mean()), success_ci=tuple(np.percentile(sb, q).tolist()),
                 threshold=threshold)


def pauc(points: Sequence[Point], no_help: float, always: float, max_help: float) -> float:
    """Normalised pAUC over help rates [0, max_help] of No Help -> points -> Always Help."""
    pts = sorted((p.help_rate, p.success_rate) for p in points)
    x = np.asarray([0.0, *(h for h, _ in pts), 1.0])
    y = np.asarray([no_help, *(s for _, s in pts), always])
    return partial_auc(Curve(help_rate=x, success_rate=y), max_help)
