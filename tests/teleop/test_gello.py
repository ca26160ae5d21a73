"""The GELLO driver through the real dynamixel_sdk against a protocol 2.0 bus on a pseudo-terminal."""

from __future__ import annotations

import subprocess
import sys
import time
from collections.abc import Callable, Iterator
from pathlib import Path

import numpy as np
import pytest
from dynamixel_sdk import PacketHandler

from tests.teleop.dxl_responder import crc16, status_packet, stuff, unstuff
from vlaconf.teleop.gello import (
    RAD_PER_TICK,
    GelloBus,
    GelloCalibration,
    GelloCalibrationError,
    GelloCommError,
    GelloLeader,
    GelloPortError,
    GelloServoMissingError,
    calibrate,
)
from vlaconf.teleop.leader import Leader, LeaderStaleError

RESPONDER = Path(__file__).with_name("dxl_responder.py")
# GELLO's FR3 known pose and signs; the leader's raw zero sits at arbitrary quarter turns.
KNOWN = np.array([0.0, 0.0, 0.0, -np.pi / 2, 0.0, np.pi / 2, np.pi / 4])
SIGNS = np.array([1, -1, 1, 1, 1, -1, 1])
TURNS = np.array([2, -1, 0, 3, -4, 1, 0])  # quarter turns of each servo's mounting


class Responder:
    """The bus subprocess: its pty path and its stdin control channel."""

    def __init__(self, *args: str):
        self.proc = subprocess.Popen([sys.executable, str(RESPONDER), *args], stdin=subprocess.PIPE,
                                     stdout=subprocess.PIPE, text=True, bufsize=1)
        assert self.proc.stdout is not None
        self.port = self.proc.stdout.readline().strip()
        assert self.port.startswith("/dev/pts/"), self.port

    def send(self, line: str) -> None:
        assert self.proc.stdin is not None and self.proc.stdout is not None
        self.proc.stdin.write(line + "\n")
        assert self.proc.stdout.readline().strip() == "ok"

    def pose(self, ticks: np.ndarray) -> None:
        for i, t in enumerate(ticks, start=1):
            self.send(f"pos {i} {int(t)}")

    def kill(self) -> None:
        self.proc.kill()
        self.proc.wait(timeout=5)


@pytest.fixture
def bus() -> Iterator[Responder]:
    r = Responder()
    yield r
    r.kill()


def known_ticks(gripper: int = 2100) -> np.ndarray:
    """Raw ticks with the leader held in KNOWN (raw = pose * sign + offset)."""
    raw = KNOWN * SIGNS + TURNS * np.pi / 2
    return np.append(np.round(raw / RAD_PER_TICK), gripper)


def calib() -> GelloCalibration:
    return GelloCalibration(offsets=list(TURNS * np.pi / 2), signs=list(SIGNS),
                            gripper_open=2100 * RAD_PER_TICK, gripper_closed=3000 * RAD_PER_TICK,
                            known_pose=list(KNOWN))


def wait_for(cond: Callable[[], bool], timeout_s: float = 4.0) -> bool:
    """Poll `cond` until true (the poller may be inside a ~1 s failed read and its pings)."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        try:
            if cond():
                return True
        except LeaderStaleError:
            pass
        time.sleep(0.05)
    return False


def raises(fn: Callable[[], object], exc: type[Exception]) -> bool:
    try:
        fn()
    except exc:
        return True
    return False


def test_responder_crc_and_stuffing_match_the_sdk() -> None:
    sdk = PacketHandler(2.0)
    rng = np.random.default_rng(0)
    for n in (1, 7, 30, 200):
        data = bytes(rng.integers(0, 256, n, dtype=np.uint8))
        assert crc16(data) == sdk.updateCRC(0, list(data), n)
    body = bytes([0x55, 0, 0xFF, 0xFF, 0xFD, 0x01])
    assert stuff(body) == bytes([0x55, 0, 0xFF, 0xFF, 0xFD, 0xFD, 0x01])
    assert unstuff(stuff(body)) == body
    pkt = list(status_packet(3, bytes([0xFF, 0xFF, 0xFD, 0x00])))
    assert sdk.removeStuffing(pkt)[9:13] == [0xFF, 0xFF, 0xFD, 0x00]


def test_reads_poses_through_the_sdk(bus: Responder) -> None:
    gb = GelloBus(bus.port)
    gb.open()
    try:
        ticks = np.array([0, 1, -1, 4095, -70000, 2**31 - 1, 0x00FDFFFF, 2048])
        bus.pose(ticks)  # negative (multi-turn) counts, int32 max, and FF FF FD in the data
        np.testing.assert_array_equal(np.round(gb.read_raw() / RAD_PER_TICK), ticks)
        bus.pose(known_ticks())
        q, g = calib().convert(gb.read_raw())
        np.testing.assert_allclose(q, KNOWN, atol=RAD_PER_TICK)
        assert g == 0.0
    finally:
        gb.close()


def test_calibration_from_the_known_pose_round_trips(bus: Responder, tmp_path: Path) -> None:
    gb = GelloBus(bus.port)
    gb.open()
    try:
        bus.pose(known_ticks())
        raw = gb.read_raw()
        cal = calibrate(raw, KNOWN, SIGNS, gripper_open=raw[7], gripper_closed=3000 * RAD_PER_TICK)
        np.testing.assert_allclose(cal.offsets, TURNS * np.pi / 2)
        cal.save(tmp_path / "gello.yaml")
        again = GelloCalibration.load(tmp_path / "gello.yaml")
        assert again == cal
        bus.send("pos 8 2550")  # half-way squeezed
        q, g = again.convert(gb.read_raw())
        np.testing.assert_allclose(q, KNOWN, atol=RAD_PER_TICK)
        assert g == pytest.approx(0.5, abs=1e-3)
        off = known_ticks()
        off[3] += round(0.6 / RAD_PER_TICK)  # joint 4 far from the known pose
        bus.pose(off)
        with pytest.raises(GelloCalibrationError, match="joint 4"):
            calibrate(gb.read_raw(), KNOWN, SIGNS, gripper_open=raw[7], gripper_closed=1.0)
    finally:
        gb.close()


def test_missing_servo_is_named(bus: Responder) -> None:
    bus.send("missing 5")
    with pytest.raises(GelloServoMissingError, match=r"\[5\]") as info:
        GelloBus(bus.port).open()
    assert info.value.ids == [5]
    bus.send("present 5")
    gb = GelloBus(bus.port)
    gb.open()
    try:
        bus.send("missing 8")  # unplugged mid-run: the whole group read fails
        with pytest.raises(GelloServoMissingError) as mid:
            gb.read_raw()
        assert mid.value.ids == [8]
    finally:
        gb.close()


def test_corrupt_crc_fails_once_then_recovers(bus: Responder) -> None:
    gb = GelloBus(bus.port)
    gb.open()
    try:
        bus.pose(known_ticks())
        bus.send("corrupt 1")
        with pytest.raises(GelloCommError, match="corrupt") as info:
            gb.read_raw()
        assert info.value.code == -3002  # COMM_RX_CORRUPT
        np.testing.assert_allclose(calib().convert(gb.read_raw())[0], KNOWN, atol=RAD_PER_TICK)
    finally:
        gb.close()


def test_silent_bus_times_out(bus: Responder) -> None:
    gb = GelloBus(bus.port)
    gb.open()
    try:
        bus.send("silent 1")
        t0 = time.monotonic()
        with pytest.raises(GelloCommError, match="no servo answers") as info:
            gb.read_raw()
        assert info.value.code == -3001  # COMM_RX_TIMEOUT
        assert time.monotonic() - t0 < 3.0  # one group read + 3 pings of ~35 ms per servo
    finally:
        gb.close()


def test_vanished_responder_is_a_port_error(bus: Responder) -> None:
    gb = GelloBus(bus.port)
    gb.open()
    gb.read_raw()
    bus.kill()
    with pytest.raises(GelloPortError, match=bus.port):
        gb.read_raw()
    gb.close()
    with pytest.raises(GelloPortError, match="cannot open"):
        GelloBus("/dev/pts/does-not-exist").open()


def test_leader_polls_goes_stale_and_reports_a_dead_port(bus: Responder) -> None:
    bus.pose(known_ticks(gripper=3000))
    leader = GelloLeader(GelloBus(bus.port), calib(), stale_s=0.5)
    assert isinstance(leader, Leader)
    leader.start()
    try:
        r = leader.read()
        np.testing.assert_allclose(r.q, KNOWN, atol=RAD_PER_TICK)
        assert r.gripper == 1.0
        bus.send("silent 1")
        time.sleep(0.25)
        leader.read()  # 0.25 s without an answer is not stale yet
        stale = None
        deadline = time.monotonic() + 4.0  # a failed read and its 24 pings take ~1 s
        while stale is None or stale.__cause__ is None:
            assert time.monotonic() < deadline, "no stale error naming the bus fault"
            time.sleep(0.05)
            try:
                leader.read()
            except LeaderStaleError as exc:
                stale = exc
        assert stale.age_s > 0.5
        assert isinstance(stale.__cause__, GelloCommError)  # the bus error that stopped it
        bus.send("silent 0")
        assert wait_for(lambda: time.monotonic() - leader.read().timestamp < 0.2)  # recovered
        bus.kill()
        assert wait_for(lambda: raises(leader.read, GelloPortError))
    finally:
        leader.close()


def test_reads_with_wire_time() -> None:
    """With 57600-baud wire time and the servos' return delay on the bus, group reads still
    return every servo's position. The rate (>= 30 Hz) is a benchmark: `bench/gello.py`."""
    r = Responder("--wire-time")
    gb = GelloBus(r.port)
    try:
        gb.open()
        r.pose(known_ticks())
        for _ in range(5):
            raw = gb.read_raw()
            assert raw.shape == (8,)
        np.testing.assert_allclose(raw, known_ticks() * RAD_PER_TICK, atol=1e-9)
    finally:
        gb.close()
        r.kill()
