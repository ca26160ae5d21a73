"""Conservative bounds for the swept-path check: batched kinematics, geometry boxes, motion.

`PathBounds` runs the forward kinematics of several configurations at once in numpy and
bounds every geometry by a sphere and a world-aligned box that contain it (world frame
[m]); `screen` gives the (configuration, pair) keys that may touch and a lower bound on
every pair's distance at the last configuration. `motion_coefficients` bounds how far a
pair's geometries can move relative to each other when the joints move: the clearance
carried between consecutive checks (`swept_path.py`) rests on it.

Both need 1-dof revolute joints about a frame axis (`joint_axes` says whether a model has
them). A bound only ever errs on the side of "may touch": a pair they clear cannot be in
contact, so coal never needs to see it.
"""

from __future__ import annotations

from typing import Any, cast

import coal
import numpy as np
import numpy.typing as npt

FloatArray = npt.NDArray[np.float64]
BoolArray = npt.NDArray[np.bool_]
# [m] bounds closer than this still go to coal. coal reports a contact only within its GJK
# tolerance (1e-6 m) of touching, and numpy's and Pinocchio's kinematics agree to 1e-12 m.
BROAD_MARGIN = 1e-3
_AXES = {"JointModelRX": 0, "JointModelRY": 1, "JointModelRZ": 2}


def joint_axes(model: Any) -> list[int] | None:
    """Axis index (0 x, 1 y, 2 z, joint frame) of every joint, or None unless all are 1-dof revolute."""
    axes = [_AXES.get(model.joints[i].shortname()) for i in range(1, model.njoints)]
    if any(a is None for a in axes) or model.nq != model.njoints - 1:
        return None
    return [int(a) for a in axes if a is not None]


def _homogeneous(m: Any) -> FloatArray:
    return np.asarray(m.homogeneous, dtype=np.float64)


def _corners(half: FloatArray) -> FloatArray:
    """(8, 3) corners of the box [-half, half]."""
    corners: FloatArray = np.array([[x, y, z] for x in (-1, 1) for y in (-1, 1)
                                    for z in (-1, 1)], np.float64) * half
    return corners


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


def _unbounded(shape: Any) -> bool:
    return isinstance(shape, (coal.Halfspace, coal.Plane))


def joint_points(obj: Any) -> FloatArray:
    """(N, 3) points in the frame of the geometry's joint whose hull contains it."""
    m = _homogeneous(obj.placement)
    return _shape_points(obj.geometry) @ m[:3, :3].T + m[:3, 3]


def _chain(model: Any, joint: int) -> list[int]:
    """Joints from the root down to `joint` (the universe, 0, left out)."""
    out: list[int] = []
    while joint != 0:
        out.append(joint)
        joint = int(model.parents[joint])
    return out[::-1]


def axis_reach(model: Any, obj: Any, axes: list[int]) -> dict[int, float]:
    """For each joint i on the geometry's chain, a bound on every point's distance to i's axis [m].

    At the geometry's own joint the distance is fixed (its points do not move in that frame).
    Above it, the distance to axis i is at most that of the next joint's origin (fixed: the
    rotation about i keeps it) plus the lengths of the rest of the chain plus the points'
    distance to their joint's origin (triangle inequality, whatever the configuration)."""
    chain = _chain(model, int(obj.parentJoint))
    if not chain:
        return {}
    pts = joint_points(obj)
    inflate = float(obj.geometry.getSweptSphereRadius())
    own = chain[-1]
    reach = {own: float(np.linalg.norm(np.delete(pts, axes[own - 1], axis=1), axis=1).max()) + inflate}
    tail = float(np.linalg.norm(pts, axis=1).max()) + inflate
    for pos in range(len(chain) - 2, -1, -1):
        i, child = chain[pos], chain[pos + 1]
        t = np.asarray(model.jointPlacements[child].translation, dtype=np.float64)
        reach[i] = float(np.linalg.norm(np.delete(t, axes[i - 1]))) + tail
        tail += float(np.linalg.norm(t))
    return reach


def motion_coefficients(model: Any, gmodel: Any, axes: list[int]) -> FloatArray | None:
    """(n_pairs, nq) c [m/rad]: along any joint path whose joint j travels at most dq_j [rad] in
    total, the distance between pair k's geometries changes by at most c[k] @ dq [m].

    A point at distance r from a revolute axis moves at r |dq| for that joint's motion, so a
    geometry moves, relative to the deepest joint the pair's chains share, by at most the sum
    over the joints below it of reach * travel, and the pair's distance by the sum of both.
    None when a geometry on a moving joint is unbounded (a plane: no reach)."""
    objs = gmodel.geometryObjects
    out = np.zeros((len(gmodel.collisionPairs), model.nq))
    reach: dict[int, dict[int, float]] = {}
    for g, obj in enumerate(objs):
        if _unbounded(obj.geometry) and int(obj.parentJoint) != 0:
            return None
        reach[g] = axis_reach(model, obj, axes) if int(obj.parentJoint) != 0 else {}
    for k, pair in enumerate(gmodel.collisionPairs):
        a, b = int(pair.first), int(pair.second)
        shared = set(_chain(model, int(objs[a].parentJoint))) & set(_chain(model, int(objs[b].parentJoint)))
        for g in (a, b):
            for i, r in reach[g].items():
                if i not in shared:
                    out[k, model.joints[i].idx_q] += r
    return out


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

    def _geometries(self, gmodel: Any) -> None:
        objs = gmodel.geometryObjects
        self._solid = {g: n for n, g in enumerate(i for i, o in enumerate(objs)
                                                   if not isinstance(o.geometry, coal.Halfspace))}
        centre, half, radius, joint = [], [], [], []
        for g in self._solid:
            obj = objs[g]
            pts = joint_points(obj)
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
        self._radii = self._radius[self._ia] + self._radius[self._ib]
        self._reach2 = (self._radii + BROAD_MARGIN) ** 2
        self._normals = np.array(normals).reshape(-1, 3)  # (H, 3)
        self._abs_normals = np.abs(self._normals)
        self._plane_pick = np.array(pg, dtype=np.int64)  # into the flat (H, G) lowest n.x
        self._offsets = np.array(offsets)[np.array(pg, dtype=np.int64) // len(self._solid)]
        self._clear_above = self._offsets + BROAD_MARGIN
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
        return self.screen(qs)[0]

    def screen(self, qs: FloatArray, candidates: BoolArray | None = None) -> tuple[list[int], FloatArray]:
        """(keys, lower): the sorted keys i * n_pairs + k of the (configuration i, pair k) that
        may touch, among the pairs `candidates` (n_pairs,) marks (None: all), and (n_pairs,) a
        lower bound on every pair's distance at the last configuration [m] (-inf: unbounded)."""
        b, n = len(qs), len(self._ia)
        wide = self._kinematics(qs)
        np.abs(wide[:, :, :, :4], out=wide[:, :, :, 4:])
        both = np.matmul(wide.reshape(b, -1, 8), self._centres_halves)  # (B, 4 * njoints, 2G)
        ce = np.take(both.reshape(b, -1), self._pick, axis=1)  # (B, 6, G): centres, half-extents
        c, e = ce[:, :3], ce[:, 3:]
        ends = np.take(ce, self._ab, axis=2)  # (B, 6, 2 * pairs): first, then second geometries
        d = ends[:, :3, :n] - ends[:, :3, n:]
        reach = ends[:, 3:, :n] + ends[:, 3:, n:]
        dd = np.einsum("bkp,bkp->bp", d, d)
        gap = np.abs(d) - reach  # (B, 3, pairs): separation of the boxes along each world axis
        apart = (dd > self._reach2) | (gap > BROAD_MARGIN).any(axis=1)
        lowest = np.matmul(self._normals, c) - np.matmul(self._abs_normals, e)  # (B, H, G)
        above = np.take(lowest.reshape(b, -1), self._plane_pick, axis=1)
        near = np.concatenate([~apart, ~(above > self._clear_above), np.ones((b, self._n_other), bool)], axis=1)
        if candidates is not None:
            near &= candidates[self._order]
        hit_rows, cols = np.nonzero(near)
        keys = cast(list[int], np.sort(hit_rows * self._n_pairs + self._order[cols]).tolist())
        # Distance of two sets >= that of their bounding spheres and of their bounding boxes.
        sep = np.maximum(gap[-1], 0.0)
        box = np.sqrt(np.einsum("kp,kp->p", sep, sep))
        solid = np.maximum(np.sqrt(dd[-1]) - self._radii, box)
        lower = np.empty(self._n_pairs)
        lower[self._order] = np.concatenate([solid, above[-1] - self._offsets, np.full(self._n_other, -np.inf)])
        return keys, lower
