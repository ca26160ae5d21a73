"""The simulated world: one compiled scene, its state, and how time advances.

Time is simulation time [s] (`MjData.time`), advanced only by `step()`:
- lockstep: the control loop calls `advance(dt)` after it has sent its command;
- real time: `RealtimeRunner` steps physics on its own thread, paced by the wall clock.

Drivers attach per-physics-step callbacks (`add_pre_step`): the arm's Ruckig
interpolation and the gripper's speed limit run there at 500 Hz, the way franky
runs them inside libfranka's 1 kHz loop. Every access to `data` from another
thread goes through `lock`.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable
from dataclasses import dataclass

import mujoco
import numpy as np

from vlaconf.sim.appearance import Appearance
from vlaconf.sim.assets import ArmAsset
from vlaconf.sim.scene import build_scene
from vlaconf.sim.task_base import TaskStatus
from vlaconf.sim.task_config import BaseTaskConfig
from vlaconf.sim.tasks import make_task

StepCallback = Callable[[mujoco.MjModel, mujoco.MjData], None]


@dataclass(frozen=True)
class Snapshot:
    """A copy of the state a renderer needs, taken under the lock."""

    time: float
    qpos: np.ndarray
    qvel: np.ndarray


class SimWorld:
    """A task scene with seeded resets and a lock-protected step."""

    def __init__(self, arm: ArmAsset, task: BaseTaskConfig):
        self.task = make_task(task)
        spec, self.handles = build_scene(arm, self.task)
        self.model: mujoco.MjModel = spec.compile()
        self.data = mujoco.MjData(self.model)
        self.arm = arm
        self.task_config = task
        self.task.bind(self.model, self.handles)
        self.appearance = Appearance(self.model, task)
        self.lock = threading.RLock()
        self._pre_step: list[StepCallback] = []
        self._post_step: list[StepCallback] = []
        self._reset_hooks: list[Callable[[], None]] = []
        m = self.model
        self.arm_qpos = np.array([m.jnt_qposadr[m.joint(j).id] for j in arm.joints])
        self.arm_dof = np.array([m.jnt_dofadr[m.joint(j).id] for j in arm.joints])
        self.arm_act = np.array([m.actuator(a).id for a in self.handles.arm_actuators])
        self.gripper_act = m.actuator(self.handles.gripper_actuator).id
        self.gripper_tendon = m.tendon(self.handles.gripper_tendon).id
        self.tcp_site = m.site(self.handles.tcp_site).id
        self.seed: int | None = None

    @property
    def time(self) -> float:
        return float(self.data.time)

    @property
    def dt(self) -> float:
        return float(self.model.opt.timestep)

    def add_pre_step(self, callback: StepCallback) -> None:
        self._pre_step.append(callback)

    def add_post_step(self, callback: StepCallback) -> None:
        """Called after each physics step (sensors sample the new state here)."""
        self._post_step.append(callback)

    def add_reset_hook(self, hook: Callable[[], None]) -> None:
        """Called after every `reset`, so drivers drop state from the previous episode."""
        self._reset_hooks.append(hook)

    def reset(self, seed: int, start_pose: np.ndarray | None = None) -> None:
        """New episode: arm at `start_pose` (default home) with seeded noise, task randomised."""
        rng = np.random.default_rng(seed)
        with self.lock:
            mujoco.mj_resetData(self.model, self.data)
            q = (self.arm.home if start_pose is None else start_pose).copy()
            noise = self.task_config.start_pose_noise
            if noise > 0:
                q = q + rng.uniform(-noise, noise, size=q.shape)
            q = np.clip(q, self.arm.q_min, self.arm.q_max)
            self.data.qpos[self.arm_qpos] = q
            self.data.ctrl[self.arm_act] = q
            opening = self.arm.gripper_max_width / 2
            self.data.ten_length[self.gripper_tendon] = opening
            for j in self._finger_joints():
                self.data.qpos[self.model.jnt_qposadr[j]] = opening
            self.data.ctrl[self.gripper_act] = opening
            self.task.randomize(self.data, rng)
            self.appearance.apply(seed)
            mujoco.mj_forward(self.model, self.data)
            self.seed = seed
        for hook in self._reset_hooks:
            hook()

    def vary_layout(self, rng: np.random.Generator) -> None:
        """After a reset, for a rendered layout only: the task's `layout_variant` (an
        articulated state episodes reach, the duck's open lid), then `mj_forward`."""
        with self.lock:
            self.task.layout_variant(self.data, rng)
            mujoco.mj_forward(self.model, self.data)

    def _finger_joints(self) -> list[int]:
        m = self.model
        fingers = {m.body(b).id for b in self.handles.finger_bodies}
        return [j for j in range(m.njnt) if int(m.jnt_bodyid[j]) in fingers]

    def step(self, n: int = 1) -> None:
        """Advance physics by `n` steps of `dt`, running the drivers' callbacks before each."""
        with self.lock:
            for _ in range(n):
                for cb in self._pre_step:
                    cb(self.model, self.data)
                mujoco.mj_step(self.model, self.data)
                for cb in self._post_step:
                    cb(self.model, self.data)

    def advance(self, duration: float) -> None:
        """Lockstep: advance simulation time by `duration` [s] (rounded to physics steps)."""
        self.step(max(1, round(duration / self.dt)))

    def snapshot(self) -> Snapshot:
        with self.lock:
            return Snapshot(self.time, self.data.qpos.copy(), self.data.qvel.copy())

    def privileged_state(self) -> dict[str, np.ndarray]:
        """Task object state for scripted experts (see the task's `privileged`)."""
        with self.lock:
            return self.task.privileged(self.data)

    def status(self) -> TaskStatus:
        with self.lock:
            return self.task.evaluate(self.data)

    def tcp_pose(self) -> tuple[np.ndarray, np.ndarray]:
        """TCP position [m] and rotation (3x3) in the world frame."""
        with self.lock:
            return (
                self.data.site_xpos[self.tcp_site].copy(),
                self.data.site_xmat[self.tcp_site].reshape(3, 3).copy(),
            )


class RealtimeRunner:
    """Steps a `SimWorld` on its own thread so simulation time follows the wall clock.

    Deadline based: each wake-up steps until simulation time has caught up with
    wall time since `start()`. A stall longer than `max_catch_up` steps is not
    made up in a burst (which would run simulated time faster than the wall
    clock): the time base slips and the stall is counted in `slips`.
    `rate` scales time (1.0 = real time).
    """

    def __init__(self, world: SimWorld, *, rate: float = 1.0, max_catch_up: int = 10):
        self.world = world
        self.rate = rate
        self.max_catch_up = max_catch_up
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self.slips = 0

    def start(self) -> None:
        if self._thread is not None:
            raise RuntimeError("RealtimeRunner already started")
        self._stop.clear()
        self._thread = threading.Thread(target=self._run, name="sim-physics", daemon=True)
        self._thread.start()

    def stop(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=2.0)
            self._thread = None

    def _run(self) -> None:
        w = self.world
        wall0 = time.perf_counter()
        sim0 = w.time
        dt = w.dt
        while not self._stop.is_set():
            target = sim0 + (time.perf_counter() - wall0) * self.rate
            behind = int((target - w.time) / dt)
            if behind > self.max_catch_up:
                self.slips += 1
                wall0, sim0 = time.perf_counter(), w.time
                behind = 1
            if behind > 0:
                # One step per lock hold: a reader (the control loop) waits one step at most.
                for _ in range(behind):
                    w.step(1)
            else:
                time.sleep(dt / 2)
