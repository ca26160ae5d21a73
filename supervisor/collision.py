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

The swept path (`first_contact_on_path`) goes through `SweptPath` (`swept_path.py`): the
clearance of each pair of links (`cover.py`) is carried from one target to the next, less
a bound on how far the joints' motion can move their geometries (`path_bounds.py`); a
batched numpy box screen takes over when many need a fresh look; only the pairs no bound
clears go to coal, in the order of checking every pair (configuration, then pair index),
so the first contact found, its rule and its fraction of the step are the ones that check
would report.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import coal
import numpy as np
import numpy.typing as npt
import pinocchio as pin
import yaml

from vlaconf.configs.loader import ConfigError
from vlaconf.drivers.description import RobotDescription
from vlaconf.supervisor.cover import build_cover
from vlaconf.supervisor.path_bounds import PathBounds, joint_axes, motion_coefficients
from vlaconf.supervisor.swept_path import SweptPath

FloatArray = npt.NDArray[np.float64]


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
        self.bounds: PathBounds | None = None  # None: not all joints revolute, each configuration in full
        self.path: SweptPath | None = None
        axes = joint_axes(self.model)
        if axes is not None:
            self.bounds = PathBounds(self.model, self.gmodel, axes)
            cover = build_cover(self.gmodel)
            motion = motion_coefficients(self.model, cover.gmodel, axes)  # None: an unbounded moving geometry
            self.path = SweptPath(self.model, self.gmodel, self.bounds, cover, motion)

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
        ((F,), each in [0, 1]), checked in that order; None when every configuration is free."""
        if self.path is None:
            qs = q0 + fractions[:, None] * (q1 - q0)
            for f, q in zip(fractions.tolist(), qs, strict=True):
                hit = self.first_contact(q)
                if hit is not None:
                    return (*hit, f)
            return None
        found = self.path.first_contact(q0, q1, fractions)
        if found is None:
            return None
        k, i = found
        a, b = self.pair_names[k]
        return self.pair_kinds[k], a, b, float(fractions[i])

    def manipulability(self, q: FloatArray) -> float:
        """Yoshikawa's sqrt(det(J J^T)) of the TCP frame's 6x7 Jacobian (world-aligned) at q."""
        jac = pin.computeFrameJacobian(self.model, self.data, q, self.tcp_frame, pin.LOCAL_WORLD_ALIGNED)
        return math.sqrt(max(float(np.linalg.det(jac.dot(jac.T))), 0.0))  # scalar math: 1.5 µs less
