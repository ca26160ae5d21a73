"""Evaluation protocols over an outcome-stratified calibration / test split.

- pre: pre-execution, u_1 = s_1 (first observation only).
- progress50 (retrospective, the paper's checkpoint): u = max(s_1..s_t*) with
  t* = ceil(0.5 * L), L = first-success step for successes, the length for
  failures. It uses the outcome to place t*, so it is not deployable.
- causal: strictly causal online. At every absolute step t <= T_min(task) (the
  shortest rollout of the task, SAFE's truncation, so that length is not the
  signal), u_t = max(s_1..s_t); ECE/Brier/NLL pool all those (episode, t) pairs,
  AUROC ranks episodes by their episode-level max risk over t <= T_min.
Each method gets its own Platt map per protocol, fit on the calibration split
(episodes weighted equally), and is scored on the test split. Repeated over seeds.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from .calibrate import fit_platt, platt_apply
from .config import PlattParams
from .episodes import Episode
from .metrics import all_metrics, auroc

F64 = npt.NDArray[np.float64]
PROTOCOLS = ("pre", "progress50", "causal")


def stratified_split(
    success: Sequence[bool], *, fraction: float, seed: int
) -> tuple[npt.NDArray[np.int64], npt.NDArray[np.int64]]:
    """(calibration, test) episode indices; each outcome class split by `fraction`
    (at least one episode of each present class goes to calibration)."""
    if not 0.0 < fraction < 1.0:
        raise ValueError(f"calibration fraction must be in (0, 1), got {fraction}")
    rng = np.random.default_rng(seed)
    y = np.asarray(success, dtype=bool)
    cal: list[int] = []
    for cls in (True, False):
        idx = np.flatnonzero(y == cls)
        if len(idx) == 0:
            continue
        n = max(1, round(fraction * len(idx)))
        n = min(n, len(idx) - 1) if len(idx) > 1 else n
        cal.extend(rng.permutation(idx)[:n].tolist())
    cal_arr = np.sort(np.asarray(cal, dtype=np.int64))
    test = np.setdiff1d(np.arange(len(y)), cal_arr).astype(np.int64)
    return cal_arr, test


def shortest_by_task(episodes: Sequence[Episode]) -> dict[str, int]:
    """T_min per task over the given episodes."""
    out: dict[str, int] = {}
    for e in episodes:
        out[e.task] = min(out.get(e.task, e.length), e.length)
    return out


def progress_step(e: Episode, fraction: float = 0.5) -> int:
    """t* = ceil(fraction * L), at least 1 (1-based)."""
    return max(1, math.ceil(fraction * e.progress_end))


def protocol_u(
    scores: Sequence[F64], episodes: Sequence[Episode], protocol: str, t_min: dict[str, int]
) -> tuple[list[F64], F64]:
    """Per episode the aggregated signal(s) of a protocol, and the episode labels.

    pre / progress50: one value per episode; causal: (T_min,) running max.
    """
    y = np.asarray([e.success for e in episodes], dtype=np.float64)
    if protocol == "pre":
        return [s[:1] for s in scores], y
    if protocol == "progress50":
        return [np.asarray([s[: progress_step(e)].max()]) for s, e in zip(scores, episodes, strict=True)], y
    if protocol == "causal":
        return [np.maximum.accumulate(s[: t_min[e.task]]) for s, e in zip(scores, episodes, strict=True)], y
    raise ValueError(f"unknown protocol {protocol!r}; expected one of {PROTOCOLS}")


def _pairs(u: Sequence[F64], y: F64) -> tuple[F64, F64, F64]:
    """Flatten per-episode signals to (u, y, weight) with each episode weighing 1."""
    flat = np.concatenate(u)
    labels = np.concatenate([np.full(len(a), yi) for a, yi in zip(u, y, strict=True)])
    w = np.concatenate([np.full(len(a), 1.0 / len(a)) for a in u])
    return flat, labels, w


def evaluate_protocol(
    scores: Sequence[F64],
    episodes: Sequence[Episode],
    cal: npt.NDArray[np.int64],
    test: npt.NDArray[np.int64],
    protocol: str,
    t_min: dict[str, int],
) -> tuple[dict[str, float], PlattParams, F64, F64]:
    """Calibrate on `cal`, score `test`: (metrics, Platt params, test p, test y)."""
    u, y = protocol_u(scores, episodes, protocol, t_min)
    uc, yc, wc = _pairs([u[i] for i in cal], y[cal])
    params = fit_platt(uc, yc, wc)
    ut, yt, _ = _pairs([u[i] for i in test], y[test])
    p = platt_apply(params, ut)
    metrics = all_metrics(p, yt)
    if protocol == "causal":  # episode-level: max risk over t <= T_min = risk at max u
        ep_max = np.asarray([u[i].max() for i in test])
        metrics["failure_auroc"] = auroc(ep_max if params.a > 0 else np.zeros_like(ep_max), y[test] == 0)
    return metrics, params, p, yt


@dataclass(frozen=True, kw_only=True)
class Summary:
    """Mean and 95 % confidence interval over seeds of one metric."""

    mean: float
    low: float
    high: float
    values: tuple[float, ...]


_T975 = {1: 12.706, 2: 4.303, 3: 3.182, 4: 2.776, 5: 2.571, 6: 2.447, 7: 2.365, 8: 2.306,
         9: 2.262, 10: 2.228, 15: 2.131, 20: 2.086, 30: 2.042}


def summarise(values: Sequence[float]) -> Summary:
    """Student-t 95 % interval of the mean (the seeds are the repeated units)."""
    v = np.asarray([x for x in values if not math.isnan(x)], dtype=np.float64)
    if len(v) == 0:
        return Summary(mean=math.nan, low=math.nan, high=math.nan, values=tuple(values))
    mean = float(v.mean())
    if len(v) == 1:
        return Summary(mean=mean, low=mean, high=mean, values=tuple(values))
    dof = len(v) - 1
    t = _T975[max(k for k in _T975 if k <= dof)]  # conservative between table rows
    half = t * float(v.std(ddof=1)) / math.sqrt(len(v))
    return Summary(mean=mean, low=mean - half, high=mean + half, values=tuple(values))
