"""`vlaconf-teleop`: the operator station (docs/teleop.md, "Operator station").

    vlaconf-teleop --device gello --port /dev/ttyUSB0 --calibration gello.yaml
    vlaconf-teleop --device sim --connect tcp/10.0.0.5:7448 --station desk-1 --tls ca.pem desk-1.pem desk-1.key
    vlaconf-teleop --device sim --no-tty < keys.txt

It connects to a robot runtime started with `vlaconf-deploy --telemetry --assist
--leader remote` (or to a fleet's router), shows every robot it hears (or only
`--robot`), and claims, releases, e-stops and resumes by key while streaming the
device's leader readings to the robot it holds. The session is retried until the robot
listens (`--connect-wait`), so the station may start first. `--no-tty` is line mode for
scripts and tests: one key per stdin line (`space`, `tab` by name), event lines on
stdout, `s` prints the view.
Exit status: 0 after `q` or end of input, 1 when the robot cannot be reached or the
device fails, 2 for bad arguments or files (nothing was sent).
"""

from __future__ import annotations

import argparse
import contextlib
import os
import queue
import re
import select
import signal
import socket
import sys
import termios
import threading
import time
import tty
from collections.abc import Iterator, Sequence
from pathlib import Path
from types import FrameType
from typing import Any

import zenoh
from rich.console import Console
from rich.live import Live

from vlaconf.configs.loader import ConfigError
from vlaconf.runtime import fleet
from vlaconf.runtime.station import StationClient
from vlaconf.runtime.telemetry_codec import WireError, check_name
from vlaconf.teleop.leader import LeaderError
from vlaconf.teleop.station_app import AppConfig, StationApp
from vlaconf.teleop.station_device import GelloDevice, StationDevice
from vlaconf.teleop.station_events import RobotPresence
from vlaconf.teleop.station_keys import action_of, key_of_line
from vlaconf.teleop.station_sim_device import SimJogDevice
from vlaconf.teleop.station_view import render

DEFAULT_CONNECT = "tcp/127.0.0.1:7448"  # vlaconf-deploy --telemetry listens here by default
REFRESH_S = 0.1  # [s] terminal redraw and key poll period


class UsageError(ValueError):
    """Bad flags or files: reported with exit status 2 before anything is sent."""


def parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="vlaconf-teleop", description=__doc__.split("\n\n")[0],
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--device", required=True, choices=("gello", "sim"),
                   help="gello: a GELLO leader arm (--port, --calibration); sim: a SIMULATED device "
                        "that mirrors the follower and is nudged by keys (no hardware, no person)")
    p.add_argument("--connect", action="append", default=None, metavar="ENDPOINT",
                   help=f"robot or router endpoint (repeatable; default {DEFAULT_CONNECT})")
    p.add_argument("--station", default=None, metavar="NAME",
                   help="this station's name in the key space (with --tls: its certificate's CN; "
                        "default: this host's name)")
    p.add_argument("--tls", nargs=3, default=None, metavar=("CA", "CERT", "KEY"),
                   help="mutual TLS: the fleet CA and this station's certificate and key (PEM)")
    p.add_argument("--robot", default=None, metavar="NAME", help="show and control only this robot")
    p.add_argument("--port", default=None, help="GELLO serial port (with --device gello)")
    p.add_argument("--calibration", type=Path, default=None,
                   help="GELLO calibration YAML (with --device gello; teleop/gello.py)")
    p.add_argument("--no-tty", action="store_true",
                   help="line mode: keys from stdin lines, event lines on stdout, no live view")
    p.add_argument("--connect-wait", type=float, default=30.0, metavar="S",
                   help="keep trying to reach the robot this long [s] (default 30)")
    p.add_argument("--reply-timeout", type=float, default=1.0, metavar="S",
                   help="how long a claim, release, e-stop or resume waits for the robot [s] (default 1)")
    return p


def default_station_name() -> str:
    """This host's name as a key chunk (letters, digits, `_.-`; at most 64)."""
    name = re.sub(r"[^A-Za-z0-9_.-]", "-", socket.gethostname()).lstrip("_.-")[:64]
    return name or "station"


def _check(args: argparse.Namespace) -> None:
    if args.device == "gello" and (args.port is None or args.calibration is None):
        raise UsageError("--device gello needs --port and --calibration")
    if args.device == "sim" and (args.port is not None or args.calibration is not None):
        raise UsageError("--port and --calibration are for --device gello; --device sim has no hardware")
    try:
        check_name("station", args.station)
        if args.robot is not None:
            check_name("robot", args.robot)
    except WireError as exc:
        raise UsageError(str(exc)) from None
    if args.connect_wait < 0 or args.reply_timeout <= 0:
        raise UsageError("--connect-wait must be >= 0 and --reply-timeout > 0")
    for what, path in zip(("CA", "CERT", "KEY"), args.tls or (), strict=False):
        if not Path(path).is_file():
            raise UsageError(f"--tls {what} {path}: no such file")
    if args.calibration is not None and not args.calibration.is_file():
        raise UsageError(f"--calibration {args.calibration}: no such file")
    if not args.no_tty and not sys.stdin.isatty():
        raise UsageError("stdin is not a terminal: use --no-tty for line mode")


def zenoh_text(exc: Exception) -> str:
    """zenoh's message without the Rust source location it appends."""
    return str(exc).split("  at /")[0].strip()


def open_session(cfg: dict[str, object], endpoints: Sequence[str], wait_s: float,
                 say: Console) -> zenoh.Session:
    """Open the station's client session, retrying while nothing listens at the endpoints
    (the robot may start after the station). `UsageError` for a malformed endpoint."""
    deadline, told = time.monotonic() + wait_s, False
    while True:
        try:
            zcfg = fleet.to_zenoh(cfg)
        except zenoh.ZError as exc:
            raise UsageError(f"--connect {' '.join(endpoints)}: {zenoh_text(exc)}") from None
        try:
            return zenoh.open(zcfg)
        except zenoh.ZError as exc:
            if "Unable to connect" not in str(exc) or time.monotonic() > deadline:
                raise
            if not told:
                say.print(f"waiting for the robot at {' '.join(endpoints)} (up to {wait_s:g} s)")
                told = True
            time.sleep(0.25)


def build_device(args: argparse.Namespace) -> StationDevice:
    if args.device == "sim":
        return SimJogDevice()
    from vlaconf.teleop.gello import GelloBus, GelloCalibration, GelloLeader

    return GelloDevice(GelloLeader(GelloBus(args.port), GelloCalibration.load(args.calibration)))


def main(argv: Sequence[str] | None = None) -> int:
    args = parser().parse_args(argv)
    args.station = args.station or default_station_name()
    say = Console(stderr=True, highlight=False)
    try:
        _check(args)
        tls = None if args.tls is None else fleet.TlsFiles(ca=args.tls[0], cert=args.tls[1], key=args.tls[2])
        endpoints = args.connect or [DEFAULT_CONNECT]
        cfg = fleet.station_config(connect=endpoints, tls=tls)
        device = build_device(args)
        session: Any = open_session(cfg, endpoints, args.connect_wait, say)  # zenoh's close() is untyped
    except (UsageError, ConfigError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    except zenoh.ZError as exc:
        print(f"error: cannot reach {' '.join(endpoints)}: {zenoh_text(exc)}", file=sys.stderr)
        return 1
    signal.signal(signal.SIGTERM, _interrupt)
    client = StationClient(session, args.station, reply_timeout_s=args.reply_timeout)
    lines = LineOut()
    app = StationApp(client, device, AppConfig(station=args.station, robot=args.robot),
                     presence=RobotPresence(session), out=lines.put if args.no_tty else None)
    try:
        app.start()
        if args.no_tty:
            line_mode(app, lines)
        else:
            tty_mode(app)
    except LeaderError as exc:  # the GELLO would not open or read: nothing was claimed
        print(f"error: device {device.name}: {exc}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        pass
    finally:
        app.close()
        client.close()
        session.close()
    return 0


def _interrupt(signum: int, frame: FrameType | None) -> None:
    raise KeyboardInterrupt  # SIGTERM quits like q: the claim is released


class LineOut:
    """stdout lines from any thread, whole and flushed (scripts read them as they come)."""

    def __init__(self) -> None:
        self._lock = threading.Lock()

    def put(self, line: str) -> None:
        with self._lock:
            sys.stdout.write(line + "\n")
            sys.stdout.flush()

    def view(self, app: StationApp) -> None:
        with self._lock:
            Console(file=sys.stdout, width=120, color_system=None, highlight=False).print(
                render(app.views(), app.status()))
            sys.stdout.flush()


def line_mode(app: StationApp, out: LineOut) -> None:
    """Keys from stdin lines until `q` or end of input."""
    inbox: queue.Queue[str | None] = queue.Queue()

    def reader() -> None:
        for line in sys.stdin:
            inbox.put(line)
        inbox.put(None)

    threading.Thread(target=reader, name="station-stdin", daemon=True).start()
    while not app.quit_requested.is_set():
        try:
            line = inbox.get(timeout=REFRESH_S)
        except queue.Empty:
            continue
        if line is None:
            return
        try:
            key = key_of_line(line)
        except ValueError as exc:
            out.put(f"ignored: {exc}")
            continue
        if key is None:
            continue
        if action_of(key) == "status":
            out.view(app)
        else:
            app.key(key)


def tty_mode(app: StationApp) -> None:
    """The live view; single key presses (cbreak: Ctrl-C still interrupts)."""
    console = Console(highlight=False)
    with _cbreak(sys.stdin.fileno()), Live(render(app.views(), app.status()), console=console,
                                            screen=True, auto_refresh=False) as live:
        while not app.quit_requested.is_set():
            ready, _, _ = select.select([sys.stdin], [], [], REFRESH_S)
            if ready:
                for ch in _read_keys(sys.stdin.fileno()):
                    app.key(ch)
            live.update(render(app.views(), app.status()), refresh=True)


def _read_keys(fd: int) -> Iterator[str]:
    data = os.read(fd, 64).decode(errors="ignore")
    skip = False
    for ch in data:
        if ch == "\x1b":  # an escape sequence (arrow keys...): no station key starts with one
            skip = True
        elif skip:
            skip = not ch.isalpha() and ch != "~"
        else:
            yield ch


@contextlib.contextmanager
def _cbreak(fd: int) -> Iterator[None]:
    saved = termios.tcgetattr(fd)
    try:
        tty.setcbreak(fd)
        yield
    finally:
        termios.tcsetattr(fd, termios.TCSADRAIN, saved)


if __name__ == "__main__":
    sys.exit(main())
