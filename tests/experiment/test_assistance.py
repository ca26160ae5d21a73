"""Operating points from real assisted outcomes: which outcome counts, stratified bootstrap,
and the pAUC with the Always Help interpolation."""

from __future__ import annotations

import numpy as np
import pytest

from vlaconf.experiment import assistance as A
from vlaconf.experiment.triggers import NO_HELP

TEST = A.TestSet(tasks=("a", "a", "b", "b"), seeds=(1, 2, 3, 4),
                 success=np.array([True, False, True, False]))


def test_helped_episodes_take_the_assisted_outcome_of_their_help_step() -> None:
    table = {("a", 2, 10): True, ("b", 4, 7): False, ("b", 3, 5): False}
    steps = np.array([NO_HELP, 10, 5, 7])
    got = A.outcomes(TEST, steps, lambda t, s, h: table[(t, s, h)])
    assert got.tolist() == [True, True, False, False]
    assert A.needed(TEST, steps) == [("a", 2, 10), ("b", 3, 5), ("b", 4, 7)]


def test_bootstrap_resamples_within_each_task() -> None:
    idx = TEST.resamples(500, seed=3)
    assert idx.shape == (500, 4)
    assert set(idx[:, :2].ravel()) <= {0, 1} and set(idx[:, 2:].ravel()) <= {2, 3}
    p = A.point("m", "online", 0.5, np.array([0, 1, 0, 1], bool),
                np.array([1, 1, 1, 0], bool), idx)
    assert p.help_rate == 0.5 and p.success_rate == 0.75
    assert 0.0 <= p.help_ci[0] <= 0.5 <= p.help_ci[1] <= 1.0
    assert p.success_ci[0] <= 0.75 <= p.success_ci[1]


def _pt(h: float, s: float) -> A.Point:
    return A.Point(method="m", protocol="online", budget=None, help_rate=h, help_ci=(h, h),
                   success_rate=s, success_ci=(s, s))


def test_pauc_interpolates_to_always_help_past_the_highest_point() -> None:
    # points at 0.1 and 0.2 only: the curve runs on to Always Help (1.0, 1.0) through 0.3
    got = A.pauc([_pt(0.1, 0.8), _pt(0.2, 0.8)], no_help=0.6, always=1.0, max_help=0.3)
    at30 = 0.8 + (1.0 - 0.8) * (0.3 - 0.2) / (1.0 - 0.2)
    want = (0.1 * (0.6 + 0.8) / 2 + 0.1 * 0.8 + 0.1 * (0.8 + at30) / 2) / 0.3
    assert got == pytest.approx(want)
    assert A.pauc([], no_help=0.5, always=0.5, max_help=0.3) == pytest.approx(0.5)
