"""Scripted expert for cup_on_table: a closed-loop pick and place from the simulator's state.

Every `infer` call decides the phase from the current state alone (where the cup
is, whether it is between closed fingers, where the TCP is), never from a clock or
a replayed plan, so the expert can take over from any state in the middle of an
episode (it doubles as the simulated teleoperator). It then plans a straight TCP
line towards the phase's waypoint at a fixed Cartesian speed, hand pointing down,
and turns it into joint targets with Pinocchio IK, one per control step.

Phases: reach above the cup, descend, close, lift, carry over the target region,
lower, open, retreat.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from vlaconf.policies.base import Observation, PolicyMetadata, PolicyOutput
from vlaconf.policies.ik import FloatArray, IKError, PoseIK
from vlaconf.policies.motion import SpeedGovernor, plan_start
from vlaconf.sim.task_config import CupOnTableConfig
from vlaconf.sim.world import SimWorld


@dataclass(frozen=True, kw_only=True)
class CupExpertConfig:
    chunk: int = 16  # H rows, as the built-in VLA emits
    control_hz: float = 15.0
    # [m/s] TCP speed on straight segments; rows are shortened where a joint would exceed the
    # speeds the driver delivers (joint 2 saturates first on the FR3 at dynamics 0.4).
    speed: float = 0.18
    # [m/s^2] TCP acceleration of the speed trapezoid: 0 to full speed in 0.3 s.
    accel: float = 0.6
    approach_height: float = 0.13  # [m] above the cup's centre before descending
    carry_height: float = 0.20  # [m] TCP height while carrying
    grasp_height_frac: float = 0.55  # grasp at this fraction of the cup's height
    xy_tol: float = 0.008  # [m] aligned above the cup
    z_tol: float = 0.008  # [m] at a waypoint's height
    close_time: float = 0.5  # [s] squeeze before lifting
    place_tol: float = 0.012  # [m] cup centre to region centre before lowering


class ScriptedCupExpert:
    """`Policy` reading privileged state from a `SimWorld`."""

    def __init__(self, world: SimWorld, ik_model: Any, tcp_frame: str,
                 config: CupExpertConfig | None = None):
        self.config = config or CupExpertConfig()
        self._world = world
        self._ik = PoseIK(ik_model, tcp_frame, rest=world.arm.home)
        _, self._down = self._ik.fk(world.arm.home)  # hand pointing down, home yaw
        task = world.task_config
        if not isinstance(task, CupOnTableConfig):
            raise TypeError(f"ScriptedCupExpert drives cup_on_table, not {task.name}")
        self._cup_r = task.cup.radius
        self._cup_h = task.cup.height
        self._goal_xy = np.asarray(task.region.center, dtype=np.float64)
        self._dq_max = world.arm.dq_max * 0.95  # margin for the servo's tracking overshoot
        self._closed_since: float | None = None
        self._last_plan: tuple[int, FloatArray] | None = None
        self._hold_at = np.zeros(3)
        self._governor = SpeedGovernor()
        self.phase = "reach"

    @property
    def metadata(self) -> PolicyMetadata:
        c = self.config
        return PolicyMetadata(name="scripted_cup", chunk=c.chunk, control_hz=c.control_hz,
                              uses_images=False)

    def reset(self, *, instruction: str, seed: int) -> None:
        self._closed_since = None
        self._last_plan = None
        self._governor.reset()
        self.phase = "reach"

    def infer(self, obs: Observation) -> PolicyOutput:
        tcp, _ = self._ik.fk(obs.q)
        q_start = plan_start(obs, self._last_plan)
        if "cup_pos" not in obs.sim_state:
            raise ValueError("scripted_cup needs Observation.sim_state['cup_pos'] (sim only)")
        cup = obs.sim_state["cup_pos"]
        v_now = self._commanded_velocity(obs.step)
        start, _ = self._ik.fk(q_start)
        # "Stay" means come to rest where braking from the commanded motion ends, not snap
        # back to where the arm was commanded when the observation was taken.
        speed = float(np.linalg.norm(v_now))
        self._hold_at = start + v_now * speed / (2.0 * self.config.accel)
        waypoint, closure = self._decide(obs, tcp, cup)
        rows = self._plan(q_start, waypoint, closure, v_now, self._governor.update(obs))
        self._last_plan = (obs.step, rows)
        return PolicyOutput(actions=rows)

    def _held(self, obs: Observation, tcp: FloatArray, cup: FloatArray) -> bool:
        d = 2 * self._cup_r
        between = np.linalg.norm(tcp[:2] - cup[:2]) < 0.02 and abs(tcp[2] - cup[2]) < 0.04
        return bool(obs.gripper_command > 0.5 and d - 0.012 < obs.gripper_width < d + 0.004
                    and between)

    def _decide(self, obs: Observation, tcp: FloatArray, cup: FloatArray) -> tuple[FloatArray, float]:
        c = self.config
        grasp_z = self._cup_h * c.grasp_height_frac
        cup_xy = cup[:2]
        at_goal = np.linalg.norm(cup_xy - self._goal_xy) < c.place_tol + 0.03
        resting = cup[2] < self._cup_h / 2 + 0.006
        if obs.gripper_command > 0.5:
            if self._closed_since is None:
                self._closed_since = obs.timestamp
        else:
            self._closed_since = None
        if self._held(obs, tcp, cup):
            return self._carry(obs, tcp, cup, grasp_z, resting)
        if at_goal and resting and np.linalg.norm(tcp[:2] - cup_xy) < 0.03:
            if obs.gripper_command > 0.0 or obs.gripper_width < 2 * self._cup_r + 0.008:
                self.phase = "release"  # open, and wait until the fingers have let go
                return self._hold_at.copy(), 0.0
            self.phase = "retreat"
            return np.array([tcp[0], tcp[1], c.carry_height + 0.05]), 0.0
        if obs.gripper_command > 0.5 and obs.gripper_width > 2 * self._cup_r + 0.004:
            self.phase = "close"  # still closing on the cup
            return self._hold_at.copy(), 1.0
        return self._approach(tcp, cup_xy, grasp_z)

    def _approach(self, tcp: FloatArray, cup_xy: FloatArray, grasp_z: float) -> tuple[FloatArray, float]:
        c = self.config
        above = np.array([cup_xy[0], cup_xy[1], grasp_z + c.approach_height])
        aligned = np.linalg.norm(tcp[:2] - cup_xy) < c.xy_tol
        if aligned and abs(tcp[2] - grasp_z) < c.z_tol:
            self.phase = "close"
            return np.array([cup_xy[0], cup_xy[1], grasp_z]), 1.0
        if aligned and tcp[2] < above[2] + c.z_tol:
            self.phase = "descend"
            return np.array([cup_xy[0], cup_xy[1], grasp_z]), 0.0
        if tcp[2] < above[2] - 0.03 and np.linalg.norm(tcp[:2] - cup_xy) > 0.03:
            self.phase = "clear"  # low and away from the cup: rise before travelling
            return np.array([tcp[0], tcp[1], above[2]]), 0.0
        self.phase = "reach"
        return above, 0.0

    def _carry(self, obs: Observation, tcp: FloatArray, cup: FloatArray, grasp_z: float,
               resting: bool) -> tuple[FloatArray, float]:
        c = self.config
        if self._closed_since is None or obs.timestamp - self._closed_since < c.close_time:
            self.phase = "squeeze"
            return self._hold_at.copy(), 1.0
        offset = tcp[:2] - cup[:2]  # keep the cup, not the TCP, over the goal
        goal = self._goal_xy + offset
        if np.linalg.norm(cup[:2] - self._goal_xy) > c.place_tol:
            if tcp[2] < c.carry_height - c.z_tol:
                self.phase = "lift"
                return np.array([tcp[0], tcp[1], c.carry_height]), 1.0
            self.phase = "carry"
            return np.array([goal[0], goal[1], c.carry_height]), 1.0
        if not resting:
            self.phase = "lower"
            return np.array([goal[0], goal[1], grasp_z + 0.002]), 1.0
        self.phase = "release"
        return self._hold_at.copy(), 0.0

    # --- motion -----------------------------------------------------------------------

    def _commanded_velocity(self, step: int) -> FloatArray:
        """TCP velocity [m/s] the previous chunk commands at `step` (zero without one)."""
        if self._last_plan is None:
            return np.zeros(3)
        origin, rows = self._last_plan
        i = step - origin
        if not 0 <= i < len(rows) - 1:
            return np.zeros(3)
        a, _ = self._ik.fk(rows[i, :7])
        b, _ = self._ik.fk(rows[i + 1, :7])
        return (b - a) * self.config.control_hz

    def _plan(self, q: FloatArray, waypoint: FloatArray, closure: float,
              v_now: FloatArray, scale: float = 1.0) -> FloatArray:
        """Rows along the straight TCP line from the start (row 0) towards `waypoint`, at
        `scale` of the TCP and joint speeds (below 1 while the arm lags, `SpeedGovernor`).

        The TCP speed follows a trapezoid: from the speed already commanded along this
        direction, up by `accel` per second to `speed`, and down so it arrives at rest.
        Starting a move at full speed would be a velocity step: the safety filter clamps
        it, and a chunk arriving a few steps late would jump by several rows at once.
        """
        c = self.config
        tcp, _ = self._ik.fk(q)
        dt = 1.0 / c.control_hz
        delta = waypoint - tcp
        dist = float(np.linalg.norm(delta))
        direction = delta / dist if dist > 1e-9 else np.zeros(3)
        v = max(0.0, float(np.dot(v_now, direction)))
        rows = np.empty((c.chunk, 8))
        rows[:, 7] = closure
        rows[0, :7] = q
        q_prev, s = q, 0.0
        for i in range(1, c.chunk):
            brake = float(np.sqrt(2.0 * c.accel * max(0.0, dist - s)))
            v = min(c.speed * scale, v + c.accel * dt, brake)
            q_prev, s_new = self._advance(q_prev, tcp, direction, s, min(dist, s + v * dt), scale)
            v = (s_new - s) / dt  # what the joint limits allowed
            s = s_new
            rows[i, :7] = q_prev
        return rows

    def _advance(self, q_prev: FloatArray, start: FloatArray, direction: FloatArray, s: float,
                 s_next: float, scale: float = 1.0) -> tuple[FloatArray, float]:
        """One row further along the line: from arc length `s` towards `s_next` [m], shortened
        where the joints would exceed the speeds the driver delivers (near singular postures
        a Cartesian step costs more joint motion), so the chunk is what the arm can follow."""
        per_row = self._dq_max * scale / self.config.control_hz
        for _ in range(4):
            try:
                q = self._ik.solve(q_prev, start + s_next * direction, self._down)
            except IKError:
                # No converged pose there: beyond the hand-down reach, or stalled a few mm short
                # (CI, HIL at 0.88x: residual 3 mm and 7 mrad ended the episode). The local
                # step below moves towards it inside the row's speeds instead.
                break
            ratio = float(np.max(np.abs(q - q_prev) / per_row))
            if ratio <= 1.0:
                return q, s_next
            s_next = s + (s_next - s) * 0.95 / ratio
        # Even the shortened step needs more joint motion than a row allows: the IK is also
        # turning the hand back to pointing down and moving the elbow in the null space, from
        # a start the arm's tracking error left off that posture (or it found another branch),
        # and neither shrinks with the step. Holding the start would plan the same chunk from
        # the same start forever (the arm stalled mid-reach on the HIL server); walking towards
        # the far solution would swing the arm off the line. One local least-squares step
        # towards the line's point, inside the row's joint speeds, closes part of the gap.
        q = self._ik.step(q_prev, start + s_next * direction, self._down, 0.95 * per_row)
        along = float(np.dot(self._ik.fk(q)[0] - start, direction))
        return q, float(np.clip(along, s, s_next))
