"""Selective-assistance machinery on given outcomes."""

from __future__ import annotations

import numpy as np
import pytest

from vlaconf.confidence.selective import (
    assistance_curve,
    at_coverages,
    bootstrap_pauc,
    partial_auc,
)


def test_curve_by_hand() -> None:
    risk = [0.9, 0.1, 0.5, 0.7]
    success = [0, 1, 1, 0]
    assisted = [1, 1, 1, 0]
    c = assistance_curve(risk, success, assisted)
    np.testing.assert_allclose(c.help_rate, [0, 0.25, 0.5, 0.75, 1.0])
    np.testing.assert_allclose(c.success_rate, [0.5, 0.75, 0.75, 0.75, 0.75])
    assert at_coverages(c, [0.3, 1.0]) == [(0.25, 0.75), (1.0, 0.75)]


def test_partial_auc_by_hand() -> None:
    c = assistance_curve([0.9, 0.1, 0.5, 0.7], [0, 1, 1, 0], [1, 1, 1, 0])
    # trapezoid on (0, .5) -> (.25, .75) then flat .75 to .3
    expected = (0.25 * (0.5 + 0.75) / 2 + 0.05 * 0.75) / 0.3
    assert partial_auc(c, 0.3) == pytest.approx(expected)
    with pytest.raises(ValueError):
        partial_auc(c, 0.0)


def test_better_ranking_gives_higher_pauc_and_bootstrap_covers() -> None:
    rng = np.random.default_rng(0)
    n = 300
    success = (rng.random(n) < 0.7).astype(float)
    assisted = np.maximum(success, rng.random(n) < 0.8)
    tasks = np.array(["a", "b", "c"])[rng.integers(0, 3, n)]
    good = (1 - success) + 0.3 * rng.random(n)
    bad = rng.random(n)
    pa_good = partial_auc(assistance_curve(good, success, assisted))
    pa_bad = partial_auc(assistance_curve(bad, success, assisted))
    assert pa_good > pa_bad + 0.05
    ci = bootstrap_pauc(good, success, assisted, tasks, resamples=2000, seed=1)
    assert ci.low < ci.estimate < ci.high
    assert ci.estimate == pytest.approx(pa_good)
    again = bootstrap_pauc(good, success, assisted, tasks, resamples=2000, seed=1)
    assert again == ci


@pytest.mark.slow
def test_bootstrap_default_10000_resamples() -> None:
    rng = np.random.default_rng(2)
    n = 450
    success = (rng.random(n) < 0.8).astype(float)
    ci = bootstrap_pauc(rng.random(n), success, np.ones(n), ["t"] * n)
    assert 0.0 <= ci.low <= ci.high <= 1.0
