"""The station app's keys against a real robot control plane on loopback: each key reaches the robot's
arbiter as the right verb, the leader stream runs only while holding, and a hold ends when the robot
gives control back, leaves the network, or the station quits."""

from __future__ import annotations

import time
from collections.abc import Iterator

import numpy as np
import pytest

from vlaconf.teleop.station_app import AppConfig, StationApp
from vlaconf.teleop.station_events import RobotPresence
from vlaconf.teleop.station_sim_device import SimJogDevice
from vlaconf.tests.runtime.zenoh_net import Sessions, wait_for
from vlaconf.tests.teleop.station_rig import Q, Rig, make_rig


@pytest.fixture
def pool() -> Iterator[Sessions]:
    p = Sessions()
    yield p
    p.close()


def start_app(rig: Rig, pool: Sessions, settle_s: float = 0.2) -> StationApp:
    app = StationApp(rig.client, SimJogDevice(), AppConfig(station="desk-a", settle_s=settle_s),
                     presence=RobotPresence(rig.session))
    app.start()
    pool.later(app.close)
    return app


def logged(app: StationApp, text: str) -> bool:
    return any(text in line for line in app.status().log)


def test_claim_streams_the_mirrored_pose_and_jogs_then_release(pool: Sessions) -> None:
    rig = make_rig(pool)
    rig.stream_state()
    app = start_app(rig, pool)
    alert = rig.tel.raise_alert(step=40, p=0.1, tau=0.5)
    wait_for(lambda: logged(app, f"alert fr3 raised {alert.id}"), what="the alert line")
    app.key("c")
    assert app.idle()
    assert rig.control.arbiter.holder == "desk-a" and rig.control.arbiter.holder_alert == alert.id
    wait_for(lambda: rig.leader.claimed, what="the leader stream to go live")
    np.testing.assert_allclose(rig.leader.read().q, Q)  # the simulated device mirrors the follower
    for key in ("3", "+", "+"):
        app.key(key)
    # The nudge ramps at 0.25 rad/s: 0.04 rad takes 0.16 s of readings.
    wait_for(lambda: abs(rig.leader.read().q[2] - (Q[2] + 0.04)) < 1e-9, what="the nudged joint")
    np.testing.assert_allclose(np.delete(rig.leader.read().q, 2), np.delete(Q, 2))
    app.key("r")
    assert app.idle() and rig.control.arbiter.released
    assert logged(app, "release fr3: ok")
    rig.leader.notify("returning", 80)
    rig.leader.notify("autonomous", 95)  # the supervisor is back: the robot ends the control
    wait_for(lambda: app.status().streaming is None, what="the stream to stop")
    assert logged(app, "stopped streaming to fr3: control is back with the robot")
    sent = app.counters.sent
    time.sleep(0.2)
    assert app.counters.sent == sent  # nothing streams without a hold
    counts = rig.control.counts()
    assert counts["claim.accepted"] == 1 and counts["release.accepted"] == 1


def test_claim_needs_an_open_alert_and_C_takes_control_unasked(pool: Sessions) -> None:
    rig = make_rig(pool)
    rig.stream_state()
    app = start_app(rig, pool)
    app.key("c")
    assert app.idle()
    assert logged(app, "claim fr3: no open alert")
    assert "claim.accepted" not in rig.control.counts() and rig.control.arbiter.holder is None
    app.key("C")
    assert app.idle() and rig.control.arbiter.holder == "desk-a"


def test_a_refused_claim_leaves_nothing_streaming(pool: Sessions) -> None:
    rig = make_rig(pool)
    rig.stream_state()
    app = start_app(rig, pool)
    alert = rig.tel.raise_alert(step=40, p=0.1, tau=0.5)
    assert rig.station("desk-b").claim("fr3", alert.id).ok
    wait_for(lambda: app.views()["fr3"].alert is None, what="the alert to close at desk-a")
    app.key("C")
    assert app.idle()
    assert logged(app, "claim fr3: refused: held by desk-b")
    st = app.status()
    assert st.streaming is None and st.holding is None and st.counters.denied == 1
    assert isinstance(app.device, SimJogDevice) and not app.device.holding


def test_pedal_claims_when_free_and_releases_when_holding(pool: Sessions) -> None:
    rig = make_rig(pool)
    rig.stream_state()
    app = start_app(rig, pool)
    rig.tel.raise_alert(step=40, p=0.1, tau=0.5)
    wait_for(lambda: app.views()["fr3"].alert is not None, what="the alert")
    app.key(" ")
    assert app.idle() and rig.control.arbiter.holder == "desk-a"
    app.key(" ")
    assert app.idle() and rig.control.arbiter.released


def test_estop_and_resume_keys(pool: Sessions) -> None:
    rig = make_rig(pool)
    app = start_app(rig, pool)
    wait_for(lambda: app.status().focus == "fr3", what="the robot in focus")
    app.key("e")  # on its own thread: an e-stop never waits behind a claim
    wait_for(lambda: rig.control.arbiter.estopped_by == "desk-a", what="the e-stop latch")
    wait_for(lambda: logged(app, "estop fr3: ok"), what="the e-stop reply")
    app.key("u")
    assert app.idle() and rig.control.arbiter.estopped_by is None


def test_claim_refused_locally_without_a_fresh_follower_state(pool: Sessions) -> None:
    rig = make_rig(pool)
    app = start_app(rig, pool)  # no state published: the simulated device has nothing to mirror
    rig.tel.raise_alert(step=40, p=0.1, tau=0.5)
    wait_for(lambda: "fr3" in app.views() and app.views()["fr3"].alert is not None, what="the alert")
    app.key("c")
    assert app.idle()
    assert logged(app, "claim fr3: not sent: simulated leader: no follower state")
    assert "claim.accepted" not in rig.control.counts()


def test_jog_keys_need_a_hold(pool: Sessions) -> None:
    rig = make_rig(pool)
    app = start_app(rig, pool)
    app.key("+")
    assert logged(app, "jog works while holding a robot")
    app.key("x")
    assert logged(app, "key 'x' does nothing")


def test_quit_releases_the_claim(pool: Sessions) -> None:
    rig = make_rig(pool)
    rig.stream_state()
    app = start_app(rig, pool)
    app.key("C")
    assert app.idle() and rig.control.arbiter.holder == "desk-a"
    app.close()
    assert rig.control.arbiter.released
    assert rig.control.counts()["release.accepted"] == 1


def test_a_robot_that_leaves_ends_the_hold(pool: Sessions) -> None:
    rig = make_rig(pool, robot_closed_by_test=True)
    rig.stream_state()
    app = start_app(rig, pool)
    app.key("C")
    assert app.idle() and rig.control.arbiter.holder == "desk-a"
    wait_for(lambda: rig.leader.claimed, what="the stream")
    rig.stop_state()  # the loop stops publishing, then the runtime exits
    rig.control.close()
    rig.tel.close()
    wait_for(lambda: logged(app, "robot fr3 gone"), what="the robot to leave")
    wait_for(lambda: app.status().streaming is None, what="the stream to stop")
    assert logged(app, "stopped streaming to fr3: the robot left the network")
    sent = app.counters.sent
    time.sleep(0.2)
    assert app.counters.sent == sent
