"""The hardware-in-the-loop robot: franky-sim's MuJoCo FR3 with a task scene, on the libfranka protocol.

`python -m vlaconf.sim.hil_server --task cup_on_table [--host 127.0.0.1]` starts
franky-sim's `MujocoSimulator` with the task's objects, table and scene camera
added to its MJCF, binds the libfranka robot (TCP/UDP 1337) and hand (1338)
servers on `--host`, and steps physics at 1 kHz against a wall-clock deadline
(franky-sim's own loop sleeps a fixed 1 ms and runs at about 0.87x; see FACTS.md).
The real `FrankaArm`/`FrankaGripper` drivers connect to it as to a robot.

Over zenoh (peer, loopback by default; key space below, `<r>` = `--robot`):
- `vlaconf/<r>/sim/camera/<camera>`: camera frames, `encode_frame` layout;
- `vlaconf/<r>/sim/status`: JSON `{"v": 1, "sim_time", "wall_time", "seed",
  "success", "privileged": {name: [floats]}}` at `status_hz`, judged by the
  task's own `evaluate` (the same predicate as the in-process sim);
- `vlaconf/<r>/sim/reset`: queryable; payload `{"seed": int}` re-randomises the
  task's objects between two physics steps and replies `{"v": 1, "ok": true,
  "seed"}`. The arm is not teleported (franky's motion would see a jump): the
  episode's start guard moves it.

The scene (the task's objects, table and camera in franky-sim's MJCF) is built by
`sim/hil_scene.py`.

Rendering reads a shadow `MjData`: a post-step callback copies `qpos` and the mocap poses under a
lock (about 1 us), the render thread (niced, so physics keeps 1.00x real time)
runs `scene.pose_for_render` (kinematics, flex vertices, cameras) on its copy;
rendering the live data would see torn states (franky-sim takes no lock around `mj_step`).
"""

from __future__ import annotations

import argparse
import contextlib
import json
import logging
import math
import os
import queue
import signal
import sys
import threading
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import mujoco
import numpy as np
import zenoh

from vlaconf.sim.hil_protocol import (
    SCENE_CAMERA,
    STATUS_VERSION,
    encode_frame,
    sim_key,
    zenoh_config,
)
from vlaconf.sim.hil_scene import attach_task, franky_handles
from vlaconf.sim.l515_model import to_z16
from vlaconf.sim.scene import pose_for_render
from vlaconf.sim.task_base import Task
from vlaconf.sim.task_config import BaseTaskConfig
from vlaconf.sim.tasks import make_task

log = logging.getLogger(__name__)

PHYSICS_DT = 0.001  # franky-sim's fixed timestep


# --- the server -----------------------------------------------------------------------


@dataclass
class ServerStats:
    steps: int = 0
    slips: int = 0
    frames: int = 0
    render_ms: list[float] = field(default_factory=list)
    started: float = 0.0
    sim_start: float = 0.0

    def rate(self, sim_time: float) -> float:
        wall = time.perf_counter() - self.started
        return (sim_time - self.sim_start) / wall if wall > 0 else float("nan")


class HilServer:
    """franky-sim + task scene + zenoh publishing, all threads owned here; `start()` / `stop()`.

    `task` None: the bare robot (driver tests). `zenoh_cfg` None: no zenoh (no camera, status or reset).
    """

    def __init__(self, *, host: str = "127.0.0.1", task: BaseTaskConfig | None = None,
                 initial_q: Sequence[float] | None = None, robot: str = "fr3",
                 zenoh_cfg: zenoh.Config | None = None, camera_fps: float | None = None,
                 status_hz: float = 30.0, rate: float = 1.0, max_catch_up: int = 20,
                 seed: int = 0):
        self.host = host
        self.robot = robot
        self.task_config = task
        self.task: Task | None = make_task(task) if task is not None else None
        self._initial_q = tuple(initial_q) if initial_q is not None else None
        self._zenoh_cfg = zenoh_cfg
        s = task.cameras.scene if task is not None else None
        # Render size and rate: the task camera's render settings where it has them (the
        # published image is what a simulated L515 renders; CPU rendering caps the rate).
        default_fps = 0.0
        self.camera_size = (0, 0)
        if s is not None:
            default_fps = min(float(s.fps), float(getattr(s, "max_render_hz", s.fps)))
            self.camera_size = (int(getattr(s, "render_height", s.height)),
                                int(getattr(s, "render_width", s.width)))
        self.camera_fps = camera_fps if camera_fps is not None else default_fps
        self._camera = s if s is not None and s.enabled and self.camera_fps > 0 else None
        self._status_every = max(1, round(1.0 / (status_hz * PHYSICS_DT)))
        self.rate = rate
        self.max_catch_up = max_catch_up
        self.seed = seed
        self.stats = ServerStats()
        self._sim: Any = None
        self._server: Any = None
        self._stop = threading.Event()
        self._frozen_until = 0.0
        self._threads: list[threading.Thread] = []
        self._requests: queue.Queue[tuple[int, threading.Event]] = queue.Queue()
        self._shadow_lock = threading.Lock()
        self._shadow_qpos: np.ndarray | None = None
        self._shadow_mocap: tuple[np.ndarray, np.ndarray] = (np.zeros((0, 3)), np.zeros((0, 4)))
        self._shadow_time = 0.0
        self._session: zenoh.Session | None = None
        self._render_error: Exception | None = None
        self._decls: list[Any] = []
        self.last_status: dict[str, Any] = {}

    # --- lifecycle --------------------------------------------------------------------

    def start(self) -> None:
        import franky_sim
        from franky_sim.mujoco_simulator import MujocoSimulator

        sim = MujocoSimulator()
        if self._initial_q is not None:
            sim.add_robot(initial_q=self._initial_q)
        else:
            sim.add_robot()
        if self.task is not None:
            attach_task(sim, self.task)
        sim.init()
        server = franky_sim.SimulationServer(sim, hostname_candidates=[self.host])
        try:
            server.init()  # compiles the model, binds 1337 (robot) and 1338 (hand)
        except OSError as exc:
            raise RuntimeError(f"franky-sim cannot bind {self.host}:1337/1338: {exc}") from exc
        self._sim, self._server = sim, server
        if self.task is not None:
            cams = (SCENE_CAMERA,) if self._camera is not None else ()
            self.task.bind(sim.model, franky_handles(sim.model, cams))
            self._apply_reset(self.seed)
        sim.register_post_step_callback(self._post_step)
        self._copy_shadow()
        if self._zenoh_cfg is not None:
            self._open_zenoh(self._zenoh_cfg)
        self._spawn(self._physics, "hil-physics")
        if self._camera is not None and self._session is not None:
            ready = threading.Event()
            self._spawn(lambda: self._render(ready), "hil-render")
            if not ready.wait(30.0) or self._render_error is not None:
                self.stop()
                why = (f"failed: {self._render_error}" if self._render_error is not None
                       else "did not start in 30 s")
                raise RuntimeError(f"HIL camera renderer {why} (headless hosts: MUJOCO_GL=egl)")

    def stop(self) -> None:
        self._stop.set()
        for th in self._threads:
            th.join(timeout=5.0)
        self._threads.clear()
        for d in self._decls:
            with contextlib.suppress(Exception):
                d.undeclare()
        self._decls.clear()
        if self._session is not None:
            with contextlib.suppress(Exception):
                self._session.close()  # type: ignore[no-untyped-call]
            self._session = None
        if self._server is not None:
            self._server.cleanup()
            self._server = None
        if self._sim is not None:
            with contextlib.suppress(RuntimeError):
                self._sim.cleanup()
            self._sim = None

    def __enter__(self) -> HilServer:
        self.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop()

    def freeze(self, duration: float) -> None:
        """Stop stepping and answering the robot for `duration` [s]: a hung controller or cut cable."""
        self._frozen_until = time.perf_counter() + duration

    @property
    def sim_time(self) -> float:
        return float(self._sim.data.time) if self._sim is not None else 0.0

    @property
    def model(self) -> mujoco.MjModel:
        return self._sim.model

    @property
    def data(self) -> mujoco.MjData:
        """Live data: read it only from the physics thread or while the server is stopped."""
        return self._sim.data

    def request_reset(self, seed: int, timeout: float = 2.0) -> bool:
        """Re-randomise the task between two physics steps; True once applied."""
        done = threading.Event()
        self._requests.put((seed, done))
        return done.wait(timeout)

    # --- threads ----------------------------------------------------------------------

    def _spawn(self, target: Any, name: str) -> None:
        th = threading.Thread(target=target, name=name, daemon=True)
        th.start()
        self._threads.append(th)

    def _physics(self) -> None:
        st = self.stats
        st.started, st.sim_start = time.perf_counter(), self.sim_time
        wall0, n = time.perf_counter(), 0
        while not self._stop.is_set():
            if time.perf_counter() < self._frozen_until:
                time.sleep(0.001)
                wall0, n = time.perf_counter(), 0
                continue
            while not self._requests.empty():
                seed, done = self._requests.get_nowait()
                self._apply_reset(seed)
                done.set()
            self._server.run_once(realtime=False)
            n += 1
            st.steps += 1
            delay = wall0 + n * PHYSICS_DT / self.rate - time.perf_counter()
            if delay > 0:
                time.sleep(delay)
            elif -delay > self.max_catch_up * PHYSICS_DT:
                st.slips += 1  # a stall is not made up in a burst: the time base slips
                wall0, n = time.perf_counter(), 0

    def _apply_reset(self, seed: int) -> None:
        assert self.task is not None
        self.seed = seed
        self.task.randomize(self._sim.data, np.random.default_rng(seed))
        mujoco.mj_forward(self._sim.model, self._sim.data)

    def _post_step(self, sim: Any) -> None:
        self._copy_shadow()
        if self.task is not None and self._session is not None and self.stats.steps % self._status_every == 0:
            self._publish_status()

    def _copy_shadow(self) -> None:
        d = self._sim.data
        with self._shadow_lock:
            if self._shadow_qpos is None:
                self._shadow_qpos = d.qpos.copy()
                self._shadow_mocap = (d.mocap_pos.copy(), d.mocap_quat.copy())
            else:
                self._shadow_qpos[:] = d.qpos
                self._shadow_mocap[0][:] = d.mocap_pos  # mocap bodies (the duck's cooker)
                self._shadow_mocap[1][:] = d.mocap_quat
            self._shadow_time = float(d.time)

    def _publish_status(self) -> None:
        assert self.task is not None and self._session is not None
        d = self._sim.data
        status = self.task.evaluate(d)
        msg = {"v": STATUS_VERSION, "sim_time": float(d.time), "wall_time": time.time(),
               "seed": self.seed, "success": bool(status.success),
               "privileged": {k: np.asarray(v, dtype=float).tolist()
                              for k, v in self.task.privileged(d).items()}}
        self.last_status = msg
        self._session.put(sim_key(self.robot, "status"), json.dumps(msg))

    def _render(self, ready: threading.Event) -> None:
        assert self._camera is not None and self._session is not None
        with contextlib.suppress(AttributeError, OSError):
            os.setpriority(os.PRIO_PROCESS, threading.get_native_id(), 10)
        m = self._sim.model
        shadow = mujoco.MjData(m)
        c = self._camera
        h, w = self.camera_size
        try:  # no GL context (MUJOCO_GL unset on a headless host) fails here: start() says so
            rgb_r = mujoco.Renderer(m, h, w)
            depth_r = None
            if c.depth:
                depth_r = mujoco.Renderer(m, h, w)
                depth_r.enable_depth_rendering()
        except Exception as exc:  # mujoco.FatalError and friends: reported, not lost in a thread
            self._render_error = exc
            ready.set()
            return
        key = sim_key(self.robot, "camera", SCENE_CAMERA)
        pub = self._session.declare_publisher(key)
        ready.set()
        period = 1.0 / self.camera_fps
        next_t = time.perf_counter()
        index = 0
        try:
            while not self._stop.is_set():
                t0 = time.perf_counter()
                with self._shadow_lock:
                    assert self._shadow_qpos is not None
                    shadow.qpos[:] = self._shadow_qpos
                    shadow.mocap_pos[:], shadow.mocap_quat[:] = self._shadow_mocap
                    shadow.time = self._shadow_time
                wall = time.time()
                pose_for_render(m, shadow)
                rgb_r.update_scene(shadow, SCENE_CAMERA)
                rgb = rgb_r.render()
                depth = None
                if depth_r is not None:
                    depth_r.update_scene(shadow, SCENE_CAMERA)
                    depth = to_z16(depth_r.render())
                index += 1
                pub.put(encode_frame(camera=SCENE_CAMERA, index=index, wall_time=wall,
                                     sim_time=float(shadow.time), rgb=rgb, depth=depth))
                self.stats.frames += 1
                self.stats.render_ms.append((time.perf_counter() - t0) * 1e3)
                next_t += period
                delay = next_t - time.perf_counter()
                if delay > 0:
                    self._stop.wait(delay)
                else:
                    next_t = time.perf_counter()
        finally:
            pub.undeclare()  # type: ignore[no-untyped-call]
            rgb_r.close()
            if depth_r is not None:
                depth_r.close()

    def _open_zenoh(self, cfg: zenoh.Config) -> None:
        self._session = zenoh.open(cfg)
        if self.task is not None:
            self._decls.append(self._session.declare_queryable(sim_key(self.robot, "reset"),
                                                               self._on_reset))

    def _on_reset(self, query: zenoh.Query) -> None:
        try:
            raw = query.payload.to_bytes() if query.payload is not None else b"{}"
            seed = int(json.loads(raw or b"{}").get("seed", self.seed))
        except (ValueError, TypeError, AttributeError) as exc:
            query.reply(query.key_expr, json.dumps({"v": STATUS_VERSION, "ok": False,
                                                    "error": f"bad reset request: {exc}"}))
            return
        ok = self.request_reset(seed)
        query.reply(query.key_expr, json.dumps({"v": STATUS_VERSION, "ok": ok, "seed": seed}))


def main(argv: Sequence[str] | None = None) -> int:
    from vlaconf.sim.task_config import load_task

    p = argparse.ArgumentParser(prog="python -m vlaconf.sim.hil_server",
                                description="franky-sim FR3 with a task scene, for --robot fr3 HIL runs")
    p.add_argument("--task", required=True, help="task name or task YAML")
    p.add_argument("--host", default="127.0.0.1", help="address for libfranka's ports 1337/1338")
    p.add_argument("--robot", default="fr3", help="robot name in the zenoh key space")
    p.add_argument("--zenoh-listen", action="append", default=None, metavar="ENDPOINT",
                   help="zenoh listen endpoint (default tcp/127.0.0.1:7447); repeatable")
    p.add_argument("--camera-fps", type=float, default=None, help="override the task camera's fps (0: off)")
    p.add_argument("--home", type=float, nargs=7, default=None, metavar="Q",
                   help="initial joint positions [rad] (default: franky-sim's)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--rate", type=float, default=1.0,
                   help="physics pace as a fraction of real time (below 1: a slow simulator, "
                        "to test how a policy copes with an arm that lags its commands)")
    p.add_argument("-v", "--verbose", action="store_true")
    args = p.parse_args(argv)
    if not 0.0 < args.rate <= 1.0:
        p.error(f"--rate must be in (0, 1], got {args.rate}")
    logging.basicConfig(level=logging.INFO if args.verbose else logging.WARNING,
                        format="%(levelname)s %(name)s: %(message)s")
    listen = args.zenoh_listen or ["tcp/127.0.0.1:7447"]
    server = HilServer(host=args.host, task=load_task(args.task), robot=args.robot,
                       initial_q=args.home, zenoh_cfg=zenoh_config(listen=listen),
                       camera_fps=args.camera_fps, seed=args.seed, rate=args.rate)
    stop = threading.Event()
    signal.signal(signal.SIGTERM, lambda *_: stop.set())
    try:
        server.start()
    except (RuntimeError, OSError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 1
    print(f"hil_server ready: franka {args.host}:1337 zenoh {','.join(listen)}", flush=True)
    try:
        while not stop.wait(5.0):
            log.info("sim %.1f s, rate %.3fx, slips %d, frames %d", server.sim_time,
                     server.stats.rate(server.sim_time), server.stats.slips, server.stats.frames)
    except KeyboardInterrupt:
        pass
    finally:
        rate = server.stats.rate(server.sim_time)
        server.stop()
        if not math.isnan(rate):
            print(f"hil_server stopped: real-time factor {rate:.3f}, slips {server.stats.slips}", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
