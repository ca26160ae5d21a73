"""`Camera` over zenoh: frames published by another process (the HIL server, a camera node).

Subscribes to one key (e.g. `vlaconf/fr3/sim/camera/scene`) carrying
`vlaconf.sim.hil_server.encode_frame` payloads and keeps the newest frame.
Timestamps: the publisher stamps the capture on the Unix clock (`wall_time`);
the frame's `timestamp` is that instant on this host's monotonic clock, so ages
are right on one host and need synchronised clocks (PTP/chrony) across hosts.
Gaps in `index` are counted as drops; malformed payloads are dropped and counted.
"""

from __future__ import annotations

import logging
import threading
import time
from typing import Any

import zenoh

from vlaconf.drivers.base import Frame, fresh
from vlaconf.sim.hil_protocol import decode_frame

log = logging.getLogger(__name__)


class ZenohCamera:
    def __init__(self, session: zenoh.Session, key: str, *, name: str):
        self._session = session
        self._key = key
        self._name = name
        self._lock = threading.Lock()
        self._frame: Frame | None = None
        self._sub: Any = None
        self.received = 0
        self.dropped = 0
        self.malformed = 0

    @property
    def name(self) -> str:
        return self._name

    def start(self) -> None:
        if self._sub is None:
            self._sub = self._session.declare_subscriber(self._key, self._on_sample)

    def stop(self) -> None:
        if self._sub is not None:
            self._sub.undeclare()
            self._sub = None

    async def latest(self, max_age: float) -> Frame:
        with self._lock:
            frame = self._frame
        return fresh(frame, self._name, max_age)

    def _on_sample(self, sample: zenoh.Sample) -> None:
        try:
            d = decode_frame(sample.payload.to_bytes())
        except (ValueError, KeyError, TypeError) as exc:
            self.malformed += 1
            if self.malformed == 1:
                log.warning("camera %r: dropping malformed frame on %s: %s", self._name, self._key, exc)
            return
        mono = time.monotonic() - max(0.0, time.time() - d.wall_time)
        frame = Frame(camera=self._name, rgb=d.rgb, depth=d.depth, depth_scale=d.depth_scale,
                      timestamp=mono, index=d.index)
        with self._lock:
            prev = self._frame
            if prev is not None and frame.index <= prev.index:
                return  # late or duplicate
            if prev is not None:
                self.dropped += frame.index - prev.index - 1
            self._frame = frame
            self.received += 1
