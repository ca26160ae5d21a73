"""Ruckig transitions: 1,000 random transitions sampled at 1 kHz never exceed a limit."""

from __future__ import annotations

import numpy as np
import pytest

from vlaconf.drivers.description import load_robot
from vlaconf.supervisor.transitions import TransitionError, TransitionPlanner

FACTOR = 0.3
RATE = 1000.0
REL, ABS = 1e-9, 1e-9  # round-off slack only


@pytest.fixture(scope="module")
def planner() -> TransitionPlanner:
    return TransitionPlanner(load_robot("fr3").limits, FACTOR)


def _random_state(rng: np.random.Generator, planner: TransitionPlanner):
    lim = planner.limits
    # Far enough from the limits that braking from any sampled velocity stays inside them.
    q = rng.uniform(lim.q_min + 0.3, lim.q_max - 0.3)
    dq = rng.uniform(-lim.dq_max, lim.dq_max)
    ddq = rng.uniform(-lim.ddq_max, lim.ddq_max) * 0.5
    return q, dq, ddq


def _assert_within_limits(planner: TransitionPlanner, plan, q0, dq0, ddq0) -> None:
    lim = planner.limits
    ts, q, dq, ddq = plan.sample(RATE)
    assert np.all(np.diff(ts) <= 1 / RATE + 1e-12)
    np.testing.assert_allclose(q[0], q0, atol=1e-9)  # starts at the measured state: no jump
    np.testing.assert_allclose(dq[0], dq0, atol=1e-9)
    np.testing.assert_allclose(ddq[0], ddq0, atol=1e-9)
    assert np.all(q >= lim.q_min - ABS) and np.all(q <= lim.q_max + ABS)
    assert np.all(np.abs(dq) <= lim.dq_max * (1 + REL) + ABS)
    assert np.all(np.abs(ddq) <= lim.ddq_max * (1 + REL) + ABS)
    jerk = np.abs(np.diff(ddq, axis=0)) / np.diff(ts)[:, None].clip(1e-12)
    short = np.diff(ts) < 1e-9  # the duplicated end sample
    assert np.all(jerk[~short] <= lim.jerk_max * (1 + 1e-6) + 1e-6)


def test_thousand_random_transitions_respect_all_limits(planner):
    rng = np.random.default_rng(0)
    kinds = ("policy_to_teleop", "teleop_to_policy", "safe_stop")
    for i in range(1000):
        q, dq, ddq = _random_state(rng, planner)
        kind = kinds[i % 3]
        if kind == "safe_stop":
            plan = planner.safe_stop(q, dq, ddq)
        else:
            # The leader is within the engage tolerance (0.8 rad) of the follower.
            target = np.clip(q + rng.uniform(-0.8, 0.8, 7), planner.limits.q_min, planner.limits.q_max)
            plan = planner.to_target(q, dq, target, kind=kind, ddq=ddq)
        _assert_within_limits(planner, plan, q, dq, ddq)
        q_end, dq_end, ddq_end = plan.at(plan.duration)
        np.testing.assert_allclose(dq_end, 0.0, atol=1e-8)
        np.testing.assert_allclose(ddq_end, 0.0, atol=1e-8)
        if kind != "safe_stop":
            np.testing.assert_allclose(q_end, target, atol=1e-8)


def test_safe_stop_is_the_velocity_interface_and_faster_than_a_move_back(planner):
    q = load_robot("fr3").home
    dq = planner.limits.dq_max * 0.9
    stop = planner.safe_stop(q, dq)
    back = planner.to_target(q, dq, q, kind="teleop_to_policy")
    assert stop.kind == "safe_stop" and stop.duration < back.duration
    q_end, _, _ = stop.at(stop.duration)
    assert np.all(q_end > q)  # stops ahead, where braking ends, without coming back


def test_states_that_cannot_stop_inside_the_limits_are_refused(planner):
    lim = planner.limits
    q = (lim.q_min + lim.q_max) / 2
    q[0] = lim.q_max[0] - 0.01
    dq = np.zeros(7)
    dq[0] = lim.dq_max[0]  # stopping takes about v^2 / 2a = 0.06 rad
    with pytest.raises(TransitionError, match="position limits"):
        planner.safe_stop(q, dq)
    with pytest.raises(TransitionError, match="outside the limits"):
        planner.to_target(q, np.zeros(7), lim.q_max + 0.1, kind="policy_to_teleop")
    with pytest.raises(TransitionError, match="not finite"):
        planner.to_target(q, np.zeros(7), np.full(7, np.nan), kind="policy_to_teleop")
