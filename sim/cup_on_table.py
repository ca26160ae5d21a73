"""cup_on_table: the cup's seeded randomisation and its success predicate.

Success (evaluated every control step) needs all of:
- upright: the cup's axis within `max_tilt_deg` of vertical;
- released: no finger touches the cup, and the cup's bottom rests on the table;
- inside: the cup's centre (xy) inside the black region shrunk by `region_margin`.
"""

from __future__ import annotations

from dataclasses import dataclass

import mujoco
import numpy as np

from vlaconf.sim.geometry import tilt_deg
from vlaconf.sim.scene_handles import SceneHandles
from vlaconf.sim.task_config import CupOnTableConfig


@dataclass(frozen=True, kw_only=True)
class CupStatus:
    success: bool
    upright: bool
    released: bool
    inside: bool
    cup_pos: tuple[float, float, float]
    tilt_deg: float


class CupOnTable:
    """The `Task` of cup_on_table: builds the cup and the region, randomises and judges them."""

    def __init__(self, config: CupOnTableConfig):
        self._config = config
        self.color_index = 0

    @property
    def config(self) -> CupOnTableConfig:
        return self._config

    def build(self, spec: mujoco.MjSpec) -> None:
        r = self._config.region
        # A flat decal: drawn on the table, never touched (the cup rests on the table box).
        spec.worldbody.add_geom(name="target_region", type=mujoco.mjtGeom.mjGEOM_BOX,
                                size=[r.half_size[0], r.half_size[1], 0.0005],
                                pos=[r.center[0], r.center[1], 0.0006], rgba=r.rgba,
                                contype=0, conaffinity=0)
        c = self._config.cup
        body = spec.worldbody.add_body(name="cup", pos=[0.5, 0.2, c.height / 2])
        body.add_freejoint(name="cup_free")
        body.add_geom(name="cup_body", type=mujoco.mjtGeom.mjGEOM_CYLINDER,
                      size=[c.radius, c.height / 2, 0], mass=c.mass, rgba=c.colors[0],
                      friction=[c.friction, 0.01, 0.001], condim=4)
        # Rim and handle are drawn only; the grasp is on the body.
        body.add_geom(name="cup_rim", type=mujoco.mjtGeom.mjGEOM_CYLINDER,
                      size=[c.radius * 1.04, 0.004, 0], pos=[0, 0, c.height / 2 - 0.004],
                      rgba=[0.95, 0.95, 0.95, 1], contype=0, conaffinity=0, mass=0)
        body.add_geom(name="cup_handle", type=mujoco.mjtGeom.mjGEOM_CAPSULE,
                      fromto=[c.radius, 0, c.height * 0.3, c.radius + 0.02, 0, 0],
                      size=[0.006, 0, 0], rgba=c.colors[0], contype=0, conaffinity=0, mass=0)

    def bind(self, model: mujoco.MjModel, handles: SceneHandles) -> None:
        self._model = model
        self._cup_body = model.body("cup").id
        self._cup_geom = model.geom("cup_body").id
        self._cup_tinted = [model.geom(n).id for n in ("cup_body", "cup_handle")]
        self._cup_qpos = model.jnt_qposadr[model.joint("cup_free").id]
        self._cup_dof = model.jnt_dofadr[model.joint("cup_free").id]
        self._finger_bodies = {model.body(n).id for n in handles.finger_bodies}

    def randomize(self, data: mujoco.MjData, rng: np.random.Generator) -> None:
        """Place the cup upright at a seeded pose with a seeded colour."""
        c = self._config.cup
        x = rng.uniform(c.x_range[0], c.x_range[1])
        y = rng.uniform(c.y_range[0], c.y_range[1])
        yaw = rng.uniform(c.yaw_range[0], c.yaw_range[1])
        self.color_index = int(rng.integers(len(c.colors)))
        a = self._cup_qpos
        data.qpos[a : a + 3] = [x, y, c.height / 2 + 1e-4]
        data.qpos[a + 3 : a + 7] = [np.cos(yaw / 2), 0.0, 0.0, np.sin(yaw / 2)]
        data.qvel[self._cup_dof : self._cup_dof + 6] = 0.0
        for gid in self._cup_tinted:
            self._model.geom_rgba[gid] = c.colors[self.color_index]

    def cup_pose(self, data: mujoco.MjData) -> tuple[np.ndarray, np.ndarray]:
        """Cup centre [m] and rotation matrix (3x3) in the world frame."""
        return data.xpos[self._cup_body].copy(), data.xmat[self._cup_body].reshape(3, 3).copy()

    def layout_variant(self, data: mujoco.MjData, rng: np.random.Generator) -> None:
        """Nothing: a rigid cup has no state a reset does not draw, other than held."""

    def privileged(self, data: mujoco.MjData) -> dict[str, np.ndarray]:
        """`cup_pos` (3,) [m] and `cup_rot` (9,) row-major, world frame."""
        pos, rot = self.cup_pose(data)
        return {"cup_pos": pos, "cup_rot": rot.reshape(9)}

    def fingers_touch_cup(self, data: mujoco.MjData) -> bool:
        for i in range(data.ncon):
            con = data.contact[i]
            g1, g2 = int(con.geom1), int(con.geom2)
            if self._cup_geom not in (g1, g2):
                continue
            other = g2 if g1 == self._cup_geom else g1
            if int(self._model.geom_bodyid[other]) in self._finger_bodies:
                return True
        return False

    def evaluate(self, data: mujoco.MjData) -> CupStatus:
        cfg = self._config
        pos, _ = self.cup_pose(data)
        tilt = tilt_deg(data.xmat[self._cup_body])
        upright = tilt <= cfg.success.max_tilt_deg
        bottom = pos[2] - cfg.cup.height / 2 * np.cos(np.radians(tilt))
        released = (not self.fingers_touch_cup(data)) and bottom <= cfg.success.max_bottom_height
        r = cfg.region
        margin = cfg.success.region_margin
        inside = bool(
            abs(pos[0] - r.center[0]) <= r.half_size[0] - margin
            and abs(pos[1] - r.center[1]) <= r.half_size[1] - margin
        )
        return CupStatus(
            success=bool(upright and released and inside),
            upright=bool(upright),
            released=bool(released),
            inside=inside,
            cup_pos=(float(pos[0]), float(pos[1]), float(pos[2])),
            tilt_deg=tilt,
        )
