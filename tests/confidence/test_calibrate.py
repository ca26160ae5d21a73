"""Prefix aggregation and constrained Platt scaling."""

from __future__ import annotations

import numpy as np
import pytest

from vlaconf.confidence.calibrate import (
    PrefixAggregator,
    aggregate,
    fit_platt,
    platt_apply,
    platt_scalar,
)
from vlaconf.confidence.config import PlattParams


def test_running_mean_and_max_match_numpy() -> None:
    s = np.random.default_rng(0).random(50) * 10
    agg = PrefixAggregator()
    pairs = np.array([agg.push(float(x)) for x in s])
    np.testing.assert_allclose(pairs[:, 0], np.cumsum(s) / np.arange(1, 51))
    np.testing.assert_allclose(pairs[:, 1], np.maximum.accumulate(s))
    np.testing.assert_allclose(aggregate(s, "mean"), pairs[:, 0])
    np.testing.assert_allclose(aggregate(s, "max"), pairs[:, 1])
    assert pairs[0, 0] == pairs[0, 1] == s[0]  # u_1 = s_1
    agg.reset()
    assert agg.push(3.0) == (3.0, 3.0)


def test_platt_recovers_known_parameters() -> None:
    rng = np.random.default_rng(1)
    u = rng.gamma(2.0, 2.0, 20000)
    a, b = 0.7, 2.0
    y = rng.random(len(u)) < platt_apply(PlattParams(a=a, b=b), u)
    fit = fit_platt(u, y)
    assert fit.a == pytest.approx(a, rel=0.1)
    assert fit.b == pytest.approx(b, rel=0.1)


def test_platt_keeps_a_nonnegative_when_data_prefers_negative_slope() -> None:
    rng = np.random.default_rng(2)
    u = rng.random(2000) * 5
    y = rng.random(2000) < 1 / (1 + np.exp(-(2.0 * u - 5.0)))  # success grows with u
    fit = fit_platt(u, y)
    assert fit.a >= 0.0
    assert fit.a < 1e-3
    # with a ~ 0 the best constant is the base rate
    assert platt_scalar(fit, 2.5) == pytest.approx(float(np.mean(y)), abs=0.01)


def test_weights_matter_and_scalar_matches_vector() -> None:
    u = np.array([0.0, 0.0, 1.0, 1.0])
    y = np.array([1, 0, 1, 0])
    w = np.array([3.0, 1.0, 1.0, 3.0])
    fit = fit_platt(u, y, w)
    assert fit.a > 0.5
    for x in (-50.0, 0.3, 900.0):
        assert platt_scalar(fit, x) == pytest.approx(float(platt_apply(fit, [x])[0]))


def test_platt_rejects_bad_input() -> None:
    with pytest.raises(ValueError):
        fit_platt([1.0, np.nan], [1, 0])
    with pytest.raises(ValueError, match=">= 0"):
        PlattParams(a=-0.1, b=0.0)
