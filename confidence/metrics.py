"""Calibration and discrimination metrics, with the binning named in every ECE.

p: (N,) predicted probabilities of task success; y: (N,) outcomes, 1 = success.
- ECE, equal-width bins (10: netcal's default; 15: torchmetrics'): bin b holds
  p in (b/n, (b+1)/n], the first bin also holding 0, exactly as scikit-learn's
  calibration_curve(strategy="uniform") bins.
- ECE, equal-mass bins (12: ConfidenceVLA): p sorted and split into 12 groups of
  (near-)equal count (numpy.array_split of the stable argsort).
- Brier: mean (p - y)^2. NLL: mean -log likelihood with p clipped to
  [eps, 1 - eps]. Failure AUROC: failure is the positive class, risk = 1 - p.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
import numpy.typing as npt

FloatArray = npt.NDArray[np.float64]
NLL_EPS = 1e-7  # clipping floor of the NLL; a hard 0/1 costs -log(1e-7) = 16.1 nats


def _check(p: npt.ArrayLike, y: npt.ArrayLike) -> tuple[FloatArray, FloatArray]:
    pa = np.asarray(p, dtype=np.float64)
    ya = np.asarray(y, dtype=np.float64)
    if pa.shape != ya.shape or pa.ndim != 1 or len(pa) == 0:
        raise ValueError(f"p and y must be 1-D of one length > 0, got {pa.shape}, {ya.shape}")
    if not ((ya == 0) | (ya == 1)).all():
        raise ValueError("y must hold 0/1 outcomes")
    if not ((pa >= 0) & (pa <= 1)).all():
        raise ValueError("p must lie in [0, 1]")
    return pa, ya


def equal_width_bins(p: FloatArray, n_bins: int) -> npt.NDArray[np.int64]:
    """(N,) bin index per probability, scikit-learn's calibration_curve binning."""
    edges = np.linspace(0.0, 1.0, n_bins + 1)
    return np.searchsorted(edges[1:-1], p, side="left").astype(np.int64)


def equal_mass_bins(p: FloatArray, n_bins: int) -> npt.NDArray[np.int64]:
    """(N,) bin index: sorted p split into n_bins groups of near-equal count."""
    ids = np.empty(len(p), dtype=np.int64)
    for b, chunk in enumerate(np.array_split(np.argsort(p, kind="stable"), n_bins)):
        ids[chunk] = b
    return ids


def ece(p: npt.ArrayLike, y: npt.ArrayLike, *, n_bins: int, binning: str = "width") -> float:
    """Expected calibration error sum_b (n_b / N) |mean(y)_b - mean(p)_b|."""
    pa, ya = _check(p, y)
    if binning == "width":
        ids = equal_width_bins(pa, n_bins)
    elif binning == "mass":
        ids = equal_mass_bins(pa, n_bins)
    else:
        raise ValueError(f"binning must be 'width' or 'mass', got {binning!r}")
    sum_p = np.bincount(ids, weights=pa, minlength=n_bins)
    sum_y = np.bincount(ids, weights=ya, minlength=n_bins)
    return float(np.abs(sum_y - sum_p).sum() / len(pa))


def brier(p: npt.ArrayLike, y: npt.ArrayLike) -> float:
    pa, ya = _check(p, y)
    return float(np.mean((pa - ya) ** 2))


def nll(p: npt.ArrayLike, y: npt.ArrayLike, *, eps: float = NLL_EPS) -> float:
    pa, ya = _check(p, y)
    pc = np.clip(pa, eps, 1.0 - eps)
    return float(-np.mean(ya * np.log(pc) + (1.0 - ya) * np.log1p(-pc)))


def auroc(score: npt.ArrayLike, positive: npt.ArrayLike) -> float:
    """ROC AUC of `score` for the positive class (Mann-Whitney with average ranks)."""
    s = np.asarray(score, dtype=np.float64)
    pos = np.asarray(positive, dtype=bool)
    n_pos, n_neg = int(pos.sum()), int((~pos).sum())
    if n_pos == 0 or n_neg == 0:
        return float("nan")
    order = np.argsort(s, kind="mergesort")
    ranks = np.empty(len(s))
    sorted_s = s[order]
    # average rank within ties
    _, first, counts = np.unique(sorted_s, return_index=True, return_counts=True)
    avg = first + (counts - 1) / 2.0 + 1.0
    ranks[order] = np.repeat(avg, counts)
    return float((ranks[pos].sum() - n_pos * (n_pos + 1) / 2.0) / (n_pos * n_neg))


def failure_auroc(p: npt.ArrayLike, y: npt.ArrayLike) -> float:
    """AUROC of the failure risk 1 - p for failure (y = 0) as the positive class."""
    pa, ya = _check(p, y)
    return auroc(1.0 - pa, ya == 0)


ECE_NAMES = ("ece_w10", "ece_w15", "ece_m12")


def all_metrics(p: npt.ArrayLike, y: npt.ArrayLike) -> dict[str, float]:
    """Every metric, keyed by a name that states the binning."""
    return {
        "ece_w10": ece(p, y, n_bins=10, binning="width"),
        "ece_w15": ece(p, y, n_bins=15, binning="width"),
        "ece_m12": ece(p, y, n_bins=12, binning="mass"),
        "brier": brier(p, y),
        "nll": nll(p, y),
        "failure_auroc": failure_auroc(p, y),
    }


@dataclass(frozen=True, kw_only=True)
class Reliability:
    """Per-bin mean predicted p, observed success rate and count (empty bins dropped)."""

    mean_p: FloatArray
    rate: FloatArray
    count: npt.NDArray[np.int64]


def reliability(p: npt.ArrayLike, y: npt.ArrayLike, *, n_bins: int = 10) -> Reliability:
    pa, ya = _check(p, y)
    ids = equal_width_bins(pa, n_bins)
    count = np.bincount(ids, minlength=n_bins)
    keep = count > 0
    sp = np.bincount(ids, weights=pa, minlength=n_bins)[keep]
    sy = np.bincount(ids, weights=ya, minlength=n_bins)[keep]
    return Reliability(mean_p=sp / count[keep], rate=sy / count[keep], count=count[keep])


def reliability_png(
    curves: dict[str, tuple[npt.ArrayLike, npt.ArrayLike]],
    path: str | Path,
    *,
    title: str,
    n_bins: int = 10,
) -> None:
    """Reliability diagram (equal-width bins) of several methods as one PNG (Agg)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(4.5, 4.5), dpi=120)
    ax.plot([0, 1], [0, 1], color="0.6", lw=1, ls="--", label="perfect")
    for name, (p, y) in curves.items():
        r = reliability(p, y, n_bins=n_bins)
        ece10 = ece(p, y, n_bins=n_bins, binning="width")
        label = f"{name} (ECE {n_bins} eq-width {ece10:.3f})"
        ax.plot(r.mean_p, r.rate, marker="o", ms=3, lw=1.2, label=label)
    ax.set_xlim(0, 1)
    ax.set_ylim(0, 1)
    ax.set_xlabel("predicted P(success)")
    ax.set_ylabel(f"observed success rate ({n_bins} equal-width bins)")
    ax.set_title(title, fontsize=9)
    ax.legend(fontsize=6, loc="upper left")
    fig.tight_layout()
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path)
    plt.close(fig)
