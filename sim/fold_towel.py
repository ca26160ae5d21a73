"""fold_towel: a MuJoCo `flexcomp` grid cloth, its seeded randomisation and its success predicate.

The towel is an n x n vertex grid (side L = (n-1) * spacing [m]) whose vertices
are bodies with three slide joints each; cloth stiffness comes from edge
equality constraints. Grasping is physical: the fingers pinch it by contact and
friction (MuJoCo's adhesion actuators give no force on flex contacts, FACTS.md);
nothing attaches it to the hand.

The scene's box table would make 5x the towel contacts of a plane (FACTS.md), so
this task turns the box into a drawing and puts a collision plane at the table
top (z = 0) for everything.

Success (evaluated every control step) needs all of, for one of the four fold
lines (the diagonals, the midlines; see `towel_metrics`):
- folded: the mean vertex-to-mirror distance under `max_mirror_frac` * L, and the
  corner pairs that fold brings together within `max_corner_frac` * L;
- halved: projected area / flat area within `area_ratio`;
- released and low: no finger touches the towel, every vertex below `max_height`.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Annotated, Literal

import mujoco
import numpy as np
from pydantic import Field, model_validator

from vlaconf.configs.loader import StrictModel
from vlaconf.sim import towel_metrics as tm
from vlaconf.sim.scene_handles import SceneHandles
from vlaconf.sim.task_config import BaseTaskConfig, Range, Rgba

# The towel's MJCF is attached with this prefix: the flex is "towel_cloth", its vertex
# bodies "towel_cloth_0" .. (an empty prefix would make the model unsaveable).
PREFIX = "towel_"
TOWEL = PREFIX + "cloth"
TOWEL_TABLE = "towel_table"


class TowelConfig(StrictModel):
    """The cloth (FACTS.md settings that fold by friction alone)."""

    count: Annotated[int, Field(ge=4, le=20)] = 10  # vertices per side
    spacing: Annotated[float, Field(gt=0.005, le=0.06)] = 0.03  # [m] between vertices
    radius: Annotated[float, Field(gt=0.0005, le=0.01)] = 0.004  # [m] half thickness
    mass: Annotated[float, Field(gt=0, le=1.0)] = 0.1  # [kg] whole towel
    friction: Annotated[float, Field(gt=0, le=3.0)] = 0.6
    # Self collision keeps the folded half on top of the other (2x the step cost).
    selfcollide: bool = True
    edge_damping: Annotated[float, Field(ge=0, le=1.0)] = 0.001
    # Where the towel's centre starts [m] and its yaw [rad] about z.
    x_range: Range
    y_range: Range
    yaw_range: Range = [-0.3, 0.3]
    colors: Annotated[list[Rgba], Field(min_length=1)]

    @property
    def side(self) -> float:
        """Side length L [m]."""
        return (self.count - 1) * self.spacing


class GraspConfig(StrictModel):
    """Finger pads and squeeze for thin cloth (this task's scene only)."""

    pad_solref: Annotated[float, Field(gt=0.001, le=0.05)] = 0.004  # [s] stiff pad contact
    gripper_kp: Annotated[float, Field(gt=0, le=10000)] = 2000.0  # [N/m] about 20 N on cloth


class TowelSuccessConfig(StrictModel):
    max_mirror_frac: Annotated[float, Field(gt=0, le=0.5)] = 0.15  # of L
    max_corner_frac: Annotated[float, Field(gt=0, le=1.0)] = 0.25  # of L
    area_ratio: Range = [0.35, 0.65]
    # [m] every vertex below: two layers are ~16 mm, a crease rolls up to ~30 mm.
    max_height: Annotated[float, Field(gt=0, le=0.2)] = 0.04
    # Rasteriser cell for the projected area [m]; 5 mm keeps the ratio within ~2 %.
    area_cell: Annotated[float, Field(gt=0.0005, le=0.02)] = 0.005

    @model_validator(mode="after")
    def _ratio(self) -> TowelSuccessConfig:
        if not 0 < self.area_ratio[0] <= self.area_ratio[1]:
            raise ValueError(f"area_ratio must be [low, high] with 0 < low <= high, got "
                             f"{self.area_ratio}")
        return self


class FoldTowelConfig(BaseTaskConfig):
    name: Literal["fold_towel"]
    towel: TowelConfig
    grasp: GraspConfig = GraspConfig()
    # The expert folds corner (0, n-1) of the grid onto (n-1, 0), along the diagonal of mesh
    # edges through (0, 0) and (n-1, n-1); success accepts any fold in half.
    success: TowelSuccessConfig = TowelSuccessConfig()


@dataclass(frozen=True, kw_only=True)
class TowelStatus:
    success: bool
    folded: bool
    halved: bool
    released: bool
    low: bool
    fold: str  # the fold line with the smallest mirror distance
    mirror_dist: float  # [m] for that fold
    corner_dist: float  # [m] largest corner pair distance for that fold
    area_ratio: float  # nan unless folded, released and low (it is the costly test)
    max_z: float  # [m]


def towel_xml(t: TowelConfig, rgba: list[float]) -> str:
    """MJCF of the towel body (the flexcomp macro has no MjSpec builder; it is attached)."""
    s = t.spacing
    self_collide = "auto" if t.selfcollide else "none"
    return f"""<mujoco><worldbody><body name="root" pos="0 0 {t.radius}">
  <flexcomp name="cloth" type="grid" dim="2" count="{t.count} {t.count} 1"
            spacing="{s} {s} {s}" radius="{t.radius}" mass="{t.mass}"
            rgba="{' '.join(map(str, rgba))}">
    <contact selfcollide="{self_collide}" condim="3" friction="{t.friction} .005 .0001"
             solref=".01 1" solimp=".95 .99 .0001"/>
    <edge equality="true" damping="{t.edge_damping}"/>
  </flexcomp>
</body></worldbody></mujoco>"""


class FoldTowel:
    """The `Task` of fold_towel: builds the towel and the plane, randomises and judges them."""

    def __init__(self, config: FoldTowelConfig):
        self._config = config
        self.color_index = 0
        n = config.towel.count
        self._n = n
        self._flat_area = tm.flat_area(n, config.towel.spacing, config.success.area_cell)

    @staticmethod
    def from_config(config: BaseTaskConfig) -> FoldTowel:
        """The registry's factory: refuses another task's config."""
        if not isinstance(config, FoldTowelConfig):
            raise TypeError(f"FoldTowel needs a FoldTowelConfig, got {type(config).__name__}")
        return FoldTowel(config)

    @property
    def config(self) -> FoldTowelConfig:
        return self._config

    def build(self, spec: mujoco.MjSpec) -> None:
        cfg = self._config
        table = spec.geom("table")
        if table is not None:  # drawn only: the plane below takes its contacts
            table.contype = 0
            table.conaffinity = 0
        t = cfg.table
        spec.worldbody.add_geom(name=TOWEL_TABLE, type=mujoco.mjtGeom.mjGEOM_PLANE,
                                size=[t.half_size[0], t.half_size[1], 0.01],
                                pos=[t.center[0], t.center[1], 0.0], rgba=[0, 0, 0, 0],
                                friction=[0.8, 0.01, 0.001])
        child = mujoco.MjSpec.from_string(towel_xml(cfg.towel, cfg.towel.colors[0]))
        spec.worldbody.add_frame().attach_body(child.worldbody.first_body(), PREFIX, "")
        # Cloth is ~8 mm thick: stiff pads and a stronger squeeze hold it (FACTS.md).
        g = cfg.grasp
        tcp = spec.site("tcp")  # the scene puts the TCP site on the hand; its children are fingers
        hand_fingers = {b.name for b in tcp.parent.bodies} if tcp is not None else set()
        for geom in spec.geoms:
            if geom.parent.name in hand_fingers and geom.contype != 0:
                geom.solref = [g.pad_solref, 1.0]
        for act in spec.actuators:
            if act.name == "gripper":
                act.gainprm[0] = g.gripper_kp
                act.biasprm[1] = -g.gripper_kp

    def bind(self, model: mujoco.MjModel, handles: SceneHandles) -> None:
        self._model = model
        self._flex = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_FLEX, TOWEL)
        if self._flex < 0:
            raise ValueError("fold_towel: the scene has no towel flex")
        n = self._n
        adr = int(model.flex_vertadr[self._flex])
        bodies = model.flex_vertbodyid[adr : adr + n * n]
        # Vertex body positions at rest, relative to the towel root (z = 0 plane).
        rest = model.body_pos[bodies].copy()
        self._order = _row_major_order(rest[:, :2], n, self._config.towel.spacing)
        self._bodies = bodies[self._order]
        self._rest = rest[self._order]
        joints = [np.flatnonzero(model.jnt_bodyid == b) for b in self._bodies]
        if any(len(j) != 3 for j in joints):
            raise ValueError("fold_towel: expected three slide joints per towel vertex")
        self._qadr = np.array([model.jnt_qposadr[j] for j in joints])  # (n*n, 3)
        self._dadr = np.array([model.jnt_dofadr[j] for j in joints])
        self._finger_bodies = {model.body(b).id for b in handles.finger_bodies}

    def randomize(self, data: mujoco.MjData, rng: np.random.Generator) -> None:
        """Lay the towel flat at a seeded centre and yaw with a seeded colour."""
        t = self._config.towel
        x = rng.uniform(t.x_range[0], t.x_range[1])
        y = rng.uniform(t.y_range[0], t.y_range[1])
        yaw = rng.uniform(t.yaw_range[0], t.yaw_range[1])
        self.color_index = int(rng.integers(len(t.colors)))
        target = tm.flat_grid(self._n, t.spacing, center=(x, y), yaw=yaw)
        # Slide joints are world aligned: qpos is the displacement from the rest position.
        target[:, 2] = self._rest[:, 2]
        data.qpos[self._qadr] = target - self._rest
        data.qvel[self._dadr] = 0.0
        self._model.flex_rgba[self._flex] = t.colors[self.color_index]

    def vertices(self, data: mujoco.MjData) -> np.ndarray:
        """(n*n, 3) vertex positions [m], row-major over the towel grid."""
        adr = int(self._model.flex_vertadr[self._flex])
        verts: np.ndarray = data.flexvert_xpos[adr : adr + self._n * self._n][self._order]
        return verts.copy()

    def layout_variant(self, data: mujoco.MjData, rng: np.random.Generator) -> None:
        """Nothing: a lifted or folded towel is a cloth state only physics produces."""

    def privileged(self, data: mujoco.MjData) -> dict[str, np.ndarray]:
        """`towel_verts` (n*n, 3) [m] row-major; `towel_corners` (4, 3): grid corners 00, 0n,
        n0, nn; `towel_touched` (1,): 1.0 while a finger touches the towel."""
        v = self.vertices(data)
        corners = v[list(tm.corner_indices(self._n).values())]
        return {"towel_verts": v, "towel_corners": corners,
                "towel_touched": np.array([float(self.fingers_touch_towel(data))])}

    def fingers_touch_towel(self, data: mujoco.MjData) -> bool:
        geom_body = self._model.geom_bodyid
        for i in range(data.ncon):
            con = data.contact[i]
            if self._flex not in (int(con.flex[0]), int(con.flex[1])):
                continue
            for g in (int(con.geom[0]), int(con.geom[1])):
                if g >= 0 and int(geom_body[g]) in self._finger_bodies:
                    return True
        return False

    def evaluate(self, data: mujoco.MjData) -> TowelStatus:
        verts = self.vertices(data)
        return judge(verts, self._config, flat_area=self._flat_area,
                     released=not self.fingers_touch_towel(data))


def judge(verts: np.ndarray, cfg: FoldTowelConfig, *, released: bool,
          flat_area: float | None = None) -> TowelStatus:
    """The success predicate on a vertex set (n*n, 3) [m]; `released`: no finger touches it."""
    n, side, s = cfg.towel.count, cfg.towel.side, cfg.success
    dists = tm.mirror_distances(verts, n)
    fold = min(dists, key=lambda k: dists[k])
    pairs = tm.corner_pairs(n, fold)
    corner = max(float(np.linalg.norm(verts[a] - verts[b])) for a, b in pairs)
    max_z = float(verts[:, 2].max())
    folded = dists[fold] < s.max_mirror_frac * side and corner < s.max_corner_frac * side
    low = max_z < s.max_height
    ratio = float("nan")
    if folded and released and low:  # rasterising is the costly part: only when it decides
        ref = flat_area if flat_area is not None else tm.flat_area(n, cfg.towel.spacing,
                                                                   s.area_cell)
        ratio = tm.projected_area(verts, n, s.area_cell) / ref
    halved = bool(s.area_ratio[0] <= ratio <= s.area_ratio[1])
    return TowelStatus(success=bool(folded and halved and released and low), folded=bool(folded),
                       halved=halved, released=released, low=bool(low), fold=fold,
                       mirror_dist=dists[fold], corner_dist=corner, area_ratio=ratio,
                       max_z=max_z)


def _row_major_order(xy: np.ndarray, n: int, spacing: float) -> np.ndarray:
    """Permutation putting rest positions (n*n, 2) in row-major grid order (row = x index)."""
    idx = np.rint((xy - xy.min(axis=0)) / spacing).astype(np.int64)
    key = idx[:, 0] * n + idx[:, 1]
    if sorted(key.tolist()) != list(range(n * n)):
        raise ValueError("fold_towel: towel vertices do not form the configured grid")
    order = np.empty(n * n, dtype=np.int64)
    order[key] = np.arange(n * n)
    return order
