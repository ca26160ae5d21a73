"""The simulated station device: mirrors the follower, anchors at a claim, nudges at a bounded rate."""

from __future__ import annotations

import time

import numpy as np
import pytest

from vlaconf.teleop.leader import LeaderError
from vlaconf.teleop.station_device import StationDevice
from vlaconf.teleop.station_sim_device import SimJogConfig, SimJogDevice

Q = np.array([0.0, -0.4, 0.1, -2.0, 0.0, 1.6, 0.8])


def test_is_a_station_device_named_as_simulated() -> None:
    dev = SimJogDevice()
    assert isinstance(dev, StationDevice) and dev.simulated and dev.name == "sim-jog"
    assert dev.period_s == pytest.approx(1 / 50)


def test_mirrors_the_follower_until_held() -> None:
    dev = SimJogDevice()
    with pytest.raises(LeaderError, match="no follower state"):
        dev.read()
    with pytest.raises(LeaderError, match="no follower state"):
        dev.hold(True)
    dev.track(Q, 0.3, time.monotonic())
    r = dev.read()
    np.testing.assert_array_equal(r.q, Q)
    assert r.gripper == 0.3
    dev.hold(True)
    dev.track(Q + 0.5, 1.0, time.monotonic())  # the follower moves: a held device stays anchored
    np.testing.assert_array_equal(dev.read().q, Q)
    dev.hold(False)
    np.testing.assert_array_equal(dev.read().q, Q + 0.5)


def test_refuses_to_anchor_on_a_stale_follower_state() -> None:
    dev = SimJogDevice(SimJogConfig(stale_s=0.5))
    dev.track(Q, 0.0, time.monotonic() - 0.8)
    with pytest.raises(LeaderError, match="0.8 s old"):
        dev.hold(True)
    assert not dev.holding


def test_a_nonfinite_follower_pose_is_not_mirrored() -> None:
    dev = SimJogDevice()
    dev.track(np.full(7, np.nan), 0.0, time.monotonic())
    with pytest.raises(LeaderError, match="no follower state"):
        dev.hold(True)


def test_jog_ramps_at_its_rate_and_is_capped() -> None:
    cfg = SimJogConfig(step_rad=0.1, rate_rad_s=1.0, max_offset_rad=0.25)
    dev = SimJogDevice(cfg)
    with pytest.raises(LeaderError, match="claim first"):
        dev.jog(0, 1)
    dev.track(Q, 0.0, time.monotonic())
    dev.hold(True)
    assert dev.jog(2, 5) == pytest.approx(0.25)  # five steps, capped
    with pytest.raises(ValueError, match="joint index 7"):
        dev.jog(7, 1)
    prev = dev.read()
    for _ in range(40):
        time.sleep(0.01)
        r = dev.read()  # stamped when read: the offset moved for exactly that long
        assert 0 < r.q[2] - prev.q[2] <= cfg.rate_rad_s * (r.timestamp - prev.timestamp) + 1e-12 \
            or r.q[2] == pytest.approx(Q[2] + 0.25, abs=1e-12)
        prev = r
    deadline = time.monotonic() + 2.0
    while abs(dev.read().q[2] - (Q[2] + 0.25)) > 1e-12 and time.monotonic() < deadline:
        time.sleep(0.01)
    np.testing.assert_allclose(dev.read().q, Q + np.eye(7)[2] * 0.25)
    dev.zero()
    time.sleep(0.3)
    assert dev.read().q[2] - Q[2] == pytest.approx(0.0, abs=1e-12)


def test_gripper_toggles_smoothly() -> None:
    dev = SimJogDevice(SimJogConfig(gripper_rate_s=5.0))
    dev.track(Q, 0.0, time.monotonic())
    dev.hold(True)
    assert dev.toggle_gripper() == 1.0
    g1 = dev.read().gripper
    assert 0.0 <= g1 < 1.0
    time.sleep(0.3)
    assert dev.read().gripper == 1.0
    assert dev.toggle_gripper() == 0.0


def test_config_refuses_nonpositive_values() -> None:
    with pytest.raises(ValueError, match="rate_rad_s must be positive"):
        SimJogConfig(rate_rad_s=0.0)
