"""The simulated camera: RGB and Z16 depth in L515 units from a MuJoCo camera.

Depth is quantised like the L515's Z16 stream: counts of `DEPTH_SCALE` (0.00025 m),
0 where nothing is in range (closer than `MIN_RANGE` or beyond 65535 counts).

Two cadences, as the world's clock has two modes:
- lockstep: a frame is rendered on demand when simulation time has reached the
  next frame slot (1 / fps), from the current state, so runs are deterministic;
- real time: a render thread renders at `fps` from a shadow copy of the state taken
  under the world lock (rendering from the live `MjData` while physics steps on
  another thread can see torn states), so the control loop never waits for a frame.
"""

from __future__ import annotations

import contextlib
import os
import threading
import time

import mujoco
import numpy as np

from vlaconf.drivers.base import DriverError, Frame, StaleFrameError
from vlaconf.sim.world import SimWorld

DEPTH_SCALE = 0.00025  # [m per count] the L515's depth unit (not the D400's 0.001)
MIN_RANGE = 0.25  # [m] the L515's minimum range


class MujocoCamera:
    def __init__(self, world: SimWorld, camera: str, *, width: int, height: int, fps: float,
                 depth: bool, realtime: bool):
        if camera not in world.handles.cameras:
            raise DriverError(f"scene has no camera {camera!r} (has {world.handles.cameras})")
        self._world = world
        self._camera = camera
        self._size = (height, width)
        self._period = 1.0 / fps
        self._depth = depth
        self._realtime = realtime
        self._frame: Frame | None = None
        self._index = 0
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._ready = threading.Event()
        self._thread: threading.Thread | None = None
        self._renderer: mujoco.Renderer | None = None
        self._depth_renderer: mujoco.Renderer | None = None
        self._shadow = mujoco.MjData(world.model)
        world.add_reset_hook(self._reset)

    @property
    def name(self) -> str:
        return self._camera

    def _reset(self) -> None:
        with self._lock:
            self._frame = None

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
        now = self._world.time
        if not self._realtime:
            with self._lock:
                due = self._frame is None or now - self._frame.timestamp >= self._period - 1e-9
            if due:
                self._store(self._render_now())
        with self._lock:
            frame = self._frame
        if frame is None:
            raise StaleFrameError(self._camera, float("inf"), max_age)
        age = now - frame.timestamp
        if age > max_age:
            raise StaleFrameError(self._camera, age, max_age)
        return frame

    # --- rendering ----------------------------------------------------------------

    def _ensure_renderers(self) -> None:
        if self._renderer is None:
            h, w = self._size
            self._renderer = mujoco.Renderer(self._world.model, h, w)
            if self._depth:
                self._depth_renderer = mujoco.Renderer(self._world.model, h, w)
                self._depth_renderer.enable_depth_rendering()

    def _close_renderers(self) -> None:
        for r in (self._renderer, self._depth_renderer):
            if r is not None:
                r.close()
        self._renderer = self._depth_renderer = None

    def _render_now(self) -> Frame:
        snap = self._world.snapshot()
        return self._render(snap.time, snap.qpos, snap.qvel)

    def _render(self, t: float, qpos: np.ndarray, qvel: np.ndarray) -> Frame:
        self._ensure_renderers()
        assert self._renderer is not None
        m, d = self._world.model, self._shadow
        d.qpos[:] = qpos
        d.qvel[:] = qvel
        d.time = t
        mujoco.mj_kinematics(m, d)
        mujoco.mj_camlight(m, d)
        self._renderer.update_scene(d, self._camera)
        rgb = self._renderer.render().copy()
        depth = None
        if self._depth_renderer is not None:
            self._depth_renderer.update_scene(d, self._camera)
            depth = to_z16(self._depth_renderer.render())
        self._index += 1
        return Frame(camera=self._camera, rgb=rgb, depth=depth, depth_scale=DEPTH_SCALE,
                     timestamp=t, index=self._index)

    def _store(self, frame: Frame) -> None:
        with self._lock:
            self._frame = frame

    def _run(self) -> None:
        _lower_priority()  # physics and the control loop come first (FACTS.md: render niceness)
        self._ensure_renderers()
        self._store(self._render_now())
        self._ready.set()
        next_t = time.perf_counter()
        while not self._stop.is_set():
            self._store(self._render_now())
            next_t += self._period
            delay = next_t - time.perf_counter()
            if delay > 0:
                self._stop.wait(delay)
            else:
                next_t = time.perf_counter()  # fell behind: drop frames rather than burst
        self._close_renderers()


def _lower_priority() -> None:
    """Nice this thread (Linux: per thread); EGL's worker threads made from it inherit it."""
    with contextlib.suppress(AttributeError, OSError):
        os.setpriority(os.PRIO_PROCESS, threading.get_native_id(), 10)


def to_z16(depth_m: np.ndarray) -> np.ndarray:
    """Metres to L515 Z16 counts; 0 marks no return (too close or beyond range)."""
    counts = np.round(depth_m / DEPTH_SCALE)
    valid = (depth_m >= MIN_RANGE) & (counts <= np.iinfo(np.uint16).max)
    return np.where(valid, counts, 0).astype(np.uint16)
