"""Telemetry: the wire codecs, and the sink publishing to a station over real zenoh sessions on loopback."""

from __future__ import annotations

import json
import struct
import time
from collections.abc import Iterator
from dataclasses import dataclass

import numpy as np
import pytest
import zenoh

from vlaconf.policies.base import Observation
from vlaconf.runtime.episode import Command, EpisodeResult, EpisodeSpec, StepRecord
from vlaconf.runtime.fleet import robot_config, station_config
from vlaconf.runtime.sources import ScheduledConfidence
from vlaconf.runtime.station import StationClient
from vlaconf.runtime.telemetry import RobotTelemetry, TappedConfidence, TelemetryError, TelemetrySink
from vlaconf.runtime.telemetry_codec import (
    LEADER_V1,
    STATE_V1,
    ConfidenceMsg,
    ControlRequest,
    Keys,
    LeaderMsg,
    StateMsg,
    WireError,
    check_name,
    decode_json,
    decode_leader,
    decode_state,
    encode_leader,
    encode_state,
    parse_teleop_key,
)
from vlaconf.supervisor.config import load_supervisor_config
from vlaconf.supervisor.handoff import Event, Handoff
from vlaconf.supervisor.trigger import Trigger
from vlaconf.tests.runtime.zenoh_net import Sessions, free_port, wait_for

Q = np.array([0.0, -0.4, 0.1, -2.0, 0.0, 1.6, 0.8])


def state_msg(**over: object) -> StateMsg:
    base: dict[str, object] = dict(
        episode=3, step=41, source="teleop", starved=False, success=True, t=2.7, wall=1.7e9, q=Q,
        dq=np.arange(7) * 0.01, gripper_width=0.04, gripper_command=0.5, target=Q + 0.01,
        gripper_target=1.0, cycle_ms=1.25)
    base.update(over)
    return StateMsg(**base)  # type: ignore[arg-type]


# --- codecs ---------------------------------------------------------------------------


def test_state_layout_round_trips_exactly() -> None:
    m = state_msg()
    data = encode_state(m)
    assert len(data) == STATE_V1.size == 228 and data[0] == 1
    d = decode_state(data)
    assert (d.episode, d.step, d.source, d.starved, d.success) == (3, 41, "teleop", False, True)
    np.testing.assert_array_equal(d.q, m.q)  # float64, bit-exact
    assert d.target is not None
    np.testing.assert_array_equal(d.target, m.target)
    assert d.gripper_target == 1.0 and d.cycle_ms == 1.25
    held = decode_state(encode_state(state_msg(target=None, gripper_target=None, source="hold", starved=True)))
    assert held.target is None and held.gripper_target is None and held.source == "hold" and held.starved


def test_state_decoder_refuses_wrong_size_and_version() -> None:
    data = encode_state(state_msg())
    with pytest.raises(WireError, match="227 bytes; layout v1 is 228"):
        decode_state(data[:-1])
    with pytest.raises(WireError, match="version 2 is not 1"):
        decode_state(b"\x02" + data[1:])
    with pytest.raises(WireError, match="q must have 7 joints"):
        encode_state(state_msg(q=np.zeros(6)))


def test_leader_layout_round_trips_and_refuses_bad_readings() -> None:
    m = LeaderMsg(stream=7, seq=12, stamp=1.7e9, q=Q, gripper=0.25)
    data = encode_leader(m)
    assert len(data) == LEADER_V1.size == 80
    d = decode_leader(data)
    assert (d.stream, d.seq, d.gripper) == (7, 12, 0.25)
    np.testing.assert_array_equal(d.q, Q)
    bad_q = LEADER_V1.pack(1, 0, 7, 13, 1.7e9, *Q[:6], float("nan"), 0.5)
    with pytest.raises(WireError, match="non-finite"):
        decode_leader(bad_q)
    with pytest.raises(WireError, match="gripper closure 2.0 outside"):
        decode_leader(LEADER_V1.pack(1, 0, 7, 13, 1.7e9, *Q, 2.0))
    with pytest.raises(WireError, match="79 bytes"):
        decode_leader(data[:-1])


@pytest.mark.parametrize(("payload", "match"), [
    (b"not json", "is not JSON"),
    (b"[1, 2]", "a JSON list, not an object"),
    (json.dumps({"v": 2}).encode(), r"ControlRequest\.v: Input should be 1"),
    (json.dumps({"v": 1, "alert": "a", "robot": "x"}).encode(), r"ControlRequest\.robot: unknown key"),
    (json.dumps({"v": 1, "alert": ""}).encode(), r"ControlRequest\.alert: String should have at least 1"),
    (b"{" + b" " * 9000 + b"}", "exceeds 8192"),
])
def test_json_decoder_names_what_is_wrong(payload: bytes, match: str) -> None:
    with pytest.raises(WireError, match=match):
        decode_json(ControlRequest, payload)


def test_keys_and_names() -> None:
    k = Keys("fr3")
    assert k.topic("state") == "vlaconf/fr3/state"
    assert k.teleop("desk-1", "claim") == "vlaconf/fr3/teleop/desk-1/claim"
    assert parse_teleop_key("vlaconf/fr3/teleop/desk-1/estop") == ("fr3", "desk-1", "estop")
    for bad in ("*", "a/b", "", "**", "x$*", "-lead", "a" * 65):
        with pytest.raises(WireError):
            check_name("station", bad)
    with pytest.raises(WireError, match="not vlaconf/<robot>/teleop"):
        parse_teleop_key("vlaconf/fr3/state")


# --- the sink over zenoh --------------------------------------------------------------


@dataclass
class Supervisor:
    """The two parts of an `AssistHook` that telemetry reads: the real handoff table and trigger."""

    handoff: Handoff
    trigger: Trigger


@pytest.fixture
def net() -> Iterator[tuple[Sessions, str]]:
    pool = Sessions()
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    yield pool, endpoint
    pool.close()


def robot_side(pool: Sessions, endpoint: str, robot: str = "fr3") -> RobotTelemetry:
    tel = RobotTelemetry(pool.open(robot_config(robot, listen=[endpoint])), robot)
    pool.later(tel.close)
    return tel


def station(pool: Sessions, endpoint: str, name: str = "desk") -> StationClient:
    st = StationClient(pool.open(station_config(connect=[endpoint])), name)
    pool.later(st.close)
    return st


def obs_at(step: int) -> Observation:
    return Observation(q=Q + 0.001 * step, dq=np.zeros(7), gripper_width=0.03, gripper_command=0.0,
                       instruction="put the cup on the table", step=step, timestamp=step / 15)


def test_sink_publishes_state_confidence_supervisor_alerts_and_episodes(net: tuple[Sessions, str]) -> None:
    pool, endpoint = net
    tel = robot_side(pool, endpoint)
    st = station(pool, endpoint)
    wait_for(lambda: all(tel.watched(t) for t in ("state", "confidence", "supervisor", "alert", "episode")),
             what="the station's subscriptions to reach the robot")
    alerts: list[str] = []
    st.on_alert = lambda a: alerts.append(a.id)
    cfg = load_supervisor_config()
    sup = Supervisor(Handoff(cfg.handoff), Trigger(cfg.trigger, tau=0.4))
    conf = TappedConfidence(ScheduledConfidence.parse("5-7", p_low=0.1))
    received: list[bytes] = []
    sub = tel.session.declare_subscriber("vlaconf/fr3/alert", lambda s: received.append(s.payload.to_bytes()))
    pool.later(sub.undeclare)
    sink = TelemetrySink(tel, supervisor=sup, confidence=conf, heartbeat_steps=4)
    spec = EpisodeSpec(index=2, seed=9, task="cup_on_table", instruction="put the cup on the table",
                       start_pose=Q, time_limit_s=1.0)
    sink.start_episode(spec)
    for step in range(12):
        obs = obs_at(step)
        conf.reading(obs)  # what AssistHook does each step
        if step == 5:
            sup.handoff.fire(Event.LOW_CONFIDENCE)
        if step == 9:
            sup.handoff.fire(Event.TIMEOUT)
        cmd = Command(q=obs.q + 0.01, gripper=0.0, source="policy") if step != 3 else Command(
            q=None, gripper=None, source="hold")
        sink.step(StepRecord(step=step, t=step / 15, obs=obs, action=np.zeros(8), command=cmd,
                             starved=step == 3, cycle_ms=1.0, success=False))
    result = EpisodeResult(spec=spec, success=False, first_success_step=None, steps=11, sim_duration_s=0.73,
                           wall_duration_s=0.8, reason="time_limit", notes={"safety_counts": {"jump": 1}})
    sink.end_episode(result)
    assert tel.flush()
    # Priorities and callback threads reorder messages across keys: wait for everything checked.
    wait_for(lambda: (v := st.view("fr3")) is not None and v.episode is not None and v.episode.kind == "end"
             and v.state is not None and v.state.step == 11 and len(v.confidence) == 3
             and v.supervisor is not None and v.supervisor.state == "autonomous" and v.alert is None,
             what="the episode end, the last state, the confidence trace and the alert cleared")
    v = st.view("fr3")
    assert v is not None and v.state is not None and v.supervisor is not None
    assert v.state.step == 11 and v.state.episode == 2
    np.testing.assert_array_equal(v.state.q, obs_at(11).q)
    assert [c.step for c in v.confidence] == [5, 6, 7]
    assert {c.p for c in v.confidence} == {0.1} and v.confidence[0].source == "schedule"
    assert v.confidence[0].tau == 0.4
    wait_for(lambda: len(received) == 2, what="alert raised and cleared")
    raised, cleared = (json.loads(r) for r in received)
    assert raised["kind"] == "raised" and raised["step"] == 5 and raised["p"] == 0.1
    assert cleared["kind"] == "cleared" and cleared["id"] == raised["id"] and cleared["reason"] == "timeout"
    assert alerts == [raised["id"]] and v.alert is None
    assert v.supervisor.state == "autonomous" and v.supervisor.step >= 9
    assert v.episode is not None and v.episode.summary["safety_counts"] == {"jump": 1}
    assert v.episode.summary["telemetry"]["dropped"] == 0
    assert len(sink.publish_us) == 12 and tel.errors == 0


def test_state_arrives_in_order_without_duplicates(net: tuple[Sessions, str]) -> None:
    """The state stream drops under congestion by design (zenoh DROP waits at most 1 ms for its
    queue); what arrives is in step order, once, and on an idle loopback nearly all of it."""
    pool, endpoint = net
    tel = robot_side(pool, endpoint)
    got: list[int] = []
    sub = pool.open(station_config(connect=[endpoint])).declare_subscriber(
        "vlaconf/fr3/state", lambda s: got.append(decode_state(s.payload.to_bytes()).step))
    pool.later(sub.undeclare)
    wait_for(lambda: tel.watched("state"), what="the subscription to reach the robot")
    sink = TelemetrySink(tel)
    sink.start_episode(EpisodeSpec(index=0, seed=0, task="t", instruction="i", start_pose=Q, time_limit_s=1))
    for step in range(200):
        sink.step(StepRecord(step=step, t=0.0, obs=obs_at(step), action=np.zeros(8),
                             command=Command(q=Q, gripper=0.0, source="policy"), starved=False, cycle_ms=0.5,
                             success=False))
        time.sleep(0.002)  # 500 Hz, 33 times the control rate
    tel.flush()
    seen = -1
    while len(got) != seen:  # until nothing more arrives for 0.3 s
        seen = len(got)
        time.sleep(0.3)
    assert got == sorted(set(got)), "reordered or duplicated"
    assert len(got) >= 180, f"only {len(got)} of 200 arrived: {sorted(set(range(200)) - set(got))}"
    assert tel.dropped == 0 and tel.errors == 0


def test_status_answers_late_joiners(net: tuple[Sessions, str]) -> None:
    pool, endpoint = net
    tel = robot_side(pool, endpoint)
    tel.episode = 4
    alert = tel.raise_alert(step=17, p=0.2, tau=0.5)
    st = station(pool, endpoint)  # joins after the alert went out
    (status,) = st.discover()
    assert status.robot == "fr3" and status.alert is not None and status.alert.id == alert.id
    assert status.alert.id.startswith(tel.run) and status.episode == 4
    v = st.view("fr3")
    assert v is not None and v.alert is not None and v.alert.id == alert.id


def test_a_second_runtime_with_the_same_robot_name_is_refused(net: tuple[Sessions, str]) -> None:
    pool, endpoint = net
    robot_side(pool, endpoint)
    other = pool.open(robot_config("fr3", listen=[], connect=[endpoint]))
    wait_for(lambda: len(other.info.peers_zid()) == 1, what="the second runtime to connect")
    with pytest.raises(TelemetryError, match="'fr3' is already live"):
        RobotTelemetry(other, "fr3")
    RobotTelemetry(other, "fr3-b").close()  # another name is fine


def test_a_dead_session_never_raises_into_the_loop(net: tuple[Sessions, str]) -> None:
    pool, endpoint = net
    tel = robot_side(pool, endpoint)
    sink = TelemetrySink(tel)
    sink.start_episode(EpisodeSpec(index=0, seed=0, task="t", instruction="i", start_pose=Q, time_limit_s=1))
    tel.flush()
    tel.session.close()
    for step in range(5):
        sink.step(StepRecord(step=step, t=0.0, obs=obs_at(step), action=np.zeros(8),
                             command=Command(q=Q, gripper=0.0, source="policy"), starved=False, cycle_ms=0.5,
                             success=False))
    tel.flush()
    assert tel.errors >= 1


def test_confidence_message_refuses_out_of_range_p() -> None:
    with pytest.raises(ValueError, match="less than or equal to 1"):
        ConfidenceMsg(episode=0, step=0, t=0.0, p=1.5, tau=None, source="vlaconf")
    assert struct.calcsize("<BBBBII2d7d7d2d7d2d") == STATE_V1.size


# --- a real episode ---------------------------------------------------------------------


@pytest.mark.slow
def test_assisted_sim_episode_is_published(net: tuple[Sessions, str]) -> None:
    """The real loop, sim, AssistHook, simulated operator and safety filter, with the sink."""
    from tests.runtime.assisted_episode import run_assisted_episode
    from vlaconf.runtime.telemetry import TelemetrySink

    pool, endpoint = net
    tel = robot_side(pool, endpoint)
    st = station(pool, endpoint)
    wait_for(lambda: tel.watched("episode"), what="the station's subscriptions to reach the robot")
    sinks: list[TelemetrySink] = []
    result = run_assisted_episode(lambda parts: sinks.append(
        TelemetrySink(tel, supervisor=parts.assist, confidence=parts.confidence)) or sinks)
    sink = sinks[0]
    tel.flush()
    wait_for(lambda: (v := st.view("fr3")) is not None and v.episode is not None and v.episode.kind == "end"
             and v.state is not None and v.state.step == result.steps and len(v.confidence) == 6,
             what="the episode end, the last state and the confidence trace")
    v = st.view("fr3")
    assert v is not None and v.state is not None and v.episode is not None
    assert [c.step for c in v.confidence] == list(range(40, 46))
    assert v.episode.summary["handoffs"] == 1 and v.episode.success is True
    us = np.asarray(sink.publish_us)
    print(f"telemetry per-step cost on the loop thread: p50 {np.percentile(us, 50):.1f} us, "
          f"p99 {np.percentile(us, 99):.1f} us over {us.size} steps")
    assert isinstance(tel.session, zenoh.Session)
