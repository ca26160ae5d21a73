"""Selective assistance: whom to help, and what helping buys.

Episodes are ranked by their max failure risk; a policy that helps the riskiest
fraction c of episodes (the coverage) turns their outcome into the assisted
outcome. Inputs are per-episode arrays: risk (N,), success (N,) without help,
assisted (N,) outcome had the episode been helped, and task (N,) names. The
assisted outcomes come from real assisted rollouts (a later issue); here the
machinery works on given outcomes.

- curve: for coverages c in [0, 1], help the top round(c N) by risk (ties broken
  by a stable order) and report (actual help rate, assisted success rate); the
  actual rate differs from c by rounding.
- pAUC over help rates [0, max_help] (default 0.3), trapezoid on the curve
  interpolated at the interval ends, normalised by max_help (a success rate).
- task-stratified bootstrap: resample episodes with replacement within each task
  (10,000 resamples by default) and take percentile intervals.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

F64 = npt.NDArray[np.float64]


@dataclass(frozen=True, kw_only=True)
class Curve:
    """help_rate (M,) actual fraction helped; success_rate (M,) with help."""

    help_rate: F64
    success_rate: F64


def assistance_curve(risk: npt.ArrayLike, success: npt.ArrayLike, assisted: npt.ArrayLike) -> Curve:
    """Assisted success rate at every number of helped episodes 0..N."""
    r = np.asarray(risk, dtype=np.float64)
    y = np.asarray(success, dtype=np.float64)
    ya = np.asarray(assisted, dtype=np.float64)
    if not (r.shape == y.shape == ya.shape) or r.ndim != 1 or len(r) == 0:
        raise ValueError("risk, success and assisted must be 1-D arrays of one length > 0")
    order = np.argsort(-r, kind="stable")
    gain = np.concatenate([[0.0], np.cumsum(ya[order] - y[order])])
    n = len(r)
    return Curve(help_rate=np.arange(n + 1) / n, success_rate=(y.sum() + gain) / n)


def at_coverages(curve: Curve, coverages: Sequence[float]) -> list[tuple[float, float]]:
    """(actual help rate, assisted success rate) at the nearest helped count to each c."""
    n = len(curve.help_rate) - 1
    out = []
    for c in coverages:
        k = round(float(np.clip(c, 0.0, 1.0)) * n)
        out.append((float(curve.help_rate[k]), float(curve.success_rate[k])))
    return out


def partial_auc(curve: Curve, max_help: float = 0.3) -> float:
    """Mean assisted success rate over help rates [0, max_help] (trapezoid)."""
    if not 0.0 < max_help <= 1.0:
        raise ValueError(f"max_help must be in (0, 1], got {max_help}")
    x, y = curve.help_rate, curve.success_rate
    inside = x < max_help
    xs = np.concatenate([x[inside], [max_help]])
    ys = np.concatenate([y[inside], [np.interp(max_help, x, y)]])
    return float(np.sum((xs[1:] - xs[:-1]) * (ys[1:] + ys[:-1]) / 2.0) / max_help)


@dataclass(frozen=True, kw_only=True)
class Interval:
    estimate: float
    low: float
    high: float


def bootstrap_pauc(
    risk: npt.ArrayLike,
    success: npt.ArrayLike,
    assisted: npt.ArrayLike,
    task: Sequence[str],
    *,
    resamples: int = 10_000,
    max_help: float = 0.3,
    seed: int = 0,
    level: float = 0.95,
) -> Interval:
    """pAUC with a task-stratified percentile bootstrap interval."""
    r = np.asarray(risk, dtype=np.float64)
    y = np.asarray(success, dtype=np.float64)
    ya = np.asarray(assisted, dtype=np.float64)
    tasks = np.asarray(task)
    groups = [np.flatnonzero(tasks == t) for t in np.unique(tasks)]
    rng = np.random.default_rng(seed)
    est = partial_auc(assistance_curve(r, y, ya), max_help)
    stats = np.empty(resamples)
    for b in range(resamples):
        idx = np.concatenate([g[rng.integers(0, len(g), len(g))] for g in groups])
        stats[b] = partial_auc(assistance_curve(r[idx], y[idx], ya[idx]), max_help)
    alpha = (1.0 - level) / 2.0
    low, high = np.quantile(stats, [alpha, 1.0 - alpha])
    return Interval(estimate=est, low=float(low), high=float(high))
