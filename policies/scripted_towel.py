"""Scripted expert for fold_towel: a closed-loop corner-to-corner fold from the simulator's state.

Every `infer` call decides the phase from the current state alone (the towel's
vertices, whether a finger touches it, the gripper, the TCP), never from a clock
or a replayed plan, so the expert can take over from any state in the middle of
an episode (it doubles as the simulated teleoperator).

The fold: pinch one corner a little inside its tip (fingertips pressed a few mm
into the cloth, then closed, FACTS.md), lift it along a straight line to an apex
above the fold line (the diagonal through the two other corners), go straight
down to the mirror of the grasp point beside the opposite corner, open, retreat.
Up-and-down beats a semicircle, which crumples the cloth (FACTS.md). The hand
points down with its fingers closing across the diagonal, so the pinch gathers a
ridge along it.

Phases: reach, descend, close, squeeze, lift, lower, release, retreat (and
regrasp after a pinch that missed). Motion is a straight TCP line per chunk at a
fixed speed, yaw turned at a bounded rate, joint targets by Pinocchio IK.
"""

from __future__ import annotations

import contextlib
from dataclasses import dataclass
from typing import Any

import numpy as np

from vlaconf.policies.base import Observation, PolicyMetadata, PolicyOutput
from vlaconf.policies.ik import FloatArray, IKError, PoseIK
from vlaconf.policies.motion import plan_start
from vlaconf.sim import towel_metrics as tm
from vlaconf.sim.fold_towel import FoldTowelConfig
from vlaconf.sim.world import SimWorld


@dataclass(frozen=True, kw_only=True)
class TowelExpertConfig:
    chunk: int = 16  # H rows, as the built-in VLA emits
    control_hz: float = 15.0
    speed: float = 0.15  # [m/s] TCP speed in free space
    carry_speed: float = 0.10  # [m/s] with the cloth: slower, so the hanging half swings less
    yaw_rate: float = 0.8  # [rad/s] hand turn rate
    # [m] grasp point inside the corner, along the diagonal. With 10 x 10 at 30 mm, pinches
    # at 15-25 mm hold the corner tip between the pads; at 30 mm the corner triangle's stiff
    # edge spans the pads and the pinch slips; at 35-50 mm the tip hangs 4 cm below the pads
    # and folds under when laid down (probed).
    grasp_inset: float = 0.02
    pinch_along: bool = True  # fingers close along the diagonal through the grasped corner
    preshape: float = 0.2  # closure while approaching: fingers 60 mm apart (40 mm or less slips)
    approach_height: float = 0.08  # [m] TCP above the cloth before descending
    # TCP height pressing the fingertips ~3 mm into the cloth (pads reach 8 mm below the TCP).
    press_z: float = 0.010
    apex_frac: float = 0.7  # apex TCP height as a fraction of half the diagonal
    place_z: float = 0.03  # [m] TCP height at which the corner is let go
    # [m] TCP inside the target corner at the release: the mirror of the grasp point.
    place_inset: float = 0.02
    retreat_z: float = 0.20  # [m]
    xy_tol: float = 0.003  # [m] at a waypoint (xy): the pinch works within +-5 mm
    z_tol: float = 0.005  # [m] at a waypoint (z)
    close_time: float = 0.8  # [s] closing and squeezing before lifting
    open_time: float = 0.5  # [s] opening before retreating
    held_dist: float = 0.05  # [m] a held corner is this close to the TCP
    done_mirror_frac: float = 0.25  # done (fraction of L) once the mirror distance is below


class ScriptedTowelExpert:
    """`Policy` reading privileged state (`towel_verts`, `towel_touched`) from the observation."""

    def __init__(self, world: SimWorld, ik_model: Any, tcp_frame: str,
                 config: TowelExpertConfig | None = None):
        self.config = config or TowelExpertConfig()
        task = world.task_config
        if not isinstance(task, FoldTowelConfig):
            raise TypeError(f"ScriptedTowelExpert drives fold_towel, not {task.name}")
        self._ik = PoseIK(ik_model, tcp_frame, rest=world.arm.home)
        _, self._down = self._ik.fk(world.arm.home)  # hand pointing down, home yaw
        self._n = task.towel.count
        self._side = task.towel.side
        self._corners = list(tm.corner_indices(self._n).values())  # 00, 0n, n0, nn
        self._closed_since: float | None = None
        self._opened_since: float | None = None
        self._last_plan: tuple[int, FloatArray] | None = None
        self.phase = "reach"

    @property
    def metadata(self) -> PolicyMetadata:
        c = self.config
        return PolicyMetadata(name="scripted_towel", chunk=c.chunk, control_hz=c.control_hz,
                              uses_images=False)

    def reset(self, *, instruction: str, seed: int) -> None:
        self._closed_since = None
        self._opened_since = None
        self._last_plan = None
        self.phase = "reach"

    def infer(self, obs: Observation) -> PolicyOutput:
        if "towel_verts" not in obs.sim_state:
            raise ValueError("scripted_towel needs Observation.sim_state['towel_verts'] (sim only)")
        verts = np.asarray(obs.sim_state["towel_verts"], dtype=np.float64)
        touched = bool(obs.sim_state.get("towel_touched", np.zeros(1))[0] > 0.5)
        q_start = plan_start(obs, self._last_plan)
        tcp, _ = self._ik.fk(obs.q)
        hold_at, _ = self._ik.fk(q_start)  # "stay" means stay where we are commanded
        self._track_gripper(obs)
        waypoint, yaw, closure, speed = self._decide(obs, verts, touched, tcp, hold_at)
        rows = self._plan(q_start, waypoint, yaw, closure, speed)
        self._last_plan = (obs.step, rows)
        return PolicyOutput(actions=rows)

    def _track_gripper(self, obs: Observation) -> None:
        """Since when the gripper has been commanded closed / open [s, robot clock]."""
        if obs.gripper_command > 0.5:
            self._opened_since = None
            if self._closed_since is None:
                self._closed_since = obs.timestamp
        else:
            self._closed_since = None
            if self._opened_since is None:
                self._opened_since = obs.timestamp

    # --- geometry of the fold -------------------------------------------------------------

    def _fold(self, verts: FloatArray, tcp: FloatArray, holding: bool) -> tuple[int, int]:
        """(grasped corner, target corner) vertex indices: corner (0, n-1) onto (n-1, 0) or back.

        That folds along the grid diagonal through (0, 0) and (n-1, n-1), which is a line of
        mesh edges (the flexcomp grid splits each cell along it): the crease forms cleanly,
        where a fold across the other diagonal corrugates. Held: the candidate nearest the
        TCP. Otherwise the one whose direction from the towel's centre is nearest -45 deg in
        the world (the far right corner; unambiguous for any yaw, the two are opposite).
        """
        a, b = self._corners[1], self._corners[2]
        if holding:
            g = min((a, b), key=lambda k: float(np.linalg.norm(verts[k] - tcp)))
        else:
            center = verts.mean(axis=0)[:2]
            d = np.array([1.0, -1.0]) / np.sqrt(2.0)
            g = max((a, b), key=lambda k: float(np.dot(verts[k, :2] - center, d)))
        return g, b if g == a else a

    def _frame(self, verts: FloatArray, g: int, t: int) -> tuple[FloatArray, FloatArray, float]:
        """Fold-line midpoint (xy), unit vector from it towards the grasped side, hand yaw.

        From the two corners on the fold line, which stay put while the other half moves.
        """
        a, b = (k for k in self._corners if k not in (g, t))
        mid = (verts[a, :2] + verts[b, :2]) / 2
        line = verts[b, :2] - verts[a, :2]
        u = np.array([-line[1], line[0]]) / max(float(np.linalg.norm(line)), 1e-9)
        if np.dot(u, verts[t, :2] - mid) > 0:
            u = -u
        # Fingers close along the hand's y, which points along (sin yaw, -cos yaw): across u,
        # or along u with `pinch_along`.
        yaw = float(np.arctan2(u[1], u[0])) + (np.pi / 2 if self.config.pinch_along else 0.0)
        yaw = (yaw + np.pi / 2) % np.pi - np.pi / 2  # the same grip turned by pi: keep |yaw| small
        return mid, u, yaw

    # --- phase logic ------------------------------------------------------------------------

    def _decide(self, obs: Observation, verts: FloatArray, touched: bool, tcp: FloatArray,
                hold_at: FloatArray) -> tuple[FloatArray, float | None, float, float]:
        """(TCP waypoint, hand yaw or None to keep it, closure, speed)."""
        c = self.config
        closed = obs.gripper_command > 0.5
        near = min(float(np.linalg.norm(verts[k] - tcp)) for k in self._corners)
        holding = closed and touched and near < c.held_dist
        g, t = self._fold(verts, tcp, holding)
        mid, u, yaw = self._frame(verts, g, t)
        half_diag = self._side / np.sqrt(2.0)
        # Folded, or so far along that a retry would do more harm than good: release, retreat.
        folded = min(tm.mirror_distances(verts, self._n).values()) < c.done_mirror_frac * self._side
        # Where the TCP lets go, from the target corner: it stays put while the fold line's
        # corners may be dragged a little, and anchoring on them would chase them.
        place_xy = verts[t, :2] + self._inset_dir(verts, t, mid) * c.place_inset
        placed = tcp[2] < c.place_z + c.z_tol and np.linalg.norm(tcp[:2] - place_xy) < 3 * c.xy_tol
        if folded and (not holding or placed):
            opening = self._opened_since is None or obs.timestamp - self._opened_since < c.open_time
            if closed or opening:
                self.phase = "release"
                return hold_at, None, 0.0, c.speed
            self.phase = "retreat"
            return np.array([tcp[0], tcp[1], c.retreat_z]), None, 0.0, c.speed
        if holding:
            return self._carry(obs, verts, tcp, hold_at, mid, u, yaw, place_xy, half_diag)
        if closed:
            grasp_xy = verts[g, :2] + self._inset_dir(verts, g, mid) * c.grasp_inset
            at_grasp = (np.linalg.norm(tcp[:2] - grasp_xy) < 2 * c.xy_tol
                        and tcp[2] < c.press_z + c.z_tol)
            if at_grasp and (self._closed_since is None or
                             obs.timestamp - self._closed_since < c.close_time):
                self.phase = "close"
                return hold_at, None, 1.0, c.speed
            # Closed without the cloth (a missed pinch, or a takeover): open and rise.
            self.phase = "regrasp"
            return np.array([tcp[0], tcp[1], c.press_z + c.approach_height]), None, 0.0, c.speed
        return self._approach(verts, tcp, g, mid, yaw)

    def _inset_dir(self, verts: FloatArray, g: int, mid: FloatArray) -> FloatArray:
        d = mid - verts[g, :2]
        out: FloatArray = d / max(float(np.linalg.norm(d)), 1e-9)
        return out

    def _approach(self, verts: FloatArray, tcp: FloatArray, g: int, mid: FloatArray,
                  yaw: float) -> tuple[FloatArray, float | None, float, float]:
        c = self.config
        grasp = verts[g, :2] + self._inset_dir(verts, g, mid) * c.grasp_inset
        above_z = c.press_z + c.approach_height
        aligned = np.linalg.norm(tcp[:2] - grasp) < c.xy_tol
        if aligned and tcp[2] < c.press_z + c.z_tol:
            self.phase = "close"
            return np.array([grasp[0], grasp[1], c.press_z]), yaw, 1.0, c.speed
        if aligned and tcp[2] < above_z + c.z_tol:
            self.phase = "descend"
            return np.array([grasp[0], grasp[1], c.press_z]), yaw, c.preshape, c.speed / 2
        if tcp[2] < above_z - 0.02 and np.linalg.norm(tcp[:2] - grasp) > 0.02:
            self.phase = "clear"  # low and away from the grasp point: rise before travelling
            return np.array([tcp[0], tcp[1], above_z]), yaw, c.preshape, c.speed
        self.phase = "reach"
        return np.array([grasp[0], grasp[1], above_z]), yaw, c.preshape, c.speed

    def _carry(self, obs: Observation, verts: FloatArray, tcp: FloatArray, hold_at: FloatArray,
               mid: FloatArray, u: FloatArray, yaw: float, place_xy: FloatArray,
               half_diag: float) -> tuple[FloatArray, float | None, float, float]:
        c = self.config
        # Squeeze before lifting; a corner already off the table was squeezed before (takeover).
        lifted = tcp[2] > c.press_z + 0.01
        squeezing = self._closed_since is None or obs.timestamp - self._closed_since < c.close_time
        if squeezing and not lifted:
            self.phase = "squeeze"
            return hold_at, None, 1.0, c.speed
        apex = np.array([mid[0], mid[1], c.apex_frac * half_diag])
        # Signed distance of the TCP past the fold line, towards the target side [m].
        past = float(np.dot(mid - tcp[:2], u))
        if past < -c.xy_tol * 2:
            self.phase = "lift"
            return apex, yaw, 1.0, c.carry_speed
        place = np.array([place_xy[0], place_xy[1], c.place_z])
        if np.linalg.norm(tcp - place) > c.z_tol * 2:
            self.phase = "lower"
            return place, yaw, 1.0, c.carry_speed
        self.phase = "release"
        return hold_at, None, 0.0, c.speed

    # --- motion -----------------------------------------------------------------------------

    def _plan(self, q: FloatArray, waypoint: FloatArray, yaw: float | None, closure: float,
              speed: float) -> FloatArray:
        """Row i: the TCP i steps along the line towards `waypoint` (row 0 = start), the hand
        turning towards `yaw` at `yaw_rate`."""
        c = self.config
        tcp, rot = self._ik.fk(q)
        yaw0 = float(np.arctan2(rot[1, 0], rot[0, 0]))  # hand x axis; 0 at the home yaw
        dyaw = 0.0 if yaw is None else float((yaw - yaw0 + np.pi) % (2 * np.pi) - np.pi)
        step = speed / c.control_hz
        turn = c.yaw_rate / c.control_hz
        delta = waypoint - tcp
        dist = float(np.linalg.norm(delta))
        rows = np.empty((c.chunk, 8))
        q_prev = q
        for i in range(c.chunk):
            frac = 1.0 if dist < 1e-9 else min(1.0, i * step / dist)
            a = yaw0 + float(np.clip(dyaw, -i * turn, i * turn))
            rz = np.array([[np.cos(a), -np.sin(a), 0.0], [np.sin(a), np.cos(a), 0.0],
                           [0.0, 0.0, 1.0]])
            # An unreachable row holds the last reachable one rather than jump.
            with contextlib.suppress(IKError):
                q_prev = self._ik.solve(q_prev, tcp + frac * delta, rz @ self._down)
            rows[i, :7] = q_prev
            rows[i, 7] = closure
        return rows
