"""Batched kinematics, box bounds and motion bounds against Pinocchio and coal."""

from __future__ import annotations

import coal
import numpy as np
import pinocchio as pin
import pytest

from vlaconf.drivers.description import load_robot
from vlaconf.supervisor.collision import ArmGeometry
from vlaconf.supervisor.config import load_supervisor_config
from vlaconf.supervisor.path_bounds import axis_reach, joint_axes, joint_points, motion_coefficients
from vlaconf.supervisor.safety import SafetyFilter


def _geometry(name: str) -> ArmGeometry:
    return SafetyFilter(load_robot(name), load_supervisor_config().safety, period_s=1 / 15).geometry


@pytest.fixture(scope="module", params=["fr3", "panda"])
def arm(request) -> tuple[object, ArmGeometry]:
    return load_robot(request.param), _geometry(request.param)


def _distances(g: ArmGeometry, gmodel, q) -> np.ndarray:
    """coal's distance of every pair of gmodel at q [m] (negative: penetration)."""
    gdata = pin.GeometryData(gmodel)
    pin.updateGeometryPlacements(g.model, g.model.createData(), gmodel, gdata, q)
    n = len(gmodel.collisionPairs)
    return np.array([pin.computeDistance(gmodel, gdata, k).min_distance for k in range(n)])


def test_batched_kinematics_match_pinocchio(arm):
    robot, g = arm
    assert g.bounds is not None
    qs = np.random.default_rng(1).uniform(robot.limits.q_min, robot.limits.q_max, (6, 7))
    placements = g.bounds.kinematics(qs)
    for q, out in zip(qs, placements, strict=True):
        pin.forwardKinematics(g.model, g.data, q)
        for i in range(g.model.njoints):
            np.testing.assert_allclose(out[i], g.data.oMi[i].homogeneous, atol=1e-12)


def test_broad_phase_keeps_every_pair_coal_finds_in_contact(arm):
    robot, g = arm
    rng = np.random.default_rng(2)
    assert g.bounds is not None
    kept = touching = 0
    for _ in range(300):
        q = rng.uniform(robot.limits.q_min, robot.limits.q_max)
        pin.computeCollisions(g.model, g.data, g.gmodel, g.gdata, q, False)
        hits = {k for k, r in enumerate(g.gdata.collisionResults) if r.isCollision()}
        near = set(g.bounds.near_pairs(q[None]))
        assert hits <= near
        touching, kept = touching + len(hits), kept + len(near)
    assert touching > 50  # the sample does reach contacts
    assert kept < 0.5 * 300 * g.n_pairs  # and most pairs are skipped


def test_screen_lower_bounds_are_below_coal_distances(arm):
    robot, g = arm
    assert g.bounds is not None
    rng = np.random.default_rng(5)
    qs = rng.uniform(robot.limits.q_min, robot.limits.q_max, (60, 7))
    slack = []
    for q in qs:
        keys, lower = g.bounds.screen(np.stack([qs[0], q]))
        exact = np.maximum(_distances(g, g.gmodel, q), 0.0)  # a penetration depth is not bounded
        over = np.flatnonzero(lower > exact + 1e-6)  # coal's GJK tolerance
        assert len(over) == 0, [g.pair_names[k] for k in over]
        slack.append(exact - lower)
        near = {k - g.n_pairs for k in keys if k >= g.n_pairs}  # keys of the last configuration
        assert {k for k in range(g.n_pairs) if lower[k] <= 1e-3} <= near
    assert np.median(slack) < 0.1  # bounds, not -inf: mostly within 10 cm of the truth


def test_screen_keeps_only_candidate_pairs(arm):
    robot, g = arm
    assert g.bounds is not None
    qs = np.random.default_rng(6).uniform(robot.limits.q_min, robot.limits.q_max, (5, 7))
    every, _ = g.bounds.screen(qs)
    some = np.zeros(g.n_pairs, dtype=bool)
    some[::3] = True
    chosen, _ = g.bounds.screen(qs, some)
    assert chosen == [key for key in every if some[key % g.n_pairs]]


def test_motion_bounds_how_far_every_pair_distance_moves(arm):
    """|d(q + dq) - d(q)| <= c @ |dq| for every pair, small and large steps, self and halfspace
    pairs; distances clipped at 0 (coal's penetration depth is not what the bound is used for)."""
    robot, g = arm
    axes = joint_axes(g.model)
    assert axes is not None
    c = motion_coefficients(g.model, g.gmodel, axes)
    assert c is not None and c.shape == (g.n_pairs, 7) and (c >= 0).all()
    rng = np.random.default_rng(7)
    tight = []
    for size in (0.01, 0.1, 1.0):
        for _ in range(40):
            q = rng.uniform(robot.limits.q_min, robot.limits.q_max)
            dq = rng.uniform(-size, size, 7)
            d0, d1 = (np.maximum(_distances(g, g.gmodel, x), 0.0) for x in (q, q + dq))
            change = np.abs(d1 - d0)
            bound = c @ np.abs(dq)
            over = np.flatnonzero(change > bound + 1e-6)  # coal's GJK tolerance
            assert len(over) == 0, [g.pair_names[k] for k in over]
            tight.append(np.max(change / np.maximum(bound, 1e-12)))
    assert max(tight) > 0.3  # the bound is not vacuous


def test_points_stay_within_the_reach_of_each_joint_axis(arm):
    """The motion bound rests on each geometry's points keeping within reach of the axes above it."""
    robot, g = arm
    axes = joint_axes(g.model)
    assert axes is not None
    rng = np.random.default_rng(8)
    objs = [o for o in g.gmodel.geometryObjects if o.parentJoint != 0]
    reach = [axis_reach(g.model, o, axes) for o in objs]
    data = g.model.createData()
    for _ in range(200):
        pin.forwardKinematics(g.model, data, rng.uniform(robot.limits.q_min, robot.limits.q_max))
        for obj, bound in zip(objs, reach, strict=True):
            m = data.oMi[obj.parentJoint]
            pts = joint_points(obj) @ m.rotation.T + m.translation
            for i, r in bound.items():
                axis = data.oMi[i].rotation[:, axes[i - 1]]
                rel = pts - data.oMi[i].translation
                dist = np.linalg.norm(rel - np.outer(rel @ axis, axis), axis=1)
                assert dist.max() <= r + 1e-9, (obj.name, i)


def test_no_motion_bounds_for_an_unbounded_moving_geometry(arm):
    _, g = arm
    gmodel = g.gmodel.copy()
    up = coal.Halfspace(np.array([0, 0, 1.0]), 0.0)
    plane = pin.GeometryObject("moving_plane", 3, pin.SE3.Identity(), up)  # on joint 3
    idx = gmodel.addGeometryObject(plane)
    gmodel.addCollisionPair(pin.CollisionPair(0, idx))
    axes = joint_axes(g.model)
    assert axes is not None
    assert motion_coefficients(g.model, gmodel, axes) is None
