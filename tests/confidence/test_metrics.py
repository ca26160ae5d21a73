"""Metrics against scikit-learn on random inputs, and calibration sanity."""

from __future__ import annotations

import numpy as np
import pytest
from sklearn.calibration import calibration_curve
from sklearn.metrics import brier_score_loss, log_loss, roc_auc_score

from vlaconf.confidence import metrics


def _sk_ece(p: np.ndarray, y: np.ndarray, n_bins: int, strategy: str) -> float:
    """ECE from scikit-learn's calibration_curve and its own bin edges."""
    prob_true, prob_pred = calibration_curve(y, p, n_bins=n_bins, strategy=strategy)
    if strategy == "uniform":
        edges = np.linspace(0.0, 1.0, n_bins + 1)
    else:
        edges = np.percentile(p, np.linspace(0, 100, n_bins + 1))
    counts = np.bincount(np.searchsorted(edges[1:-1], p), minlength=n_bins)
    counts = counts[counts > 0]
    return float(np.sum(counts / len(p) * np.abs(prob_true - prob_pred)))


@pytest.mark.parametrize("seed", range(5))
def test_metrics_equal_sklearn(seed: int) -> None:
    rng = np.random.default_rng(seed)
    n = 1200  # divisible by 12: sklearn's quantile bins equal our equal-mass bins
    p = rng.random(n)
    y = (rng.random(n) < p**1.5).astype(int)
    for bins in (10, 15):
        assert metrics.ece(p, y, n_bins=bins) == pytest.approx(_sk_ece(p, y, bins, "uniform"), abs=1e-9)
    assert metrics.ece(p, y, n_bins=12, binning="mass") == pytest.approx(
        _sk_ece(p, y, 12, "quantile"), abs=1e-9)
    assert metrics.brier(p, y) == pytest.approx(brier_score_loss(y, p), abs=1e-9)
    assert metrics.nll(p, y) == pytest.approx(log_loss(y, p), abs=1e-9)
    assert metrics.failure_auroc(p, y) == pytest.approx(roc_auc_score(1 - y, 1 - p), abs=1e-9)


def test_equal_width_bins_on_edges_match_sklearn() -> None:
    p = np.array([0.0, 0.1, 0.2, 0.30000000000000004, 0.5, 0.7, 1.0, 0.95, 0.05, 0.1])
    y = np.array([0, 1, 0, 1, 1, 0, 1, 1, 0, 0])
    assert metrics.ece(p, y, n_bins=10) == pytest.approx(_sk_ece(p, y, 10, "uniform"), abs=1e-12)


def test_auroc_with_ties_equals_sklearn() -> None:
    rng = np.random.default_rng(3)
    s = rng.integers(0, 5, 300).astype(float)
    pos = rng.random(300) < 0.3
    assert metrics.auroc(s, pos) == pytest.approx(roc_auc_score(pos, s), abs=1e-12)


def test_perfectly_calibrated_predictor_has_small_ece() -> None:
    rng = np.random.default_rng(7)
    n = 20000
    p = rng.random(n)
    y = (rng.random(n) < p).astype(int)
    # Sampling error of ECE: sum_b w_b |noise_b|, each ~ sqrt(p(1-p)/n_b); 10 bins of 2000.
    bound = 3 * np.sqrt(0.25 / (n / 10))
    assert metrics.ece(p, y, n_bins=10) < bound
    miscal = np.clip(p + 0.1, 0, 1)
    assert metrics.ece(miscal, y, n_bins=10) > 0.08


def test_nll_clips_hard_probabilities() -> None:
    value = metrics.nll([0.0, 1.0], [1, 0])
    assert np.isfinite(value)
    assert value == pytest.approx(-np.log(metrics.NLL_EPS), rel=1e-6)


def test_bad_inputs_are_rejected() -> None:
    with pytest.raises(ValueError, match="0/1"):
        metrics.brier([0.5], [2])
    with pytest.raises(ValueError, match=r"\[0, 1\]"):
        metrics.brier([1.5], [1])
    with pytest.raises(ValueError, match="binning"):
        metrics.ece([0.5], [1], n_bins=10, binning="quantile")


def test_reliability_png(tmp_path) -> None:
    rng = np.random.default_rng(0)
    p = rng.random(500)
    y = (rng.random(500) < p).astype(int)
    r = metrics.reliability(p, y, n_bins=10)
    assert r.count.sum() == 500
    assert np.all(np.abs(r.rate - r.mean_p) < 0.2)
    out = tmp_path / "rel.png"
    metrics.reliability_png({"a": (p, y)}, out, title="t")
    assert out.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
