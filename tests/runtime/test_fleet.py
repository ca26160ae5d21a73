"""Fleets through a zenoh router (a Python session in router mode) on loopback: several robots and
stations, claims raced by threads, and the router's certificate-based access control."""

from __future__ import annotations

import threading
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest

from vlaconf.runtime.control_plane import ControlPlane, RemoteLeader
from vlaconf.runtime.fleet import (
    FleetSpec,
    StationSpec,
    TlsFiles,
    open_router,
    robot_config,
    router_config,
    station_config,
)
from vlaconf.runtime.station import StationClient, StationError
from vlaconf.runtime.telemetry import RobotTelemetry, TelemetryError
from vlaconf.runtime.telemetry_codec import AlertMsg, ControlReply, Keys
from vlaconf.tests.runtime.zenoh_net import Sessions, free_port, make_pki, send_until, wait_for

ROBOTS = ("fr3-left", "fr3-right")
STATIONS = ("desk-1", "desk-2", "desk-3", "desk-4")


@dataclass
class Robot:
    tel: RobotTelemetry
    control: ControlPlane
    leader: RemoteLeader


def join_robot(pool: Sessions, name: str, cfg: dict[str, object]) -> Robot:
    session = pool.open(cfg)
    tel = RobotTelemetry(session, name)
    pool.later(tel.close)
    control = ControlPlane(tel)
    pool.later(control.close)
    return Robot(tel, control, RemoteLeader(control))


def join_station(pool: Sessions, name: str, cfg: dict[str, object], **kw: object) -> StationClient:
    st = StationClient(pool.open(cfg), name, **kw)  # type: ignore[arg-type]
    pool.later(st.close)
    return st


@dataclass
class Fleet:
    pool: Sessions
    endpoint: str
    robots: dict[str, Robot]
    stations: dict[str, StationClient]
    alerts: dict[str, list[AlertMsg]]


@pytest.fixture(scope="module")
def fleet() -> Iterator[Fleet]:
    pool = Sessions()
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    router = open_router(router_config(listen=[endpoint]))
    alerts: dict[str, list[AlertMsg]] = {s: [] for s in STATIONS}
    robots = {r: join_robot(pool, r, robot_config(r, listen=[], connect=[endpoint])) for r in ROBOTS}
    stations = {s: join_station(pool, s, station_config(connect=[endpoint]), on_alert=alerts[s].append)
                for s in STATIONS}
    for r in robots.values():
        wait_for(lambda r=r: r.tel.watched("alert"), what="stations' subscriptions through the router")
    yield Fleet(pool, endpoint, robots, stations, alerts)
    pool.close()
    router.close()


def race(stations: dict[str, StationClient],
         claims: list[tuple[str, str]]) -> dict[tuple[str, str], ControlReply]:
    """Every station sends every claim (robot, alert id) at once, from its own thread."""
    barrier = threading.Barrier(len(stations))
    out: dict[tuple[str, str], ControlReply] = {}
    lock = threading.Lock()

    def go(name: str) -> None:
        barrier.wait()
        for robot, alert in claims:
            reply = stations[name].claim(robot, alert)
            with lock:
                out[(name, robot)] = reply

    threads = [threading.Thread(target=go, args=(n,)) for n in stations]
    for t in threads:
        t.start()
    for t in threads:
        t.join(timeout=10)
    return out


def test_every_alert_is_claimed_by_exactly_one_station(fleet: Fleet) -> None:
    winners: dict[str, set[str]] = {r: set() for r in ROBOTS}
    for round_ in range(8):
        opened = {r: fleet.robots[r].tel.raise_alert(step=10 * round_, p=0.1, tau=0.5) for r in ROBOTS}
        # Half the stations try left then right, half right then left.
        order = [(r, opened[r].id) for r in ROBOTS]
        replies = race(fleet.stations, order if round_ % 2 else order[::-1])
        assert len(replies) == len(STATIONS) * len(ROBOTS)
        for r in ROBOTS:
            granted = [s for (s, robot), rep in replies.items() if robot == r and rep.ok]
            assert len(granted) == 1, (round_, r, replies)
            winner = granted[0]
            winners[r].add(winner)
            assert fleet.robots[r].control.arbiter.holder == winner
            for (s, robot), rep in replies.items():
                if robot == r and s != winner:
                    assert rep.reason == f"held by {winner}" and rep.holder == winner
            # The supervisor engages, teleops and hands back: the next alert is open to all.
            fleet.robots[r].leader.notify("engaging", 10 * round_ + 1)
            fleet.robots[r].leader.notify("autonomous", 10 * round_ + 9)
            assert fleet.robots[r].control.arbiter.holder is None
    for s in STATIONS:  # every station heard every alert, from both robots
        wait_for(lambda s=s: len(fleet.alerts[s]) == 16, what=f"{s}'s alerts")
        assert {a.robot for a in fleet.alerts[s]} == set(ROBOTS)
    counts = fleet.robots[ROBOTS[0]].control.counts()
    assert counts["claim.accepted"] == 8 and counts["claim.denied"] == 8 * (len(STATIONS) - 1)


def test_stations_discover_and_watch_every_robot(fleet: Fleet) -> None:
    st = fleet.stations["desk-1"]
    assert {s.robot for s in st.discover()} == set(ROBOTS)
    assert fleet.stations["desk-2"].claim(ROBOTS[1]).ok
    r = fleet.robots[ROBOTS[1]]
    send_until(lambda: fleet.stations["desk-2"].send_leader(ROBOTS[1], np.zeros(7), 0.0),
               lambda: r.control.leader("desk-2") is not None, "the leader through the router")
    assert r.leader.read().gripper == 0.0
    wait_for(lambda: (v := st.view(ROBOTS[1])) is not None and v.holder is not None
             and v.holder.holder == "desk-2", what="the holder seen by another station")
    r.leader.notify("engaging", 1)
    r.leader.notify("autonomous", 2)


def test_a_robot_name_is_served_once_in_the_fleet(fleet: Fleet) -> None:
    session = fleet.pool.open(robot_config(ROBOTS[0], listen=[], connect=[fleet.endpoint]))
    with pytest.raises(TelemetryError, match="already live"):
        RobotTelemetry(session, ROBOTS[0])


# --- a fleet with TLS and the router's ACL ----------------------------------------------


def test_fleet_spec_is_checked() -> None:
    with pytest.raises(ValueError, match="give tls with mtls"):
        router_config(listen=["tcp/127.0.0.1:7447"], fleet=FleetSpec(robots=("r1",), stations=()))
    spec = FleetSpec(robots=("r1",), stations=(StationSpec(name="desk", robots=("r9",)),))
    with pytest.raises(ValueError, match=r"robots \['r9'\] are not in the fleet"):
        here = Path(__file__)
        router_config(listen=[], tls=TlsFiles(ca=here, cert=here, key=here), fleet=spec)
    with pytest.raises(ValueError, match="pattern"):
        StationSpec(name="desk/*")


@dataclass
class TlsFleet:
    robots: dict[str, Robot]
    stations: dict[str, StationClient]


@pytest.fixture(scope="module")
def tls_fleet(tmp_path_factory: pytest.TempPathFactory) -> Iterator[TlsFleet]:
    """Router with mutual TLS and the fleet ACL; robots r1, r2; desk-a may control r1 only."""
    pki = make_pki(tmp_path_factory.mktemp("fleet-pki"), ["router", "r1", "r2", "desk-a", "desk-b"])
    port = free_port()
    ep = [f"tls/localhost:{port}"]
    spec = FleetSpec(robots=("r1", "r2"), stations=(StationSpec(name="desk-a", robots=("r1",)),
                                                    StationSpec(name="desk-b")))
    router = open_router(router_config(listen=ep, tls=pki["router"], fleet=spec))
    pool = Sessions()
    robots = {r: join_robot(pool, r, robot_config(r, listen=[], connect=ep, tls=pki[r],
                                                  control_interfaces=None, control_cert_names=["router"]))
              for r in ("r1", "r2")}
    stations = {s: join_station(pool, s, station_config(connect=ep, tls=pki[s]), reply_timeout_s=0.5)
                for s in ("desk-a", "desk-b")}
    for r in robots.values():
        wait_for(lambda r=r: r.tel.watched("alert"), what="subscriptions through the router")
    yield TlsFleet(robots, stations)
    pool.close()
    router.close()


def test_router_acl_binds_each_station_to_its_own_keys(tls_fleet: TlsFleet) -> None:
    robots, stations = tls_fleet.robots, tls_fleet.stations
    a, b = stations["desk-a"], stations["desk-b"]
    assert {s.robot for s in a.discover(0.5)} == {"r1", "r2"}  # everyone may watch
    alert = robots["r1"].tel.raise_alert(step=5, p=0.0, tau=0.5)
    with pytest.raises(StationError, match="no answer"):  # desk-a may not control r2
        a.claim("r2")
    # desk-a speaking for desk-b: the router drops it, whatever the key says.
    forged = list(a.session.get(Keys("r2").teleop("desk-b", "claim"), payload=b"{}", timeout=0.5))
    assert all(r.ok is None for r in forged) and robots["r2"].control.arbiter.holder is None
    a.session.put(Keys("r1").teleop("desk-b", "leader"), b"\x01" * 80)
    assert a.claim("r1", alert.id).ok
    assert b.claim("r2").ok  # desk-b may control every robot
    send_until(lambda: b.send_leader("r2", np.zeros(7), 1.0),
               lambda: robots["r2"].control.leader("desk-b") is not None, "desk-b's reading")
    assert robots["r1"].control.counts() == {"claim.accepted": 1}  # the forged reading never arrived
    assert set(robots["r2"].control.counts()) == {"claim.accepted", "leader.received"}
    for r in robots.values():
        r.leader.notify("engaging", 6)
        r.leader.notify("autonomous", 7)


def test_router_acl_keeps_impostors_from_arbitrating(tls_fleet: TlsFleet) -> None:
    """A station's session serving r1's claim keys is dropped at the router: only r1 answers."""
    robots, stations = tls_fleet.robots, tls_fleet.stations
    asked: list[str] = []
    fake = stations["desk-b"].session.declare_queryable(
        Keys("r1").any_station("claim"), lambda q: (asked.append(str(q.key_expr)), q.reply(q.key_expr, b"{}")))
    try:
        for _ in range(3):
            reply = stations["desk-a"].claim("r1")
            assert reply.ok
            robots["r1"].leader.notify("engaging", 1)
            robots["r1"].leader.notify("autonomous", 2)
        assert asked == []
    finally:
        fake.undeclare()


def test_without_the_router_acl_a_station_can_speak_for_another(fleet: Fleet) -> None:
    """Why fleets need the ACL: on a bare router the key's station name is only a claim."""
    robot = fleet.robots[ROBOTS[0]]
    forger = fleet.stations["desk-3"]
    replies = list(forger.session.get(Keys(ROBOTS[0]).teleop("desk-4", "claim"), payload=b"{}", timeout=1.0))
    assert any(r.ok is not None for r in replies) and robot.control.arbiter.holder == "desk-4"
    robot.leader.notify("engaging", 1)
    robot.leader.notify("autonomous", 2)
