"""duck_into_cooker (articulated): open the cooker's hinged lid, put the toy duck in the pot.

Scene geometry is in `duck_assets`. Positions in m in the world frame, angles in rad
unless a key says deg. The cooker's pot frame is the centre of its floor's underside,
x towards its hinged (back) wall, z up.

Success (evaluated every control step) needs all of:
- inside: the duck's centre inside the pot's inner footprint shrunk by `footprint_margin`
  (in the pot frame) and below the rim;
- released: no finger touches the duck;
- resting: the duck moves slower than `max_speed`.
A closed lid blocks the opening physically, so the duck cannot get in without opening it.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Annotated, Literal

import mujoco
import numpy as np
from pydantic import Field, model_validator

from vlaconf.configs.loader import StrictModel
from vlaconf.sim.duck_assets import (
    COOKER_BODY,
    DUCK_BODY,
    DUCK_JOINT,
    DUCK_TINTED,
    KNOB_GEOM,
    LID_JOINT,
    add_cooker,
    add_duck,
)
from vlaconf.sim.scene_handles import SceneHandles
from vlaconf.sim.task_config import BaseTaskConfig, Range, Rgba

Length = Annotated[float, Field(gt=0.0, le=0.3)]


class DuckConfig(StrictModel):
    # Semi-axes of the body ellipsoid (length, width, height) [m]; the width is what the
    # gripper pinches, so it must fit the Franka Hand's 80 mm stroke with room to spare.
    body_half_size: Annotated[list[Annotated[float, Field(gt=0.005, le=0.06)]],
                              Field(min_length=3, max_length=3)]
    head_radius: Annotated[float, Field(gt=0.005, le=0.03)]
    mass: Annotated[float, Field(gt=0, le=0.5)]  # [kg] whole duck
    friction: Annotated[float, Field(gt=0, le=3.0)] = 1.0
    x_range: Range
    y_range: Range
    yaw_range: Range = [-3.1416, 3.1416]
    colors: Annotated[list[Rgba], Field(min_length=1)]

    @model_validator(mode="after")
    def _check(self) -> DuckConfig:
        if 2 * self.body_half_size[1] > 0.07:
            raise ValueError(f"body_half_size[1] {self.body_half_size[1]} makes the duck wider "
                             "than 70 mm: the Franka Hand (80 mm) could not grasp it")
        return self


class CookerConfig(StrictModel):
    inner_half_size: Annotated[float, Field(ge=0.04, le=0.15)]  # square pot, inside [m]
    wall_height: Length  # above the floor's top [m]
    wall_thickness: Annotated[float, Field(gt=0.002, le=0.03)] = 0.008
    floor_thickness: Annotated[float, Field(gt=0.002, le=0.03)] = 0.008
    lid_mass: Annotated[float, Field(gt=0, le=1.0)] = 0.1  # [kg] plate, post and knob
    lid_max_open_deg: Annotated[float, Field(gt=90, le=170)] = 110.0  # hinge stop
    hinge_damping: Annotated[float, Field(ge=0, le=5)] = 0.05  # [N m s/rad]
    hinge_frictionloss: Annotated[float, Field(ge=0, le=1)] = 0.02  # [N m]
    knob_radius: Annotated[float, Field(ge=0.006, le=0.03)] = 0.012  # [m] pinched ball
    knob_height: Annotated[float, Field(ge=0.02, le=0.1)] = 0.045  # ball centre above the lid
    x_range: Range
    y_range: Range
    yaw_range: Range = [0.0, 0.0]
    pot_rgba: Rgba = [0.75, 0.75, 0.78, 1.0]
    lid_rgba: Rgba = [0.55, 0.56, 0.6, 1.0]


class DuckSuccessConfig(StrictModel):
    footprint_margin: Annotated[float, Field(ge=0, le=0.05)] = 0.0  # [m]
    max_speed: Annotated[float, Field(gt=0, le=1.0)] = 0.05  # [m/s] duck centre "resting"


class DuckIntoCookerConfig(BaseTaskConfig):
    name: Literal["duck_into_cooker"]
    duck: DuckConfig
    cooker: CookerConfig
    success: DuckSuccessConfig = DuckSuccessConfig()

    @model_validator(mode="after")
    def _apart(self) -> DuckIntoCookerConfig:
        """The duck's start area must stay off the cooker's (yawed, open-lid) footprint."""
        c = self.cooker
        reach = (c.inner_half_size + c.wall_thickness) * math.sqrt(2) + 0.02
        d = self.duck
        gap_y = max(d.y_range[0] - c.y_range[1], c.y_range[0] - d.y_range[1])
        gap_x = max(d.x_range[0] - c.x_range[1], c.x_range[0] - d.x_range[1])
        if max(gap_x, gap_y) < reach + d.body_half_size[0]:
            raise ValueError("duck.x_range/y_range overlap the cooker's footprint at "
                             f"cooker.x_range/y_range (keep them {reach + d.body_half_size[0]:.3f} "
                             "m apart in x or y)")
        return self


@dataclass(frozen=True, kw_only=True)
class DuckStatus:
    success: bool
    inside: bool
    released: bool
    resting: bool
    duck_pos: tuple[float, float, float]
    lid_angle: float  # [rad] 0 = closed


def _draw(rng: np.random.Generator, r: list[float]) -> float:
    return float(rng.uniform(r[0], r[1]))


def _yaw_quat(yaw: float) -> list[float]:
    return [math.cos(yaw / 2), 0.0, 0.0, math.sin(yaw / 2)]


class DuckIntoCooker:
    """The `Task` of duck_into_cooker: builds duck and cooker, randomises and judges them."""

    def __init__(self, config: DuckIntoCookerConfig):
        self._config = config
        self.color_index = 0

    @classmethod
    def from_config(cls, config: BaseTaskConfig) -> DuckIntoCooker:
        """Registry factory: `config` must be a `DuckIntoCookerConfig`."""
        if not isinstance(config, DuckIntoCookerConfig):
            raise TypeError(f"duck_into_cooker needs a DuckIntoCookerConfig, not {type(config)}")
        return cls(config)

    @property
    def config(self) -> DuckIntoCookerConfig:
        return self._config

    def build(self, spec: mujoco.MjSpec) -> None:
        add_duck(spec, self._config.duck)
        add_cooker(spec, self._config.cooker)

    def bind(self, model: mujoco.MjModel, handles: SceneHandles) -> None:
        self._model = model
        self._duck = model.body(DUCK_BODY).id
        self._duck_geoms = {g for g in range(model.ngeom) if model.geom_bodyid[g] == self._duck}
        self._duck_tinted = [model.geom(n).id for n in DUCK_TINTED]
        joint = model.joint(DUCK_JOINT).id
        self._duck_qpos = int(model.jnt_qposadr[joint])
        self._duck_dof = int(model.jnt_dofadr[joint])
        self._mocap = int(model.body_mocapid[model.body(COOKER_BODY).id])
        self._pot = model.body(COOKER_BODY).id
        self._hinge = model.joint(LID_JOINT).id
        self._lid_qpos = int(model.jnt_qposadr[self._hinge])
        self._knob = model.geom(KNOB_GEOM).id
        self._fingers = {model.body(n).id for n in handles.finger_bodies}

    def randomize(self, data: mujoco.MjData, rng: np.random.Generator) -> None:
        """Cooker (lid closed) and duck (upright) at seeded poses; a seeded duck colour."""
        c, d = self._config.cooker, self._config.duck
        data.mocap_pos[self._mocap] = [_draw(rng, c.x_range), _draw(rng, c.y_range), 0.0]
        data.mocap_quat[self._mocap] = _yaw_quat(_draw(rng, c.yaw_range))
        data.qpos[self._lid_qpos] = 0.0
        a = self._duck_qpos
        height = d.body_half_size[2] + 1e-4
        data.qpos[a : a + 3] = [_draw(rng, d.x_range), _draw(rng, d.y_range), height]
        data.qpos[a + 3 : a + 7] = _yaw_quat(_draw(rng, d.yaw_range))
        data.qvel[self._duck_dof : self._duck_dof + 6] = 0.0
        self.color_index = int(rng.integers(len(d.colors)))
        for gid in self._duck_tinted:
            self._model.geom_rgba[gid] = d.colors[self.color_index]

    def layout_variant(self, data: mujoco.MjData, rng: np.random.Generator) -> None:
        """The lid at a uniform angle from closed to its stop: every episode swings it
        open, and a reset only ever draws it closed."""
        data.qpos[self._lid_qpos] = rng.uniform(0.0, math.radians(self._config.cooker.lid_max_open_deg))

    def pot_pose(self, data: mujoco.MjData) -> tuple[np.ndarray, np.ndarray]:
        """Pot frame origin [m] and rotation (3x3), world frame."""
        return data.xpos[self._pot].copy(), data.xmat[self._pot].reshape(3, 3).copy()

    def privileged(self, data: mujoco.MjData) -> dict[str, np.ndarray]:
        """World frame, m and rad: `duck_pos` (3,), `duck_rot` (9,) row-major, `duck_vel` (3,),
        `lid_angle` (1,) (0 closed), `knob_pos` (3,), `hinge_pos` (3,) a point on the hinge
        axis, `hinge_axis` (3,) unit (positive rotation opens), `pot_pos` (3,), `pot_rot` (9,)."""
        pot, rot = self.pot_pose(data)
        dv = data.qvel[self._duck_dof : self._duck_dof + 3]
        return {
            "duck_pos": data.xpos[self._duck].copy(),
            "duck_rot": data.xmat[self._duck].copy(),
            "duck_vel": np.array(dv, dtype=np.float64),
            "lid_angle": np.array([data.qpos[self._lid_qpos]], dtype=np.float64),
            "knob_pos": data.geom_xpos[self._knob].copy(),
            "hinge_pos": data.xanchor[self._hinge].copy(),
            "hinge_axis": data.xaxis[self._hinge].copy(),
            "pot_pos": pot,
            "pot_rot": rot.reshape(9),
        }

    def fingers_touch_duck(self, data: mujoco.MjData) -> bool:
        for i in range(data.ncon):
            con = data.contact[i]
            g1, g2 = int(con.geom1), int(con.geom2)
            if g1 in self._duck_geoms:
                other = g2
            elif g2 in self._duck_geoms:
                other = g1
            else:
                continue
            if int(self._model.geom_bodyid[other]) in self._fingers:
                return True
        return False

    def duck_in_pot_frame(self, data: mujoco.MjData) -> np.ndarray:
        """The duck's centre in the pot frame [m]."""
        pot, rot = self.pot_pose(data)
        out: np.ndarray = rot.T @ (data.xpos[self._duck] - pot)
        return out

    def evaluate(self, data: mujoco.MjData) -> DuckStatus:
        cfg = self._config
        c = cfg.cooker
        local = self.duck_in_pot_frame(data)
        half = c.inner_half_size - cfg.success.footprint_margin
        rim = c.floor_thickness + c.wall_height
        inside = bool(abs(local[0]) <= half and abs(local[1]) <= half and 0 < local[2] < rim)
        released = not self.fingers_touch_duck(data)
        speed = float(np.linalg.norm(data.qvel[self._duck_dof : self._duck_dof + 3]))
        resting = speed <= cfg.success.max_speed
        pos = data.xpos[self._duck]
        return DuckStatus(
            success=bool(inside and released and resting),
            inside=inside,
            released=released,
            resting=resting,
            duck_pos=(float(pos[0]), float(pos[1]), float(pos[2])),
            lid_angle=float(data.qpos[self._lid_qpos]),
        )
