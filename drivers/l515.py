"""Intel RealSense L515 on `pyrealsense2` 2.54 (the last SDK line with L515 code): `Camera` protocol.

Streams: colour RGB8 1280x720 at 30 fps and Z16 depth at 30 fps (640x480 by default),
depth aligned to colour by librealsense (`rs.align`), depth units read from the device's
depth sensor (0.00025 m per count on an L515). Any other size, rate or alignment is a
config value (`L515Config`), checked when loaded and again against the modes the device
itself lists when it is opened.

Opening (this file) and processing (`drivers/l515_frames.py`) are separate. Opening finds
the camera in a librealsense context (by serial number, or the only L515 connected),
picks the two stream profiles, turns on librealsense's global time (the camera's clock
mapped onto the host's), opens the depth and colour sensors and starts both into one
`rs.syncer`, which pairs frames by timestamp (the same matcher `rs.pipeline` uses). The
frame thread waits on the syncer (librealsense releases the GIL while waiting), hands
each frameset to `FramesetProcessor` and publishes the newest `Frame` under a lock;
`latest(max_age)` never blocks for a new one. Timestamps and drop counters are described
in `drivers/l515_frames.py`; `stats` returns a copy of the counters.

Every failure at start is a `DriverError` that says what is wrong: no L515 connected,
no camera with the configured serial (listing the connected ones), two L515s and no
serial, a mode the camera does not offer (listing the ones it does), a sensor that
will not open (busy, or no permission: see the udev notes in docs/hardware.md).
"""

from __future__ import annotations

import atexit
import logging
import threading
from dataclasses import dataclass
from pathlib import Path
from typing import Annotated, Any

import pyrealsense2 as rs
from pydantic import Field, model_validator

from vlaconf.configs.loader import StrictModel, load_model
from vlaconf.drivers.base import DriverError, Frame, fresh
from vlaconf.drivers.l515_frames import FramesetProcessor, L515Stats, to_intrinsics
from vlaconf.sim.l515_model import Intrinsics

log = logging.getLogger(__name__)

__all__ = ["L515Camera", "L515Config", "L515Stats", "L515Stream", "StreamInfo", "load_l515_config",
           "open_stream", "select_device"]


class L515Config(StrictModel):
    """The L515's streams; validated on load (`load_l515_config`), modes checked again on open."""

    # None opens the only L515 connected (two connected is an error naming both serials).
    serial: Annotated[str, Field(min_length=1)] | None = None
    # The L515's colour default and the scene camera's stream size (configs/tasks/*.yaml).
    color_width: Annotated[int, Field(gt=0, le=1920)] = 1280
    color_height: Annotated[int, Field(gt=0, le=1080)] = 720
    # One rate for both streams, so the syncer pairs every colour frame with a depth frame.
    # The L515's depth modes are 30 fps; which colour rates exist is checked on the device.
    fps: Annotated[int, Field(gt=0, le=60)] = 30
    depth: bool = True
    # 640x480 is the L515's default depth mode; 1024x768 has 2.6x the pixels to align.
    depth_width: Annotated[int, Field(gt=0, le=1024)] = 640
    depth_height: Annotated[int, Field(gt=0, le=768)] = 480
    # Depth reprojected into the colour image: policies and recordings index both alike.
    align: bool = True
    # Framesets the syncer holds for the frame thread. `latest` wants the newest: a deeper
    # queue only adds latency; overflow drops the oldest and shows as frame-number gaps.
    queue_size: Annotated[int, Field(ge=1, le=64)] = 2
    # librealsense maps the camera clock onto the host's (off by default on L515s): frames
    # carry their capture time rather than their USB arrival time.
    global_time: bool = True
    # The frame thread's wait on the syncer [ms]: bounds how long stop() takes.
    wait_timeout_ms: Annotated[int, Field(ge=10, le=5000)] = 200

    @model_validator(mode="after")
    def _align_needs_depth(self) -> L515Config:
        if self.align and not self.depth:
            raise ValueError("align needs depth: true (there is no depth to align)")
        return self

    @property
    def color_mode(self) -> tuple[int, int, int]:
        return self.color_width, self.color_height, self.fps

    @property
    def depth_mode(self) -> tuple[int, int, int]:
        return self.depth_width, self.depth_height, self.fps


def load_l515_config(path: str | Path | None = None) -> L515Config:
    """The config in YAML file `path` (a `ConfigError` names the file and key), or the defaults."""
    return L515Config() if path is None else load_model(L515Config, Path(path))


def _describe(dev: Any) -> str:
    name = dev.get_info(rs.camera_info.name).replace("\n", " ")
    serial = dev.get_info(rs.camera_info.serial_number) if dev.supports(rs.camera_info.serial_number) else "?"
    return f"{name} #{serial}"


def select_device(devices: Any, serial: str | None) -> Any:
    """The L515 among `devices` (an `rs.device_list` or a list) with `serial`, or the only one."""
    found = list(devices)
    seen = ", ".join(_describe(d) for d in found) or "none"
    if serial is not None:
        match = [d for d in found if d.supports(rs.camera_info.serial_number)
                 and d.get_info(rs.camera_info.serial_number) == serial]
        if not match:
            raise DriverError(f"no RealSense camera with serial {serial!r} (connected: {seen})")
        if "L515" not in match[0].get_info(rs.camera_info.name):
            raise DriverError(f"camera {serial!r} is a {_describe(match[0])}, not an L515")
        return match[0]
    l515 = [d for d in found if "L515" in d.get_info(rs.camera_info.name)]
    if not l515:
        raise DriverError(f"no RealSense L515 connected (connected: {seen}); check the USB 3 cable, "
                          "the udev rules (docs/hardware.md) and `rs-enumerate-devices`")
    if len(l515) > 1:
        raise DriverError(f"{len(l515)} L515 cameras connected ({', '.join(map(_describe, l515))}): "
                          "set `serial` in the camera config")
    return l515[0]


def _find_profile(dev: Any, stream: Any, fmt: Any, mode: tuple[int, int, int]) -> tuple[Any, Any]:
    """(sensor, video stream profile) of `dev` for `stream` in `fmt` at (width, height, fps)."""
    offered: set[tuple[int, int, int]] = set()
    for sensor in dev.query_sensors():
        for p in sensor.get_stream_profiles():
            if p.stream_type() != stream or p.format() != fmt or not p.is_video_stream_profile():
                continue
            vp = p.as_video_stream_profile()
            m = (vp.width(), vp.height(), p.fps())
            if m == mode:
                return sensor, vp
            offered.add(m)
    modes = ", ".join(f"{w}x{h}@{f}" for w, h, f in sorted(offered)) or "none"
    raise DriverError(f"{_describe(dev)}: {stream.name} {mode[0]}x{mode[1]} {fmt.name} at {mode[2]} fps is "
                      f"not a mode of this camera ({stream.name} {fmt.name} modes: {modes})")


@dataclass(frozen=True, kw_only=True)
class StreamInfo:
    """What the opened camera reports about itself."""

    device: str  # name and serial
    depth_scale: float | None  # [m per Z16 count]; None without depth
    color_intrinsics: Intrinsics
    depth_intrinsics: Intrinsics | None


@dataclass(kw_only=True)
class L515Stream:
    """An opened, streaming camera: its sensors feed `syncer`; `close()` stops and closes them."""

    info: StreamInfo
    syncer: Any
    sensors: list[Any]

    @property
    def device(self) -> str:
        return self.info.device

    def wait(self, timeout_ms: int) -> Any | None:
        ok, frames = self.syncer.try_wait_for_frames(timeout_ms)
        return frames if ok else None

    def close(self) -> None:
        for sensor in self.sensors:
            for step in (sensor.stop, sensor.close):
                try:
                    step()
                except RuntimeError as exc:  # already stopped (a played-back file ended, unplugged)
                    log.debug("%s: %s: %s", self.device, step.__name__, exc)


def _set_global_time(sensor: Any, on: bool, device: str) -> None:
    opt = rs.option.global_time_enabled
    if sensor.supports(opt) and not sensor.is_option_read_only(opt):
        try:
            sensor.set_option(opt, 1.0 if on else 0.0)
        except RuntimeError as exc:
            log.warning("%s: cannot set global time to %s: %s", device, on, exc)


def open_stream(config: L515Config, context: Any) -> L515Stream:
    """Find, configure and start the camera in `context` (an `rs.context`); see the module docstring."""
    try:
        devices = context.query_devices()
    except RuntimeError as exc:
        raise DriverError(f"librealsense cannot list devices: {exc} (libusb-1.0-0 installed?)") from exc
    dev = select_device(devices, config.serial)
    name = _describe(dev)
    wanted = [_find_profile(dev, rs.stream.color, rs.format.rgb8, config.color_mode)]
    if config.depth:
        wanted.append(_find_profile(dev, rs.stream.depth, rs.format.z16, config.depth_mode))
    depth_scale = None
    if config.depth:
        depth_sensor = wanted[1][0]
        if not depth_sensor.is_depth_sensor():
            raise DriverError(f"{name}: its depth stream's sensor reports no depth units")
        depth_scale = float(depth_sensor.as_depth_sensor().get_depth_scale())
        if not 0.0 < depth_scale < 1.0:
            raise DriverError(f"{name}: implausible depth units {depth_scale} m per count")
    by_sensor: dict[str, tuple[Any, list[Any]]] = {}
    for sensor, profile in wanted:  # a sensor may carry both streams; its Python objects differ per query
        by_sensor.setdefault(sensor.get_info(rs.camera_info.name), (sensor, []))[1].append(profile)
    syncer = rs.syncer(config.queue_size)
    info = StreamInfo(device=name, depth_scale=depth_scale,
                      color_intrinsics=to_intrinsics(wanted[0][1].get_intrinsics()),
                      depth_intrinsics=to_intrinsics(wanted[1][1].get_intrinsics()) if config.depth else None)
    stream = L515Stream(info=info, syncer=syncer, sensors=[])
    try:  # all open, then all start: the streams begin together (a played-back file starts on the first)
        for sensor, profiles in by_sensor.values():
            _set_global_time(sensor, config.global_time, name)
            sensor.open(profiles if len(profiles) > 1 else profiles[0])
            stream.sensors.append(sensor)
        for sensor in stream.sensors:
            sensor.start(syncer)
    except RuntimeError as exc:
        stream.close()
        raise DriverError(f"{name}: cannot start streaming: {exc} (another process using the camera, "
                          "or no permission on its USB device: see docs/hardware.md)") from exc
    return stream


class L515Camera:
    """`Camera` on an L515 (module docstring). Intrinsics and depth scale are known after `start()`.

    context: the librealsense context to find the camera in (default: a new one, which sees
    the USB cameras); tests pass one holding a software or played-back device.
    """

    def __init__(self, config: L515Config, *, name: str = "scene", context: Any = None):
        self._config = config
        self._name = name
        self._context = context
        self._lock = threading.Lock()
        self._frame: Frame | None = None
        self._stats = L515Stats()
        self._info: StreamInfo | None = None  # kept after stop(): what the camera reported
        self._stream: L515Stream | None = None
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None

    @property
    def name(self) -> str:
        return self._name

    @property
    def config(self) -> L515Config:
        return self._config

    @property
    def stats(self) -> L515Stats:
        """A copy of the counters (see `drivers/l515_frames.py`)."""
        with self._lock:
            return self._stats.snapshot()

    @property
    def depth_scale(self) -> float | None:
        """[m per Z16 count] as the device reports it; None before `start()` or without depth."""
        return None if self._info is None else self._info.depth_scale

    @property
    def intrinsics(self) -> Intrinsics | None:
        """Of the colour stream (and of aligned depth); None before `start()`."""
        return None if self._info is None else self._info.color_intrinsics

    @property
    def depth_intrinsics(self) -> Intrinsics | None:
        """Of the raw depth stream (the geometry of `Frame.depth` when `align` is off)."""
        return None if self._info is None else self._info.depth_intrinsics

    def start(self) -> None:
        """Open the camera and start the frame thread; a `DriverError` says why it cannot."""
        if self._thread is not None:
            return
        stream = open_stream(self._config, self._context if self._context is not None else rs.context())
        info = stream.info
        try:
            processor = FramesetProcessor(camera=self._name, depth_scale=info.depth_scale,
                                          align=self._config.align, intrinsics=info.color_intrinsics)
        except BaseException:
            stream.close()
            raise
        log.info("camera %r: %s, colour %dx%d, depth %s at %d fps, %g m per count", self._name, stream.device,
                 self._config.color_width, self._config.color_height,
                 f"{self._config.depth_width}x{self._config.depth_height}" if self._config.depth else "off",
                 self._config.fps, info.depth_scale or 0.0)
        with self._lock:
            self._stream, self._info, self._frame, self._stats = stream, info, None, L515Stats()
        self._stop.clear()
        self._thread = threading.Thread(target=self._run, args=(stream, processor), name=f"l515-{self._name}",
                                        daemon=True)
        self._thread.start()
        # A frame thread still inside librealsense at interpreter exit aborts the process
        # ("terminate called without an active exception"): stop first, whoever forgot to.
        atexit.register(self.stop)

    def stop(self) -> None:
        atexit.unregister(self.stop)
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=5.0)
            self._thread = None
        if self._stream is not None:
            self._stream.close()
            self._stream = None  # librealsense's objects go now, not at interpreter exit

    async def latest(self, max_age: float) -> Frame:
        """The newest frame; `StaleFrameError` if none yet, or if it was captured over `max_age` [s] ago."""
        with self._lock:
            frame = self._frame
        return fresh(frame, self._name, max_age)

    def _run(self, stream: L515Stream, processor: FramesetProcessor) -> None:
        timeout = self._config.wait_timeout_ms
        while not self._stop.is_set():
            frame = self._next(stream, processor, timeout)
            with self._lock:
                if frame is not None:
                    self._frame = frame
                self._stats = processor.stats.snapshot()

    def _next(self, stream: L515Stream, processor: FramesetProcessor, timeout_ms: int) -> Frame | None:
        """Wait for one frameset and process it; it goes back to librealsense's pool on return."""
        frames = stream.wait(timeout_ms)
        if frames is None:
            processor.stats.wait_timeouts += 1
            return None
        try:
            return processor.process(frames)
        except Exception:  # the thread must outlive a bad frameset; counted, the first one logged
            processor.stats.errors += 1
            if processor.stats.errors == 1:
                log.exception("camera %r: frameset %d failed", self._name, processor.stats.framesets)
            return None
