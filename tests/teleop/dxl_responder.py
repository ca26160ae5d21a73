"""A Dynamixel protocol 2.0 bus on a pseudo-terminal, for testing the GELLO driver with the real SDK.

Run as a subprocess: `python dxl_responder.py --ids 1 2 3 4 5 6 7 8 [--wire-time]`.
It opens a pty, prints the slave's path on the first stdout line and answers
PING, READ, WRITE, SYNC_READ and SYNC_WRITE packets on the master side like a bus
of XL330 servos would: CRC-16 (polynomial 0x8005), byte stuffing after FF FF FD,
one status packet per servo of a sync read, in the order asked. A missing servo
stays silent, which is what fails the SDK's group read.

Faults and poses are set over stdin, one command a line, each answered "ok":
  pos ID RAW      present position (address 132) of servo ID, signed ticks
  missing ID      servo ID stops answering;  present ID: it answers again
  corrupt N       the next N status packets go out with a wrong CRC
  silent 0|1      the whole bus stops (1) or resumes (0) answering
  quit

The slave fd is closed here after the pty is set raw (no echo), so only the SDK
holds the slave; while the SDK closes and reopens the port no fd is open and reads
on the master fail with EIO: that is retried, not fatal. `--wire-time` sleeps for
the bytes' time on a 57600 baud wire plus each servo's return delay, so a polling
rate measured against it is close to real hardware's.
"""

from __future__ import annotations

import argparse
import errno
import os
import select
import sys
import time
import tty

HEADER = bytes([0xFF, 0xFF, 0xFD, 0x00])
PING, READ, WRITE, STATUS, SYNC_READ, SYNC_WRITE = 0x01, 0x02, 0x03, 0x55, 0x82, 0x83
BROADCAST = 0xFE
MODEL_XL330_M288 = 1200
ADDR_PRESENT_POSITION = 132
RETURN_DELAY_S = 250e-6  # XL330 default return delay time (address 9 = 125 x 2 us)


def crc16(data: bytes | bytearray) -> int:
    """CRC-16 of protocol 2.0: polynomial 0x8005, initial value 0, not reflected."""
    crc = 0
    for b in data:
        crc ^= b << 8
        for _ in range(8):
            crc = ((crc << 1) ^ 0x8005) & 0xFFFF if crc & 0x8000 else (crc << 1) & 0xFFFF
    return crc


def stuff(body: bytes) -> bytes:
    """Insert FD after every FF FF FD inside the packet (after its header)."""
    out = bytearray()
    for b in body:
        out.append(b)
        if b == 0xFD and out[-3:] == b"\xff\xff\xfd":
            out.append(0xFD)
    return bytes(out)


def unstuff(body: bytes) -> bytes:
    out = bytearray()
    for b in body:
        if b == 0xFD and out[-3:] == b"\xff\xff\xfd":
            continue  # the inserted FD of an FF FF FD FD sequence
        out.append(b)
    return bytes(out)


def status_packet(dxl_id: int, params: bytes, error: int = 0, *, bad_crc: bool = False) -> bytes:
    body = stuff(bytes([STATUS, error]) + params)
    length = len(body) + 2
    pkt = HEADER + bytes([dxl_id, length & 0xFF, length >> 8]) + body
    crc = crc16(pkt) ^ (0x5A5A if bad_crc else 0)
    return pkt + bytes([crc & 0xFF, crc >> 8])


class Bus:
    def __init__(self, ids: list[int], wire_time: bool):
        self.tables = {i: bytearray(256) for i in ids}
        for i, t in self.tables.items():
            t[0:2] = MODEL_XL330_M288.to_bytes(2, "little")
            t[6], t[7], t[8] = 52, i, 1  # firmware, ID, baud rate index 1 = 57600
        self.missing: set[int] = set()
        self.corrupt = 0
        self.silent = False
        self.wire_time = wire_time
        self.buf = bytearray()

    def set_position(self, dxl_id: int, raw: int) -> None:
        t = self.tables[dxl_id]
        t[ADDR_PRESENT_POSITION:ADDR_PRESENT_POSITION + 4] = (raw & 0xFFFFFFFF).to_bytes(4, "little")

    def _status(self, dxl_id: int, params: bytes = b"") -> bytes:
        bad = self.corrupt > 0
        self.corrupt -= int(bad)
        return status_packet(dxl_id, params, bad_crc=bad)

    def feed(self, data: bytes) -> bytes:
        """Bytes from the host in, the bus's answer out (empty while a packet is incomplete)."""
        self.buf += data
        out = bytearray()
        while True:
            start = self.buf.find(HEADER)
            if start < 0:
                del self.buf[:-3]  # keep a possible partial header
                return bytes(out)
            del self.buf[:start]
            if len(self.buf) < 7:
                return bytes(out)
            length = self.buf[5] | self.buf[6] << 8
            if len(self.buf) < 7 + length:
                return bytes(out)
            pkt = bytes(self.buf[:7 + length])
            del self.buf[:7 + length]
            if crc16(pkt[:-2]) != (pkt[-2] | pkt[-1] << 8):
                continue  # a servo ignores a packet with a bad CRC
            reply = self._handle(pkt[4], unstuff(pkt[7:-2]))
            if reply and self.wire_time:
                n_status = max(1, reply.count(HEADER))
                time.sleep((len(pkt) + len(reply)) * 10 / 57600 + n_status * RETURN_DELAY_S)
            out += reply

    def _alive(self, dxl_id: int) -> bool:
        return not self.silent and dxl_id in self.tables and dxl_id not in self.missing

    def _handle(self, dxl_id: int, body: bytes) -> bytes:
        inst, p = body[0], body[1:]
        if inst == PING:
            ids = list(self.tables) if dxl_id == BROADCAST else [dxl_id]
            return b"".join(self._status(i, self.tables[i][0:2] + bytes([self.tables[i][6]]))
                            for i in ids if self._alive(i))
        if inst == READ and self._alive(dxl_id):
            addr, n = p[0] | p[1] << 8, p[2] | p[3] << 8
            return self._status(dxl_id, bytes(self.tables[dxl_id][addr:addr + n]))
        if inst == WRITE and self._alive(dxl_id):
            addr = p[0] | p[1] << 8
            self.tables[dxl_id][addr:addr + len(p) - 2] = p[2:]
            return self._status(dxl_id)
        if inst == SYNC_READ and dxl_id == BROADCAST:
            addr, n = p[0] | p[1] << 8, p[2] | p[3] << 8
            return b"".join(self._status(i, bytes(self.tables[i][addr:addr + n]))
                            for i in p[4:] if self._alive(i))
        if inst == SYNC_WRITE and dxl_id == BROADCAST and not self.silent:
            addr, n = p[0] | p[1] << 8, p[2] | p[3] << 8
            for k in range(4, len(p), n + 1):
                if p[k] in self.tables and p[k] not in self.missing:
                    self.tables[p[k]][addr:addr + n] = p[k + 1:k + 1 + n]
        return b""

    def command(self, line: str) -> bool:
        """Apply one control line; False on quit."""
        words = line.split()
        if not words:
            return True
        cmd, args = words[0], [int(w) for w in words[1:]]
        if cmd == "quit":
            return False
        if cmd == "pos":
            self.set_position(args[0], args[1])
        elif cmd == "missing":
            self.missing.add(args[0])
        elif cmd == "present":
            self.missing.discard(args[0])
        elif cmd == "corrupt":
            self.corrupt = args[0]
        elif cmd == "silent":
            self.silent = bool(args[0])
        else:
            raise ValueError(f"unknown command {line!r}")
        return True


def serve(bus: Bus) -> None:
    master, slave = os.openpty()
    tty.setraw(slave)  # no echo, no line discipline: bytes pass as they are
    print(os.ttyname(slave), flush=True)
    os.close(slave)
    stdin = sys.stdin.fileno()
    pending = b""
    while True:
        ready, _, _ = select.select([master, stdin], [], [], 0.5)
        if stdin in ready:
            chunk = os.read(stdin, 4096)
            if not chunk:
                return  # the test process went away
            pending += chunk
            while b"\n" in pending:
                line, pending = pending.split(b"\n", 1)
                if not bus.command(line.decode()):
                    return
                print("ok", flush=True)
        if master in ready:
            try:
                data = os.read(master, 4096)
            except OSError as exc:
                if exc.errno != errno.EIO:
                    raise
                time.sleep(0.001)  # no slave fd open (the SDK is reopening the port): retry
                continue
            reply = bus.feed(data)
            if reply:
                os.write(master, reply)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--ids", type=int, nargs="+", default=list(range(1, 9)))
    ap.add_argument("--wire-time", action="store_true")
    args = ap.parse_args()
    serve(Bus(args.ids, args.wire_time))


if __name__ == "__main__":
    main()
