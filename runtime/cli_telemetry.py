"""`vlaconf-deploy --telemetry`: the robot's zenoh session, telemetry and control plane.

Flags (docs/telemetry.md): `--telemetry` publishes `vlaconf/<robot>/...` and serves
the control plane (claim, release, e-stop, resume); `--leader remote` takes the
teleoperator's leader from the station that holds the robot. The robot listens on
`tcp/127.0.0.1:7448` by default (7447 is the HIL server's), accepting control only
over loopback; `--zenoh-tls` with `--control-cert` admits remote stations by
certificate instead.
"""

from __future__ import annotations

import argparse
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

from vlaconf.configs.loader import ConfigError

if TYPE_CHECKING:
    from vlaconf.runtime.control_plane import ControlPlane
    from vlaconf.runtime.telemetry import RobotTelemetry

DEFAULT_LISTEN = "tcp/127.0.0.1:7448"


def add_arguments(p: argparse.ArgumentParser) -> None:
    g = p.add_argument_group("telemetry and control plane (zenoh, docs/telemetry.md)")
    g.add_argument("--telemetry", action="store_true",
                   help="publish state, confidence, supervisor state, alerts and episodes; accept "
                        "claims, releases, e-stops and resumes from operator stations")
    g.add_argument("--robot-name", default=None, help="name in the key space (default: the robot's)")
    g.add_argument("--zenoh-listen", action="append", default=None, metavar="ENDPOINT",
                   help=f"endpoint the robot listens on (repeatable; default {DEFAULT_LISTEN}, none "
                        "when --zenoh-connect is given: a fleet router's client)")
    g.add_argument("--zenoh-connect", action="append", default=[], metavar="ENDPOINT",
                   help="router or peer to connect to (repeatable)")
    g.add_argument("--zenoh-tls", nargs=3, default=None, metavar=("CA", "CERT", "KEY"),
                   help="mutual TLS: the fleet CA and this robot's certificate and key (PEM)")
    g.add_argument("--control-cert", action="append", default=[], metavar="CN",
                   help="with --zenoh-tls: certificate name allowed to send control messages "
                        "(repeatable); then control over plain loopback is refused")
    g.add_argument("--station", action="append", default=[], metavar="NAME",
                   help="station names allowed to control (repeatable; default: any the transport admits)")


def validate(args: argparse.Namespace) -> str | None:
    """An error message for inconsistent flags, or None."""
    if args.leader == "remote" and not args.telemetry:
        return "--leader remote takes the leader from an operator station: it needs --telemetry"
    if args.control_cert and args.zenoh_tls is None:
        return "--control-cert names TLS certificates: it needs --zenoh-tls CA CERT KEY"
    return None


@dataclass
class TelemetryStack:
    """The open session, its telemetry and control plane; `close()` undoes all three."""

    session: Any  # zenoh.Session (zenoh has no type stubs)
    telemetry: RobotTelemetry
    control: ControlPlane

    def close(self) -> None:
        self.control.close()
        self.telemetry.close()
        self.session.close()


def open_telemetry(args: argparse.Namespace, robot_name: str, leader_stale_s: float) -> TelemetryStack:
    """Open the robot's session (`ConfigError` on bad flags or files, before anything moves)."""
    import zenoh

    from vlaconf.runtime import fleet
    from vlaconf.runtime.control_plane import ControlPlane, ControlPlaneConfig
    from vlaconf.runtime.telemetry import RobotTelemetry, TelemetryError

    name = args.robot_name or robot_name
    tls = None
    if args.zenoh_tls is not None:
        ca, cert, key = (Path(x) for x in args.zenoh_tls)
        for what, path in (("CA", ca), ("CERT", cert), ("KEY", key)):
            if not path.is_file():
                raise ConfigError("--zenoh-tls", what, f"{path}: no such file")
        tls = fleet.TlsFiles(ca=ca, cert=cert, key=key)
    listen = args.zenoh_listen if args.zenoh_listen is not None else (
        [] if args.zenoh_connect else [DEFAULT_LISTEN])
    cfg = fleet.robot_config(name, listen=listen, connect=args.zenoh_connect, tls=tls,
                             control_interfaces=None if args.control_cert else ("lo",),
                             control_cert_names=args.control_cert)
    try:
        session: Any = zenoh.open(fleet.to_zenoh(cfg))
    except zenoh.ZError as exc:
        raise ConfigError("--zenoh-listen/--zenoh-connect", listen + args.zenoh_connect, str(exc)) from exc
    try:
        tel = RobotTelemetry(session, name)
    except (TelemetryError, ValueError) as exc:
        session.close()
        raise ConfigError("--robot-name", name, str(exc)) from exc
    control = ControlPlane(tel, ControlPlaneConfig(stations=tuple(args.station) or None,
                                                   leader_stale_s=leader_stale_s))
    return TelemetryStack(session=session, telemetry=tel, control=control)
