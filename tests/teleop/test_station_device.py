"""A GELLO at the station: the real dynamixel_sdk against the pty protocol 2.0 bus, its readings streamed
over zenoh to a real robot control plane at the arm's own read rate; a silent bus streams nothing."""

from __future__ import annotations

import time
from collections.abc import Callable, Iterator

import numpy as np
import pytest

from tests.teleop.test_gello import KNOWN, Responder, calib, known_ticks
from vlaconf.teleop.gello import RAD_PER_TICK, GelloBus, GelloLeader
from vlaconf.teleop.leader import LeaderStaleError
from vlaconf.teleop.station_app import AppConfig, StationApp
from vlaconf.teleop.station_device import GelloDevice, StationDevice
from vlaconf.teleop.station_events import RobotPresence
from vlaconf.tests.runtime.zenoh_net import Sessions, wait_for
from vlaconf.tests.teleop.station_rig import make_rig


@pytest.fixture
def pool() -> Iterator[Sessions]:
    p = Sessions()
    yield p
    p.close()


@pytest.fixture
def gello_bus() -> Iterator[Responder]:
    r = Responder()
    yield r
    r.kill()


def stale(read: Callable[[], object]) -> bool:
    try:
        read()
    except LeaderStaleError:
        return True
    return False


def test_gello_streams_at_the_arm_rate_and_stops_when_stale(pool: Sessions, gello_bus: Responder) -> None:
    rig = make_rig(pool)
    gello_bus.pose(known_ticks())
    dev = GelloDevice(GelloLeader(GelloBus(gello_bus.port), calib()))
    assert isinstance(dev, StationDevice) and dev.name == "gello" and not dev.simulated
    app = StationApp(rig.client, dev, AppConfig(station="desk-a", settle_s=0.2),
                     presence=RobotPresence(rig.session))
    app.start()
    pool.later(app.close)
    wait_for(lambda: app.status().focus == "fr3", what="the robot in focus")
    app.key("C")
    assert app.idle() and rig.control.arbiter.holder == "desk-a"
    wait_for(lambda: rig.leader.claimed, what="the GELLO stream")
    np.testing.assert_allclose(rig.leader.read().q, KNOWN, atol=RAD_PER_TICK)
    # One published reading per bus read: the stream runs at the arm's rate, not the station's.
    reads0, sent0 = dev.leader.rate_stats[0], app.counters.sent
    time.sleep(1.0)
    reads, sent = dev.leader.rate_stats[0] - reads0, app.counters.sent - sent0
    assert reads >= 10 and 0.8 * reads <= sent <= reads + 1, (reads, sent)
    gello_bus.send("silent 1")
    wait_for(lambda: app.status().counters.stale > 0, what="the station to see a stale leader")
    sent = app.counters.sent
    time.sleep(0.2)
    assert app.counters.sent == sent
    wait_for(lambda: stale(rig.leader.read), what="the robot to judge the leader stale")
    gello_bus.send("silent 0")
    wait_for(lambda: app.counters.sent > sent, what="the stream to resume")
    log = app.status().log
    told = [line for line in log if "device: leader 'gello'" in line and "nothing is sent" in line]
    assert len(told) == 1, log  # said once, not at every streamer tick
    assert any("device: readings are fresh again" in line for line in log)


def test_a_stale_gello_does_not_claim(pool: Sessions, gello_bus: Responder) -> None:
    rig = make_rig(pool)
    gello_bus.pose(known_ticks())
    dev = GelloDevice(GelloLeader(GelloBus(gello_bus.port), calib()))
    app = StationApp(rig.client, dev, AppConfig(station="desk-a", settle_s=0.2),
                     presence=RobotPresence(rig.session))
    app.start()
    pool.later(app.close)
    wait_for(lambda: app.status().focus == "fr3", what="the robot in focus")
    gello_bus.send("silent 1")
    wait_for(lambda: stale(dev.read), timeout_s=5.0, what="the GELLO to go stale")
    app.key("C")
    assert app.idle()
    assert any("claim fr3: not sent: leader 'gello'" in line for line in app.status().log)
    assert rig.control.arbiter.holder is None and "claim.accepted" not in rig.control.counts()
