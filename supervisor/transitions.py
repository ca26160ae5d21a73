"""Ruckig transitions: time-optimal, jerk-limited moves from the measured state on a source switch.

Three kinds, all within the robot's limits scaled by `TransitionConfig.dynamics_factor`:
- `to_target`: policy -> teleop (to the leader's pose) and teleop -> policy (to the
  policy's first target), ending at rest at the target;
- `safe_stop`: Ruckig's velocity interface driven to zero velocity and acceleration
  (the arm brakes as fast as the limits allow and stays where it stopped).

Ruckig's community version does not enforce position limits, so every plan's
position range is checked: a state moving so fast towards a limit that it cannot
stop before it raises `TransitionError` (then only the robot's own reflexes remain;
the filter's velocity and acceleration rules exist to never get there). A move to a
target behind the direction of motion brakes at the full limits first, so its
overshoot equals a pure brake's (sampled over 3,000 random states: no case where the
direct plan left the limits and a brake did not).

The range is exact, not sampled: `position_range` reads the plan's constant-jerk
segments (brake pre-phase, the seven profile phases, the hold after a joint's own
profile ends) and takes each segment's end points and its interior zero-velocity
points. Ruckig's own `position_extrema` cannot be used: it skips the extremum of a
constant-acceleration segment (measured: 2.5 mm short for a joint braking from its
velocity limit) and, under the velocity interface, reports an unset target position.

Units: rad, rad/s, rad/s^2, rad/s^3, s. The measured acceleration is taken as zero
unless given (`Arm.state()` reports q and dq only).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import cast

import numpy as np
from ruckig import ControlInterface, InputParameter, Result, Ruckig, Trajectory

from vlaconf.drivers.description import JointLimits
from vlaconf.supervisor.collision import FloatArray

_POS_TOL = 1e-9  # [rad] position extrema may touch a limit within round-off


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
        # one input per interface, the constant fields set once (each set converts a list)
        self._inputs = {}
        for interface in (ControlInterface.Position, ControlInterface.Velocity):
            inp = InputParameter(7)
            inp.max_velocity = self.limits.dq_max.tolist()
            inp.max_acceleration = self.limits.ddq_max.tolist()
            inp.max_jerk = self.limits.jerk_max.tolist()
            inp.control_interface = interface
            inp.target_velocity, inp.target_acceleration = [0.0] * 7, [0.0] * 7
            self._inputs[interface] = inp
        self._q_min, self._q_max = self.limits.q_min.tolist(), self.limits.q_max.tolist()
        self._floor = (self.limits.q_min - _POS_TOL).tolist()
        self._ceiling = (self.limits.q_max + _POS_TOL).tolist()

    def _calculate(self, q: list[float], dq: list[float], ddq: list[float], *,
                   target: list[float] | None) -> Trajectory:
        """Ruckig's plan to rest at `target`, or (None) to zero velocity and acceleration."""
        inp = self._inputs[ControlInterface.Velocity if target is None else ControlInterface.Position]
        inp.current_position, inp.current_velocity, inp.current_acceleration = q, dq, ddq
        inp.target_position = q if target is None else target  # the velocity interface ignores it
        traj = Trajectory(7)
        res = self._otg.calculate(inp, traj)
        if res not in (Result.Working, Result.Finished):
            raise TransitionError(f"Ruckig refused the transition: {res}")
        return traj

    def _inside(self, traj: Trajectory) -> bool:
        """Whether the trajectory's positions stay inside the limits (within round-off)."""
        lows, highs = _position_range(traj)
        return all(lo >= m for lo, m in zip(lows, self._floor, strict=True)) and \
            all(hi <= m for hi, m in zip(highs, self._ceiling, strict=True))

    def safe_stop(self, q: FloatArray, dq: FloatArray, ddq: FloatArray | None = None) -> TransitionPlan:
        """Brake to rest through the velocity interface."""
        traj = self._calculate(_floats(q), _floats(dq), _floats(ddq), target=None)
        if not self._inside(traj):
            raise TransitionError("the arm cannot stop inside its position limits from this state")
        return TransitionPlan("safe_stop", [_Segment(0.0, traj)])

    def to_target(self, q: FloatArray, dq: FloatArray, target: FloatArray, *, kind: str,
                  ddq: FloatArray | None = None) -> TransitionPlan:
        """Time-optimal move from the measured state to rest at `target` (inside the limits)."""
        tgt = _floats(target)
        inside = all(lo <= x <= hi for x, lo, hi in zip(tgt, self._q_min, self._q_max, strict=False))
        if len(tgt) != 7 or not inside:  # NaN compares False: refused too
            raise TransitionError(f"{kind}: target {tgt} is not finite or outside the limits")
        traj = self._calculate(_floats(q), _floats(dq), _floats(ddq), target=tgt)
        if not self._inside(traj):
            raise TransitionError(f"{kind}: the arm cannot stay inside its position limits from this state")
        return TransitionPlan(kind, [_Segment(0.0, traj)])


def _floats(x: FloatArray | None) -> list[float]:
    """A (7,) joint vector as floats (None: zeros), for Ruckig's inputs."""
    return [0.0] * 7 if x is None else cast(list[float], np.asarray(x, dtype=np.float64).tolist())


def position_range(traj: Trajectory) -> tuple[FloatArray, FloatArray]:
    """Exact (min, max) per joint [rad] of the positions `traj.at_time` gives on [0, duration]."""
    lows, highs = _position_range(traj)
    return np.array(lows), np.array(highs)


def _position_range(traj: Trajectory) -> tuple[list[float], list[float]]:
    """(min, max) per joint as float lists; see `position_range`.

    Ruckig integrates each joint through constant-jerk segments (t, p, v, a, j): at most two
    brake segments, seven profile segments whose boundary states it stores, then constant
    acceleration up to the plan's duration. Positions are continuous, so the extremes are
    the boundary positions and the roots of v + a s + j s^2 / 2 inside a segment; a profile
    segment has one only if v or a changes sign strictly inside it. Plain floats: on these
    short lists numpy's per-call overhead costs twice as much.
    """
    if len(traj.profiles) != 1:  # plans here have no intermediate waypoints
        raise TransitionError(f"expected a one-section trajectory, got {len(traj.profiles)} sections")
    duration = float(traj.duration)
    lows, highs = [], []
    for prof in traj.profiles[0]:
        t, p, v, a = prof.t, prof.p, prof.v, prof.a
        lo, hi = min(p), max(p)
        # A root strictly inside needs v to change sign, or a (a dip of v and back).
        segs = [(ti, pi, vi, ai, ji)
                for ti, pi, vi, v1, ai, a1, ji in zip(t, p, v, v[1:], a, a[1:], prof.j, strict=False)
                if vi * v1 < 0 or ai * a1 < 0]
        brake = prof.brake
        t_brake = float(brake.duration)
        if t_brake > 0:
            bt, bp, bv, ba, bj = brake.t, brake.p, brake.v, brake.a, brake.j
            lo, hi = min(lo, bp[0]), max(hi, bp[0])  # the plan's start; the brake ends at p[0]
            segs.append((bt[0], bp[0], bv[0], ba[0], bj[0]))
            if bt[1] > 0:  # else its slot is unset
                lo, hi = min(lo, bp[1]), max(hi, bp[1])
                segs.append((bt[1], bp[1], bv[1], ba[1], bj[1]))
        hold = duration - t_brake - sum(t)  # at constant acceleration after the profile
        if hold > 0:
            end = p[7] + hold * (v[7] + hold * a[7] / 2)
            lo, hi = min(lo, end), max(hi, end)
            segs.append((hold, p[7], v[7], a[7], 0.0))
        lo, hi = _interior_range(segs, lo, hi)
        lows.append(lo)
        highs.append(hi)
    return lows, highs


def _interior_range(segs: list[tuple[float, float, float, float, float]], lo: float,
                    hi: float) -> tuple[float, float]:
    """(lo, hi) widened by every segment's zero-velocity points strictly inside it."""
    for t, p, v, a, j in segs:
        if t <= 0:
            continue
        if j != 0:
            disc = a * a - 2 * j * v
            if disc < 0:
                continue
            root = math.sqrt(disc)
            roots: tuple[float, ...] = ((-a - root) / j, (-a + root) / j)
        elif a != 0:
            roots = (-v / a,)
        else:
            continue
        for r in roots:
            if 0 < r < t:
                x = p + r * (v + r * (a / 2 + r * j / 6))
                lo, hi = (x, hi) if x < lo else (lo, x) if x > hi else (lo, hi)
    return lo, hi
