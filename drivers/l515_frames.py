"""L515 frame processing: a librealsense frameset in, a `Frame` out (alignment, depth units,
timestamps, drop accounting). No device is opened here: `drivers/l515.py` opens the camera
and feeds its syncer's framesets to `FramesetProcessor.process`, and the tests feed
framesets from `pyrealsense2.software_device` sensors through exactly the same code.

Timestamps. librealsense stamps each frame in one of three domains:
- `global_time`: the camera's hardware clock mapped onto the host's Unix clock by
  librealsense (a running linear fit of device time against host time): the capture
  instant. The L515 driver turns it on (`global_time_enabled`, off by default on L515s).
- `system_time`: the host's Unix clock when the frame arrived (no device timestamp).
- `hardware_clock`: the camera's own clock since power-up, unrelated to the host's; the
  frame's `time_of_arrival` metadata (host Unix clock) is used instead.
Host-clock stamps (the last two) include the USB transfer, so ages read a few ms young;
they are counted in `host_stamped`. `Frame.timestamp` is the capture instant on the
loop's clock (`time.monotonic`, as `RealtimeClock` and the arm's states use): Unix time
minus the current offset between the two clocks, read when the frame is processed. A stamp
in the future (a clock step) is clamped to now, so a frame never looks younger than it
is; a stamp before the previous frame's is clamped to that one: timestamps never decrease.

Drops. `Frame.index` is the colour frame number. A gap in a stream's frame numbers is
counted in `dropped_color` / `dropped_depth` (frames the camera, USB or a full queue
lost). A frameset missing an enabled stream (the syncer found no partner) is counted in
`incomplete`, a frame whose number does not advance (late, or repeated) in `out_of_order`;
neither is published, so colour and depth of a `Frame` always come from one new capture.
"""

from __future__ import annotations

import logging
import math
import time
from collections.abc import Callable
from dataclasses import dataclass, replace
from typing import Any

import numpy as np
import pyrealsense2 as rs

from vlaconf.drivers.base import Frame
from vlaconf.sim.l515_model import Intrinsics

log = logging.getLogger(__name__)

__all__ = ["FramesetProcessor", "L515Stats", "capture_time_unix", "to_intrinsics"]

UNITS_RTOL = 1e-4  # depth units are floats on the wire: 0.00025 reads back as 0.000250000012


@dataclass(kw_only=True)
class L515Stats:
    """Counters of one L515 stream since `start()`; `L515Camera.stats` returns a copy."""

    framesets: int = 0  # framesets handed to the processor
    delivered: int = 0  # frames published to `latest`
    dropped_color: int = 0  # colour frame numbers never seen
    dropped_depth: int = 0  # depth frame numbers never seen
    incomplete: int = 0  # framesets missing colour, or depth when depth is on
    out_of_order: int = 0  # frames whose number did not advance (late or repeated)
    unit_mismatch: int = 0  # depth frames whose own units differ from the device's
    host_stamped: int = 0  # frames stamped on arrival by the host, not by the camera
    future_stamps: int = 0  # capture times after now, clamped to now
    stamp_regressions: int = 0  # capture times before the previous frame's, clamped to it
    wait_timeouts: int = 0  # waits of the frame thread that got nothing
    errors: int = 0  # framesets that raised while being processed
    last_latency_s: float = math.nan  # processing time minus capture time of the last frame [s]

    def snapshot(self) -> L515Stats:
        return replace(self)


def to_intrinsics(intr: Any) -> Intrinsics:
    """`pyrealsense2.intrinsics` -> the project's `Intrinsics` (pixels; model by librealsense name)."""
    c = [float(x) for x in intr.coeffs]
    return Intrinsics(width=int(intr.width), height=int(intr.height), fx=float(intr.fx), fy=float(intr.fy),
                      ppx=float(intr.ppx), ppy=float(intr.ppy), model=str(intr.model.name),
                      coeffs=(c[0], c[1], c[2], c[3], c[4]))


def capture_time_unix(frame: Any, now_unix: float) -> tuple[float, bool]:
    """Capture time of `frame` on the host's Unix clock [s], and whether the host stamped it.

    See the module docstring for the three domains; `now_unix` is the last resort for a
    hardware-clock frame without arrival metadata (software and played-back frames).
    """
    domain = frame.get_frame_timestamp_domain()
    if domain == rs.timestamp_domain.global_time:
        return float(frame.get_timestamp()) / 1e3, False
    if domain == rs.timestamp_domain.system_time:
        return float(frame.get_timestamp()) / 1e3, True
    toa = rs.frame_metadata_value.time_of_arrival
    if frame.supports_frame_metadata(toa):
        return float(frame.get_frame_metadata(toa)) / 1e3, True
    return now_unix, True


class FramesetProcessor:
    """Framesets -> `Frame`s for one camera, keeping the counters (one thread calls `process`).

    depth_scale: [m per Z16 count] read from the device, or None for a colour-only stream.
    align: reproject depth into the colour image (`rs.align(rs.stream.color)`), so depth has
    the colour stream's size and `intrinsics`; off, depth keeps its own size and geometry.
    monotonic, wall: the loop's clock and the host's Unix clock [s] (injectable for tests).
    """

    def __init__(self, *, camera: str, depth_scale: float | None, align: bool, intrinsics: Intrinsics,
                 monotonic: Callable[[], float] = time.monotonic, wall: Callable[[], float] = time.time):
        if align and depth_scale is None:
            raise ValueError("alignment needs a depth stream")
        self.camera = camera
        self.depth_scale = depth_scale
        self.intrinsics = intrinsics
        self.stats = L515Stats()
        self._align = rs.align(rs.stream.color) if align else None
        self._monotonic, self._wall = monotonic, wall
        self._last: dict[str, int | None] = {"color": None, "depth": None}
        self._last_ts = -math.inf

    def process(self, frames: Any) -> Frame | None:
        """One frameset from the syncer -> a `Frame`, or None when it is not published (counted)."""
        s = self.stats
        s.framesets += 1
        color = frames.get_color_frame()
        depth = frames.get_depth_frame() if self.depth_scale is not None else None
        color_new = self._advance("color", color)
        depth_new = self._advance("depth", depth)
        if not color or (self.depth_scale is not None and not depth):
            s.incomplete += 1
            return None
        if not color_new or (self.depth_scale is not None and not depth_new):
            return None  # counted in `out_of_order`
        if depth and not self._units_ok(depth):
            return None
        timestamp = self._timestamp(color)
        if self._align is not None:
            depth = self._align.process(frames).get_depth_frame()
        rgb = np.array(color.get_data(), dtype=np.uint8, copy=True)
        z16 = None if not depth else np.array(depth.get_data(), dtype=np.uint16, copy=True)
        s.delivered += 1
        return Frame(camera=self.camera, rgb=rgb, depth=z16, depth_scale=self.depth_scale or 0.0,
                     timestamp=timestamp, index=int(color.get_frame_number()), intrinsics=self.intrinsics)

    def _advance(self, stream: str, frame: Any) -> bool:
        """Drop accounting for one stream: True when `frame` is newer than the last one seen."""
        if not frame:
            return False
        n = int(frame.get_frame_number())
        last = self._last[stream]
        if last is not None and n <= last:
            self.stats.out_of_order += 1
            return False
        if last is not None:
            gap = n - last - 1
            if stream == "color":
                self.stats.dropped_color += gap
            else:
                self.stats.dropped_depth += gap
        self._last[stream] = n
        return True

    def _units_ok(self, depth: Any) -> bool:
        """The frame's own depth units (stamped by librealsense at capture) must be the device's.

        0 means the frame carries none (pyrealsense2 2.54's software frames): the device's
        scale applies, but alignment cannot project such a frame and it is refused.
        """
        assert self.depth_scale is not None
        units = float(depth.as_depth_frame().get_units())
        if units == 0.0 and self._align is None:
            return True
        if math.isclose(units, self.depth_scale, rel_tol=UNITS_RTOL):
            return True
        self.stats.unit_mismatch += 1
        if self.stats.unit_mismatch == 1:
            log.error("camera %r: depth frame %d has units %g m, the device reports %g m; frames refused",
                      self.camera, depth.get_frame_number(), units, self.depth_scale)
        return False

    def _timestamp(self, color: Any) -> float:
        """Capture time of the frameset on the loop's clock [s] (module docstring)."""
        now_mono, now_unix = self._monotonic(), self._wall()
        unix, host = capture_time_unix(color, now_unix)
        ts = unix - now_unix + now_mono
        s = self.stats
        s.host_stamped += host
        if ts > now_mono:
            s.future_stamps += 1
            ts = now_mono
        if ts < self._last_ts:
            s.stamp_regressions += 1
            ts = self._last_ts
        self._last_ts = ts
        s.last_latency_s = now_mono - ts
        return ts
