"""`retime`: same path, never faster than planned, inside velocity and acceleration limits."""

from __future__ import annotations

import numpy as np

from vlaconf.policies.retime import retime

DT = 1 / 15
DQ = np.full(7, 0.4)
DDQ = np.full(7, 4.0)


def rows_along(step: float, n: int = 16, start: float = 0.0) -> np.ndarray:
    rows = np.zeros((n, 8))
    rows[:, 0] = start + step * np.arange(n)
    rows[:, 7] = (np.arange(n) >= n // 2).astype(float)
    return rows


def test_slow_plan_is_left_alone_once_moving() -> None:
    rows = rows_along(0.01)  # 0.15 rad/s, well inside the limits
    out = retime(rows, v_start=np.r_[0.15, np.zeros(6)], dq_max=DQ, ddq_max=DDQ, dt=DT)
    np.testing.assert_allclose(out[:10, 0], rows[:10, 0], atol=1e-9)
    assert set(out[:, 7]) <= {0.0, 1.0}


def test_too_fast_plan_is_slowed_to_the_limits_and_stays_on_the_path() -> None:
    rows = rows_along(0.08)  # 1.2 rad/s asked, 0.4 allowed
    out = retime(rows, v_start=np.zeros(7), dq_max=DQ, ddq_max=DDQ, dt=DT)
    v = np.diff(out[:, 0]) / DT
    a = np.diff(v) / DT
    assert np.all(v <= 0.4 + 1e-9) and np.all(v >= -1e-12)
    assert np.all(np.abs(a) <= 4.0 + 1e-6)
    assert np.all(out[:, 1:7] == 0.0)  # still the same path
    assert out[-1, 0] <= rows[-1, 0]


def test_start_from_rest_ramps_and_end_of_motion_brakes() -> None:
    rows = rows_along(0.02, n=16)
    rows[10:, :7] = rows[9, :7]  # the plan stops at row 9
    out = retime(rows, v_start=np.zeros(7), dq_max=DQ, ddq_max=DDQ, dt=DT)
    v = np.diff(out[:, 0]) / DT
    assert v[0] <= 4.0 * DT + 1e-9  # no velocity step from rest
    assert np.all(np.abs(np.diff(v)) / DT <= 4.0 + 1e-6)
    assert out[-1, 0] <= rows[9, 0] + 1e-12


def test_standing_plan_stays() -> None:
    rows = np.tile(np.r_[np.linspace(-1, 1, 7), 0.5], (16, 1))
    out = retime(rows, v_start=np.zeros(7), dq_max=DQ, ddq_max=DDQ, dt=DT)
    np.testing.assert_array_equal(out, rows)


def test_follow_makes_the_next_chunk_start_from_the_rows_another_policy_sent() -> None:
    from vlaconf.policies.base import Observation, PolicyMetadata, PolicyOutput
    from vlaconf.policies.retime import Retimed

    class Inner:
        metadata = PolicyMetadata(name="inner", chunk=16, control_hz=15.0, uses_images=False)
        seen: list[np.ndarray | None] = []

        def reset(self, *, instruction: str, seed: int) -> None: ...

        def infer(self, obs: Observation) -> PolicyOutput:
            self.seen.append(obs.commanded_q)
            return PolicyOutput(actions=rows_along(0.0, start=0.3))

    inner = Inner()
    r = Retimed(inner, dq_max=DQ, ddq_max=DDQ)
    r.reset(instruction="", seed=0)

    def at(step: int) -> Observation:
        return Observation(q=np.zeros(7), dq=np.zeros(7), gripper_width=0.08, gripper_command=0.0,
                           instruction="", step=step, timestamp=step * DT)

    first = r.infer(at(0)).actions
    sent = rows_along(0.01, start=-0.2)  # another policy's chunk went out instead
    r.follow(4, sent)
    out = r.infer(at(6)).actions
    np.testing.assert_allclose(inner.seen[-1], sent[2, :7])  # planned from what is sent now
    np.testing.assert_allclose(out[0, :7], sent[2, :7])
    assert not np.allclose(first[6, :7], sent[2, :7])  # its own chunk would have started elsewhere
