"""Every baseline through the same interface, on the synthetic rollouts."""

from __future__ import annotations

import numpy as np
import pytest

from vlaconf.confidence import baselines
from vlaconf.confidence.baselines import FitData
from vlaconf.confidence.metrics import auroc


@pytest.fixture(scope="module")
def fitted(demos, rollouts):
    eps, _ = rollouts
    data = FitData(demos=demos, calibration=eps[:40], seed=0)
    methods = baselines.make(["all"])
    for m in methods:
        m.fit(data)
    return {m.name: m for m in methods}


def test_all_baselines_score_every_step(fitted, rollouts) -> None:
    eps, _ = rollouts
    assert set(fitted) == set(baselines.BASELINES)
    for m in fitted.values():
        s = m.scores(eps[0])
        assert s.shape == (eps[0].length,) and np.isfinite(s).all(), m.name


def test_density_baselines_see_drift(fitted, rollouts) -> None:
    eps, kinds = rollouts
    keep = [k != "stall" for k in kinds]
    test = [e for e, k in zip(eps, keep, strict=True) if k]
    fail = np.array([not e.success for e in test])
    t_min = min(e.length for e in test)
    for name in ("mahalanobis", "pca-kmeans", "energy", "deep-svdd"):
        risk = np.array([fitted[name].scores(e)[:t_min].max() for e in test])
        assert auroc(risk, fail) > 0.7, name
    risk = np.array([fitted["random"].scores(e)[:t_min].max() for e in test])
    assert 0.3 < auroc(risk, fail) < 0.7


def test_priors_and_rules(fitted, rollouts) -> None:
    eps, _ = rollouts
    e = eps[50]
    assert np.all(fitted["success-prior"].scores(e) == 0.0)
    assert np.all(fitted["time"].scores(e) == np.arange(1, e.length + 1))
    cal = eps[:40]
    rate = (sum(x.success for x in cal if x.task == e.task) + 1) / (
        sum(x.task == e.task for x in cal) + 2)
    assert fitted["task-prior"].scores(e)[0] == pytest.approx(-np.log(rate / (1 - rate)))
    np.testing.assert_array_equal(fitted["random"].scores(e), fitted["random"].scores(e))


def test_unknown_baseline_is_named() -> None:
    with pytest.raises(ValueError, match="'oracle'"):
        baselines.make(["oracle"])
