"""One convex hull per link, covering the arm's collision pairs two links at a time.

The swept-path check carries clearance between calls per *cover pair*: two links (or a
link and a world-fixed halfspace). A link's geometries (the FR3 finger is four boxes)
are wrapped in one convex hull in their joint's frame, which contains all of them, so
the distance between two links' hulls is at most that of any pair of their geometries:
one coal distance bounds every geometry pair the two links form. Links of a single
geometry keep it as it is (the same distances); halfspaces are their own cover.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import coal
import numpy as np
import numpy.typing as npt
import pinocchio as pin

from vlaconf.supervisor.path_bounds import joint_points

IntArray = npt.NDArray[np.intp]


@dataclass(frozen=True)
class Cover:
    """gmodel: the covering geometries (pinocchio GeometryModel, same joints and frames as the
    arm's) with one collision pair per cover pair; members[c]: the sorted indices of the
    arm's pairs that cover pair c bounds; owner[k]: the cover pair of the arm's pair k."""

    gmodel: Any
    members: list[list[int]]
    owner: IntArray


def _hull(objs: list[Any]) -> Any:
    """A convex hull (joint frame) containing every geometry of one link, qhull on their points."""
    points = coal.StdVec_Vec3s()
    for p in np.concatenate([joint_points(o) for o in objs]):
        points.append(p)
    hull = coal.Convex.convexHull(points, False, "Qt")
    hull.setSweptSphereRadius(max(float(o.geometry.getSweptSphereRadius()) for o in objs))
    return hull


def _groups(gmodel: Any) -> list[list[int]]:
    """The arm's geometries by link (body frame); a halfspace alone. Every geometry alone when
    some pair joins two geometries of one link (they could not be covered by one hull)."""
    objs = gmodel.geometryObjects
    by_link: dict[tuple[int, int], list[int]] = {}
    groups: list[list[int]] = []
    for g, obj in enumerate(objs):
        if isinstance(obj.geometry, (coal.Halfspace, coal.Plane)):
            groups.append([g])
        else:
            by_link.setdefault((int(obj.parentJoint), int(obj.parentFrame)), []).append(g)
    groups += list(by_link.values())
    where = {g: n for n, group in enumerate(groups) for g in group}
    if any(where[int(p.first)] == where[int(p.second)] for p in gmodel.collisionPairs):
        return [[g] for g in range(len(objs))]
    return groups


def build_cover(gmodel: Any) -> Cover:
    """The link hulls of the arm's GeometryModel and the cover pairs of its collision pairs."""
    objs = gmodel.geometryObjects
    cover = pin.GeometryModel()
    where: dict[int, int] = {}
    for group in _groups(gmodel):
        first = objs[group[0]]
        if len(group) == 1:
            obj = pin.GeometryObject(first)
        else:
            obj = pin.GeometryObject(f"{first.name}_link", int(first.parentJoint), int(first.parentFrame),
                                     pin.SE3.Identity(), _hull([objs[g] for g in group]))
        index = cover.addGeometryObject(obj)
        where.update(dict.fromkeys(group, index))
    pairs: dict[tuple[int, int], int] = {}
    members: list[list[int]] = []
    owner = np.empty(len(gmodel.collisionPairs), dtype=np.intp)
    for k, pair in enumerate(gmodel.collisionPairs):
        a, b = where[int(pair.first)], where[int(pair.second)]
        key = (min(a, b), max(a, b))
        if key not in pairs:
            pairs[key] = len(members)
            members.append([])
            cover.addCollisionPair(pin.CollisionPair(*key))
        owner[k] = pairs[key]
        members[pairs[key]].append(k)
    return Cover(gmodel=cover, members=members, owner=owner)
