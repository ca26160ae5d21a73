"""Feature statistics: per episode (``meta/episodes``) and overall (``meta/stats.json``).

Numeric columns get element-wise ``min``, ``max``, ``mean``, ``std`` (population) and
``count`` (frames), in the column's own unit; NaN values (``confidence`` when absent)
are ignored, and an element that is NaN in every frame has NaN statistics. Video keys
get per-channel statistics of RGB in [0, 1], shaped (3, 1, 1) in ``stats.json`` as
LeRobot does; they are estimated from every 4th pixel in each direction.
"""

from __future__ import annotations

import warnings
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np
from numpy.typing import NDArray

from .dataset_schema import StepSchema, VideoKey

STAT_KEYS: tuple[str, ...] = ("min", "max", "mean", "std", "count")
Stats = dict[str, dict[str, list[float]]]

_PIXEL_STRIDE = 4


def array_stats(values: NDArray[np.float64]) -> dict[str, list[float]]:
    """Element-wise statistics of ``values`` shaped (T, n), NaN ignored."""
    with warnings.catch_warnings(), np.errstate(invalid="ignore"):
        warnings.simplefilter("ignore", RuntimeWarning)
        return {"min": np.nanmin(values, axis=0).tolist(),
                "max": np.nanmax(values, axis=0).tolist(),
                "mean": np.nanmean(values, axis=0).tolist(),
                "std": np.nanstd(values, axis=0).tolist(),
                "count": [float(values.shape[0])]}


def episode_stats(columns: Mapping[str, NDArray[Any]], schema: StepSchema) -> Stats:
    """Statistics of every numeric column of one episode (``columns`` from the reader)."""
    out: Stats = {}
    for column in schema.columns:
        if column.dtype == "string" or len(columns[column.name]) == 0:
            continue
        values = np.asarray(columns[column.name], dtype=np.float64).reshape(-1, column.shape[0])
        out[column.name] = array_stats(values)
    return out


class ImageStats:
    """Running per-channel statistics of uint8 RGB frames, in [0, 1]."""

    def __init__(self) -> None:
        self._count = 0
        self._sum = np.zeros(3)
        self._sumsq = np.zeros(3)
        self._min = np.full(3, np.inf)
        self._max = np.full(3, -np.inf)

    def add(self, frame: NDArray[np.uint8]) -> None:
        """Accumulate one (H, W, 3) frame."""
        pixels = frame[::_PIXEL_STRIDE, ::_PIXEL_STRIDE].reshape(-1, 3).astype(np.float64) / 255.0
        self._count += pixels.shape[0]
        self._sum += pixels.sum(axis=0)
        self._sumsq += np.square(pixels).sum(axis=0)
        self._min = np.minimum(self._min, pixels.min(axis=0))
        self._max = np.maximum(self._max, pixels.max(axis=0))

    def result(self, frames: int) -> dict[str, list[float]]:
        """The statistics, ``count`` being the number of ``frames`` [frames]."""
        if self._count == 0:
            nan = [float("nan")] * 3
            return {"min": nan, "max": nan, "mean": nan, "std": nan, "count": [float(frames)]}
        mean = self._sum / self._count
        std = np.sqrt(np.maximum(self._sumsq / self._count - mean**2, 0.0))
        return {"min": self._min.tolist(), "max": self._max.tolist(), "mean": mean.tolist(),
                "std": std.tolist(), "count": [float(frames)]}


def aggregate(episodes: Sequence[Stats]) -> Stats:
    """Combine per-episode statistics (pooled mean and variance, weighted by frames)."""
    keys = sorted({key for stats in episodes for key in stats})
    return {key: _combine([s[key] for s in episodes if key in s]) for key in keys}


def _combine(parts: Sequence[Mapping[str, list[float]]]) -> dict[str, list[float]]:
    counts = np.array([p["count"][0] for p in parts], dtype=np.float64)[:, None]
    means = np.array([p["mean"] for p in parts], dtype=np.float64)
    stds = np.array([p["std"] for p in parts], dtype=np.float64)
    weights = np.where(np.isfinite(means), counts, 0.0)
    with warnings.catch_warnings(), np.errstate(invalid="ignore", divide="ignore"):
        warnings.simplefilter("ignore", RuntimeWarning)
        total = weights.sum(axis=0)
        mean = np.nansum(weights * means, axis=0) / total
        var = np.nansum(weights * (stds**2 + (means - mean) ** 2), axis=0) / total
        low = np.nanmin(np.array([p["min"] for p in parts], dtype=np.float64), axis=0)
        high = np.nanmax(np.array([p["max"] for p in parts], dtype=np.float64), axis=0)
    return {"min": low.tolist(), "max": high.tolist(), "mean": mean.tolist(),
            "std": np.sqrt(var).tolist(), "count": [float(counts.sum())]}


def stats_json(stats: Stats, videos: Sequence[VideoKey]) -> dict[str, Any]:
    """``meta/stats.json`` content: counts as ints, video stats shaped (3, 1, 1)."""
    video_names = {v.name for v in videos}
    out: dict[str, Any] = {}
    for key, entry in stats.items():
        item: dict[str, Any] = {"count": [int(entry["count"][0])]}
        for name in ("min", "max", "mean", "std"):
            item[name] = [[[v]] for v in entry[name]] if key in video_names else entry[name]
        out[key] = item
    return out
