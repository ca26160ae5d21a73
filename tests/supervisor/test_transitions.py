"""Ruckig transitions: 1,000 random transitions sampled at 1 kHz never exceed a limit."""

from __future__ import annotations

import numpy as np
import pytest

from vlaconf.drivers.description import load_robot
from vlaconf.supervisor.transitions import TransitionError, TransitionPlanner, position_range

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


def _sampled_range(plan, dt: float):
    ts = np.append(np.arange(0.0, plan.duration, dt), plan.duration)
    q = np.array([plan.at(float(t))[0] for t in ts])
    return q.min(axis=0), q.max(axis=0)


def test_position_range_is_exact_where_ruckigs_extrema_are_not(planner):
    lim = planner.limits
    q = (lim.q_min + lim.q_max) / 2
    dq = lim.dq_max.copy()  # braking from the velocity limit: a constant-deceleration phase
    for plan in (planner.safe_stop(q, dq), planner.to_target(q, dq, q, kind="teleop_to_policy")):
        traj = plan._segments[0].traj
        lo, hi = position_range(traj)
        s_lo, s_hi = _sampled_range(plan, 1e-4)
        slack = lim.ddq_max * 1e-8 / 8 + 1e-12  # sampling misses at most a * dt^2 / 8
        assert np.all(lo <= s_lo + 1e-12) and np.all(s_lo - lo <= slack)
        assert np.all(hi >= s_hi - 1e-12) and np.all(hi - s_hi <= slack)
    back = planner.to_target(q, dq, q, kind="teleop_to_policy")._segments[0].traj
    ruckig_hi = np.array([b.max for b in back.position_extrema])
    assert np.max(position_range(back)[1] - ruckig_hi) > 1e-3  # what the sampled brake phase covered


def test_position_range_matches_sampling_over_random_plans(planner):
    rng = np.random.default_rng(5)
    for i in range(40):
        q, dq, ddq = _random_state(rng, planner)
        target = np.clip(q + rng.uniform(-0.8, 0.8, 7), planner.limits.q_min, planner.limits.q_max)
        plan = planner.safe_stop(q, dq, ddq) if i % 2 else planner.to_target(q, dq, target, kind="x", ddq=ddq)
        lo, hi = position_range(plan._segments[0].traj)
        s_lo, s_hi = _sampled_range(plan, 2e-4)
        slack = planner.limits.ddq_max * 4e-8 / 8 + 1e-12
        assert np.all(lo <= s_lo + 1e-12) and np.all(s_lo - lo <= slack)
        assert np.all(hi >= s_hi - 1e-12) and np.all(hi - s_hi <= slack)


def test_refusal_boundary_is_the_limit_itself(planner):
    lim = planner.limits
    dq = np.zeros(7)
    dq[0] = 0.8 * lim.dq_max[0]
    mid = (lim.q_min + lim.q_max) / 2
    _, hi = position_range(planner.safe_stop(mid, dq)._segments[0].traj)
    overshoot = hi[0] - mid[0]  # a brake does not depend on where it starts
    for margin, ok in ((1e-6, True), (-1e-6, False)):
        q = mid.copy()
        q[0] = lim.q_max[0] - overshoot - margin
        if ok:
            planner.safe_stop(q, dq)
        else:
            with pytest.raises(TransitionError, match="position limits"):
                planner.safe_stop(q, dq)
