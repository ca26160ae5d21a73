"""Calibration across task completion: Brier and ECE of u = max(s_1..s_t*) with t* at
10 %, 20 %, ..., 100 % of each episode's progress length (first success for successes, the
length for failures), Platt-calibrated per fraction on each split's calibration part.

Like the paper's @50 % column this places t* with the outcome's timing, so it is a
retrospective view (labelled so in the report); the causal per-step view is the tables'.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np

from vlaconf.confidence.calibrate import fit_platt, platt_apply
from vlaconf.confidence.episodes import Episode
from vlaconf.confidence.metrics import all_metrics
from vlaconf.confidence.protocols import progress_step, stratified_split

FRACTIONS = tuple(round(0.1 * k, 1) for k in range(1, 11))


def curve(method: Any, episodes: Sequence[Episode], *, seeds: int, fraction: float
          ) -> dict[str, list[float]]:
    """{'fraction', 'brier', 'ece'}: means over split seeds at each completion fraction."""
    scores = [np.asarray(method.scores(e), dtype=np.float64) for e in episodes]
    y = np.asarray([e.success for e in episodes], dtype=np.float64)
    splits = [stratified_split(list(y.astype(bool)), fraction=fraction, seed=s) for s in range(seeds)]
    brier, ece = [], []
    for f in FRACTIONS:
        u = np.asarray([s[:progress_step(e, f)].max() for s, e in zip(scores, episodes, strict=True)])
        b, c = [], []
        for cal, test in splits:
            params = fit_platt(u[cal], y[cal])
            m = all_metrics(platt_apply(params, u[test]), y[test])
            b.append(m["brier"])
            c.append(m["ece_w10"])
        brier.append(float(np.mean(b)))
        ece.append(float(np.mean(c)))
    return {"fraction": list(FRACTIONS), "brier": brier, "ece": ece}


def plot(curves: dict[str, dict[str, dict[str, list[float]]]], path: Any) -> None:
    """One panel per task: Brier against completion for each method."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    tasks = list(curves)
    fig, axes = plt.subplots(1, len(tasks), figsize=(4.2 * len(tasks), 3.4), squeeze=False)
    for ax, task in zip(axes[0], tasks, strict=True):
        for name, c in curves[task].items():
            ax.plot(np.asarray(c["fraction"]) * 100, c["brier"], marker="o", ms=3, label=name)
        ax.set_title(task)
        ax.set_xlabel("task completion [%] (retrospective)")
        ax.set_ylabel("Brier (test splits)")
        ax.grid(alpha=0.3)
    axes[0][-1].legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
