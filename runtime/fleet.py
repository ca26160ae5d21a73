"""Fleets over zenoh: session configs (loopback, TLS, routers), access control, and the claim arbiter.

Topologies (docs/telemetry.md):
- one robot, local station: the robot's session is a peer listening on loopback only;
  stations connect to it as clients. Control keys are accepted over `lo` only (ACL).
- remote stations: the robot listens on `tls/...` with mutual TLS; the ACL accepts
  control keys only from certificates whose common name is a configured station.
- a fleet: robots and stations are clients of one router (`open_router`, a Python
  zenoh session in router mode, or `zenohd` with the same JSON config). The router's
  ACL binds each station's certificate to its own `teleop/<station>/...` keys and each
  robot's certificate to its own `vlaconf/<robot>/...` publications and queryables, so
  a station cannot speak for another and only the real robot can arbitrate its claims.

Every config is a plain JSON-able dict (write it to a file for `zenohd -c`), turned
into a `zenoh.Config` by `to_zenoh`. Scouting is off: peers are named, never found.
"""

from __future__ import annotations

import json
import threading
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Annotated, Any, Literal

import zenoh
from pydantic import Field

from vlaconf.configs.loader import StrictModel
from vlaconf.runtime.telemetry_codec import PREFIX, AlertMsg, check_name

Mode = Literal["peer", "client", "router"]
Name = Annotated[str, Field(pattern=r"^[A-Za-z0-9][A-Za-z0-9_.-]{0,63}$")]
# Every message kind zenoh 1.x access control filters.
ALL_MESSAGES = ["put", "delete", "declare_subscriber", "query", "reply", "declare_queryable",
                "liveliness_token", "liveliness_query", "declare_liveliness_subscriber"]
_OBSERVE = ["declare_subscriber", "declare_liveliness_subscriber", "liveliness_query"]


class TlsFiles(StrictModel):
    """PEM files of one node. ca: the fleet's CA; cert/key: this node's (its CN = its name).
    mtls: demand a certificate from whoever connects (needed for per-station ACLs)."""

    ca: Path
    cert: Path
    key: Path
    mtls: bool = True


def session_config(*, mode: Mode, listen: Sequence[str] = (), connect: Sequence[str] = (),
                   tls: TlsFiles | None = None, acl: dict[str, Any] | None = None) -> dict[str, Any]:
    """A zenoh config as a dict. Endpoints like `tcp/127.0.0.1:7447` or `tls/robot.lab:7447`."""
    cfg: dict[str, Any] = {
        "mode": mode,
        "listen": {"endpoints": list(listen)},
        "connect": {"endpoints": list(connect)},
        # Named endpoints only: multicast scouting would join whatever else is on the LAN, and
        # gossip would let stations open links to each other, around the robot's ACL.
        "scouting": {"multicast": {"enabled": False}, "gossip": {"enabled": False}},
    }
    if tls is not None:
        for f in (tls.ca, tls.cert, tls.key):
            if not Path(f).is_file():
                raise FileNotFoundError(f"TLS file {f} does not exist")
        cfg["transport"] = {"link": {"tls": {
            "root_ca_certificate": str(tls.ca),
            "listen_certificate": str(tls.cert), "listen_private_key": str(tls.key),
            "connect_certificate": str(tls.cert), "connect_private_key": str(tls.key),
            "enable_mtls": tls.mtls, "verify_name_on_connect": True}}}
    if acl is not None:
        cfg["access_control"] = acl
    return cfg


def to_zenoh(cfg: dict[str, Any]) -> zenoh.Config:
    return zenoh.Config.from_json5(json.dumps(cfg))


def _rule(rid: str, messages: list[str], flow: str, keys: list[str]) -> dict[str, Any]:
    return {"id": rid, "messages": messages, "flows": [flow], "permission": "allow", "key_exprs": keys}


def robot_acl(robot: str, *, control_interfaces: Sequence[str] | None = ("lo",),
              control_cert_names: Sequence[str] = ()) -> dict[str, Any]:
    """The robot session's ACL: default deny; anyone may watch; control keys only from
    `control_interfaces` (default loopback) or TLS peers named in `control_cert_names`.

    Give `control_interfaces=None` with cert names to accept control only over TLS, even
    from this host. In a fleet the robot's control peer is the router (its cert's CN).
    """
    check_name("robot", robot)
    own = f"{PREFIX}/{robot}/**"
    rules = [
        _rule("robot-out", ALL_MESSAGES, "egress", [own]),
        _rule("observe-in", _OBSERVE, "ingress", [f"{PREFIX}/**"]),
        _rule("status-in", ["query"], "ingress", [f"{PREFIX}/*/status"]),
        # Another runtime's token (the robot-name uniqueness check) and its answer.
        _rule("alive-in", ["liveliness_token", "reply"], "ingress", [f"{PREFIX}/*/alive"]),
        _rule("control-in", ["query", "put"], "ingress", [f"{PREFIX}/{robot}/teleop/*/*"]),
    ]
    subjects: list[dict[str, Any]] = [{"id": "anyone"}]
    controllers: list[str] = []
    if control_interfaces:
        subjects.append({"id": "control-interfaces", "interfaces": list(control_interfaces)})
        controllers.append("control-interfaces")
    if control_cert_names:
        subjects.append({"id": "control-certs", "cert_common_names": list(control_cert_names)})
        controllers.append("control-certs")
    policies = [{"rules": ["robot-out", "observe-in", "status-in", "alive-in"], "subjects": ["anyone"]}]
    if controllers:
        policies.append({"rules": ["control-in"], "subjects": controllers})
    return {"enabled": True, "default_permission": "deny", "rules": rules, "subjects": subjects,
            "policies": policies}


def robot_config(robot: str, *, listen: Sequence[str] = ("tcp/127.0.0.1:7448",), connect: Sequence[str] = (),
                 tls: TlsFiles | None = None, control_interfaces: Sequence[str] | None = ("lo",),
                 control_cert_names: Sequence[str] = ()) -> dict[str, Any]:
    """The robot runtime's session, with `robot_acl`: a peer listening on loopback by default
    (port 7448: the HIL server has 7447); with `connect` and no `listen`, a client of the
    fleet's router (zenoh routes queries between a router's clients, not between its peers)."""
    mode: Mode = "client" if connect and not listen else "peer"
    return session_config(mode=mode, listen=listen, connect=connect, tls=tls,
                          acl=robot_acl(robot, control_interfaces=control_interfaces,
                                        control_cert_names=control_cert_names))


def station_config(*, connect: Sequence[str], tls: TlsFiles | None = None) -> dict[str, Any]:
    """A station's session: a client of the robot (or of the fleet's router), never a peer of
    other stations."""
    return session_config(mode="client", connect=connect, tls=tls)


class StationSpec(StrictModel):
    """A teleop station of the fleet: its name (= its certificate's CN) and the robots it
    may control (None: all of the fleet's)."""

    name: Name
    robots: tuple[Name, ...] | None = None


class FleetSpec(StrictModel):
    """Who is in the fleet: robot names (= their certificates' CNs) and stations."""

    robots: tuple[Name, ...]
    stations: tuple[StationSpec, ...]


def router_acl(fleet: FleetSpec) -> dict[str, Any]:
    """The router's ACL, by certificate common name: default deny; robots publish and serve
    only their own keys; stations watch everything and control only as themselves."""
    rules = [_rule("route-out", ALL_MESSAGES, "egress", [f"{PREFIX}/**"]),
             _rule("observe-in", _OBSERVE, "ingress", [f"{PREFIX}/**"]),
             _rule("status-in", ["query"], "ingress", [f"{PREFIX}/*/status"])]
    subjects = [{"id": "members", "cert_common_names": [*fleet.robots, *(s.name for s in fleet.stations)]}]
    policies = [{"rules": ["route-out"], "subjects": ["anyone"]},
                {"rules": ["observe-in", "status-in"], "subjects": ["members"]}]
    subjects.append({"id": "anyone"})
    own = ["put", "delete", "declare_queryable", "reply", "liveliness_token"]
    for r in fleet.robots:
        rules.append(_rule(f"robot-{r}", own, "ingress", [f"{PREFIX}/{r}/**"]))
        subjects.append({"id": f"robot-{r}", "cert_common_names": [r]})
        policies.append({"rules": [f"robot-{r}"], "subjects": [f"robot-{r}"]})
    for s in fleet.stations:
        robots = s.robots if s.robots is not None else fleet.robots
        unknown = set(robots) - set(fleet.robots)
        if unknown:
            raise ValueError(f"station {s.name}: robots {sorted(unknown)} are not in the fleet")
        rules.append(_rule(f"station-{s.name}-control", ["query"], "ingress",
                           [f"{PREFIX}/{r}/teleop/{s.name}/*" for r in robots]))
        rules.append(_rule(f"station-{s.name}-leader", ["put"], "ingress",
                           [f"{PREFIX}/{r}/teleop/{s.name}/leader" for r in robots]))
        subjects.append({"id": f"station-{s.name}", "cert_common_names": [s.name]})
        policies.append({"rules": [f"station-{s.name}-control", f"station-{s.name}-leader"],
                         "subjects": [f"station-{s.name}"]})
    return {"enabled": True, "default_permission": "deny", "rules": rules, "subjects": subjects,
            "policies": policies}


def router_config(*, listen: Sequence[str], tls: TlsFiles | None = None,
                  fleet: FleetSpec | None = None) -> dict[str, Any]:
    """A router for the fleet. With `fleet` (which needs `tls` with mTLS) the ACL is on."""
    if fleet is not None and (tls is None or not tls.mtls):
        raise ValueError("a fleet ACL identifies members by certificate: give tls with mtls")
    return session_config(mode="router", listen=listen, tls=tls,
                          acl=None if fleet is None else router_acl(fleet))


def open_router(cfg: dict[str, Any]) -> zenoh.Session:
    """A zenoh router in this process (the wheel has no `zenohd`; the config is the same)."""
    if cfg.get("mode") != "router":
        raise ValueError(f"open_router needs mode 'router', got {cfg.get('mode')!r}")
    return zenoh.open(to_zenoh(cfg))


# --- claims ---------------------------------------------------------------------------


@dataclass(frozen=True)
class Decision:
    ok: bool
    reason: str
    holder: str | None
    alert: str | None


class ClaimArbiter:
    """The robot's one authority over who controls it, safe to call from zenoh's threads.

    An alert is claimed by exactly one station because every claim for this robot is
    decided here, in one process, under one lock: the first claim for the open alert
    while nobody holds the robot wins, and every later one sees the holder. The station
    learns the outcome only from the robot's reply, never by guessing among stations.
    Claims are idempotent for the holder (a retried claim whose reply was lost is granted
    again). The holder keeps control until the supervisor is back in AUTONOMOUS or in
    SAFE_STOP (`end_control`); `release` only asks for the hand-back.
    """

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._alert: AlertMsg | None = None
        self._holder: str | None = None
        self._holder_alert: str | None = None
        self._released = False
        self._estopped_by: str | None = None
        self.state: str | None = None  # the supervisor's state, as last notified

    # --- what the robot side reads ----------------------------------------------------

    @property
    def holder(self) -> str | None:
        with self._lock:
            return self._holder

    @property
    def released(self) -> bool:
        with self._lock:
            return self._released

    @property
    def estopped_by(self) -> str | None:
        with self._lock:
            return self._estopped_by

    @property
    def holder_alert(self) -> str | None:
        """The alert the holder claimed (None: control taken unasked)."""
        with self._lock:
            return self._holder_alert

    @property
    def alert(self) -> AlertMsg | None:
        with self._lock:
            return self._alert

    # --- alerts -----------------------------------------------------------------------

    def open_alert(self, alert: AlertMsg) -> None:
        with self._lock:
            self._alert = alert

    def close_alert(self) -> AlertMsg | None:
        with self._lock:
            alert, self._alert = self._alert, None
            return alert

    # --- station requests -------------------------------------------------------------

    def claim(self, station: str, alert: str | None) -> Decision:
        with self._lock:
            open_id = None if self._alert is None else self._alert.id
            if self._estopped_by is not None:
                return Decision(False, f"e-stopped by {self._estopped_by}: resume first", self._holder, open_id)
            if self.state == "safe_stop":
                return Decision(False, "the robot is safe-stopped", self._holder, open_id)
            if self._holder == station and alert in (None, self._holder_alert):
                return Decision(True, "already yours", station, self._holder_alert)
            if self._holder is not None:
                return Decision(False, f"held by {self._holder}", self._holder, self._holder_alert)
            if alert is not None and alert != open_id:
                return Decision(False, f"alert {alert} is not open (open: {open_id})", None, open_id)
            self._holder, self._holder_alert, self._released = station, alert, False
            return Decision(True, "granted", station, alert)

    def release(self, station: str) -> Decision:
        with self._lock:
            if self._holder != station:
                return Decision(False, f"not the holder (holder: {self._holder})", self._holder,
                                self._holder_alert)
            self._released = True
            return Decision(True, "hand-back requested", station, self._holder_alert)

    def estop(self, station: str) -> Decision:
        with self._lock:
            self._estopped_by = self._estopped_by or station
            return Decision(True, f"e-stopped by {self._estopped_by}", self._holder, self._holder_alert)

    def resume(self, station: str) -> Decision:
        with self._lock:
            if self._estopped_by is None:
                return Decision(False, "not e-stopped", self._holder, self._holder_alert)
            self._estopped_by = None
            return Decision(True, f"resumed by {station}", self._holder, self._holder_alert)

    def end_control(self) -> str | None:
        """Control is back with the policy (or stopped): forget the holder; returns who it was."""
        with self._lock:
            was, self._holder, self._holder_alert, self._released = self._holder, None, None, False
            return was
