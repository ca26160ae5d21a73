"""Scripted expert for duck_into_cooker: open the lid by its knob, then put the duck in the pot.

Closed loop from the simulator's state, like the cup expert: every `infer` decides
the phase from the current state alone (lid angle, where the knob and the duck are,
what is between the fingers, where the TCP is), never from a clock or a replayed
plan, so a fresh instance can take over from any state in the middle of an episode.
It plans from the commanded state of its previous chunk, hand pointing down, with a
yaw about world z chosen per phase, and turns TCP poses into joint targets with
Pinocchio IK, one per control step.

Lid: pinch the knob (a ball that turns freely between the pads), swing it along the
hinge arc past vertical (the hand translates only; the ball pivots), let go, rise.
Duck: reach above it, descend, close, lift, carry over the pot (turning the hand so
its wide palm runs along the hinge, clear of the open lid), lower to just above the
rim, open, retreat. Frames: world; positions in m, angles in rad, times in s.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from vlaconf.policies.base import Observation, PolicyMetadata, PolicyOutput
from vlaconf.policies.ik import FloatArray, IKError, PoseIK
from vlaconf.policies.motion import plan_start
from vlaconf.sim.duck_into_cooker import DuckIntoCookerConfig
from vlaconf.sim.world import SimWorld


@dataclass(frozen=True, kw_only=True)
class DuckExpertConfig:
    chunk: int = 16  # H rows, as the built-in VLA emits
    control_hz: float = 15.0
    speed: float = 0.18  # [m/s] TCP speed on straight lines
    yaw_rate: float = 1.2  # [rad/s] hand yaw about world z
    swing_rate: float = 0.9  # [rad/s] lid angular speed while swinging it open
    approach_height: float = 0.10  # [m] above a grasp point before descending
    xy_tol: float = 0.008  # [m] aligned above a grasp point
    z_tol: float = 0.008  # [m] at a waypoint's height
    yaw_tol: float = 0.06  # [rad] hand yaw aligned before descending
    close_time: float = 0.5  # [s] squeeze before moving what is held
    # [s] a close still wider than its target after this is blocked (a finger on the knob's
    # post or the lid's rim after a pinch off the ball): open and try again. A clean close
    # on the knob reaches its width in 0.8 s, on the duck in 0.55 s (holdout demos).
    blocked_time: float = 1.5
    lid_open_deg: float = 85.0  # the lid counts as open from here (it stays: frictionloss)
    lid_target_deg: float = 100.0  # swing to here, past vertical, then let go
    drop_clearance: float = 0.015  # [m] duck bottom above the rim when released
    place_tol: float = 0.015  # [m] duck centre to pot centre before lowering


@dataclass(frozen=True)
class _Line:
    """Move the TCP straight to `waypoint`, turning the hand to `yaw`."""

    waypoint: FloatArray
    yaw: float
    closure: float


@dataclass(frozen=True)
class _Arc:
    """Carry the held knob about the hinge axis until the lid reaches `angle` [rad]."""

    angle: float
    closure: float


@dataclass(frozen=True)
class _State:
    duck: FloatArray
    duck_yaw: float
    lid: float
    knob: FloatArray
    hinge: FloatArray
    axis: FloatArray
    pot: FloatArray
    pot_rot: FloatArray

    @classmethod
    def read(cls, sim: dict[str, FloatArray]) -> _State:
        missing = {"duck_pos", "duck_rot", "lid_angle", "knob_pos", "hinge_pos", "hinge_axis",
                   "pot_pos", "pot_rot"} - set(sim)
        if missing:
            raise ValueError(f"scripted_duck needs Observation.sim_state {sorted(missing)} (sim only)")
        rot = sim["duck_rot"].reshape(3, 3)
        return cls(duck=sim["duck_pos"], duck_yaw=math.atan2(rot[1, 0], rot[0, 0]),
                   lid=float(sim["lid_angle"][0]), knob=sim["knob_pos"], hinge=sim["hinge_pos"],
                   axis=sim["hinge_axis"], pot=sim["pot_pos"], pot_rot=sim["pot_rot"].reshape(3, 3))


def wrap_half_turn(a: float) -> float:
    """`a` modulo pi into [-pi/2, pi/2): the gripper is symmetric under a half turn."""
    return (a + math.pi / 2) % math.pi - math.pi / 2


def _rotate(v: FloatArray, axis: FloatArray, angle: float) -> FloatArray:
    """Rodrigues: `v` turned by `angle` about the unit `axis`."""
    c, s = math.cos(angle), math.sin(angle)
    out: FloatArray = v * c + np.cross(axis, v) * s + axis * float(axis @ v) * (1 - c)
    return out


class ScriptedDuckExpert:
    """`Policy` reading privileged state (`Observation.sim_state`) of duck_into_cooker."""

    def __init__(self, world: SimWorld, ik_model: Any, tcp_frame: str,
                 config: DuckExpertConfig | None = None):
        self.config = config or DuckExpertConfig()
        self._ik = PoseIK(ik_model, tcp_frame, rest=world.arm.home)
        _, self._down = self._ik.fk(world.arm.home)  # hand pointing down, home yaw
        # World angle of the finger closing axis (the hand's y) at home yaw.
        self._close0 = math.atan2(self._down[1, 1], self._down[0, 1])
        task = world.task_config
        if not isinstance(task, DuckIntoCookerConfig):
            raise TypeError(f"ScriptedDuckExpert drives duck_into_cooker, not {task.name}")
        self._task = task
        self._duck_w = 2 * task.duck.body_half_size[1]
        self._duck_c = task.duck.body_half_size[2]
        self._knob_w = 2 * task.cooker.knob_radius
        self._rim = task.cooker.floor_thickness + task.cooker.wall_height
        self._closed_since: float | None = None
        self._last_plan: tuple[int, FloatArray] | None = None
        self._hold_at = np.zeros(3)
        self.ik_failures = 0
        self.phase = "reach_knob"

    @property
    def metadata(self) -> PolicyMetadata:
        c = self.config
        return PolicyMetadata(name="scripted_duck", chunk=c.chunk, control_hz=c.control_hz,
                              uses_images=False)

    def reset(self, *, instruction: str, seed: int) -> None:
        self._closed_since = None
        self._last_plan = None
        self.phase = "reach_knob"

    def infer(self, obs: Observation) -> PolicyOutput:
        s = _State.read(obs.sim_state)
        tcp, _ = self._ik.fk(obs.q)
        q_start = plan_start(obs, self._last_plan)
        self._hold_at, rot = self._ik.fk(q_start)  # "stay" means stay where we are commanded
        self._hold_yaw = self._yaw_of(rot)
        if obs.gripper_command > 0.5:
            if self._closed_since is None:
                self._closed_since = obs.timestamp
        else:
            self._closed_since = None
        motion = self._decide(obs, tcp, s)
        rows = self._plan_arc(q_start, s, motion) if isinstance(motion, _Arc) \
            else self._plan_line(q_start, motion)
        self._last_plan = (obs.step, rows)
        return PolicyOutput(actions=rows)

    def _rot(self, yaw: float) -> FloatArray:
        c, s = math.cos(yaw), math.sin(yaw)
        rz = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
        out: FloatArray = rz @ self._down
        return out

    def _yaw_of(self, rot: FloatArray) -> float:
        rel = rot @ self._down.T
        return math.atan2(rel[1, 0], rel[0, 0])

    def _yaw_closing_along(self, angle: float) -> float:
        """Hand yaw (relative to home) that puts the closing axis along world `angle`."""
        return wrap_half_turn(angle - self._close0)

    def _knob_yaw(self, s: _State) -> float:
        # Pinch axis along the hinge axis: the ball then pivots about it inside the pinch.
        return self._yaw_closing_along(math.atan2(s.axis[1], s.axis[0]))

    # --- phase logic ------------------------------------------------------------------

    def _hold(self, closure: float) -> _Line:
        return _Line(self._hold_at.copy(), self._hold_yaw, closure)

    def _holds(self, obs: Observation, tcp: FloatArray, target: FloatArray, width: float,
               near: float) -> bool:
        return bool(obs.gripper_command > 0.5 and width - 0.012 < obs.gripper_width < width + 0.004
                    and np.linalg.norm(tcp - target) < near)

    def _closing_on(self, obs: Observation, tcp: FloatArray, target: FloatArray,
                    width: float) -> bool:
        return bool(obs.gripper_command > 0.5 and obs.gripper_width > width + 0.004
                    and np.linalg.norm(tcp - target) < 0.02)

    def _squeezing(self, obs: Observation) -> bool:
        return self._closed_since is None or obs.timestamp - self._closed_since < self.config.close_time

    def _decide(self, obs: Observation, tcp: FloatArray, s: _State) -> _Line | _Arc:
        """The phase's motion: whatever is held first, then the lid, then the duck."""
        lid_open = s.lid >= math.radians(self.config.lid_open_deg)
        if self._holds(obs, tcp, s.duck, self._duck_w, 0.035):
            return self._carry(obs, tcp, s, lid_open)
        if self._holds(obs, tcp, s.knob, self._knob_w, 0.02):
            return self._swing(obs, s)
        if not lid_open:
            return self._grasp(obs, tcp, s.knob, self._knob_yaw(s), self._knob_w, "knob")
        if np.linalg.norm(tcp[:2] - s.knob[:2]) < 0.05 and tcp[2] < s.knob[2] + 0.07:
            self.phase = "leave_knob"  # straight up: the fingers straddle the knob's post
            return _Line(np.array([tcp[0], tcp[1], s.knob[2] + 0.09]), self._hold_yaw, 0.0)
        local = s.pot_rot.T @ (s.duck - s.pot)
        if np.max(np.abs(local[:2])) < self._task.cooker.inner_half_size:
            if obs.gripper_command > 0.0 or local[2] >= self._rim:
                self.phase = "release"  # the fingers are still opening; the duck falls in
                return self._hold(0.0)
            self.phase = "retreat"
            return _Line(np.array([tcp[0], tcp[1], self._rim + 0.18]), self._hold_yaw, 0.0)
        duck_yaw = self._yaw_closing_along(s.duck_yaw + math.pi / 2)
        return self._grasp(obs, tcp, s.duck, duck_yaw, self._duck_w, "duck")

    def _swing(self, obs: Observation, s: _State) -> _Line | _Arc:
        """Knob in the hand: squeeze, swing the lid past vertical, let go."""
        target = math.radians(self.config.lid_target_deg)
        if self._squeezing(obs):
            self.phase = "squeeze_knob"
            return self._hold(1.0)
        if s.lid < target:
            self.phase = "swing"
            return _Arc(target + 0.02, 1.0)  # aim a little past: the arm lags its command
        self.phase = "release_knob"
        return self._hold(0.0)

    def _grasp(self, obs: Observation, tcp: FloatArray, target: FloatArray, yaw: float,
               width: float, name: str) -> _Line:
        """Open if closed on nothing or blocked, then reach above `target`, descend, close."""
        blocked = (self._closed_since is not None
                   and obs.timestamp - self._closed_since > self.config.blocked_time)
        if self._closing_on(obs, tcp, target, width) and not blocked:
            self.phase = f"close_{name}"
            return self._hold(1.0)
        if obs.gripper_command > 0.5:
            self.phase = "open"  # closed on nothing or blocked (a missed grasp, a dropped object)
            return self._hold(0.0)
        c = self.config
        above = target + np.array([0.0, 0.0, c.approach_height])
        aligned = (np.linalg.norm(tcp[:2] - target[:2]) < c.xy_tol
                   and abs(wrap_half_turn(self._hold_yaw - yaw)) < c.yaw_tol)
        if aligned and abs(tcp[2] - target[2]) < c.z_tol:
            self.phase = f"close_{name}"
            return _Line(target.copy(), yaw, 1.0)
        if aligned and tcp[2] < above[2] + c.z_tol:
            self.phase = f"descend_{name}"
            return _Line(target.copy(), yaw, 0.0)
        if tcp[2] < above[2] - 0.03 and np.linalg.norm(tcp[:2] - target[:2]) > 0.03:
            self.phase = "clear"  # low and away from the target: rise before travelling
            return _Line(np.array([tcp[0], tcp[1], above[2]]), self._hold_yaw, 0.0)
        self.phase = f"reach_{name}"
        return _Line(above, yaw, 0.0)

    def _carry(self, obs: Observation, tcp: FloatArray, s: _State, lid_open: bool) -> _Line:
        c = self.config
        if self._squeezing(obs):
            self.phase = "squeeze_duck"
            return self._hold(1.0)
        dz = tcp[2] - s.duck[2]
        if not lid_open:
            # Holding the duck with the lid shut (a takeover): set it down where it is.
            table_z = self._duck_c + dz
            if tcp[2] > table_z + c.z_tol:
                self.phase = "set_down"
                return _Line(np.array([tcp[0], tcp[1], table_z]), self._hold_yaw, 1.0)
            self.phase = "release"
            return self._hold(0.0)
        release_z = self._rim + c.drop_clearance + self._duck_c + dz
        carry_z = release_z + 0.04
        goal = s.pot[:2] + (tcp[:2] - s.duck[:2])  # keep the duck, not the TCP, over the pot
        yaw = self._knob_yaw(s)  # palm along the hinge: clear of the open lid
        if np.linalg.norm(s.duck[:2] - s.pot[:2]) > c.place_tol:
            if tcp[2] < carry_z - c.z_tol:
                self.phase = "lift"
                return _Line(np.array([tcp[0], tcp[1], carry_z]), self._hold_yaw, 1.0)
            self.phase = "carry"
            return _Line(np.array([goal[0], goal[1], carry_z]), yaw, 1.0)
        if tcp[2] > release_z + c.z_tol:
            self.phase = "lower"
            return _Line(np.array([goal[0], goal[1], release_z]), yaw, 1.0)
        self.phase = "release"
        return self._hold(0.0)

    # --- motion -----------------------------------------------------------------------

    def _solve_rows(self, q: FloatArray, poses: list[tuple[FloatArray, float]],
                    closure: float) -> FloatArray:
        """IK row by row, warm started from the previous row; an unreachable pose holds."""
        rows = np.empty((len(poses), 8))
        q_prev = q
        for i, (pos, yaw) in enumerate(poses):
            try:
                q_prev = self._ik.solve(q_prev, pos, self._rot(yaw))
            except IKError:
                self.ik_failures += 1  # keep the last reachable row; the next chunk re-plans
            rows[i, :7] = q_prev
            rows[i, 7] = closure
        return rows

    def _plan_line(self, q: FloatArray, m: _Line) -> FloatArray:
        """Row i: the TCP i steps along the line towards the waypoint (row 0 = start),
        the yaw turning towards its target at `yaw_rate`."""
        c = self.config
        tcp, rot = self._ik.fk(q)
        yaw0 = self._yaw_of(rot)
        step, turn = c.speed / c.control_hz, c.yaw_rate / c.control_hz
        delta = m.waypoint - tcp
        dist = float(np.linalg.norm(delta))
        dyaw = m.yaw - yaw0
        poses = []
        for i in range(c.chunk):
            frac = 1.0 if dist < 1e-9 else min(1.0, i * step / dist)
            poses.append((tcp + frac * delta, yaw0 + float(np.clip(dyaw, -i * turn, i * turn))))
        return self._solve_rows(q, poses, m.closure)

    def _plan_arc(self, q: FloatArray, s: _State, m: _Arc) -> FloatArray:
        """Row i: the commanded TCP turned about the hinge axis by i steps of `swing_rate`,
        until the lid would reach the target; the hand's yaw and tilt stay as they are."""
        c = self.config
        tcp, rot = self._ik.fk(q)
        yaw = self._yaw_of(rot)
        axis = s.axis / np.linalg.norm(s.axis)
        rc = tcp - s.hinge
        rk = s.knob - s.hinge
        rk_p, rc_p = rk - axis * float(axis @ rk), rc - axis * float(axis @ rc)
        # The lid angle the commanded TCP stands for: the measured angle plus how far the
        # commanded TCP leads the knob about the axis (so a lagging arm is not overdriven).
        lead = math.atan2(float(axis @ np.cross(rk_p, rc_p)), float(rk_p @ rc_p))
        remaining = max(0.0, m.angle - (s.lid + lead))
        step = c.swing_rate / c.control_hz
        poses = [(s.hinge + _rotate(rc, axis, min(i * step, remaining)), yaw)
                 for i in range(c.chunk)]
        return self._solve_rows(q, poses, m.closure)
