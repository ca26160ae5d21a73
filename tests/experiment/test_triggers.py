"""Help steps per trigger: exact coverage (retrospective), thresholds fixed on calibration
(online), the random trigger's nesting, and the rows a trigger may act on."""

from __future__ import annotations

import numpy as np

from vlaconf.confidence.episodes import Episode
from vlaconf.experiment import triggers as T


def _ep(uid: str, n: int, task: str = "a") -> Episode:
    z = np.zeros((n, 2), np.float32)
    return Episode(uid=uid, task=task, success=True, first_success_step=n, visual=z, language=z,
                   proprio=z)


def test_running_risk_ignores_row_zero_and_the_judged_last_row() -> None:
    r = T.risks_from_scores([np.array([9.0, 1.0, 3.0, 2.0, 9.0])])
    np.testing.assert_array_equal(r.running[0], [-np.inf, 1.0, 3.0, 3.0, 3.0])
    assert r.maxima[0] == 3.0


def test_retrospective_helps_exactly_the_riskiest_share_at_their_first_crossing() -> None:
    eps = [_ep(f"e{i}", 6) for i in range(10)]
    scores = [np.array([0, 0, i, i, i, 0], float) for i in range(10)]  # e9 riskiest
    steps = T.retrospective(T.risks_from_scores(scores), eps, 0.3)
    helped = np.flatnonzero(steps != T.NO_HELP)
    assert helped.tolist() == [7, 8, 9]
    assert (steps[helped] == 2).all()  # where each crosses the 3rd-largest max (7)
    assert (T.retrospective(T.risks_from_scores(scores), eps, 0.0) == T.NO_HELP).all()


def test_retrospective_breaks_ties_in_a_fixed_order_for_exact_coverage() -> None:
    eps = [_ep(f"e{i}", 4) for i in range(10)]
    scores = [np.ones(4) for _ in range(10)]  # a constant prior: every episode ties
    a = T.retrospective(T.risks_from_scores(scores), eps, 0.2)
    b = T.retrospective(T.risks_from_scores(scores), eps, 0.2)
    assert (a != T.NO_HELP).sum() == 2 and (a == b).all()


def test_online_threshold_is_fixed_on_calibration_and_allows_at_most_the_budget() -> None:
    cal = np.array([1.0, 2.0, 3.0, 4.0, 5.0, 6.0, 7.0, 8.0, 9.0, 10.0])
    thr = T.threshold_for(cal, 0.2)
    assert (cal >= thr).sum() == 2
    test = T.risks_from_scores([np.array([0, 9.5, 0, 0.0]), np.array([0, 1, 20, 0.0]),
                                     np.array([0, 7.9, 7.9, 0.0])])
    steps, used = T.online(test, cal, 0.2)
    assert used == thr and steps.tolist() == [1, 2, T.NO_HELP]


def test_random_trigger_is_episode_level_nested_and_arrives_before_the_horizon() -> None:
    eps = [_ep(f"r{i}", 50) for i in range(40)]
    r = T.random_risks(eps, {"a": 20})
    small = set(np.flatnonzero(T.retrospective(r, eps, 0.1) != T.NO_HELP))
    large = set(np.flatnonzero(T.retrospective(r, eps, 0.3) != T.NO_HELP))
    assert small < large and len(large) == 12
    first = [int(np.flatnonzero(np.isfinite(x))[0]) for x in r.running]
    assert min(first) >= 1 and max(first) < 20
