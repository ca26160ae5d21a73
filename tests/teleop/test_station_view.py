"""The station view rendered to a string console from real `RobotView`s: telemetry published by a
robot's `RobotTelemetry` and received by a `StationClient` over loopback."""

from __future__ import annotations

import io
import time
from collections.abc import Iterator

import pytest
from rich.console import Console
from rich.text import Text

from vlaconf.runtime.telemetry_codec import ConfidenceMsg, EpisodeMsg, SupervisorMsg
from vlaconf.teleop.station_app import AppConfig, StationApp
from vlaconf.teleop.station_events import RobotPresence
from vlaconf.teleop.station_sim_device import SimJogDevice
from vlaconf.teleop.station_view import STATE_STYLE, confidence_chart, render, state_badge
from vlaconf.tests.runtime.zenoh_net import Sessions, wait_for
from vlaconf.tests.teleop.station_rig import Rig, make_rig, state

TRACE = [0.9, 0.8, 0.6, 0.4, 0.2]


@pytest.fixture
def pool() -> Iterator[Sessions]:
    p = Sessions()
    yield p
    p.close()


def screen(app: StationApp) -> str:
    app.poll()
    out = io.StringIO()
    Console(file=out, width=130, color_system=None).print(render(app.views(), app.status()))
    return out.getvalue()


def app_for(rig: Rig) -> StationApp:
    """A station app that is not started: `screen` polls it once per render."""
    return StationApp(rig.client, SimJogDevice(), AppConfig(station="desk-a"),
                      presence=RobotPresence(rig.session))


def supervisor(state_name: str, *, holder: str | None = None, estopped: bool = False) -> SupervisorMsg:
    return SupervisorMsg(episode=0, step=41, state=state_name, source="policy", holder=holder,
                         estopped=estopped, handoffs=1, tau=0.5, wall=time.time())


def alerting_robot(rig: Rig) -> str:
    """Publish an episode in ALERT with a falling confidence trace; returns the alert id."""
    t = rig.tel
    t.episode = 0
    t.publish("episode", EpisodeMsg(kind="start", episode=0, seed=3, task="cup_on_table", instruction="cup"))
    t.publish("state", state(41))
    for i, p in enumerate(TRACE):
        t.publish("confidence", ConfidenceMsg(episode=0, step=37 + i, t=(37 + i) / 15, p=p, tau=0.5,
                                              source="vlaconf"))
    t.publish("supervisor", supervisor("alert"))
    alert = t.raise_alert(step=41, p=0.2, tau=0.5)
    assert t.flush()
    wait_for(lambda: (v := rig.client.view("fr3")) is not None and v.alert is not None and v.episode is not None
             and len(v.confidence) == len(TRACE) and v.supervisor is not None and v.state is not None,
             what="every message at the station")
    return alert.id


def test_view_shows_state_alert_trace_and_holder(pool: Sessions) -> None:
    rig = make_rig(pool)
    app = app_for(rig)
    alert = alerting_robot(rig)
    text = screen(app)
    assert "SIMULATED DEVICE (no leader arm, no person)" in text
    assert "▶ fr3" in text and "online" in text
    assert "0 cup_on_table (seed 3) step 41" in text and "source policy" in text
    assert " ALERT " in text and "handoffs this episode 1" in text
    assert f"OPEN {alert} at step 41: p 0.20 < tau 0.50, open 0." in text
    assert "p 0.20  (5 readings" in text and "tau 0.50" in text
    assert "nobody" in text
    assert f"alert fr3 raised {alert}" in text  # the event panel
    assert "claims granted 0 refused 0" in text

    assert rig.station("desk-b").claim("fr3", alert).ok  # another station takes it
    wait_for(lambda: (v := rig.client.view("fr3")) is not None and v.holder is not None and v.alert is None,
             what="the holder and the closed alert")
    text = screen(app)
    assert "│ holder     desk-b " in text and "none open" in text, text


def test_view_shows_our_hold_the_estop_latch_and_the_episode_outcome(pool: Sessions) -> None:
    rig = make_rig(pool)
    app = app_for(rig)
    alert = alerting_robot(rig)
    assert rig.client.claim("fr3", alert).ok
    rig.tel.publish("supervisor", supervisor("safe_stop", holder="desk-a", estopped=True))
    wait_for(lambda: (v := rig.client.view("fr3")) is not None and v.holder is not None
             and v.supervisor is not None and v.supervisor.estopped, what="holder and e-stop")
    text = screen(app)
    assert "you (desk-a)" in text and " SAFE_STOP " in text and "E-STOP LATCHED (u resumes)" in text
    rig.tel.publish("episode", EpisodeMsg(kind="end", episode=0, seed=3, task="cup_on_table", instruction="cup",
                                          success=True, steps=171, reason="success",
                                          summary={"handoffs": 1, "teleop_steps": 32}))
    wait_for(lambda: (v := rig.client.view("fr3")) is not None and v.episode is not None
             and v.episode.kind == "end", what="the episode end")
    text = screen(app)
    assert "0 cup_on_table ended: success, 171 steps, handoffs 1, teleop steps 32 (success)" in text
    assert "episode fr3 0 end success True steps 171 handoffs 1 teleop_steps 32 reason success" in text


def test_a_robot_that_leaves_is_shown_gone(pool: Sessions) -> None:
    rig = make_rig(pool, robot_closed_by_test=True)
    app = app_for(rig)
    wait_for(lambda: "online" in screen(app), what="the robot online")
    rig.control.close()
    rig.tel.close()
    wait_for(lambda: "gone (left the network)" in screen(app), what="the robot gone")


def test_no_robot_yet_says_what_to_check(pool: Sessions) -> None:
    rig = make_rig(pool)
    app = StationApp(rig.client, SimJogDevice(), AppConfig(station="desk-a", robot="other"))
    assert "no robot heard yet" in screen(app)  # fr3 is filtered out by --robot other


def styles(t: Text, char: str) -> set[str]:
    return {str(t.get_style_at_offset(Console(), i)) for i, c in enumerate(t.plain) if c == char}


def test_confidence_chart_marks_tau_and_colours_by_it() -> None:
    chart = confidence_chart([0.0, 0.3, 0.6, 1.0], 0.5, width=6, height=4)
    rows = chart.plain.split("\n")
    assert len(rows) == 4 and rows[0].startswith("1.0") and rows[3].startswith("0.0")
    cols = [row[4:10] for row in rows]  # after the 4-character axis label
    assert [c[5] for c in cols] == ["█"] * 4  # p = 1.0 fills every row
    assert cols[3][2] == "▁" and all(c[2] == " " for c in cols[:2])  # p = 0 still shows
    assert cols[2][3] == "▂" and cols[3][3] == "█"  # p = 0.3 -> 1.2 rows: 0.2 of a cell is 2/8
    assert cols[1][4] == "▃" and cols[2][4] == "█"  # p = 0.6 -> 2.4 rows
    # tau = 0.5 is the top edge of the second row from the bottom: marked where nothing covers it.
    assert rows[2].endswith(" tau 0.50") and cols[2][:2] == "▔▔" and cols[1][:2] == "  "
    assert styles(chart, "▁") == {"red"} and styles(chart, "▂") == {"red"}
    assert styles(chart, "▃") == {"green"} and styles(chart, "▔") == {"dim yellow"}
    assert styles(chart, "█") == {"red", "green"}  # p = 0.3 is below tau, 0.6 and 1.0 above it
    assert "tau" not in confidence_chart([0.4], None, width=3).plain


def test_state_badges_have_their_colours() -> None:
    assert set(STATE_STYLE) == {"autonomous", "alert", "engaging", "teleop", "returning", "safe_stop"}
    for name, style in STATE_STYLE.items():
        badge = state_badge(name)
        assert badge.plain == f" {name.upper()} " and str(badge.get_style_at_offset(Console(), 1)) == style
