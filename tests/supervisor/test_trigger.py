"""Choosing tau from calibration rollouts and the trigger's budgets."""

from __future__ import annotations

import numpy as np
import pytest

from vlaconf.supervisor.config import TriggerConfig
from vlaconf.supervisor.trigger import Trigger, tau_conformal, tau_for_help_rate


@pytest.mark.parametrize("rate", [0.1, 0.2, 0.3])
def test_help_rate_tau_hits_the_budget(rate):
    minima = np.random.default_rng(0).uniform(size=200)
    tau = tau_for_help_rate(minima, rate)
    assert np.mean(minima < tau) == pytest.approx(rate)
    assert np.mean(minima < np.nextafter(tau, 2)) > rate  # the largest such tau


def test_conformal_false_alarm_bound_holds_on_fresh_successes():
    rng = np.random.default_rng(1)
    rates = []
    for _ in range(200):
        cal, fresh = rng.beta(5, 2, 39), rng.beta(5, 2, 2000)
        rates.append(np.mean(fresh < tau_conformal(cal, 0.1)))
    assert np.mean(rates) <= 0.1 + 0.01
    assert tau_conformal([0.5] * 5, 0.1) == 0.0  # n too small for the bound: never trigger


def test_trigger_budgets():
    t = Trigger(TriggerConfig(tau=0.5, max_handoffs_per_episode=2, cooldown_steps=10,
                              session_help_budget=0.5, min_step=3, budget_min_steps=1))
    t.start_episode()
    for _ in range(100):
        t.count_step(False)
    assert not t.should_alert(None, 5) and not t.should_alert(0.6, 5) and not t.should_alert(0.1, 2)
    assert t.should_alert(0.1, 5)
    assert not t.should_alert(0.1, 14)  # cooldown
    assert t.should_alert(0.1, 15)
    assert not t.should_alert(0.1, 40)  # two handoffs per episode
    t.start_episode()
    for _ in range(100):
        t.count_step(True)  # half the session steps were help
    assert t.budget_exhausted and not t.should_alert(0.1, 50)


def test_a_fresh_session_can_be_helped():
    """The first alert of a session is not over budget: 0.2 of at least 450 steps."""
    t = Trigger(TriggerConfig(tau=0.5, session_help_budget=0.2))
    t.start_episode()
    for _ in range(30):
        t.count_step(False)
    assert t.should_alert(0.1, 30)
    for _ in range(89):
        t.count_step(True)
    assert not t.budget_exhausted  # 89 help steps of 119: still under 0.2 x 450
    t.count_step(True)
    assert t.budget_exhausted  # 90 = 0.2 x 450
    for _ in range(1000):
        t.count_step(False)
    assert not t.budget_exhausted  # 90 of 1120 once the session is long
