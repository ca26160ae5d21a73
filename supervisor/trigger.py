"""When to ask for help: calibrated p_t < tau, with per-episode, cooldown and session budgets.

tau is chosen from calibration rollouts, each summarised by the lowest p_t it reached
(an episode is "helped" when that minimum falls below tau):
- `tau_for_help_rate(minima, rate)`: the paper's 10/20/30 % budgets, the largest tau
  that triggers on at most `rate` of the calibration episodes;
- `tau_conformal(success_minima, alpha)`: split-conformal bound on false alarms among
  successful rollouts (as FAIL-Detect and SAFE do): with n exchangeable successful
  calibration rollouts, tau = the floor(alpha (n + 1))-th smallest minimum gives
  P(a new successful rollout triggers) <= alpha.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from vlaconf.supervisor.config import TriggerConfig


def tau_for_help_rate(minima: Sequence[float], rate: float) -> float:
    """Largest tau with mean(minima < tau) <= rate (the rate is a fraction of episodes)."""
    m = np.sort(np.asarray(minima, dtype=np.float64))
    if m.size == 0 or not 0.0 <= rate <= 1.0:
        raise ValueError("need calibration minima and a rate in [0, 1]")
    k = int(np.floor(rate * m.size))  # episodes allowed to trigger
    return float(m[k]) if k < m.size else float(np.nextafter(m[-1], np.inf))


def tau_conformal(success_minima: Sequence[float], alpha: float) -> float:
    """tau bounding the false-alarm rate on successful rollouts by alpha (0 when n is too small)."""
    m = np.sort(np.asarray(success_minima, dtype=np.float64))
    if not 0.0 < alpha < 1.0:
        raise ValueError("alpha must be in (0, 1)")
    k = int(np.floor(alpha * (m.size + 1)))
    return 0.0 if k == 0 else float(m[k - 1])


class Trigger:
    """Per step: `should_alert(p, step)`; the runtime reports help steps with `count_step`."""

    def __init__(self, config: TriggerConfig, tau: float | None = None):
        self.config = config
        self.tau = config.tau if tau is None else tau
        self.session_steps = 0
        self.help_steps = 0
        self._handoffs = 0
        self._last_alert: int | None = None

    def start_episode(self) -> None:
        self._handoffs, self._last_alert = 0, None

    def count_step(self, helped: bool) -> None:
        """One control step of the session; helped = a human was asked for or in control."""
        self.session_steps += 1
        self.help_steps += int(helped)

    @property
    def budget_exhausted(self) -> bool:
        """Help steps reached `session_help_budget` of the session's steps (counted as at
        least `budget_min_steps`, so the first alert of a session is not over budget)."""
        c = self.config
        return self.help_steps >= c.session_help_budget * max(self.session_steps, c.budget_min_steps)

    def should_alert(self, p: float | None, step: int) -> bool:
        """True when p < tau and every budget allows a new handoff (an uncalibrated p never alerts)."""
        c = self.config
        if p is None or not p < self.tau or step < c.min_step:
            return False
        if self._handoffs >= c.max_handoffs_per_episode or self.budget_exhausted:
            return False
        if self._last_alert is not None and step - self._last_alert < c.cooldown_steps:
            return False
        self._handoffs += 1
        self._last_alert = step
        return True
