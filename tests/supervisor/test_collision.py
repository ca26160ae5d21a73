"""The collision model: real convex hulls, and the swept-path check against coal on every pair.

(The bounds the swept path rests on: test_path_bounds.py, test_cover.py; sequences of
paths that wear the carried clearance down: test_swept_path.py.)"""

from __future__ import annotations

import numpy as np
import pinocchio as pin
import pytest

from vlaconf.drivers.description import load_robot
from vlaconf.supervisor.collision import ArmGeometry, build_arm_model
from vlaconf.supervisor.config import load_supervisor_config
from vlaconf.supervisor.safety import SafetyFilter


@pytest.fixture(scope="module")
def fr3():
    return load_robot("fr3")


@pytest.fixture(scope="module")
def geometry(fr3) -> ArmGeometry:
    return SafetyFilter(fr3, load_supervisor_config().safety, period_s=1 / 15).geometry


def test_meshes_become_convex_hulls_that_contain_them(fr3):
    _, gmodel = build_arm_model(fr3)
    full = pin.buildModelFromUrdf(str(fr3.urdf))
    meshes = pin.buildGeomFromUrdf(full, str(fr3.urdf), pin.COLLISION, package_dirs=[str(fr3.package_dir)])
    raw = {o.name: o.geometry for o in meshes.geometryObjects}
    hulls = 0
    for obj in gmodel.geometryObjects:
        if not hasattr(obj.geometry, "normals"):
            continue  # a primitive (the finger boxes)
        n, off = np.asarray(obj.geometry.normals()), np.asarray(obj.geometry.offsets())
        pts = np.asarray(obj.geometry.points())
        assert len(n) > 0, obj.name
        assert (pts @ n.T + off).max() <= 1e-9, f"{obj.name}: a hull point outside a hull face (not convex)"
        mesh = np.asarray(raw[obj.name].vertices())
        assert (mesh @ n.T + off).max() <= 1e-9, f"{obj.name}: a mesh vertex outside its hull"
        hulls += 1
    assert hulls == 9  # link0..link7 and the hand


def test_narrow_phase_does_not_depend_on_the_previous_query(fr3, geometry):
    # On the mesh-as-convex representation 12 of 3000 random configurations flipped.
    rng = np.random.default_rng(0)
    g = geometry
    for _ in range(300):
        q = rng.uniform(fr3.limits.q_min, fr3.limits.q_max)
        pin.updateGeometryPlacements(g.model, g.data, g.gmodel, g.gdata, q)
        first = [pin.computeCollision(g.gmodel, g.gdata, k) for k in range(g.n_pairs)]
        again = [pin.computeCollision(g.gmodel, g.gdata, k) for k in range(g.n_pairs)]
        assert first == again


def _random_paths(robot, rng: np.random.Generator, n: int, step: float):
    for _ in range(n):
        q0 = rng.uniform(robot.limits.q_min, robot.limits.q_max)
        yield q0, q0 + rng.uniform(-step, step, 7)


@pytest.mark.parametrize("step", [0.05, 0.6])
def test_path_check_reports_what_checking_every_pair_reports(fr3, geometry, step):
    g, rng = geometry, np.random.default_rng(3)
    fractions = np.arange(1, 6) / 5
    hits = 0
    for q0, q1 in _random_paths(fr3, rng, 1500, step):
        slow = None
        for f in fractions:
            hit = g.first_contact(q0 + f * (q1 - q0))
            if hit is not None:
                slow = (*hit, float(f))
                break
        assert g.first_contact_on_path(q0, q1, fractions) == slow
        hits += slow is not None
    assert 300 < hits < 1400  # both outcomes are exercised


def test_path_check_without_batched_bounds_checks_each_configuration(fr3):
    g = SafetyFilter(fr3, load_supervisor_config().safety, period_s=1 / 15).geometry
    g.bounds = g.path = None  # what a robot with a non-revolute joint gets
    rng, fractions = np.random.default_rng(4), np.arange(1, 6) / 5
    fast = SafetyFilter(fr3, load_supervisor_config().safety, period_s=1 / 15).geometry
    for q0, q1 in _random_paths(fr3, rng, 300, 0.6):
        assert g.first_contact_on_path(q0, q1, fractions) == fast.first_contact_on_path(q0, q1, fractions)
