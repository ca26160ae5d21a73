"""The control plane on real zenoh sessions on loopback: claims, release, e-stop, resume, the leader
stream, and that malformed or unauthorised messages are dropped, counted and never move the robot."""

from __future__ import annotations

import asyncio
import json
import threading
import time
from collections.abc import Iterator
from dataclasses import dataclass

import numpy as np
import pytest
import zenoh

from vlaconf.policies.base import Observation
from vlaconf.runtime.control_plane import (
    ControlPlane,
    ControlPlaneConfig,
    ControlPlaneHook,
    EStopLatched,
    RemoteLeader,
)
from vlaconf.runtime.episode import Command, EpisodeResult, EpisodeSpec, LoopHook
from vlaconf.runtime.fleet import TlsFiles, robot_config, session_config, station_config, to_zenoh
from vlaconf.runtime.station import StationClient, StationError
from vlaconf.runtime.telemetry import RobotTelemetry
from vlaconf.runtime.telemetry_codec import LEADER_V1, ControlReply, Keys, decode_json
from vlaconf.teleop.leader import LeaderError, LeaderStaleError
from vlaconf.tests.runtime.zenoh_net import (
    Sessions,
    free_port,
    make_pki,
    non_loopback_ipv4,
    send_until,
    wait_for,
)

Q = np.array([0.0, -0.4, 0.1, -2.0, 0.0, 1.6, 0.8])
SPEC = EpisodeSpec(index=1, seed=0, task="t", instruction="i", start_pose=Q, time_limit_s=1.0)


@dataclass
class Robot:
    tel: RobotTelemetry
    control: ControlPlane
    leader: RemoteLeader


@pytest.fixture
def pool() -> Iterator[Sessions]:
    p = Sessions()
    yield p
    p.close()


def robot(pool: Sessions, cfg: dict[str, object], *, stations: tuple[str, ...] | None = ("desk-a", "desk-b"),
          stale_s: float = 0.5) -> Robot:
    session = pool.open(cfg)
    tel = RobotTelemetry(session, "fr3")
    pool.later(tel.close)
    control = ControlPlane(tel, ControlPlaneConfig(stations=stations, leader_stale_s=stale_s))
    pool.later(control.close)
    return Robot(tel, control, RemoteLeader(control))


def station(pool: Sessions, name: str, cfg: dict[str, object], timeout_s: float = 1.0) -> StationClient:
    st = StationClient(pool.open(cfg), name, reply_timeout_s=timeout_s)
    pool.later(st.close)
    return st


def served(r: Robot) -> None:
    """Wait until the robot's queryables and subscriber are known where stations connect."""
    wait_for(lambda: r.tel.watched("teleop/holder"), what="a station to subscribe")


@dataclass
class Local:
    """The robot on loopback (the default ACL) and two configured stations."""

    pool: Sessions
    r: Robot
    a: StationClient
    b: StationClient
    endpoint: str


@pytest.fixture
def local(pool: Sessions) -> Local:
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    r = robot(pool, robot_config("fr3", listen=[endpoint]))
    a = station(pool, "desk-a", station_config(connect=[endpoint]))
    b = station(pool, "desk-b", station_config(connect=[endpoint]))
    served(r)
    return Local(pool, r, a, b, endpoint)


def test_one_claim_wins_and_only_the_holder_drives(local: Local) -> None:
    r, a, b = local.r, local.a, local.b
    alert = r.tel.raise_alert(step=40, p=0.1, tau=0.5)
    got = a.claim("fr3", alert.id)
    assert got.ok and got.reason == "granted" and got.holder == "desk-a"
    lost = b.claim("fr3", alert.id)
    assert not lost.ok and lost.reason == "held by desk-a"
    assert a.claim("fr3", alert.id).reason == "already yours"  # a retry after a lost reply
    assert not r.leader.claimed  # granted, but the supervisor engages only with a live stream
    send_until(lambda: b.send_leader("fr3", Q + 0.3, 1.0), lambda: r.control.leader("desk-b") is not None,
               "desk-b's reading")
    assert not r.leader.claimed  # another station's stream does not count
    send_until(lambda: a.send_leader("fr3", Q, 0.5), lambda: r.control.leader("desk-a") is not None,
               "desk-a's reading")
    assert r.leader.claimed and not r.leader.released
    reading = r.leader.read()
    np.testing.assert_array_equal(reading.q, Q)  # desk-b's stream is never what the robot follows
    assert reading.gripper == 0.5
    assert not b.release("fr3").ok  # not the holder
    assert a.release("fr3").ok and r.leader.released
    r.leader.notify("engaging", 41)
    r.leader.notify("autonomous", 60)  # the supervisor handed back: control returns
    assert r.control.arbiter.holder is None and not r.leader.claimed
    with pytest.raises(LeaderError, match="no station holds"):
        r.leader.read()
    wait_for(lambda: (v := b.view("fr3")) is not None and v.holder is not None and v.holder.holder is None,
             what="the holder going back to nobody")
    counts = r.control.counts()
    assert counts["claim.accepted"] == 2 and counts["claim.denied"] == 1
    assert counts["release.denied"] == 1 and counts["release.accepted"] == 1


def test_a_stale_or_closed_claim_is_refused(local: Local) -> None:
    r, a = local.r, local.a
    old = r.tel.raise_alert(step=10, p=0.1, tau=0.5)
    r.tel.clear_alert("timeout")
    reply = a.claim("fr3", old.id)
    assert not reply.ok and "is not open" in reply.reason
    assert r.control.arbiter.holder is None


def test_unconfigured_stations_are_dropped_and_counted(local: Local) -> None:
    r = local.r
    intruder = station(local.pool, "lab-guest", station_config(connect=[local.endpoint]))
    alert = r.tel.raise_alert(step=3, p=0.0, tau=0.5)
    with pytest.raises(StationError, match="'lab-guest' is not configured"):
        intruder.claim("fr3", alert.id)
    with pytest.raises(StationError, match="not configured"):
        intruder.estop("fr3")
    send_until(lambda: intruder.send_leader("fr3", Q, 0.0),
               lambda: r.control.counts().get("leader.unauthorised", 0) >= 3, "the intruder's readings")
    assert r.control.leader("lab-guest") is None
    assert r.control.arbiter.holder is None and r.control.arbiter.estopped_by is None
    assert r.control.counts()["unauthorised"] == 2
    with pytest.raises(LeaderError):
        r.leader.read()


@pytest.mark.parametrize(("key", "payload", "why"), [
    ("vlaconf/fr3/teleop/desk-a/claim", b"\xff\xfe", "is not JSON"),
    ("vlaconf/fr3/teleop/desk-a/claim", json.dumps({"v": 9}).encode(), "ControlRequest.v"),
    ("vlaconf/fr3/teleop/desk-a/estop", json.dumps({"v": 1, "force": True}).encode(), "unknown key"),
    ("vlaconf/fr3/teleop/desk-a/resume", b"{" + b" " * 10000 + b"}", "exceeds"),
])
def test_malformed_requests_are_refused_and_counted(local: Local,
                                                    key: str, payload: bytes, why: str) -> None:
    r, a = local.r, local.a
    r.tel.raise_alert(step=3, p=0.0, tau=0.5)
    replies = list(a.session.get(key, payload=payload, timeout=1.0))
    assert len(replies) == 1 and replies[0].err is not None
    assert why in replies[0].err.payload.to_bytes().decode()
    assert r.control.counts() == {"malformed": 1}
    assert r.control.arbiter.holder is None and r.control.arbiter.estopped_by is None


def test_malformed_leader_readings_never_reach_the_supervisor(local: Local) -> None:
    r, a = local.r, local.a
    alert = r.tel.raise_alert(step=3, p=0.0, tau=0.5)
    assert a.claim("fr3", alert.id).ok
    key = Keys("fr3").teleop("desk-a", "leader")
    bad = [b"", b"\x01" * 79, LEADER_V1.pack(1, 0, 1, 0, 0.0, *Q[:6], float("inf"), 0.0),
           LEADER_V1.pack(1, 0, 1, 1, 0.0, *Q, -0.5), LEADER_V1.pack(2, 0, 1, 2, 0.0, *Q, 0.5)]
    for i, payload in enumerate(bad):
        send_until(lambda p=payload: a.session.put(key, p),  # type: ignore[misc]
                   lambda i=i: r.control.counts().get("leader.malformed", 0) > i, f"bad reading {i}")
    with pytest.raises(LeaderError, match="has sent no leader reading"):
        r.leader.read()
    send_until(lambda: a.send_leader("fr3", Q, 0.2), lambda: r.control.leader("desk-a") is not None,
               "the good reading")
    assert r.leader.read().gripper == 0.2


def test_a_stale_leader_is_refused(pool: Sessions) -> None:
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    r = robot(pool, robot_config("fr3", listen=[endpoint]), stale_s=0.1)
    a = station(pool, "desk-a", station_config(connect=[endpoint]))
    served(r)
    assert a.claim("fr3").ok  # control taken unasked
    send_until(lambda: a.send_leader("fr3", Q, 0.0), lambda: r.control.leader("desk-a") is not None,
               "the reading")
    r.leader.read()
    wait_for(lambda: _stale(r), timeout_s=2.0, what="the reading to go stale")


def _stale(r: Robot) -> bool:
    try:
        r.leader.read()
    except LeaderStaleError:
        return True
    return False


def test_estop_holds_every_command_until_resumed(local: Local) -> None:
    r, a, b = local.r, local.a, local.b
    requested: list[str] = []
    hook = ControlPlaneHook(r.control, request_estop=lambda: requested.append("estop"))
    obs = Observation(q=Q, dq=np.zeros(7), gripper_width=0.0, gripper_command=0.0, instruction="i", step=0,
                      timestamp=0.0)
    teleop = Command(q=Q + 0.01, gripper=1.0, source="teleop")
    assert hook.on_step(obs, teleop) is teleop
    reply = b.estop("fr3", note="hand in the workspace")
    assert reply.ok and r.control.arbiter.estopped_by == "desk-b"
    for _ in range(3):
        assert hook.on_step(obs, teleop).q is None  # a hold, whatever the source
    assert requested == ["estop"]  # the assist hook told once
    assert not a.claim("fr3").ok  # no claim while stopped
    with pytest.raises(EStopLatched, match="desk-b is latched"):
        hook.on_episode_start(SPEC)
    assert a.resume("fr3").ok
    asyncio.run(asyncio.wait_for(r.control.wait_resumed(), 1.0))
    assert not a.resume("fr3").ok  # nothing to resume
    assert hook.on_step(obs, teleop) is teleop
    hook.on_episode_start(SPEC)
    result = EpisodeResult(spec=SPEC, success=None, first_success_step=None, steps=0, sim_duration_s=0,
                           wall_duration_s=0, reason="time_limit")
    hook.on_episode_end(result)
    notes = result.notes["control_plane"]
    assert isinstance(notes, dict) and notes["counts"]["estop.accepted"] == 1


def test_claims_are_refused_without_a_handoff(pool: Sessions) -> None:
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    session = pool.open(robot_config("fr3", listen=[endpoint]))
    tel = RobotTelemetry(session, "fr3")
    pool.later(tel.close)
    control = ControlPlane(tel)  # no RemoteLeader: nothing would follow a claim
    pool.later(control.close)
    a = station(pool, "desk-a", station_config(connect=[endpoint]))
    served_tel(tel)
    reply = a.claim("fr3")
    assert not reply.ok and "no teleop handoff" in reply.reason
    assert a.estop("fr3").ok  # an e-stop always works


def served_tel(tel: RobotTelemetry) -> None:
    wait_for(lambda: tel.watched("teleop/holder"), what="a station to subscribe")


# --- transport: loopback only by default, TLS with named certificates ------------------


def test_control_is_loopback_only_by_default(pool: Sessions) -> None:
    """A station reaching the robot over another interface can watch but not control."""
    addr = non_loopback_ipv4()
    if addr is None:
        pytest.skip("this host has no non-loopback IPv4 address")
    port = free_port()
    r = robot(pool, robot_config("fr3", listen=[f"tcp/0.0.0.0:{port}"]))
    remote = station(pool, "desk-a", station_config(connect=[f"tcp/{addr}:{port}"]), timeout_s=0.5)
    near = station(pool, "desk-b", station_config(connect=[f"tcp/127.0.0.1:{port}"]), timeout_s=0.5)
    wait_for(lambda: r.tel.watched("teleop/holder"), what="subscriptions")
    (status,) = remote.discover(0.5)  # watching is allowed
    assert status.robot == "fr3"
    alert = r.tel.raise_alert(step=1, p=0.0, tau=0.5)
    with pytest.raises(StationError, match="no answer"):
        remote.claim("fr3", alert.id)
    with pytest.raises(StationError, match="no answer"):
        remote.estop("fr3")
    assert near.claim("fr3", alert.id).ok  # the same verbs over lo
    for _ in range(5):
        remote.send_leader("fr3", Q, 0.0)
    send_until(lambda: near.send_leader("fr3", Q, 0.0), lambda: r.control.leader("desk-b") is not None,
               "the local reading")
    assert r.control.leader("desk-a") is None and r.control.arbiter.estopped_by is None
    assert set(r.control.counts()) == {"claim.accepted", "leader.received"}  # zenoh dropped the rest


@pytest.fixture(scope="module")
def pki(tmp_path_factory: pytest.TempPathFactory) -> dict[str, TlsFiles]:
    root = tmp_path_factory.mktemp("pki")
    files = make_pki(root, ["fr3", "desk-a", "rogue"])
    files["other-ca"] = make_pki(root / "other", ["desk-a"], ca="someone-else")["desk-a"]
    return files


def test_tls_admits_only_named_certificates(pool: Sessions, pki: dict[str, TlsFiles]) -> None:
    """Mutual TLS, control only from the certificate named desk-a (not over lo either)."""
    port = free_port()
    cfg = robot_config("fr3", listen=[f"tls/localhost:{port}"], tls=pki["fr3"], control_interfaces=None,
                       control_cert_names=["desk-a"])
    r = robot(pool, cfg, stations=None)
    ep = [f"tls/localhost:{port}"]
    good = station(pool, "desk-a", station_config(connect=ep, tls=pki["desk-a"]), timeout_s=0.5)
    rogue = station(pool, "rogue", station_config(connect=ep, tls=pki["rogue"]), timeout_s=0.5)
    wait_for(lambda: r.tel.watched("teleop/holder"), what="subscriptions")
    alert = r.tel.raise_alert(step=1, p=0.0, tau=0.5)
    with pytest.raises(StationError, match="no answer"):  # the CA's certificate, but not named
        rogue.claim("fr3", alert.id)
    assert good.claim("fr3", alert.id).ok
    # A certificate from another CA, and no TLS at all: no session at all.
    for proto, tls in (("tls", pki["other-ca"]), ("tcp", None)):
        bad = session_config(mode="client", connect=[f"{proto}/localhost:{port}"], tls=tls)
        bad["connect"]["timeout_ms"] = 500
        with pytest.raises(zenoh.ZError, match="Unable to connect"):
            zenoh.open(to_zenoh(bad))
    assert r.control.counts() == {"claim.accepted": 1}


def test_reply_schema_is_what_stations_decode(local: Local) -> None:
    (reply,) = list(local.a.session.get(Keys("fr3").teleop("desk-a", "release"), payload=b"", timeout=1.0))
    assert reply.ok is not None
    decoded = decode_json(ControlReply, reply.ok.payload.to_bytes())
    assert decoded.verb == "release" and not decoded.ok and decoded.reason.startswith("not the holder")


# --- a real assisted episode, the operator on another zenoh session -------------------


class RemoteOperator:
    """A station thread standing in for a person at a leader arm, seeing the robot only through
    telemetry: on an alert it claims; its leader follows the follower's measured pose until the
    supervisor engages, then holds still; it streams at 200 Hz until control comes back."""

    def __init__(self, st: StationClient):
        self.st = st
        self.replies: list[ControlReply] = []
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def _run(self) -> None:
        claimed, held = False, None
        while not self._stop.wait(0.005):
            v = self.st.view("fr3")
            if v is None or v.state is None:
                continue
            sup = None if v.supervisor is None else v.supervisor.state
            if not claimed and v.alert is not None:
                reply = self.st.claim("fr3", v.alert.id)
                self.replies.append(reply)
                claimed = reply.ok
            if not claimed:
                continue
            if held is None and sup in ("engaging", "teleop"):
                held = v.state.q.copy()
            self.st.send_leader("fr3", v.state.q if held is None else held, float(v.state.gripper_command))
            if held is not None and sup == "autonomous":
                claimed, held = False, None  # handed back

    def close(self) -> None:
        self._stop.set()
        self._thread.join(timeout=2)


class WallPace:
    """Test sink: sleeps a little each step, so the lockstep sim does not run hundreds of steps
    ahead of a thread that acts on the wall clock (as a person at a station does)."""

    def __init__(self, seconds: float):
        self.seconds = seconds

    def start_episode(self, spec: EpisodeSpec) -> None:
        return None

    def step(self, record: object) -> None:
        time.sleep(self.seconds)

    def end_episode(self, result: EpisodeResult) -> None:
        return None


@pytest.mark.slow
def test_assisted_sim_episode_with_a_remote_operator(pool: Sessions) -> None:
    from vlaconf.drivers.description import load_robot
    from vlaconf.runtime.assist import AssistHook
    from vlaconf.runtime.config import LoopConfig
    from vlaconf.runtime.loop import ControlLoop
    from vlaconf.runtime.sim_stack import build_policy, build_sim_stack
    from vlaconf.runtime.sources import ScheduledConfidence
    from vlaconf.runtime.telemetry import TappedConfidence, TelemetrySink
    from vlaconf.sim.task_config import load_task
    from vlaconf.supervisor.config import load_supervisor_config
    from vlaconf.supervisor.safety import SafetyFilter, SafetyFilterHook

    endpoint = f"tcp/127.0.0.1:{free_port()}"
    r = robot(pool, robot_config("fr3", listen=[endpoint]), stations=("desk-a",))
    operator = RemoteOperator(station(pool, "desk-a", station_config(connect=[endpoint])))
    pool.later(operator.close)
    served(r)
    desc, task, loop_cfg = load_robot("fr3"), load_task("cup_on_table"), LoopConfig()
    stack = build_sim_stack(desc, task, loop_cfg, realtime=False)
    base = load_supervisor_config()
    # The alert waits for the operator (no timeout, no session budget): the claim's timing is the
    # wall clock's, the sim's is not.
    cfg = base.model_copy(update={"handoff": base.handoff.model_copy(update={"alert_timeout_s": 1e3}),
                                  "trigger": base.trigger.model_copy(update={"session_help_budget": 1.0})})
    safety = SafetyFilter(desc, cfg.safety, period_s=loop_cfg.period)
    conf = TappedConfidence(ScheduledConfidence.parse("40-45"))
    assist = AssistHook(cfg, desc.limits, r.leader, conf, period_s=loop_cfg.period, safety=safety)
    estop = ControlPlaneHook(r.control, assist.request_estop)
    hooks: list[LoopHook] = [assist, estop, SafetyFilterHook(safety)]
    sink = TelemetrySink(r.tel, supervisor=assist, confidence=conf)
    loop = ControlLoop(arm=stack.arm, gripper=stack.gripper, cameras=stack.cameras,
                       policy=build_policy("scripted", stack, desc), clock=stack.clock, env=stack.env,
                       config=loop_cfg, hooks=hooks, sinks=[sink, WallPace(0.003)])
    spec = EpisodeSpec(index=0, seed=0, task=task.name, instruction=task.instruction_for(0),
                       start_pose=desc.home, time_limit_s=task.time_limit_s)
    try:
        result = asyncio.run(loop.run_episode(spec))
    finally:
        loop.close()
        stack.close()
    notes = result.notes["assist"]
    assert isinstance(notes, dict)
    path = [(e[1], e[3]) for e in notes["events"]]
    assert path[:5] == [("autonomous", "alert"), ("alert", "engaging"), ("engaging", "teleop"),
                        ("teleop", "returning"), ("returning", "autonomous")], notes["events"]
    assert notes["teleop_steps"] == cfg.handoff.teleop_chunks * cfg.handoff.chunk_steps
    assert [rep.ok for rep in operator.replies] == [True]
    assert r.control.arbiter.holder is None  # control came back
    counts = r.control.counts()
    # Lockstep runs many times faster than the wall clock: a few readings, each fresh (< 0.5 s)
    # for many steps. On the wall clock every step reads a new one.
    assert counts["claim.accepted"] == 1 and counts["leader.received"] >= 1
    assert "malformed" not in counts and "unauthorised" not in counts
