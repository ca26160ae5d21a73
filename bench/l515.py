"""Cost of the L515 frame processing (`FramesetProcessor.process`) per frameset.

    python bench/l515.py --frames 60 --depth 640x480 1024x768

Frames of a software L515 (colour 1280x720 RGB8, depth Z16 at each `--depth` size) are
recorded to a librealsense .bag and played back (played-back depth frames carry their
units, which `rs.align` needs: see tests/drivers/test_l515.py), through `open_stream`'s
syncer. Each frameset is processed on this thread and timed; prints p50/p99 [ms] of the
whole processing (`process_*`) and of the alignment alone (`align_*`), during which
librealsense holds the GIL (pyrealsense2 2.54 binds `rs.align.process` without releasing
it), and the colour-only copy (`align_off_*`). `frames` counts the framesets processed: a
played-back sensor drops frames once its pool (`frames_queue_size`, 16) is held in the queue.

Then the cost to other threads (`--gil-seconds`): the file plays back in real time (30 fps)
into an `L515Camera`, whose frame thread processes it, while this thread sleeps 5 ms at a
time, as the control loop's thread waits; prints the p99 and max oversleep [ms]
(`oversleep_*`), with alignment on and off. Pinned to one core; a loaded machine inflates
the p99.
"""

from __future__ import annotations

import argparse
import gc
import os
import tempfile
import time
from pathlib import Path

import numpy as np
import pyrealsense2 as rs

from vlaconf.drivers.l515 import L515Camera, L515Config, open_stream
from vlaconf.drivers.l515_frames import FramesetProcessor
from vlaconf.tests.drivers.test_l515 import SERIAL, SoftwareL515, record


def run(depth: tuple[int, int], frames: int, align: bool, bag: Path) -> tuple[list[float], list[float]]:
    sw = SoftwareL515(depth=depth)
    record(sw, bag, list(range(1, frames + 1)))
    ctx = rs.context()
    playback = ctx.load_device(str(bag))
    playback.set_real_time(False)
    cfg = L515Config(serial=SERIAL, depth_width=depth[0], depth_height=depth[1], queue_size=64, align=align)
    stream = open_stream(cfg, ctx)
    proc = FramesetProcessor(camera="scene", depth_scale=stream.info.depth_scale, align=align,
                             intrinsics=stream.info.color_intrinsics)
    total, aligned = [], []
    real_align = proc._align
    try:
        while (fs := stream.wait(1000)) is not None:
            t0 = time.perf_counter()
            out = proc.process(fs)
            t1 = time.perf_counter()
            if out is not None:
                total.append((t1 - t0) * 1e3)
                if real_align is not None:
                    t2 = time.perf_counter()
                    real_align.process(fs)
                    aligned.append((time.perf_counter() - t2) * 1e3)
    finally:
        stream.close()
        del playback
        gc.collect()
    return total, aligned


def oversleep(depth: tuple[int, int], frames: int, align: bool, bag: Path, seconds: float) -> list[float]:
    sw = SoftwareL515(depth=depth)
    record(sw, bag, list(range(1, frames + 1)), paced=True)
    ctx = rs.context()
    playback = ctx.load_device(str(bag))  # real time: 30 fps, as recorded, as from the camera
    cfg = L515Config(serial=SERIAL, depth_width=depth[0], depth_height=depth[1], align=align)
    cam = L515Camera(cfg, context=ctx)
    cam.start()
    late = []
    try:
        end = time.perf_counter() + seconds
        while time.perf_counter() < end:
            t0 = time.perf_counter()
            time.sleep(0.005)
            late.append((time.perf_counter() - t0 - 0.005) * 1e3)
        st = cam.stats
        print(f"  delivered={st.delivered} dropped_color={st.dropped_color} "
              f"latency_s={st.last_latency_s:.3f}")
    finally:
        cam.stop()
        del playback
        gc.collect()
    return late


def main() -> None:
    p = argparse.ArgumentParser()
    p.add_argument("--frames", type=int, default=60)
    p.add_argument("--depth", nargs="+", default=["640x480", "1024x768"])
    p.add_argument("--gil-seconds", type=float, default=2.0)
    p.add_argument("--one-core", action="store_true", help="pin the process (all its threads) to one core")
    args = p.parse_args()
    if args.one_core:
        os.sched_setaffinity(0, {min(os.sched_getaffinity(0))})
    with tempfile.TemporaryDirectory() as tmp:
        for size in args.depth:
            w, h = (int(x) for x in size.split("x"))
            total, aligned = run((w, h), args.frames, True, Path(tmp) / f"{size}.bag")
            print(f"process_{size}_p50_ms={np.percentile(total, 50):.2f} "
                  f"process_{size}_p99_ms={np.percentile(total, 99):.2f} frames={len(total)}")
            print(f"align_{size}_p50_ms={np.percentile(aligned, 50):.2f} "
                  f"align_{size}_p99_ms={np.percentile(aligned, 99):.2f}")
            total, _ = run((w, h), args.frames, False, Path(tmp) / f"{size}-raw.bag")
            print(f"align_off_{size}_p50_ms={np.percentile(total, 50):.2f} "
                  f"align_off_{size}_p99_ms={np.percentile(total, 99):.2f}")
            for align in (True, False):
                n = int(args.gil_seconds * 30) + 10
                late = oversleep((w, h), n, align, Path(tmp) / f"{size}-{align}.bag", args.gil_seconds)
                tag = f"{size}_align_{'on' if align else 'off'}"
                print(f"oversleep_{tag}_p99_ms={np.percentile(late, 99):.2f} "
                      f"oversleep_{tag}_max_ms={max(late):.2f}")


if __name__ == "__main__":
    main()
