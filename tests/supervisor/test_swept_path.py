"""The carried clearance never changes an answer: sequences of paths against checking every pair.

Each call of `first_contact_on_path` is compared with coal on every pair at every swept
configuration, over sequences chosen to wear the carried rooms down in the ways the
control loop can: smooth walks through contact-rich regions, walks that creep into a
contact and back out, paths that start away from the last target (after a hold),
jumps between small steps, the same path again and reversed, zero-length paths.
"""

from __future__ import annotations

import itertools
from collections.abc import Iterator

import numpy as np
import pinocchio as pin
import pytest

from vlaconf.drivers.description import load_robot
from vlaconf.supervisor.collision import ArmGeometry
from vlaconf.supervisor.config import load_supervisor_config
from vlaconf.supervisor.safety import SafetyFilter
from vlaconf.supervisor.swept_path import SweptPath

FRACTIONS = np.arange(1, 6) / 5
Segment = tuple[np.ndarray, np.ndarray]


def _geometry(robot) -> ArmGeometry:
    return SafetyFilter(robot, load_supervisor_config().safety, period_s=1 / 15).geometry


@pytest.fixture(scope="module")
def fr3():
    return load_robot("fr3")


@pytest.fixture(scope="module")
def reference(fr3) -> ArmGeometry:
    return _geometry(fr3)


def every_pair(g: ArmGeometry, q0, q1, fractions=FRACTIONS):
    """What checking every pair at every configuration reports (the definition)."""
    for f in fractions:
        hit = g.first_contact(q0 + f * (q1 - q0))
        if hit is not None:
            return (*hit, float(f))
    return None


class Counting:
    """Counts the box screens and coal distances a SweptPath runs (to show the rooms are used)."""

    def __init__(self, path: SweptPath):
        self.screens = self.refines = 0
        screened, refine = path._screened, path._refine

        def count_screen(*a):
            self.screens += 1
            return screened(*a)

        def count_refine(*a):
            self.refines += 1
            return refine(*a)

        path._screened, path._refine = count_screen, count_refine  # type: ignore[method-assign]


def run(g: ArmGeometry, reference: ArmGeometry, segments: Iterator[Segment],
        fractions=FRACTIONS) -> dict[str, int]:
    out = {"calls": 0, "hits": 0, "inside": 0}
    for q0, q1 in segments:
        expected = every_pair(reference, q0, q1, fractions)
        assert g.first_contact_on_path(q0, q1, fractions) == expected, (q0.tolist(), q1.tolist())
        out["calls"] += 1
        out["hits"] += expected is not None
        out["inside"] += expected is not None and expected[3] < 1.0 and every_pair(reference, q1, q1) is None
    return out


def walk(robot, rng: np.random.Generator, n: int, step: float, start=None) -> np.ndarray:
    """(n + 1, 7) a smooth random walk: velocity with momentum, at most `step` rad a joint a step."""
    lim = robot.limits
    q = rng.uniform(lim.q_min, lim.q_max) if start is None else np.array(start, dtype=float)
    v, out = np.zeros(7), [q]
    for _ in range(n):
        v = np.clip(0.8 * v + rng.uniform(-0.5, 0.5, 7) * step, -step, step)
        q = np.clip(q + v, lim.q_min, lim.q_max)
        v = np.where((q <= lim.q_min) | (q >= lim.q_max), -v, v)
        out.append(q)
    return np.array(out)


def near_contact(robot, reference: ArmGeometry, rng: np.random.Generator) -> np.ndarray:
    """A random configuration in contact: walks from there leave and re-enter contacts."""
    while True:
        q = rng.uniform(robot.limits.q_min, robot.limits.q_max)
        if reference.first_contact(q) is not None:
            return q


def pairs_of(qs: np.ndarray) -> Iterator[Segment]:
    return itertools.pairwise(qs)


def test_smooth_walks_through_contact_regions(fr3, reference):
    g = _geometry(fr3)
    assert g.path is not None
    count = Counting(g.path)
    rng, total = np.random.default_rng(10), {"calls": 0, "hits": 0, "inside": 0}
    for n in range(12):
        start = near_contact(fr3, reference, rng) if n % 2 else None
        got = run(g, reference, pairs_of(walk(fr3, rng, 120, 0.02, start)))
        total = {k: total[k] + got[k] for k in total}
    assert total["hits"] > 100 and total["calls"] - total["hits"] > 300  # both outcomes, many times
    assert count.screens < 0.03 * total["calls"], count.screens  # the rooms do the work
    assert count.refines > 0.5 * total["calls"], count.refines


def test_creeping_into_a_contact_and_back_out(fr3, reference):
    """Free to colliding in small steps, then back: the rooms run out exactly where it matters."""
    g = _geometry(fr3)
    rng, hits = np.random.default_rng(11), 0
    for _ in range(25):
        free = colliding = None
        while free is None or colliding is None:
            q = rng.uniform(fr3.limits.q_min, fr3.limits.q_max)
            if reference.first_contact(q) is None:
                free = q
            else:
                colliding = q
        line = free + np.linspace(0, 1, 60)[:, None] * (colliding - free)
        line = line + rng.normal(0, 1e-3, line.shape)
        hits += run(g, reference, pairs_of(np.concatenate([line, line[::-1]])))["hits"]
    assert hits > 100


def test_paths_that_start_away_from_the_last_target(fr3, reference):
    """After a hold the path starts where the arm is, not at the last target."""
    g = _geometry(fr3)
    rng = np.random.default_rng(12)

    def segments() -> Iterator[Segment]:
        qs = np.concatenate([walk(fr3, rng, 100, 0.015, near_contact(fr3, reference, rng) if n % 2 else None)
                             for n in range(6)])
        for t in range(len(qs) - 1):
            start = qs[t] + (rng.uniform(-0.05, 0.05, 7) if t % 7 == 3 else 0.0)
            yield start, qs[t + 1]

    assert run(g, reference, segments())["hits"] > 20


def test_jumps_between_small_steps(fr3, reference):
    g = _geometry(fr3)
    rng = np.random.default_rng(13)

    def segments() -> Iterator[Segment]:
        for _ in range(20):
            qs = walk(fr3, rng, 25, 0.02)  # each walk starts somewhere new: a jump from the last
            yield from pairs_of(qs)
            yield qs[-1], qs[-1] + rng.uniform(-0.6, 0.6, 7)

    got = run(g, reference, segments())
    assert got["hits"] > 30


def test_repeated_reversed_and_zero_length_paths(fr3, reference):
    g = _geometry(fr3)
    rng = np.random.default_rng(14)

    def segments() -> Iterator[Segment]:
        qs = np.concatenate([walk(fr3, rng, 50, 0.03, near_contact(fr3, reference, rng) if n % 2 else None)
                             for n in range(6)])
        for a, b in pairs_of(qs):
            yield a, b
            yield a, b
            yield b, a
            yield b, b

    assert run(g, reference, segments())["hits"] > 30


def test_contacts_inside_a_step_whose_ends_are_free(fr3, reference):
    """Steps of up to 0.15 rad (the jump limit) graze contacts that neither end is in."""
    g = _geometry(fr3)
    rng, inside = np.random.default_rng(15), 0
    for _ in range(30):
        inside += run(g, reference, pairs_of(walk(fr3, rng, 40, 0.15)))["inside"]
    assert inside > 0


def test_panda_walks(reference):
    panda = load_robot("panda")
    g, ref = _geometry(panda), _geometry(panda)
    rng, hits = np.random.default_rng(16), 0
    for _ in range(6):
        hits += run(g, ref, pairs_of(walk(panda, rng, 100, 0.02, near_contact(panda, ref, rng))))["hits"]
    assert hits > 30


def test_without_motion_bounds_every_call_screens_afresh(fr3, reference):
    g = _geometry(fr3)
    assert g.path is not None and g.bounds is not None
    g.path = SweptPath(g.model, g.gmodel, g.bounds, g.path.cover, None)
    count = Counting(g.path)
    got = run(g, reference, pairs_of(walk(fr3, np.random.default_rng(17), 200, 0.02)))
    assert count.screens == got["calls"] and count.refines == 0


def test_a_non_finite_path_is_refused(fr3):
    g = _geometry(fr3)
    q = fr3.home.copy()
    g.first_contact_on_path(q, q, FRACTIONS)
    bad = q.copy()
    bad[3] = np.nan
    with pytest.raises(ValueError, match="not finite"):
        g.first_contact_on_path(q, bad, FRACTIONS)
    assert g.first_contact_on_path(q, q + 0.01, FRACTIONS) == every_pair(g, q, q + 0.01)  # not poisoned


def test_paths_checked_short_of_their_end(fr3, reference):
    """Fractions that stop short of the target: the rooms must still hold at the target. A jump
    (the box screen) into a contact region, then small steps from there."""
    g = _geometry(fr3)
    rng, hits = np.random.default_rng(18), 0
    for _ in range(30):
        far, start = rng.uniform(fr3.limits.q_min, fr3.limits.q_max), near_contact(fr3, reference, rng)
        qs = walk(fr3, rng, 10, 0.01, start)
        segments = itertools.chain([(far, start)], pairs_of(qs))
        hits += run(g, reference, segments, np.array([0.05, 0.5]))["hits"]
    assert hits > 30


def test_a_distance_coal_cannot_give_clears_nothing(fr3, reference, monkeypatch):
    """NaN distances (a failed query) leave every pair to the collision test."""
    g = _geometry(fr3)
    asked = []

    class NoDistance:
        min_distance = float("nan")

    def nan_distance(gmodel, gdata, k):
        asked.append(k)
        return NoDistance()

    rng = np.random.default_rng(19)
    run(g, reference, pairs_of(walk(fr3, rng, 5, 0.01)))  # rooms from the box screen first
    monkeypatch.setattr(pin, "computeDistance", nan_distance)
    got = run(g, reference, pairs_of(walk(fr3, rng, 60, 0.01, near_contact(fr3, reference, rng))))
    assert asked and got["hits"] > 5


@pytest.mark.parametrize("fractions", [np.array([0.5, 1.2]), np.array([-0.1, 0.5]), np.array([])])
def test_fractions_outside_the_segment_are_refused(fr3, fractions):
    g = _geometry(fr3)
    with pytest.raises(ValueError, match="fractions"):
        g.first_contact_on_path(fr3.home, fr3.home + 0.01, fractions)
