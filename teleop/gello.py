"""GELLO leader arm on `dynamixel_sdk`: protocol 2.0 group sync read, calibration, stale detection.

The bus: 7 joint servos and 1 gripper servo (IDs 1..8 by default), 57600 baud,
present position at address 132 (4 bytes, signed ticks, 4096 per turn), all read
in one `GroupSyncRead`. Joint i = (raw_i - offset_i) * sign_i [rad], offsets
multiples of pi/2 found from a known pose (`calibrate`), saved to YAML. The gripper
is normalised between its open and closed readings to [0, 1] (1 = closed).

Every failure is a typed `GelloError` naming the port, the servo or the SDK's
result: a port that will not open or vanishes (EIO), servos that do not answer a
ping, a timed-out or corrupt read. There is no fallback to a fake leader: a
teleoperator must never drive the robot from numbers nobody is holding.

`GelloLeader` polls the bus on its own thread (the SDK busy-waits for replies, and
on real hardware a sync read of 8 servos takes 25-35 ms of a 66 ms control
period), and `read()` returns the newest reading, or `LeaderStaleError` once it is
older than `stale_s` (0.5 s, the FR3 GELLO controller's limit).
"""

from __future__ import annotations

import contextlib
import logging
import termios
import threading
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Annotated, Any

import numpy as np
import serial  # type: ignore[import-untyped]
import yaml
from dynamixel_sdk import (
    COMM_SUCCESS,
    GroupSyncRead,
    PacketHandler,
    PortHandler,
)
from pydantic import Field, field_validator

from vlaconf.configs.loader import StrictModel, load_model
from vlaconf.policies.base import Observation
from vlaconf.teleop.leader import (
    FloatArray,
    LeaderError,
    LeaderReading,
    LeaderStaleError,
    OperatorIntent,
    check_fresh,
)

log = logging.getLogger(__name__)

PROTOCOL = 2.0
ADDR_PRESENT_POSITION = 132
LEN_PRESENT_POSITION = 4
TICKS_PER_TURN = 4096
RAD_PER_TICK = 2 * np.pi / TICKS_PER_TURN
QUARTER = np.pi / 2
# Port faults surface from pyserial (read/write) and termios (tcflush in `clearPort`).
_PORT_FAULTS = (OSError, termios.error, serial.SerialException)
# The SDK's result codes a read can end with (robotis_def.py), named for the messages.
_RESULT_NAMES = {-1000: "port busy", -1001: "tx failed", -1002: "rx failed", -2000: "tx error",
                 -3000: "rx waiting", -3001: "rx timeout", -3002: "rx corrupt", -9000: "not available"}


class GelloError(LeaderError):
    """A GELLO fault; the message names the port and what failed."""


class GelloPortError(GelloError):
    """The serial port cannot be opened, or it went away (unplugged, EIO)."""


class GelloCommError(GelloError):
    """A bus read failed (timeout, corrupt packet); `code` is the SDK's result."""

    def __init__(self, message: str, code: int):
        self.code = code
        super().__init__(message)


class GelloServoMissingError(GelloError):
    """Servos that do not answer a ping (unpowered, unplugged, wrong ID)."""

    def __init__(self, port: str, ids: Sequence[int]):
        self.ids = list(ids)
        super().__init__(f"GELLO on {port}: servo(s) {self.ids} do not answer a ping")


class GelloCalibrationError(GelloError):
    """The leader is not in the known pose (or a sign is wrong) when calibrating."""


class GelloCalibration(StrictModel):
    """Offsets [rad] (multiples of pi/2) and signs of the 7 joints; gripper readings [rad]."""

    offsets: Annotated[list[float], Field(min_length=7, max_length=7)]
    signs: Annotated[list[int], Field(min_length=7, max_length=7)]
    gripper_open: float  # [rad] raw reading with the trigger released
    gripper_closed: float  # [rad] raw reading with the trigger squeezed
    known_pose: Annotated[list[float], Field(min_length=7, max_length=7)]  # [rad] follower pose

    @field_validator("signs")
    @classmethod
    def _unit(cls, v: list[int]) -> list[int]:
        if any(s not in (-1, 1) for s in v):
            raise ValueError(f"signs must be +1 or -1, got {v}")
        return v

    @field_validator("offsets")
    @classmethod
    def _quarters(cls, v: list[float]) -> list[float]:
        for o in v:
            if abs(o / QUARTER - round(o / QUARTER)) > 1e-6:
                raise ValueError(f"offset {o} is not a multiple of pi/2")
        return v

    def convert(self, raw_rad: FloatArray) -> tuple[FloatArray, float]:
        """(8,) raw [rad] -> (q (7,) [rad], gripper closure in [0, 1])."""
        q = (raw_rad[:7] - np.asarray(self.offsets)) * np.asarray(self.signs, dtype=np.float64)
        span = self.gripper_closed - self.gripper_open
        g = float(np.clip((raw_rad[7] - self.gripper_open) / span, 0.0, 1.0))
        return q, g

    def save(self, path: str | Path) -> None:
        Path(path).write_text("# GELLO calibration (teleop/gello.py): joint = (raw - offset) * sign [rad]\n"
                              + yaml.safe_dump(self.model_dump(), sort_keys=False))

    @classmethod
    def load(cls, path: str | Path) -> GelloCalibration:
        return load_model(cls, Path(path))


def calibrate(raw_rad: FloatArray, known_pose: Sequence[float], signs: Sequence[int], *,
              gripper_open: float, gripper_closed: float,
              tolerance_rad: float = 0.35) -> GelloCalibration:
    """Offsets from a reading taken with the leader held in `known_pose` (7,) [rad].

    raw_rad: (7,) or (8,) raw joint readings [rad]. For each joint the multiple of pi/2
    bringing (raw - offset) * sign closest to the known pose is kept; a joint left more
    than `tolerance_rad` away means the leader was not in the pose (or its sign is wrong).
    """
    raw = np.asarray(raw_rad, dtype=np.float64)[:7]
    pose, sg = np.asarray(known_pose, dtype=np.float64), np.asarray(signs, dtype=np.float64)
    if abs(gripper_closed - gripper_open) < 0.05:
        raise GelloCalibrationError("gripper open and closed readings are less than 0.05 rad apart")
    # raw - offset = pose * sign  =>  offset = raw - pose * sign, rounded to a quarter turn.
    k = np.round((raw - pose * sg) / QUARTER)
    offsets = k * QUARTER
    err = np.abs((raw - offsets) * sg - pose)
    if np.any(err > tolerance_rad):
        j = int(np.argmax(err))
        raise GelloCalibrationError(f"joint {j + 1} is {err[j]:.2f} rad from the known pose "
                                    f"(tolerance {tolerance_rad}): is the leader in that pose?")
    return GelloCalibration(offsets=[float(o) for o in offsets], signs=[int(s) for s in sg],
                            gripper_open=gripper_open, gripper_closed=gripper_closed,
                            known_pose=[float(p) for p in pose])


def _signed32(v: int) -> int:
    """`getData` returns unsigned values; present position is a signed 32-bit count."""
    return v - (1 << 32) if v >= 1 << 31 else v


class GelloBus:
    """The servos of one leader on one serial port; `read_raw()` is one group sync read."""

    def __init__(self, port: str, ids: Sequence[int] = tuple(range(1, 9)), baudrate: int = 57600):
        self.port_name, self.ids, self.baudrate = port, list(ids), baudrate
        self._port: Any = None
        self._ph: Any = None
        self._sync: Any = None

    def open(self) -> None:
        """Open the port, ping every servo (`GelloServoMissingError` names the silent ones)."""
        _set_latency_timer(self.port_name)
        port = PortHandler(self.port_name)
        try:
            ok = port.openPort() and port.setBaudRate(self.baudrate)
        except _PORT_FAULTS as exc:
            raise GelloPortError(f"GELLO: cannot open {self.port_name}: {exc}") from exc
        if not ok:
            raise GelloPortError(f"GELLO: cannot open {self.port_name} at {self.baudrate} baud")
        self._port, self._ph = port, PacketHandler(PROTOCOL)
        sync = GroupSyncRead(port, self._ph, ADDR_PRESENT_POSITION, LEN_PRESENT_POSITION)
        for i in self.ids:
            sync.addParam(i)
        self._sync = sync
        missing = self.missing_ids()
        if missing:
            self.close()
            if len(missing) == len(self.ids):
                raise GelloCommError(f"GELLO on {self.port_name}: no servo answers "
                                     "(powered off, wrong port or baud rate?)", -3001)
            raise GelloServoMissingError(self.port_name, missing)

    def missing_ids(self, tries: int = 3) -> list[int]:
        """IDs that answer none of `tries` pings (one late answer on a busy host is no fault)."""
        out = []
        for i in self.ids:
            for _ in range(tries):
                try:
                    _, res, _ = self._ph.ping(self._port, i)
                except _PORT_FAULTS as exc:
                    raise GelloPortError(f"GELLO: port {self.port_name} went away: {exc}") from exc
                if res == COMM_SUCCESS:
                    break
            else:
                out.append(i)
        return out

    def read_raw(self) -> FloatArray:
        """One group sync read: (len(ids),) positions [rad], unwrapped raw (no calibration)."""
        if self._sync is None:
            raise GelloError(f"GELLO on {self.port_name}: read before open()")
        try:
            res = self._sync.txRxPacket()
        except _PORT_FAULTS as exc:
            raise GelloPortError(f"GELLO: port {self.port_name} went away: {exc}") from exc
        if res != COMM_SUCCESS:
            text = self._ph.getTxRxResult(res)
            # One servo down fails the whole group read; a ping says which.
            missing = self.missing_ids()
            if missing and len(missing) < len(self.ids):
                raise GelloServoMissingError(self.port_name, missing)
            if missing:
                name = _RESULT_NAMES.get(res, str(res))
                raise GelloCommError(f"GELLO on {self.port_name}: no servo answers ({name}: {text})", res)
            name = _RESULT_NAMES.get(res, str(res))
            raise GelloCommError(f"GELLO on {self.port_name}: sync read failed ({name}): {text}", res)
        ticks = [_signed32(self._sync.getData(i, ADDR_PRESENT_POSITION, LEN_PRESENT_POSITION))
                 for i in self.ids]
        return np.asarray(ticks, dtype=np.float64) * RAD_PER_TICK

    def close(self) -> None:
        if self._port is not None:
            with contextlib.suppress(*_PORT_FAULTS):  # already gone: nothing left to release
                self._port.closePort()
        self._port = self._sync = None


def _set_latency_timer(port: str) -> None:
    """FTDI adapters buffer 16 ms by default: reads are jerky unless the timer is 1 ms."""
    name = Path(port).resolve().name
    path = Path(f"/sys/bus/usb-serial/devices/{name}/latency_timer")
    if not path.exists():
        return  # not an FTDI adapter (or a pty in tests)
    try:
        if path.read_text().strip() != "1":
            path.write_text("1")
    except OSError as exc:
        log.warning("GELLO: cannot set %s to 1 ms (%s); reads will be jerky. "
                    "Run: echo 1 | sudo tee %s", path, exc, path)


@dataclass(kw_only=True)
class _Latest:
    reading: LeaderReading | None = None
    error: GelloError | None = None
    reads: int = 0
    failures: int = 0
    lock: threading.Lock = field(default_factory=threading.Lock)


class GelloLeader:
    """`Leader` on a GELLO: a polling thread, calibration, stale detection, operator intent.

    `intent` is set by the operator station (keys, a pedal): `intent.claim()` /
    `intent.release()`. `supervisor_state` is the newest state the runtime notified.
    """

    name = "gello"

    def __init__(self, bus: GelloBus, calibration: GelloCalibration, *, stale_s: float = 0.5,
                 poll_hz: float = 100.0):
        if len(bus.ids) != 8:
            raise GelloError(f"GELLO needs 7 joint servos and a gripper servo, got IDs {bus.ids}")
        self.bus, self.calibration = bus, calibration
        self.stale_s, self.poll_period = stale_s, 1.0 / poll_hz
        self.intent = OperatorIntent()
        self.supervisor_state = "autonomous"
        self._latest = _Latest()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None

    def start(self) -> None:
        """Open the bus and start polling."""
        self.bus.open()
        self.poll_once()  # a first reading, or the fault now rather than later
        self._thread = threading.Thread(target=self._run, name="gello-poll", daemon=True)
        self._thread.start()

    def poll_once(self) -> LeaderReading:
        """One bus read, converted and stored; raises the bus's `GelloError`."""
        raw = self.bus.read_raw()
        q, g = self.calibration.convert(raw)
        reading = LeaderReading(q=q, gripper=g, timestamp=time.monotonic())
        with self._latest.lock:
            self._latest.reading, self._latest.error = reading, None
            self._latest.reads += 1
        return reading

    def _run(self) -> None:
        while not self._stop.is_set():
            t0 = time.monotonic()
            try:
                self.poll_once()
            except GelloPortError as exc:
                with self._latest.lock:
                    self._latest.error = exc
                log.error("%s; GELLO polling stopped", exc)
                return  # the port is gone: read() raises this from now on
            except GelloError as exc:  # a bad packet or a servo hiccup: the next read may recover
                with self._latest.lock:
                    self._latest.error = exc
                    self._latest.failures += 1
            self._stop.wait(max(0.0, self.poll_period - (time.monotonic() - t0)))

    @property
    def rate_stats(self) -> tuple[int, int]:
        """(successful reads, failed reads) since `start`."""
        with self._latest.lock:
            return self._latest.reads, self._latest.failures

    # --- Leader protocol ----------------------------------------------------------------

    def read(self) -> LeaderReading:
        with self._latest.lock:
            reading, error = self._latest.reading, self._latest.error
        if isinstance(error, GelloPortError):
            raise error
        if reading is None:
            raise GelloError(f"GELLO on {self.bus.port_name}: no reading yet (call start())")
        try:
            return check_fresh(self.name, reading, time.monotonic(), self.stale_s)
        except LeaderStaleError as exc:
            raise exc from error  # the last bus error says why the readings stopped

    @property
    def claimed(self) -> bool:
        return self.intent.claimed

    @property
    def released(self) -> bool:
        return self.intent.released

    def notify(self, state: str, step: int) -> None:
        if state != self.supervisor_state:
            log.info("GELLO operator: supervisor %s -> %s at step %d", self.supervisor_state, state, step)
        self.supervisor_state = state
        if state in ("autonomous", "safe_stop"):
            self.intent.clear()  # an old claim must not take the next alert by itself

    def observe(self, obs: Observation) -> None:
        return None  # the operator looks at the robot

    def close(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=2.0)
        self.bus.close()
