"""GELLO polling rate over the real dynamixel-sdk against the pseudo-terminal Dynamixel bus.

    python bench/gello.py [--reads 200]

The bus (tests/teleop/dxl_responder.py, its own process) answers protocol 2.0 group sync
reads with 57600-baud wire time and the servos' return delay (`--wire-time`). Prints
`gello_read_p50_ms=`, `gello_read_p99_ms=` and `gello_poll_hz=` (from the median); the issue
asks for at least 30 Hz.
"""

from __future__ import annotations

import argparse
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

from vlaconf.teleop.gello import GelloBus

RESPONDER = Path(__file__).resolve().parents[1] / "tests" / "teleop" / "dxl_responder.py"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--reads", type=int, default=200)
    args = ap.parse_args()
    proc = subprocess.Popen([sys.executable, str(RESPONDER), "--wire-time"], stdin=subprocess.PIPE,
                            stdout=subprocess.PIPE, text=True, bufsize=1)
    assert proc.stdout is not None
    port = proc.stdout.readline().strip()
    bus = GelloBus(port)
    try:
        bus.open()
        dt = np.empty(args.reads)
        for i in range(args.reads):
            t0 = time.perf_counter()
            bus.read_raw()
            dt[i] = time.perf_counter() - t0
    finally:
        bus.close()
        proc.kill()
        proc.wait(timeout=5)
    p50, p99 = np.percentile(dt, [50, 99]) * 1e3
    print(f"gello_read_p50_ms={p50:.1f}")
    print(f"gello_read_p99_ms={p99:.1f}")
    print(f"gello_poll_hz={1e3 / p50:.0f}   # target >= 30")


if __name__ == "__main__":
    main()
