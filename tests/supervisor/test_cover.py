"""Link hulls: each contains its link's geometries, covers exactly the arm's pairs, and is never farther."""

from __future__ import annotations

import numpy as np
import pinocchio as pin
import pytest

from vlaconf.drivers.description import load_robot
from vlaconf.supervisor.collision import ArmGeometry
from vlaconf.supervisor.config import load_supervisor_config
from vlaconf.supervisor.cover import build_cover
from vlaconf.supervisor.path_bounds import joint_points
from vlaconf.supervisor.safety import SafetyFilter


@pytest.fixture(scope="module", params=["fr3", "panda"])
def arm(request) -> tuple[object, ArmGeometry]:
    robot = load_robot(request.param)
    return robot, SafetyFilter(robot, load_supervisor_config().safety, period_s=1 / 15).geometry


def test_every_pair_has_one_cover_pair_on_its_own_links(arm):
    _, g = arm
    cover = build_cover(g.gmodel)
    objs, cobjs = g.gmodel.geometryObjects, cover.gmodel.geometryObjects
    assert sorted(k for m in cover.members for k in m) == list(range(g.n_pairs))
    assert all(m == sorted(m) and m for m in cover.members)
    assert len(cover.members) == len(cover.gmodel.collisionPairs) < g.n_pairs  # the fingers' boxes merge
    for c, (pair, members) in enumerate(zip(cover.gmodel.collisionPairs, cover.members, strict=True)):
        ends = {(cobjs[i].parentJoint, cobjs[i].parentFrame) for i in (pair.first, pair.second)}
        for k in members:
            assert cover.owner[k] == c
            p = g.gmodel.collisionPairs[k]
            assert {(objs[i].parentJoint, objs[i].parentFrame) for i in (p.first, p.second)} == ends


def test_link_hulls_contain_their_geometries(arm):
    _, g = arm
    cover = build_cover(g.gmodel)
    merged = 0
    for hull in cover.gmodel.geometryObjects:
        inside = [o for o in g.gmodel.geometryObjects
                  if (o.parentJoint, o.parentFrame) == (hull.parentJoint, hull.parentFrame)]
        if len(inside) < 2 or not hasattr(hull.geometry, "normals"):
            continue
        n, off = np.asarray(hull.geometry.normals()), np.asarray(hull.geometry.offsets())
        pts = np.concatenate([joint_points(o) for o in inside])
        assert (pts @ n.T + off).max() <= 1e-9, hull.name
        merged += 1
    assert merged == 2  # left and right finger, four boxes each


def test_a_cover_pair_is_never_farther_than_the_pairs_it_covers(arm):
    robot, g = arm
    cover = build_cover(g.gmodel)
    data, gdata, cdata = g.model.createData(), pin.GeometryData(g.gmodel), pin.GeometryData(cover.gmodel)
    rng = np.random.default_rng(9)
    for _ in range(100):
        q = rng.uniform(robot.limits.q_min, robot.limits.q_max)
        pin.updateGeometryPlacements(g.model, data, g.gmodel, gdata, q)
        pin.updateGeometryPlacements(g.model, data, cover.gmodel, cdata, q)
        for c, members in enumerate(cover.members):
            outer = pin.computeDistance(cover.gmodel, cdata, c).min_distance
            nearest = min(pin.computeDistance(g.gmodel, gdata, k).min_distance for k in members)
            assert max(outer, 0.0) <= max(nearest, 0.0) + 1e-6  # GJK's tolerance (seen: 1.1e-7)
            if len(members) == 1:
                assert outer == pytest.approx(nearest, abs=1e-9)  # the same geometry, unchanged


def test_a_pair_within_one_link_leaves_every_geometry_alone(arm):
    _, g = arm
    gmodel = g.gmodel.copy()
    finger = next(i for i, o in enumerate(gmodel.geometryObjects) if o.name.endswith("leftfinger_0"))
    gmodel.addCollisionPair(pin.CollisionPair(finger, finger + 1))  # two boxes of one finger
    cover = build_cover(gmodel)
    assert len(cover.gmodel.geometryObjects) == len(gmodel.geometryObjects)
    assert len(cover.members) == len(gmodel.collisionPairs)
