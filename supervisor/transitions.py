"""Ruckig transitions: time-optimal, jerk-limited moves from the measured state on a source switch.

Three kinds, all within the robot's limits scaled by `TransitionConfig.dynamics_factor`:
- `to_target`: policy -> teleop (to the leader's pose) and teleop -> policy (to the
  policy's first target), ending at rest at the target;
- `safe_stop`: Ruckig's velocity interface driven to zero velocity and acceleration
  (the arm brakes as fast as the limits allow and stays where it stopped).

Ruckig's community version does not enforce position limits, so every plan's
position extrema are checked: a state moving so fast towards a limit that it cannot
stop before it raises `TransitionError` (then only the robot's own reflexes remain;
the filter's velocity and acceleration rules exist to never get there). A move to a
target behind the direction of motion brakes at the full limits first, so its
overshoot equals a pure brake's (sampled over 3,000 random states: no case where the
direct plan left the limits and a brake did not).

Units: rad, rad/s, rad/s^2, rad/s^3, s. The measured acceleration is taken as zero
unless given (`Arm.state()` reports q and dq only).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from ruckig import ControlInterface, InputParameter, Result, Ruckig, Trajectory

from vlaconf.drivers.description import JointLimits
from vlaconf.supervisor.collision import FloatArray

_POS_TOL = 1e-9  # [rad] position extrema may touch a limit within round-off
_GRID = 0.01  # [s] sampling step of the brake-phase position check


class TransitionError(RuntimeError):
    """No trajectory within the limits exists from this state (or Ruckig refused the input)."""


@dataclass(frozen=True)
class _Segment:
    start: float  # [s] since the plan's start
    traj: Trajectory


class TransitionPlan:
    """A sequence of Ruckig trajectories; `at(t)` for t in [0, duration] (clamped outside)."""

    def __init__(self, kind: str, segments: list[_Segment]):
        self.kind = kind
        self._segments = segments
        last = segments[-1]
        self.duration = last.start + float(last.traj.duration)

    def at(self, t: float) -> tuple[FloatArray, FloatArray, FloatArray]:
        """(q, dq, ddq) at t seconds after the plan's start."""
        t = min(max(t, 0.0), self.duration)
        seg = self._segments[0]
        for s in self._segments[1:]:
            if t >= s.start:
                seg = s
        pos, vel, acc = seg.traj.at_time(min(t - seg.start, float(seg.traj.duration)))
        return np.asarray(pos), np.asarray(vel), np.asarray(acc)

    def sample(self, rate_hz: float) -> tuple[FloatArray, FloatArray, FloatArray, FloatArray]:
        """(t, q, dq, ddq) sampled at `rate_hz` from 0 through the end (inclusive) [s, rad, ...]."""
        n = int(np.floor(self.duration * rate_hz)) + 1
        ts = np.append(np.arange(n) / rate_hz, self.duration)
        rows = [self.at(float(t)) for t in ts]
        q, dq, ddq = (np.array([r[k] for r in rows], dtype=np.float64) for k in range(3))
        return ts, q, dq, ddq


class TransitionPlanner:
    """Plans transitions for one arm; `limits` are the robot's full limits, scaled here."""

    def __init__(self, limits: JointLimits, dynamics_factor: float):
        self.limits = limits.scaled(dynamics_factor)
        self._otg = Ruckig(7)
        self._inp = InputParameter(7)
        self._inp.max_velocity = self.limits.dq_max.tolist()
        self._inp.max_acceleration = self.limits.ddq_max.tolist()
        self._inp.max_jerk = self.limits.jerk_max.tolist()

    def _calculate(self, q: FloatArray, dq: FloatArray, ddq: FloatArray, *,
                   target: FloatArray | None) -> Trajectory:
        inp = self._inp
        inp.current_position, inp.current_velocity = q.tolist(), dq.tolist()
        inp.current_acceleration = ddq.tolist()
        if target is None:
            inp.control_interface = ControlInterface.Velocity
            inp.target_position = q.tolist()  # unused by the velocity interface
        else:
            inp.control_interface = ControlInterface.Position
            inp.target_position = target.tolist()
        inp.target_velocity, inp.target_acceleration = [0.0] * 7, [0.0] * 7
        traj = Trajectory(7)
        res = self._otg.calculate(inp, traj)
        if res not in (Result.Working, Result.Finished):
            raise TransitionError(f"Ruckig refused the transition: {res}")
        return traj

    def _inside(self, traj: Trajectory, dq: FloatArray, ddq: FloatArray, *,
                velocity_interface: bool = False) -> bool:
        """Whether the trajectory's positions stay inside the limits.

        Ruckig's `position_extrema` leave out its initial brake phase (measured: a joint
        starting at its velocity limit overshoots the reported maximum by 0.017 rad), so
        the start, where that phase lives, is also sampled every `_GRID` s: at an interior
        extremum the velocity is zero, so sampling misses at most a_max * _GRID^2 / 8.
        """
        lim = self.limits
        slack = lim.ddq_max * _GRID**2 / 8 + _POS_TOL
        # Longest brake phase: shed the velocity and the acceleration, ramp the acceleration twice.
        t_brake = float(np.max(np.abs(dq) / lim.ddq_max + (np.abs(ddq) + 2 * lim.ddq_max) / lim.jerk_max))
        if not velocity_interface:  # its extrema are wrong too (a joint at rest reported at 0 rad)
            ext = traj.position_extrema
            lo = np.array([b.min for b in ext])
            hi = np.array([b.max for b in ext])
            if np.any(lo < lim.q_min - _POS_TOL) or np.any(hi > lim.q_max + _POS_TOL):
                return False
        else:
            t_brake = float(traj.duration)  # a safe stop is all brake: sample it whole
        for t in np.arange(0.0, min(t_brake, float(traj.duration)) + _GRID, _GRID):
            pos = np.asarray(traj.at_time(min(float(t), float(traj.duration)))[0])
            if np.any(pos < lim.q_min + slack) or np.any(pos > lim.q_max - slack):
                return False
        return True

    def safe_stop(self, q: FloatArray, dq: FloatArray, ddq: FloatArray | None = None) -> TransitionPlan:
        """Brake to rest through the velocity interface."""
        acc = np.zeros(7) if ddq is None else ddq
        traj = self._calculate(np.asarray(q, float), np.asarray(dq, float), acc, target=None)
        if not self._inside(traj, np.asarray(dq, float), acc, velocity_interface=True):
            raise TransitionError("the arm cannot stop inside its position limits from this state")
        return TransitionPlan("safe_stop", [_Segment(0.0, traj)])

    def to_target(self, q: FloatArray, dq: FloatArray, target: FloatArray, *, kind: str,
                  ddq: FloatArray | None = None) -> TransitionPlan:
        """Time-optimal move from the measured state to rest at `target` (inside the limits)."""
        tgt = np.asarray(target, dtype=np.float64)
        if not np.all(np.isfinite(tgt)) or np.any(tgt < self.limits.q_min) or np.any(tgt > self.limits.q_max):
            raise TransitionError(f"{kind}: target {tgt.tolist()} is not finite or outside the limits")
        q0, dq0 = np.asarray(q, float), np.asarray(dq, float)
        acc = np.zeros(7) if ddq is None else np.asarray(ddq, float)
        traj = self._calculate(q0, dq0, acc, target=tgt)
        if not self._inside(traj, dq0, acc):
            raise TransitionError(f"{kind}: the arm cannot stay inside its position limits from this state")
        return TransitionPlan(kind, [_Segment(0.0, traj)])
