"""The simulated camera (an L515 by default): RGB and Z16 depth with the sensor's timing.

Timing, as on the real sensor:
- frames are captured on a fixed cadence (`fps`, 30 for the L515): at each frame
  slot the physics step copies the state it needs (a few microseconds), so the
  image shows the world at its capture `timestamp`, not when it is rendered;
- a frame becomes available `latency` seconds after capture;
- `index` counts capture slots, so a gap means dropped frames.

Rendering happens at an internal resolution (`render_size`) and is resized to the
stream size (`width` x `height`, 1280 x 720 for the L515's colour default); depth is
quantised to Z16 counts of 0.00025 m with the L515's minimum range, with the noise
and dropout model of `sim/l515_model.py`, seeded per frame so episodes replay.

Two cadences of rendering, as the world's clock has two modes:
- lockstep: the newest available frame is rendered on demand from its slot's copy of
  the state, so runs are deterministic;
- real time: a niced render thread renders the newest available slot at most
  `max_render_hz` times a second (CPU rendering costs tens of ms per frame here);
  slots it never renders are dropped frames.
"""

from __future__ import annotations

import collections
import contextlib
import os
import threading
import time
import zlib
from dataclasses import dataclass

import mujoco
import numpy as np

from vlaconf.drivers.base import DriverError, Frame, StaleFrameError
from vlaconf.sim.l515_model import (
    DEPTH_SCALE,
    MIN_RANGE,
    Intrinsics,
    NoiseBank,
    NoiseModel,
    apply_noise,
    pinhole,
    resize_depth,
    resize_rgb,
    to_z16,
)
from vlaconf.sim.scene import ROBOT_COLLISION_GROUP, ROBOT_VISUAL_GROUP, pose_for_render
from vlaconf.sim.task_config import StreamConfig
from vlaconf.sim.world import SimWorld

__all__ = ["DEPTH_SCALE", "MIN_RANGE", "MujocoCamera", "to_z16"]


@dataclass(frozen=True)
class _Slot:
    index: int  # device frame counter
    k: int  # slot number within the episode (seeds the noise: episodes replay)
    time: float
    qpos: np.ndarray
    qvel: np.ndarray
    # Mocap bodies (the duck task's cooker) are posed by data.mocap_pos/quat, not qpos: a
    # copy without them drew the cooker at its default pose in every frame until 2026-12-21.
    mocap_pos: np.ndarray
    mocap_quat: np.ndarray


class MujocoCamera:
    def __init__(self, world: SimWorld, camera: str, *, width: int, height: int, fps: float,
                 depth: bool, realtime: bool, render_size: tuple[int, int] | None = None,
                 latency: float = 0.0, noise: NoiseModel | None = None,
                 max_render_hz: float = 10.0, detail: str = "visual"):
        """width, height: stream size [px]; render_size: (width, height) rendered internally
        (default: the stream size); latency [s] from capture to availability."""
        if camera not in world.handles.cameras:
            raise DriverError(f"scene has no camera {camera!r} (has {world.handles.cameras})")
        self._world, self._camera = world, camera
        self._out = (width, height)
        self._render_wh = render_size or (width, height)
        self._period = 1.0 / fps
        self._depth, self._realtime = depth, realtime
        self._latency = latency
        self._noise = noise or NoiseModel()
        self._render_period = 1.0 / max_render_hz
        self._option = mujoco.MjvOption()
        if detail == "collision":
            self._option.geomgroup[ROBOT_VISUAL_GROUP] = 0
            self._option.geomgroup[ROBOT_COLLISION_GROUP] = 1
        elif detail != "visual":
            raise DriverError(f"camera {camera!r}: detail must be 'visual' or 'collision'")
        cam_id = world.model.camera(camera).id
        self.intrinsics: Intrinsics = pinhole(width, height, float(world.model.cam_fovy[cam_id]))
        self._slots: collections.deque[_Slot] = collections.deque(maxlen=16)
        self._next_slot = 0
        self._base_index = 0  # frame indices keep counting across episodes, as a device's do
        self._frame: Frame | None = None
        self._lock = threading.Lock()
        self._stop, self._ready = threading.Event(), threading.Event()
        self._thread: threading.Thread | None = None
        self._renderer: mujoco.Renderer | None = None
        self._depth_renderer: mujoco.Renderer | None = None
        self._shadow = mujoco.MjData(world.model)
        self._salt = zlib.crc32(camera.encode())
        self._bank: tuple[tuple[int, int, int], NoiseBank] | None = None
        world.add_post_step(self._capture)
        world.add_reset_hook(self._reset)
        self._reset()

    @classmethod
    def from_config(cls, world: SimWorld, name: str, cam: StreamConfig, *,
                    realtime: bool) -> MujocoCamera:
        """The camera a task's stream config describes (sizes, rate, latency, noise)."""
        n = cam.noise
        return cls(world, name, width=cam.width, height=cam.height, fps=cam.fps,
                   depth=cam.depth, realtime=realtime,
                   render_size=(cam.render_width, cam.render_height),
                   latency=cam.latency_s, max_render_hz=cam.max_render_hz, detail=cam.detail,
                   noise=NoiseModel(rgb_std=n.rgb_std, depth_std_m=n.depth_std_m,
                                    depth_std_rel=n.depth_std_rel, dropout=n.dropout))

    @property
    def name(self) -> str:
        return self._camera

    # --- capture (after each physics step, world lock held) ---------------------------

    def _capture(self, model: object, data: object) -> None:
        w = self._world
        if w.time + 1e-9 >= self._next_slot * self._period:
            self._slots.append(_Slot(self._base_index + self._next_slot, self._next_slot, w.time,
                                     w.data.qpos.copy(), w.data.qvel.copy(),
                                     w.data.mocap_pos.copy(), w.data.mocap_quat.copy()))
            self._next_slot += 1

    def _reset(self) -> None:
        """New episode: time restarts at 0; the reset state is slot 0."""
        with self._lock:
            self._frame = None
            self._base_index += self._next_slot
            self._slots.clear()
            self._next_slot = 0
        with self._world.lock:
            self._capture(None, None)

    def _newest_available(self) -> _Slot | None:
        now = self._world.time
        with self._world.lock:
            for slot in reversed(self._slots):
                if slot.time + self._latency <= now + 1e-9:
                    return slot
        return None

    # --- Camera protocol ----------------------------------------------------------

    def start(self) -> None:
        """Real time: start the render thread and wait until its renderer is up.

        Creating a renderer compiles llvmpipe's shaders (about half a second); paying
        that here keeps it out of the first control cycles.
        """
        if self._realtime and self._thread is None:
            self._stop.clear()
            self._ready.clear()
            self._thread = threading.Thread(target=self._run, name=f"camera-{self._camera}",
                                            daemon=True)
            self._thread.start()
            if not self._ready.wait(timeout=30.0):
                raise DriverError(f"camera {self._camera!r}: renderer did not start in 30 s")

    def stop(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=2.0)
            self._thread = None
        self._close_renderers()

    async def latest(self, max_age: float) -> Frame:
        """The newest frame; `StaleFrameError` if none, or if it was captured over `max_age` ago."""
        if not self._realtime:
            slot = self._newest_available()
            with self._lock:
                cached = self._frame
            if slot is not None and (cached is None or cached.index != slot.index):
                self._store(self._render(slot))
        with self._lock:
            frame = self._frame
        if frame is None:
            raise StaleFrameError(self._camera, float("inf"), max_age)
        age = self._world.time - frame.timestamp
        if age > max_age:
            raise StaleFrameError(self._camera, age, max_age)
        return frame

    def render_current(self) -> Frame:
        """Lockstep only: render the world as it is now, outside the slot cadence and the
        latency model (a pose set by hand, e.g. a scene layout for localisation training).
        The frame carries index -1 and is not stored as the newest; the noise of the
        current episode's slot 0 applies. Hold no world lock when calling."""
        if self._realtime:
            raise DriverError(f"camera {self._camera!r}: render_current is for lockstep worlds")
        w = self._world
        with w.lock:
            slot = _Slot(-1, 0, w.time, w.data.qpos.copy(), w.data.qvel.copy(),
                         w.data.mocap_pos.copy(), w.data.mocap_quat.copy())
        return self._render(slot)

    # --- rendering ----------------------------------------------------------------

    def _ensure_renderers(self) -> None:
        if self._renderer is None:
            w, h = self._render_wh
            self._renderer = mujoco.Renderer(self._world.model, h, w)
            if self._depth:
                self._depth_renderer = mujoco.Renderer(self._world.model, h, w)
                self._depth_renderer.enable_depth_rendering()

    def _close_renderers(self) -> None:
        for r in (self._renderer, self._depth_renderer):
            if r is not None:
                r.close()
        self._renderer = self._depth_renderer = None

    def _render(self, slot: _Slot) -> Frame:
        self._ensure_renderers()
        assert self._renderer is not None
        m, d = self._world.model, self._shadow
        d.qpos[:], d.qvel[:], d.time = slot.qpos, slot.qvel, slot.time
        d.mocap_pos[:], d.mocap_quat[:] = slot.mocap_pos, slot.mocap_quat
        pose_for_render(m, d)
        self._renderer.update_scene(d, self._camera, scene_option=self._option)
        w, h = self._out
        rgb = resize_rgb(self._renderer.render(), w, h)
        depth_m = None
        if self._depth_renderer is not None:
            self._depth_renderer.update_scene(d, self._camera, scene_option=self._option)
            depth_m = resize_depth(self._depth_renderer.render(), w, h)
        if self._noise.active:
            rgb, depth = apply_noise(rgb, depth_m, self._noise, self._frame_rng(slot.k),
                                     self._noise_bank(h, w))
        else:
            rgb, depth = rgb.copy(), None if depth_m is None else to_z16(depth_m)
        return Frame(camera=self._camera, rgb=rgb, depth=depth, depth_scale=DEPTH_SCALE,
                     timestamp=slot.time, index=slot.index, intrinsics=self.intrinsics)

    def _frame_rng(self, k: int) -> np.random.Generator:
        return np.random.default_rng([self._world.seed or 0, self._salt, k])

    def _noise_bank(self, h: int, w: int) -> NoiseBank:
        """One bank per episode (seeded like its frames), so an episode replays exactly."""
        key = (self._world.seed or 0, h, w)
        if self._bank is None or self._bank[0] != key:
            self._bank = (key, NoiseBank(h, w, self._frame_rng(-1 % (1 << 32))))
        return self._bank[1]

    def _store(self, frame: Frame) -> None:
        with self._lock:
            self._frame = frame

    def _run(self) -> None:
        _lower_priority()  # physics and the control loop come first (FACTS.md: render niceness)
        self._ensure_renderers()
        self._ready.set()
        while not self._stop.is_set():
            t0 = time.perf_counter()
            slot = self._newest_available()
            with self._lock:
                done = self._frame is not None and slot is not None and self._frame.index == slot.index
            if slot is not None and not done:
                self._store(self._render(slot))
            self._stop.wait(max(0.002, self._render_period - (time.perf_counter() - t0)))
        self._close_renderers()


def _lower_priority() -> None:
    """Nice this thread (Linux: per thread); EGL's worker threads made from it inherit it."""
    with contextlib.suppress(AttributeError, OSError):
        os.setpriority(os.PRIO_PROCESS, threading.get_native_id(), 10)
