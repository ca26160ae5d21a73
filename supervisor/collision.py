"""The arm's collision model for the safety filter: Pinocchio kinematics + coal convex hulls.

`ArmGeometry(description, disabled)` builds the arm from the robot's URDF with the
fingers locked fully open (the widest the hand gets, so the check is conservative),
replaces every collision mesh by its convex hull (coal GJK on hulls: about 0.2 µs a
pair, against 15 µs for BVH mesh traversal; a hull contains its mesh, so a hull check
never misses a mesh contact). The hull is computed by qhull (`buildConvexHull`):
`buildConvexRepresentation` only wraps the mesh itself as a "convex" object, and GJK's
hill-climbing support search on a non-convex mesh missed contacts up to 2 cm deep and
gave answers that depended on the previous query. It enables every pair of geometries on different bodies
and removes the disabled pairs (the Panda's SRDF, or the FR3 file made by
`gen_disabled_pairs`).

The workspace box and the table plane are coal halfspaces fixed to the world and
paired with every moving link's hull, so the same call checks them (world frame [m]).
The base link (fixed to the world) is not paired: it cannot move and stands on the table.

The swept path (`first_contact_on_path`) is checked in two phases. `PathBounds` runs the
forward kinematics of all its configurations at once in numpy and bounds every geometry
by a sphere and a world-aligned box that contain it; a pair whose bounds are more than
`BROAD_MARGIN` apart cannot touch and is skipped. Only the rest go to coal, in the same
order as before (configuration, then pair index), so the first contact found, its rule
and its fraction of the step are the ones a check of every pair would report.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any, cast

import coal
import numpy as np
import numpy.typing as npt
import pinocchio as pin
import yaml

from vlaconf.configs.loader import ConfigError
from vlaconf.drivers.description import RobotDescription

FloatArray = npt.NDArray[np.float64]
IntArray = npt.NDArray[np.int64]
# [m] bounds closer than this still go to coal. coal reports a contact only within its GJK
# tolerance (1e-6 m) of touching, and numpy's and Pinocchio's kinematics agree to 1e-12 m.
BROAD_MARGIN = 1e-3
_AXES = {"JointModelRX": 0, "JointModelRY": 1, "JointModelRZ": 2}


@dataclass(frozen=True)
class DisabledPairs:
    """Link-name pairs never checked for self-collision; `srdf` instead names an SRDF file."""

    pairs: frozenset[frozenset[str]]
    srdf: Path | None = None


def load_disabled_pairs(spec: str, robot: RobotDescription, config_dir: Path) -> DisabledPairs:
    """`"srdf"`: the robot's SRDF; otherwise a YAML file (relative to `config_dir`)."""
    if spec == "srdf":
        if robot.srdf is None:
            raise ConfigError(robot.config_path, "model.srdf", "the supervisor needs an SRDF for this robot")
        return DisabledPairs(pairs=frozenset(), srdf=robot.srdf)
    path = (config_dir / spec).resolve()
    try:
        data = yaml.safe_load(path.read_text(encoding="utf-8"))
    except (OSError, yaml.YAMLError) as exc:
        raise ConfigError(path, "", f"cannot read disabled pairs: {exc}") from exc
    if not isinstance(data, dict) or data.get("robot") != robot.name:
        raise ConfigError(path, "robot", f"expected a mapping for robot {robot.name!r}")
    pairs = data.get("disabled")
    if not isinstance(pairs, list) or not all(isinstance(p, dict) and "links" in p for p in pairs):
        raise ConfigError(path, "disabled", "expected a list of {links: [a, b], reason: ...}")
    return DisabledPairs(pairs=frozenset(frozenset(p["links"]) for p in pairs))


def build_arm_model(robot: RobotDescription) -> tuple[Any, Any]:
    """(model, geometry model) of the arm, fingers locked open, meshes as convex hulls."""
    full = pin.buildModelFromUrdf(str(robot.urdf))
    geom = pin.buildGeomFromUrdf(full, str(robot.urdf), pin.COLLISION,
                                 package_dirs=[str(robot.package_dir)])
    keep = set(robot.joints)
    lock = [i for i in range(1, full.njoints) if full.names[i] not in keep]
    q_ref = pin.neutral(full)
    for i in lock:  # finger joints: half the stroke each, fully open
        q_ref[full.joints[i].idx_q] = robot.gripper_max_width / 2
    model, gmodel = pin.buildReducedModel(full, geom, lock, q_ref) if lock else (full, geom)
    for obj in gmodel.geometryObjects:
        shape = obj.geometry
        if isinstance(shape, coal.BVHModelBase):
            shape.buildConvexHull(True, "Qt")  # qhull; its return value is not a success flag
            obj.geometry = shape.convex
    return model, gmodel


def geometry_link(model: Any, gmodel: Any, index: int) -> str:
    """Name of the body frame a geometry object hangs on (the SRDF's link name)."""
    return str(model.frames[gmodel.geometryObjects[index].parentFrame].name)


def enable_pairs(model: Any, gmodel: Any, disabled: DisabledPairs) -> None:
    """Every pair on different links, minus the disabled ones."""
    gmodel.removeAllCollisionPairs()
    n = len(gmodel.geometryObjects)
    for a in range(n):
        for b in range(a + 1, n):
            la, lb = geometry_link(model, gmodel, a), geometry_link(model, gmodel, b)
            same_joint = gmodel.geometryObjects[a].parentJoint == gmodel.geometryObjects[b].parentJoint
            if la == lb or same_joint or frozenset((la, lb)) in disabled.pairs:
                continue  # rigidly attached geometries never move relative to each other
            gmodel.addCollisionPair(pin.CollisionPair(a, b))
    if disabled.srdf is not None:
        pin.removeCollisionPairs(model, gmodel, str(disabled.srdf))


@dataclass(frozen=True)
class Bounds:
    """The workspace box and the table plane, world frame [m]. A link touching `floor_z` or a
    box wall is in contact (the margin is already in `floor_z`)."""

    box_min: tuple[float, float, float]
    box_max: tuple[float, float, float]
    floor_z: float
    # Links allowed to touch the table (fingertips) and the lower floor their hulls are held to.
    contact_links: frozenset[str] = frozenset()
    contact_floor_z: float = 0.0

    def halfspaces(self) -> list[tuple[str, str, FloatArray, float]]:
        """(kind, name, n, d): coal's halfspace n.x <= d is the forbidden side. The
        "table_contact" halfspace is paired with `contact_links` only, "table" with the rest."""
        up = np.array([0.0, 0.0, 1.0])
        out: list[tuple[str, str, FloatArray, float]] = [("table", "table", up, self.floor_z)]
        if self.contact_links:
            out.append(("table", "table_contact", up.copy(), self.contact_floor_z))
        for k, axis in enumerate("xyz"):
            n = np.zeros(3)
            n[k] = -1.0
            out.append(("workspace", f"workspace_{axis}_max", n, -self.box_max[k]))
            n = np.zeros(3)
            n[k] = 1.0
            out.append(("workspace", f"workspace_{axis}_min", n, self.box_min[k]))
        return out


class ArmGeometry:
    """Self-collision, workspace-box and table contacts of the arm's hulls, one configuration at a time.

    The table plane and the six box walls are halfspaces fixed to the world, paired with
    every moving link, so one `computeCollisions` call (C++) checks all three rules.
    """

    def __init__(self, robot: RobotDescription, disabled: DisabledPairs, bounds: Bounds | None = None):
        self.model, self.gmodel = build_arm_model(robot)
        enable_pairs(self.model, self.gmodel, disabled)
        self._kind: dict[str, str] = {}
        if bounds is not None:
            self._add_bounds(bounds)
        self.data = self.model.createData()
        self.gdata = pin.GeometryData(self.gmodel)
        self.tcp_frame = self.model.getFrameId(robot.tcp_frame)
        objs = self.gmodel.geometryObjects
        self.pair_names = [
            (self._label(p.first), self._label(p.second)) for p in self.gmodel.collisionPairs
        ]
        self.pair_kinds = [self._kind.get(objs[p.second].name, "self_collision")
                           for p in self.gmodel.collisionPairs]
        self.bounds = PathBounds.build(self.model, self.gmodel)  # None: not all joints revolute

    def _label(self, index: int) -> str:
        name = str(self.gmodel.geometryObjects[index].name)
        return name if name in self._kind else geometry_link(self.model, self.gmodel, index)

    def _add_bounds(self, bounds: Bounds) -> None:
        moving = [i for i, o in enumerate(self.gmodel.geometryObjects) if o.parentJoint != 0]
        known = {geometry_link(self.model, self.gmodel, i) for i in moving}
        unknown = sorted(bounds.contact_links - known)
        if unknown:
            raise ValueError(f"workspace.contact_links names no moving link: {unknown} "
                             f"(links: {sorted(known)})")
        for kind, name, n, d in bounds.halfspaces():
            obj = pin.GeometryObject(name, 0, 0, pin.SE3.Identity(), coal.Halfspace(n, d))
            idx = self.gmodel.addGeometryObject(obj)
            self._kind[name] = kind
            for i in moving:  # the base link stands on the table and cannot move: never paired
                contact = geometry_link(self.model, self.gmodel, i) in bounds.contact_links
                if (name == "table" and contact) or (name == "table_contact" and not contact):
                    continue
                self.gmodel.addCollisionPair(pin.CollisionPair(i, idx))

    @property
    def n_pairs(self) -> int:
        return len(self.gmodel.collisionPairs)

    def first_contact(self, q: FloatArray) -> tuple[str, str, str] | None:
        """(rule, a, b) of the first contact at q: rule is self_collision, table or workspace."""
        if not pin.computeCollisions(self.model, self.data, self.gmodel, self.gdata, q, True):
            return None
        for k, res in enumerate(self.gdata.collisionResults):
            if res.isCollision():
                a, b = self.pair_names[k]
                return self.pair_kinds[k], a, b
        return None  # pragma: no cover - computeCollisions said one collides

    def first_contact_on_path(self, q0: FloatArray, q1: FloatArray,
                              fractions: FloatArray) -> tuple[str, str, str, float] | None:
        """(rule, a, b, fraction) of the first contact at q0 + f * (q1 - q0), f in `fractions`
        (increasing, (F,)), checked in that order; None when every configuration is free."""
        qs = q0 + fractions[:, None] * (q1 - q0)
        if self.bounds is None:
            for f, q in zip(fractions.tolist(), qs, strict=True):
                hit = self.first_contact(q)
                if hit is not None:
                    return (*hit, f)
            return None
        n, placed = self.n_pairs, -1
        for key in self.bounds.near_pairs(qs):
            i, k = divmod(key, n)
            if i != placed:
                pin.updateGeometryPlacements(self.model, self.data, self.gmodel, self.gdata, qs[i])
                placed = i
            if pin.computeCollision(self.gmodel, self.gdata, k):
                a, b = self.pair_names[k]
                return self.pair_kinds[k], a, b, float(fractions[i])
        return None

    def manipulability(self, q: FloatArray) -> float:
        """Yoshikawa's sqrt(det(J J^T)) of the TCP frame's 6x7 Jacobian (world-aligned) at q."""
        jac = pin.computeFrameJacobian(self.model, self.data, q, self.tcp_frame, pin.LOCAL_WORLD_ALIGNED)
        return float(np.sqrt(max(np.linalg.det(jac @ jac.T), 0.0)))


def _homogeneous(m: Any) -> FloatArray:
    return np.asarray(m.homogeneous, dtype=np.float64)


def _corners(half: FloatArray) -> FloatArray:
    """(8, 3) corners of the box [-half, half]."""
    return np.array([[x, y, z] for x in (-1, 1) for y in (-1, 1) for z in (-1, 1)]) * half


def _shape_points(shape: Any) -> FloatArray:
    """(N, 3) points in the shape's frame whose convex hull contains the shape."""
    if isinstance(shape, coal.ConvexBase):
        return np.asarray(shape.points(), dtype=np.float64)
    if isinstance(shape, coal.Box):
        return _corners(np.asarray(shape.halfSide, dtype=np.float64))
    shape.computeLocalAABB()
    lo = np.asarray(shape.aabb_local.min_, dtype=np.float64)
    hi = np.asarray(shape.aabb_local.max_, dtype=np.float64)
    return (lo + hi) / 2 + _corners((hi - lo) / 2)


class PathBounds:
    """Batched forward kinematics and conservative bounds of every geometry (world frame [m]).

    Each solid geometry gets, in its joint's frame, a box (centre, half-extents) and a
    sphere (same centre) around its points, inflated by coal's swept-sphere radius. At a
    configuration the box becomes a world-aligned box (|R| @ half-extents). A solid pair
    is apart when its spheres or its boxes are more than `BROAD_MARGIN` apart; a
    (solid, halfspace n.x <= d) pair is clear when the box's lowest n.x exceeds d by more.
    """

    def __init__(self, model: Any, gmodel: Any, axes: list[int]):
        joints = range(1, model.njoints)
        self._parents = [int(model.parents[i]) for i in joints]
        self._qidx = np.array([model.joints[i].idx_q for i in joints])
        basis = []
        for i, axis in zip(joints, axes, strict=True):  # M_i Rot(a, t) = M_i (K0 + sin t Ks + cos t Kc)
            a = np.eye(3)[axis]
            k = np.array([[0, -a[2], a[1]], [a[2], 0, -a[0]], [-a[1], a[0], 0]])
            k0, ks, kc = np.eye(4), np.zeros((4, 4)), np.zeros((4, 4))
            k0[:3, :3], ks[:3, :3], kc[:3, :3] = np.eye(3) + k @ k, k, -k @ k
            m = _homogeneous(model.jointPlacements[i])
            basis.append([(m @ b).ravel() for b in (k0, ks, kc)])
        self._basis = np.array(basis)  # (J, 3, 16)
        self._n_pairs = len(gmodel.collisionPairs)
        self._geometries(gmodel)
        self._pairs(gmodel)

    @classmethod
    def build(cls, model: Any, gmodel: Any) -> PathBounds | None:
        """Bounds for a model of 1-dof revolute joints about a frame axis, else None."""
        axes = [_AXES.get(model.joints[i].shortname()) for i in range(1, model.njoints)]
        if any(a is None for a in axes) or model.nq != model.njoints - 1:
            return None
        return cls(model, gmodel, [int(a) for a in axes if a is not None])

    def _geometries(self, gmodel: Any) -> None:
        objs = gmodel.geometryObjects
        self._solid = {g: n for n, g in enumerate(i for i, o in enumerate(objs)
                                                   if not isinstance(o.geometry, coal.Halfspace))}
        centre, half, radius, joint = [], [], [], []
        for g in self._solid:
            obj = objs[g]
            m = _homogeneous(obj.placement)
            pts = _shape_points(obj.geometry) @ m[:3, :3].T + m[:3, 3]
            inflate = float(obj.geometry.getSweptSphereRadius())
            lo, hi = pts.min(axis=0), pts.max(axis=0)
            c = (lo + hi) / 2
            centre.append([*c, 1.0])
            half.append([*((hi - lo) / 2 + inflate), 0.0])
            radius.append(float(np.linalg.norm(pts - c, axis=1).max()) + inflate)
            joint.append(int(obj.parentJoint))
        n_geo = len(self._solid)
        # Every joint's placement rows times every geometry's homogeneous centre (and |R| times
        # half-extents) in one matmul each; `_pick` keeps row 4 * joint + axis of geometry g,
        # giving (B, 3, G) arrays: world centres and world-aligned half-extents.
        # [placement | |placement|] rows (B, 4 * njoints, 8) @ this (8, 2G) gives both at once
        self._centres_halves = np.zeros((8, 2 * n_geo))
        self._centres_halves[:4, :n_geo] = np.array(centre).T
        self._centres_halves[4:, n_geo:] = np.array(half).T
        # (6, G): where centre axis k (k < 3) or half-extent axis k - 3 of geometry g lands
        self._pick = np.array([[(4 * j + k % 3) * 2 * n_geo + (k // 3) * n_geo + g
                                for g, j in enumerate(joint)] for k in range(6)])
        self._radius = np.array(radius)

    def _pairs(self, gmodel: Any) -> None:
        objs = gmodel.geometryObjects
        solid_k: list[int] = []
        ia: list[int] = []
        ib: list[int] = []
        plane_k: list[int] = []
        pg: list[int] = []
        other: list[int] = []
        normals: list[FloatArray] = []
        offsets: list[float] = []
        planes: dict[int, int] = {}
        for k, pair in enumerate(gmodel.collisionPairs):
            a, b = int(pair.first), int(pair.second)
            if a in self._solid and b in self._solid:
                solid_k.append(k)
                ia.append(self._solid[a])
                ib.append(self._solid[b])
                continue
            g, h = (a, b) if a in self._solid else (b, a)
            hs = objs[h]
            if g not in self._solid or hs.parentJoint != 0:
                other.append(k)  # not bounded here: always to coal
                continue
            if h not in planes:
                m = _homogeneous(hs.placement)
                n = m[:3, :3] @ np.asarray(hs.geometry.n, dtype=np.float64)
                planes[h] = len(normals)
                normals.append(n)
                offsets.append(float(hs.geometry.d) + float(n @ m[:3, 3]))
            plane_k.append(k)
            pg.append(planes[h] * len(self._solid) + self._solid[g])
        self._ia, self._ib = np.array(ia, dtype=np.int64), np.array(ib, dtype=np.int64)
        self._ab = np.concatenate([self._ia, self._ib])
        self._reach2 = (self._radius[self._ia] + self._radius[self._ib] + BROAD_MARGIN) ** 2
        self._normals = np.array(normals).reshape(-1, 3)  # (H, 3)
        self._abs_normals = np.abs(self._normals)
        self._plane_pick = np.array(pg, dtype=np.int64)  # into the flat (H, G) lowest n.x
        self._clear_above = np.array(offsets)[np.array(pg, dtype=np.int64) // len(self._solid)] + BROAD_MARGIN
        self._order = np.array(solid_k + plane_k + other, dtype=np.int64)
        self._n_other = len(other)
        self._buffers: dict[int, tuple[FloatArray, FloatArray]] = {}  # by batch size

    def kinematics(self, qs: FloatArray) -> FloatArray:
        """(B, njoints, 4, 4) world placements of every joint (0: the world) at qs (B, nq).

        A view into a buffer reused by the next call with the same B."""
        return self._kinematics(qs)[:, :, :, :4]

    def _kinematics(self, qs: FloatArray) -> FloatArray:
        """(B, njoints, 4, 8): placements, then room for their absolute values."""
        b, nj = len(qs), len(self._parents)
        if b not in self._buffers:
            coef = np.ones((b, nj, 1, 3))
            wide = np.empty((b, nj + 1, 4, 8))
            wide[:, 0, :, :4] = np.eye(4)
            self._buffers[b] = coef, wide
        coef, wide = self._buffers[b]
        out = wide[:, :, :, :4]
        qq = qs[:, self._qidx]
        np.sin(qq, out=coef[:, :, 0, 1])
        np.cos(qq, out=coef[:, :, 0, 2])
        local = np.matmul(coef, self._basis).reshape(b, nj, 4, 4)
        for i, p in enumerate(self._parents):
            np.matmul(out[:, p], local[:, i], out=out[:, i + 1])
        return wide

    def near_pairs(self, qs: FloatArray) -> list[int]:
        """Sorted keys i * n_pairs + k of the (configuration i, pair k) that may touch."""
        b, n = len(qs), len(self._ia)
        wide = self._kinematics(qs)
        np.abs(wide[:, :, :, :4], out=wide[:, :, :, 4:])
        both = np.matmul(wide.reshape(b, -1, 8), self._centres_halves)  # (B, 4 * njoints, 2G)
        ce = np.take(both.reshape(b, -1), self._pick, axis=1)  # (B, 6, G): centres, half-extents
        c, e = ce[:, :3], ce[:, 3:]
        ends = np.take(ce, self._ab, axis=2)  # (B, 6, 2 * pairs): first, then second geometries
        d = ends[:, :3, :n] - ends[:, :3, n:]
        reach = ends[:, 3:, :n] + ends[:, 3:, n:]
        apart = np.einsum("bkp,bkp->bp", d, d) > self._reach2
        apart |= (np.abs(d) - reach > BROAD_MARGIN).any(axis=1)
        lowest = np.matmul(self._normals, c) - np.matmul(self._abs_normals, e)  # (B, H, G)
        clear = np.take(lowest.reshape(b, -1), self._plane_pick, axis=1) > self._clear_above
        near = np.concatenate([~apart, ~clear, np.ones((b, self._n_other), bool)], axis=1)
        hit_rows, cols = np.nonzero(near)
        return cast(list[int], np.sort(hit_rows * self._n_pairs + self._order[cols]).tolist())
