"""Judging wall-clock HIL checks on a slow host.

The control loop and the drivers' streams run on the wall clock; the HIL server steps
physics in Python and cannot hold real time on a host throttled by its neighbours (one 2-core
machine here ran it at 0.08-0.25x for minutes at a time). There the arm moves a fraction of
every commanded step, and no wall-clock time limit or tracking bound means anything. A check
that fails while the server ran below MIN_JUDGED_PACE is skipped with the pace in its reason;
a pass counts at any pace, and a failure at or above it fails.
"""

from __future__ import annotations

import math

import pytest

# Sim seconds per wall second. Measured here before the cup expert's speed governor, with
# busy neighbour threads: between 0.13x and 0.84x the scripted episode passed about one run
# in three (the others: stale task status, IKError, time_limit, a stale last frame); at full
# pace it passed every run. The CI failure that started this was at 0.97x over the server's
# life (18 stalls), so a failure above this bound is still a failure to read.
MIN_JUDGED_PACE = 0.7


def pace(before: tuple[float, float] | None, after: tuple[float, float] | None) -> float:
    """Pace between two (sim_time, wall_time) samples; NaN without both."""
    if before is None or after is None or after[1] <= before[1]:
        return math.nan
    return (after[0] - before[0]) / (after[1] - before[1])


def skip_unless_judged(measured_pace: float, failure: str | None) -> None:
    """Skip when `failure` (None: the check passed) happened below MIN_JUDGED_PACE."""
    if failure is not None and not measured_pace >= MIN_JUDGED_PACE:
        pytest.skip(f"HIL server ran at {measured_pace:.2f}x real time (< {MIN_JUDGED_PACE}) and "
                    f"{failure}: too slow a host to judge a wall-clock check")
