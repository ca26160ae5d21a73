"""The L515 driver against `pyrealsense2.software_device`: a librealsense device with an L515's
sensors (Z16 depth with depth units, RGB8 colour, intrinsics, depth-to-colour extrinsics)
whose frames are injected with `on_video_frame` and reach `L515Camera` through the same
context lookup, sensor opening, syncer and `FramesetProcessor` as a USB camera's.

pyrealsense2 2.54.2 leaves the depth units of Python-made software frames unset (fixed
upstream after 2.54, librealsense PR #12196), and `rs.align` needs them. The alignment
tests therefore record the software device with `rs.recorder` and play the file back
(`rs.context.load_device`): played-back depth frames carry the recorded sensor's units, as
frames from a camera do. Everything else runs on the live software device.
"""

from __future__ import annotations

import asyncio
import gc
import math
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pyrealsense2 as rs
import pytest

from vlaconf.configs.loader import ConfigError
from vlaconf.drivers.base import Camera, DriverError, Frame, StaleFrameError
from vlaconf.drivers.l515 import L515Camera, L515Config, load_l515_config, select_device

SERIAL = "f0000001"
NEAR, FAR = 1.0, 2.0  # [m] the left and right halves of the injected depth image
FPS = 30
PERIOD_MS = 1000.0 / FPS


class SoftwareL515:
    """A software device shaped like an L515 (serial, depth units, streams, intrinsics)."""

    def __init__(self, *, serial: str = SERIAL, name: str = "Intel RealSense L515",
                 depth_units: float = 0.00025, color: tuple[int, int] = (1280, 720),
                 depth: tuple[int, int] = (640, 480)):
        self.dev = rs.software_device()
        self.dev.register_info(rs.camera_info.name, name)
        self.dev.register_info(rs.camera_info.serial_number, serial)
        self.depth_units = depth_units
        self.depth_sensor = self.dev.add_sensor("L500 Depth Sensor")
        self.depth_sensor.add_read_only_option(rs.option.depth_units, depth_units)
        self.color_sensor = self.dev.add_sensor("RGB Camera")
        # Depth sees a little wider than colour (tan of the half angle 0.727 > 0.711), as on an L515.
        self.depth_profile = self.depth_sensor.add_video_stream(
            _video_stream(rs.stream.depth, 0, depth, rs.format.z16, 2, f=440.0 * depth[0] / 640), True)
        self.color_profile = self.color_sensor.add_video_stream(
            _video_stream(rs.stream.color, 1, color, rs.format.rgb8, 3, f=900.0 * color[0] / 1280), True)
        same = rs.extrinsics()
        same.rotation, same.translation = [1, 0, 0, 0, 1, 0, 0, 0, 1], [0, 0, 0]
        self.depth_profile.register_extrinsics_to(self.color_profile, same)
        self.dev.create_matcher(rs.matchers.default)
        dw, dh = depth
        self.depth_image = np.full((dh, dw), round(NEAR / depth_units), np.uint16)
        self.depth_image[:, dw // 2:] = round(FAR / depth_units)
        cw, ch = color
        self.color_image = np.zeros((ch, cw, 3), np.uint8)
        self.color_image[..., 0] = 200
        self.color_image[:, cw // 2:, 2] = 100

    def context(self) -> Any:
        ctx = rs.context()
        self.dev.add_to(ctx)
        return ctx

    def inject(self, n: int, ts_ms: float, *, streams: str = "dc",
               domain: Any = rs.timestamp_domain.global_time) -> None:
        """Frame number `n` of each stream in `streams` ("d" depth, "c" colour), stamped `ts_ms`."""
        for key, sensor, profile, image in (("d", self.depth_sensor, self.depth_profile, self.depth_image),
                                            ("c", self.color_sensor, self.color_profile, self.color_image)):
            if key in streams:
                f = rs.software_video_frame()
                f.pixels = image
                f.bpp = image.itemsize * (image.shape[2] if image.ndim == 3 else 1)
                f.stride = image.shape[1] * f.bpp
                f.timestamp, f.domain, f.frame_number = ts_ms, domain, n
                f.profile = profile.as_video_stream_profile()
                sensor.on_video_frame(f)


def _video_stream(kind: Any, uid: int, size: tuple[int, int], fmt: Any, bpp: int, *, f: float) -> Any:
    w, h = size
    s = rs.video_stream()
    s.type, s.index, s.uid, s.width, s.height, s.fps, s.bpp, s.fmt = kind, 0, uid, w, h, FPS, bpp, fmt
    intr = rs.intrinsics()
    intr.width, intr.height, intr.fx, intr.fy, intr.ppx, intr.ppy = w, h, f, f, w / 2, h / 2
    intr.model, intr.coeffs = rs.distortion.none, [0.0] * 5
    s.intrinsics = intr
    return s


def now_ms() -> float:
    return time.time() * 1e3


def wait_for(cam: L515Camera, delivered: int = 0, framesets: int = 0, timeout: float = 5.0) -> None:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        s = cam.stats
        if s.delivered >= delivered and s.framesets >= framesets:
            return
        time.sleep(0.005)
    raise AssertionError(f"camera did not get there in {timeout} s: {cam.stats}")


def latest(cam: L515Camera, max_age: float) -> Frame:
    return asyncio.run(cam.latest(max_age))


def config(**kw: Any) -> L515Config:
    return L515Config(serial=SERIAL, **kw)


@pytest.fixture
def sw() -> SoftwareL515:
    return SoftwareL515()


@pytest.fixture
def live(sw: SoftwareL515) -> Iterator[tuple[SoftwareL515, L515Camera]]:
    """The camera on the live software device, depth unaligned (its frames carry no units)."""
    cam = L515Camera(config(align=False, queue_size=16), context=sw.context())
    cam.start()
    yield sw, cam
    cam.stop()


def stream_steady(sw: SoftwareL515, cam: L515Camera, numbers: list[int]) -> None:
    """Inject frames `numbers`, stamped 30 fps apart and up to now, each processed before the next.

    The syncer pairs frames by timestamp within half a period: stamps closer than the
    camera's cadence would pair colour n with depth n + 1.
    """
    t0 = now_ms() - (max(numbers) + 1) * PERIOD_MS
    for n in numbers:
        before = cam.stats.framesets
        sw.inject(n, t0 + n * PERIOD_MS)
        wait_for(cam, framesets=before + 1)


# --- alignment (recorded, played back) -------------------------------------------------


def record(sw: SoftwareL515, path: Path, numbers: list[int], *, paced: bool = False) -> None:
    """Record software frames `numbers` (30 fps stamps) to a librealsense .bag at `path`.

    A real-time playback replays the recording's own cadence: `paced` records at 30 fps
    (the tests play back as fast as frames are taken, and need not wait).
    """
    rec = rs.recorder(str(path), sw.dev, False)
    sensors = rec.query_sensors()
    for s in sensors:
        s.open(s.get_stream_profiles()[0])
        s.start(lambda f: None)
    t0 = now_ms()
    for n in numbers:
        if paced:
            time.sleep(max(0.0, (t0 + n * PERIOD_MS - now_ms()) / 1e3))
        sw.inject(n, t0 + n * PERIOD_MS)
    for s in sensors:
        s.stop()
        s.close()
    del rec, sensors, s
    gc.collect()  # the recorder writes the bag's index when it is destroyed


@pytest.fixture
def played(sw: SoftwareL515, tmp_path: Path) -> Iterator[L515Camera]:
    path = tmp_path / "l515.bag"
    record(sw, path, list(range(1, 9)))
    ctx = rs.context()
    playback = ctx.load_device(str(path))  # the context lists it only while this reference lives
    playback.set_real_time(False)  # as fast as the frame thread takes them
    cam = L515Camera(config(queue_size=32), context=ctx)
    cam.start()
    yield cam
    cam.stop()
    del playback


def test_aligned_frame_shapes_units_and_geometry(played: L515Camera) -> None:
    wait_for(played, delivered=5)
    f = latest(played, max_age=60.0)  # played back: stamps are the recording's
    assert isinstance(played, Camera)
    assert f.rgb.shape == (720, 1280, 3) and f.rgb.dtype == np.uint8
    assert f.depth is not None and f.depth.shape == (720, 1280) and f.depth.dtype == np.uint16
    assert f.depth_scale == pytest.approx(0.00025, rel=1e-6) == played.depth_scale
    assert f.intrinsics == played.intrinsics and f.intrinsics is not None
    assert (f.intrinsics.width, f.intrinsics.height, f.intrinsics.fx) == (1280, 720, pytest.approx(900.0))
    assert played.depth_intrinsics is not None and played.depth_intrinsics.width == 640
    assert np.all(f.rgb[..., 0] == 200) and np.all(f.rgb[:, 640:, 2] == 100)
    metres = f.depth.astype(np.float64) * f.depth_scale
    assert np.mean(f.depth > 0) > 0.99  # depth sees wider than colour: nearly every pixel has depth
    # Same optical centre: the near/far edge at depth column 320 lands on colour column 640.
    rows = slice(100, 620)
    assert np.allclose(metres[rows, 20:636], NEAR, atol=1e-3)
    assert np.allclose(metres[rows, 644:1260], FAR, atol=1e-3)
    s = played.stats
    assert s.unit_mismatch == 0 and s.errors == 0 and s.dropped_color == 0


def test_live_frames_without_units_are_refused_for_alignment(sw: SoftwareL515) -> None:
    """A depth frame librealsense cannot project is never published as aligned depth."""
    cam = L515Camera(config(), context=sw.context())
    cam.start()
    try:
        stream_steady(sw, cam, [1, 2, 3, 4])
        s = cam.stats
        assert s.delivered == 0 and s.unit_mismatch >= 2
        with pytest.raises(StaleFrameError):
            latest(cam, 1.0)
    finally:
        cam.stop()


# --- live software device --------------------------------------------------------------


def test_depth_scale_is_read_from_the_device() -> None:
    sw = SoftwareL515(depth_units=0.001)  # a D400's unit: nothing may assume the L515's
    cam = L515Camera(config(align=False), context=sw.context())
    cam.start()
    try:
        assert cam.depth_scale == pytest.approx(0.001)
        stream_steady(sw, cam, [1, 2, 3])
        f = latest(cam, 1.0)
        assert f.depth_scale == pytest.approx(0.001)
        assert f.depth is not None and f.depth.shape == (480, 640)
        assert f.depth[0, 0] * f.depth_scale == pytest.approx(NEAR)
    finally:
        cam.stop()


def test_timestamps_are_capture_times_on_the_monotonic_clock(live: tuple[SoftwareL515, L515Camera]) -> None:
    sw, cam = live
    stamps, offsets = [], []
    t0 = now_ms() - 50 * PERIOD_MS  # captured in the past, 30 fps apart, stamped by "global time"
    for n in range(1, 11):
        before = cam.stats
        sw.inject(n, t0 + n * PERIOD_MS)
        if n == 1:  # the syncer passes the first colour and depth frames apart
            wait_for(cam, framesets=before.framesets + 1)
        else:
            wait_for(cam, delivered=before.delivered + 1)
            f = latest(cam, 5.0)
            assert f.index == n
            stamps.append(f.timestamp)
            offsets.append(f.timestamp - ((t0 + n * PERIOD_MS) / 1e3 - time.time() + time.monotonic()))
    assert np.all(np.diff(stamps) > 0)
    assert np.allclose(np.diff(stamps), PERIOD_MS / 1e3, atol=1e-3)
    assert max(abs(o) for o in offsets) < 0.02  # the Unix -> monotonic mapping
    s = cam.stats
    assert s.host_stamped == 0 and s.future_stamps == 0 and s.stamp_regressions == 0
    assert s.last_latency_s == pytest.approx(time.monotonic() - stamps[-1], abs=0.5)


def test_future_and_backward_stamps_are_clamped_and_counted(sw: SoftwareL515) -> None:
    cam = L515Camera(config(depth=False, align=False, queue_size=16), context=sw.context())
    cam.start()
    try:
        t = now_ms()
        for n, ts in ((1, t - 100), (2, t - 50), (3, t - 80), (4, t + 10_000)):
            sw.inject(n, ts, streams="c")
            wait_for(cam, delivered=n)
            stamp = latest(cam, 60.0).timestamp
            if n == 2:
                second = stamp
            if n == 3:
                assert stamp == second  # never earlier than the frame before
            if n == 4:
                assert stamp <= time.monotonic()  # a frame never looks younger than now
        s = cam.stats
        assert (s.stamp_regressions, s.future_stamps) == (1, 1)
    finally:
        cam.stop()


def test_hardware_clock_frames_are_stamped_on_arrival(sw: SoftwareL515) -> None:
    cam = L515Camera(config(depth=False, align=False), context=sw.context())
    cam.start()
    try:
        sw.color_sensor.set_metadata(rs.frame_metadata_value.time_of_arrival, int(now_ms() - 30))
        sw.inject(1, 123456.0, streams="c", domain=rs.timestamp_domain.hardware_clock)
        wait_for(cam, delivered=1)
        age = time.monotonic() - latest(cam, 1.0).timestamp
        assert 0.025 < age < 2.0  # arrival metadata, not the device's clock (123 s after power-up)
        assert cam.stats.host_stamped == 1
    finally:
        cam.stop()


def test_hardware_clock_frames_without_arrival_time_are_stamped_when_processed(sw: SoftwareL515) -> None:
    """Played-back and software frames carry no arrival metadata: the host's clock on processing."""
    cam = L515Camera(config(depth=False, align=False), context=sw.context())
    cam.start()
    try:
        before = time.monotonic()
        sw.inject(1, 123456.0, streams="c", domain=rs.timestamp_domain.hardware_clock)
        wait_for(cam, delivered=1)
        assert before <= latest(cam, 1.0).timestamp <= time.monotonic()
        assert cam.stats.host_stamped == 1
    finally:
        cam.stop()


def test_injected_drops_are_counted(live: tuple[SoftwareL515, L515Camera]) -> None:
    sw, cam = live
    t0 = now_ms() - 20 * PERIOD_MS
    # colour and depth both lose 4 and 5; colour loses 8 alone, depth 10 alone
    for n, streams in ((1, "dc"), (2, "dc"), (3, "dc"), (6, "dc"), (7, "dc"), (8, "d"), (9, "dc"),
                       (10, "c"), (11, "dc"), (12, "dc")):
        sw.inject(n, t0 + n * PERIOD_MS, streams=streams)
    wait_for(cam, delivered=7)  # 2, 3, 6, 7, 9, 11, 12
    time.sleep(0.05)
    s = cam.stats
    assert s.delivered == 7 and s.future_stamps == 0
    assert (s.dropped_color, s.dropped_depth) == (3, 3)
    assert s.incomplete >= 3  # the first frames (the syncer is still learning) and 8, 10
    assert latest(cam, 5.0).index == 12
    before = s.delivered
    sw.inject(12, t0 + 12 * PERIOD_MS, streams="c")  # a repeat and a late pair: counted, never published
    sw.inject(5, t0 + 5 * PERIOD_MS)
    sw.inject(13, t0 + 13 * PERIOD_MS)
    wait_for(cam, delivered=before + 1)
    s = cam.stats
    assert s.out_of_order >= 3 and s.delivered == before + 1 and latest(cam, 5.0).index == 13
    assert (s.dropped_color, s.dropped_depth) == (3, 3)


def test_stale_frames_raise_naming_the_age(live: tuple[SoftwareL515, L515Camera]) -> None:
    sw, cam = live
    with pytest.raises(StaleFrameError, match="'scene'.*inf ms old"):
        latest(cam, 0.1)  # nothing yet
    stream_steady(sw, cam, [1, 2])
    wait_for(cam, delivered=1)
    assert latest(cam, 1.0).index == 2
    time.sleep(0.35)
    with pytest.raises(StaleFrameError) as err:
        latest(cam, 0.3)
    assert err.value.camera == "scene" and 0.35 < err.value.age_s < 5.0 and err.value.max_age_s == 0.3
    assert "ms old (limit 300.0 ms)" in str(err.value)
    assert cam.stats.wait_timeouts >= 1


# --- config and device errors ----------------------------------------------------------


@pytest.mark.parametrize(("text", "key", "msg"), [
    ("fps: 0\n", "fps", "greater than 0"),
    ("depth: false\n", "", "align needs depth"),
    ("queue_size: 100\n", "queue_size", "less than or equal to 64"),
    ("color_width: 4096\n", "color_width", "less than or equal to 1920"),
    ("serial: ''\n", "serial", "at least 1 character"),
    ("exposure: 3\n", "exposure", "unknown key"),
])
def test_bad_config_is_refused_on_load(tmp_path: Path, text: str, key: str, msg: str) -> None:
    path = tmp_path / "l515.yaml"
    path.write_text(text)
    with pytest.raises(ConfigError, match=msg) as err:
        load_l515_config(path)
    assert err.value.key == key and err.value.path == str(path)


def test_config_defaults_and_file(tmp_path: Path) -> None:
    d = load_l515_config()
    assert (d.color_mode, d.depth_mode, d.align, d.serial) == ((1280, 720, 30), (640, 480, 30), True, None)
    path = tmp_path / "l515.yaml"
    path.write_text("serial: '0123'\ndepth_width: 1024\ndepth_height: 768\n")
    assert load_l515_config(path).depth_mode == (1024, 768, 30)


def test_wrong_serial_names_the_connected_cameras(sw: SoftwareL515) -> None:
    cam = L515Camera(L515Config(serial="nope"), context=sw.context())
    expected = rf"no RealSense camera with serial 'nope' \(connected: .*L515 #{SERIAL}\)"
    with pytest.raises(DriverError, match=expected):
        cam.start()


def test_no_l515_and_two_l515s() -> None:
    d435 = SoftwareL515(serial="123", name="Intel RealSense D435")
    with pytest.raises(DriverError, match="no RealSense L515 connected .*D435 #123"):
        select_device([d435.dev], None)
    with pytest.raises(DriverError, match="is a .*D435 #123, not an L515"):
        select_device([d435.dev], "123")
    a, b = SoftwareL515(serial="a1"), SoftwareL515(serial="b2")
    with pytest.raises(DriverError, match="2 L515 cameras connected .*#a1.*#b2.*set `serial`"):
        select_device([a.dev, b.dev], None)
    assert select_device([d435.dev, b.dev], None).get_info(rs.camera_info.serial_number) == "b2"


def test_unsupported_mode_lists_the_camera_modes(sw: SoftwareL515) -> None:
    cam = L515Camera(config(depth_width=1024, depth_height=768), context=sw.context())
    with pytest.raises(DriverError, match=r"depth 1024x768 z16 at 30 fps is not a mode .*modes: 640x480@30\)"):
        cam.start()
    cam = L515Camera(config(fps=60), context=sw.context())
    with pytest.raises(DriverError, match=r"color 1280x720 rgb8 at 60 fps .*modes: 1280x720@30\)"):
        cam.start()


def test_stop_releases_the_sensors_for_a_second_start(sw: SoftwareL515) -> None:
    ctx = sw.context()
    for _ in range(2):
        cam = L515Camera(config(align=False), context=ctx)
        cam.start()
        try:
            stream_steady(sw, cam, [1, 2])
            assert math.isfinite(latest(cam, 1.0).timestamp)
        finally:
            cam.stop()
