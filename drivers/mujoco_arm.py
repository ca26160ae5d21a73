"""The simulated arm: joint targets at the control rate, Ruckig at the physics rate.

Like franky's asynchronous joint motions on hardware, each new target pre-empts
the trajectory in flight. The trajectory is time-optimal under the robot's
velocity, acceleration and jerk limits (scaled by the dynamics factor) and its
position limits; it starts from the planner's own previous state, so the
commanded motion is continuous in position, velocity and acceleration whatever
the targets do. The target velocity is the finite difference of the last two
targets (a streaming feed-forward), so a stream of targets is tracked without
stopping at each one.

Holding is the velocity interface driven to zero: the arm brakes within its
limits and stays where it stopped. The watchdog holds when no target arrives
within `command_timeout` [s] of simulation time.
"""

from __future__ import annotations

import numpy as np
from ruckig import ControlInterface, InputParameter, OutputParameter, Result, Ruckig

from vlaconf.drivers.base import ArmState, FloatArray, InvalidCommandError
from vlaconf.drivers.description import JointLimits
from vlaconf.sim.world import SimWorld

# Stream grace: after reaching a target with the feed-forward velocity, keep
# extrapolating this many command intervals before braking (a late target is not
# a stop).
STREAM_GRACE = 1.2


def check_target(q: FloatArray, limits: JointLimits, *, source: str = "target") -> FloatArray:
    """Shape (7,), finite, inside the position limits; else `InvalidCommandError`."""
    arr = np.asarray(q, dtype=np.float64)
    if arr.shape != limits.q_min.shape:
        raise InvalidCommandError(f"{source}: expected shape {limits.q_min.shape}, got {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise InvalidCommandError(f"{source}: non-finite joint target {arr.tolist()}")
    bad = np.flatnonzero((arr < limits.q_min) | (arr > limits.q_max))
    if bad.size:
        j = int(bad[0])
        raise InvalidCommandError(
            f"{source}: joint {j + 1} target {arr[j]:.4f} rad outside "
            f"[{limits.q_min[j]:.4f}, {limits.q_max[j]:.4f}]"
        )
    return arr


class MujocoArm:
    """`Arm` over a `SimWorld`; all motion happens inside the world's physics step."""

    def __init__(self, world: SimWorld, limits: JointLimits, *, dynamics_factor: float,
                 command_timeout: float = 0.2):
        self._world = world
        self._limits = limits
        self._dyn = limits.scaled(dynamics_factor)
        self.command_timeout = command_timeout
        m = world.model
        kp = m.actuator_gainprm[world.arm_act, 0]
        kv = -m.actuator_biasprm[world.arm_act, 2]
        self._ff_gain = kv / kp  # ctrl = q + kv/kp * dq turns the servo into PD with feed-forward
        self._otg = Ruckig(7, world.dt)
        self._inp = InputParameter(7)
        self._out = OutputParameter(7)
        self._inp.max_velocity = self._dyn.dq_max.tolist()
        self._inp.max_acceleration = self._dyn.ddq_max.tolist()
        self._inp.max_jerk = self._dyn.jerk_max.tolist()
        self._inp.min_position = limits.q_min.tolist()
        self._inp.max_position = limits.q_max.tolist()
        self._watchdog_trips = 0
        self._last_target: FloatArray | None = None
        self._last_cmd_time: float | None = None
        self._target_velocity: FloatArray = np.zeros(7)
        self._interval = 0.0
        self._holding = True
        self._reset_state()
        world.add_pre_step(self._physics_step)
        world.add_reset_hook(self._reset_state)

    # --- Arm protocol -------------------------------------------------------------

    @property
    def limits(self) -> JointLimits:
        return self._limits

    @property
    def watchdog_trips(self) -> int:
        return self._watchdog_trips

    async def state(self) -> ArmState:
        w = self._world
        with w.lock:
            return ArmState(q=w.data.qpos[w.arm_qpos].copy(), dq=w.data.qvel[w.arm_dof].copy(),
                            timestamp=w.time)

    async def command(self, q_target: FloatArray) -> None:
        target = check_target(q_target, self._limits)
        with self._world.lock:
            now = self._world.time
            if self._last_target is not None and self._last_cmd_time is not None:
                interval = now - self._last_cmd_time
                if interval > 1e-9:
                    ff = (target - self._last_target) / interval
                    self._interval = interval
                else:
                    ff = self._target_velocity
            else:
                ff = np.zeros(7)
            # A feed-forward the planner cannot reach would make it fail; clip inside the limits.
            ff = np.clip(ff, -0.95 * self._dyn.dq_max, 0.95 * self._dyn.dq_max)
            self._last_target = target
            self._target_velocity = ff
            self._last_cmd_time = now
            self._holding = False
            self._inp.control_interface = ControlInterface.Position
            self._inp.target_position = target.tolist()
            self._inp.target_velocity = ff.tolist()
            self._inp.target_acceleration = [0.0] * 7
            # Arrive when the next target is due, not earlier: a time-optimal arrival
            # followed by feed-forward extrapolation would overshoot every target.
            self._inp.minimum_duration = self._interval if self._interval > 0 else None

    async def hold(self) -> None:
        with self._world.lock:
            self._start_hold()

    # --- internals ----------------------------------------------------------------

    def _start_hold(self) -> None:
        self._holding = True
        self._inp.control_interface = ControlInterface.Velocity
        self._inp.minimum_duration = None
        self._inp.target_velocity = [0.0] * 7
        self._inp.target_acceleration = [0.0] * 7

    def _reset_state(self) -> None:
        """Planner state = measured state; no target (the arm holds where it is)."""
        w = self._world
        q = w.data.qpos[w.arm_qpos].copy()
        dq = w.data.qvel[w.arm_dof].copy()
        self._inp.current_position = q.tolist()
        self._inp.current_velocity = dq.tolist()
        self._inp.current_acceleration = [0.0] * 7
        self._inp.target_position = q.tolist()
        self._last_target = None
        self._last_cmd_time = None
        self._target_velocity = np.zeros(7)
        self._interval = 0.0
        self._start_hold()

    def _physics_step(self, model: object, data: object) -> None:
        w = self._world
        if not self._holding and self._last_cmd_time is not None:
            since = w.time - self._last_cmd_time
            if since > self.command_timeout:
                self._watchdog_trips += 1
                self._start_hold()
        result = self._otg.update(self._inp, self._out)
        if result not in (Result.Working, Result.Finished):
            # Infeasible input (cannot happen for targets inside the limits); brake instead.
            self._start_hold()
            result = self._otg.update(self._inp, self._out)
        self._out.pass_to_input(self._inp)
        if (
            result == Result.Finished
            and not self._holding
            and self._last_cmd_time is not None
            and w.time - self._last_cmd_time > STREAM_GRACE * max(self._interval, w.dt)
            and np.any(self._target_velocity != 0.0)
        ):
            self._start_hold()
        q = np.asarray(self._out.new_position)
        dq = np.asarray(self._out.new_velocity)
        w.data.ctrl[w.arm_act] = q + self._ff_gain * dq
