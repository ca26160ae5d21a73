"""The swept-path contact check, with clearance carried from one call to the next.

The safety filter checks the straight joint path from the previous target to the next
one: a few mm of motion at the control rate. `SweptPath` keeps, per cover pair (two
links, or a link and a halfspace: `cover.py`), a *room* [m]: a lower bound on the
distance of every geometry pair it covers, less a margin, valid at the last checked
target and at whatever follows once the joints' travel since then, through
`motion_coefficients`, is taken off. A call
1. takes the travel from the last target to this path's start, and along it, off every
   room: a cover pair with room left cannot touch anywhere on the path;
2. when few are out of room, asks coal for each one's hull distance at the new target:
   the configurations where neither that distance (less the motion back from the target)
   nor the room at the path's start (less the motion from there) clears it are left, and
   the room takes the fresh distance;
3. when many are (the first call, a jump), runs the batched box screen of `PathBounds`
   over all configurations and geometry pairs instead, and the rooms take its bounds;
4. tests what is left with coal's collision test, geometry pair by geometry pair,
   configuration by configuration in order and by pair index within one, so the first
   contact reported is exactly the one checking every pair reports.
A room is only lowered by motion or raised to a fresh lower bound, whatever the sequence
of calls (a path need not start where the last one ended): the answer never depends on
the history, only the work does.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
import numpy.typing as npt
import pinocchio as pin

from vlaconf.supervisor.cover import Cover
from vlaconf.supervisor.path_bounds import BROAD_MARGIN, FloatArray, PathBounds

IntArray = npt.NDArray[np.intp]
# Cover pairs out of room above which one batched box screen (about 60 µs for all pairs and
# configurations) beats a coal distance each (1-2 µs from Python, and exact).
EXACT_MAX = 40
# [m] a coal distance above this is room: coal's collision test reports contact only within
# its GJK tolerance (1e-6 m) of touching, and its distance errs by about as much. The box
# screen keeps BROAD_MARGIN.
EXACT_MARGIN = 1e-4


class SweptPath:
    """First contact on a swept joint path; its own pinocchio data, so other queries keep theirs."""

    def __init__(self, model: Any, gmodel: Any, bounds: PathBounds, cover: Cover, motion: FloatArray | None):
        """motion: `motion_coefficients` of the cover's pairs, or None to screen every call afresh."""
        self.cover = cover
        self._model, self._gmodel, self._cover = model, gmodel, cover.gmodel
        self._data = model.createData()
        self._gdata, self._cdata = pin.GeometryData(gmodel), pin.GeometryData(cover.gmodel)
        self._bounds, self._motion = bounds, motion
        self._members, self._owner = cover.members, cover.owner
        self._n_pairs, n_cover = len(gmodel.collisionPairs), len(cover.members)
        self._order = np.concatenate([np.asarray(m, dtype=np.intp) for m in cover.members])
        self._starts = np.cumsum([0] + [len(m) for m in cover.members[:-1]])
        self._room = np.full(n_cover, -np.inf)  # nothing known yet
        self._last: FloatArray | None = None

    def first_contact(self, q0: FloatArray, q1: FloatArray, fractions: FloatArray) -> tuple[int, int] | None:
        """(pair index, index into `fractions`) of the first contact at q0 + f * (q1 - q0) for f
        in `fractions` ((F,), in [0, 1]), in that order; None when all are free. q [rad]."""
        near = fractions.tolist()
        if not (near and min(near) >= 0.0 and max(near) <= 1.0):  # the bounds cover the segment only
            raise ValueError(f"swept path fractions {near}: expected one or more values in [0, 1]")
        step = np.abs(q1 - q0)
        unclear = self._advance(q0, q1, step)
        if len(unclear) > EXACT_MAX:
            return self._screened(q0, q1, fractions, unclear, step)
        if len(unclear) == 0:
            return None
        return self._collide(q0, q1, fractions, self._refine(q1, unclear, step, near))

    def _advance(self, q0: FloatArray, q1: FloatArray, step: FloatArray) -> IntArray:
        """Take the travel since the last target, and along this path, off every room; the
        cover pairs left without any. Afterwards each room holds at q1 and whatever follows."""
        travel = step if self._last is None else step + np.abs(q0 - self._last)
        if not math.isfinite(float(travel.sum())):
            raise ValueError(f"swept path from {q0.tolist()} to {q1.tolist()}: not finite")
        if self._motion is None:
            return np.arange(len(self._room))
        self._room -= self._motion @ travel
        self._last = np.array(q1, dtype=np.float64)
        return (self._room <= 0.0).nonzero()[0]

    def _refine(self, q1: FloatArray, unclear: IntArray, step: FloatArray, near: list[float]) -> list[int]:
        """Coal hull distance at q1 for each cover pair out of room; the sorted keys
        i * n_pairs + k (configuration i, geometry pair k) that neither bound clears."""
        assert self._motion is not None  # every pair is out of room without it: never here
        pin.updateGeometryPlacements(self._model, self._data, self._cover, self._cdata, q1)
        cs = unclear.tolist()
        fresh = [pin.computeDistance(self._cover, self._cdata, c).min_distance - EXACT_MARGIN for c in cs]
        old = self._room[unclear]
        self._room[unclear] = np.fmax(old, fresh)  # fmax: a NaN from coal never becomes room
        moves = self._motion[unclear] @ step  # [m] the most a distance changes along the path
        keys: list[int] = []
        n = self._n_pairs
        for c, m, before, r in zip(cs, moves.tolist(), old.tolist(), fresh, strict=True):
            if r > m:
                continue
            at_q0 = before + m
            for i, f in enumerate(near):
                if not (at_q0 > f * m or r > (1.0 - f) * m):  # (a NaN clears nothing)
                    keys += [i * n + k for k in self._members[c]]
        keys.sort()
        return keys

    def _screened(self, q0: FloatArray, q1: FloatArray, fractions: FloatArray, unclear: IntArray,
                  step: FloatArray) -> tuple[int, int] | None:
        """The batched box screen over all configurations, for the pairs of the unclear covers;
        its bounds at the last configuration, carried on to q1, raise the rooms."""
        qs = q0 + fractions[:, None] * (q1 - q0)
        candidates = None
        if len(unclear) < len(self._room):
            out = np.zeros(len(self._room), dtype=bool)
            out[unclear] = True
            candidates = out[self._owner]
        keys, lower = self._bounds.screen(qs, candidates)
        if self._motion is not None:  # a cover pair is as far as its nearest geometry pair
            room = np.minimum.reduceat(lower[self._order], self._starts) - BROAD_MARGIN
            short = 1.0 - float(fractions[-1])  # of the step from the last configuration to q1
            if short > 0.0:
                room -= short * (self._motion @ step)
            np.fmax(self._room, room, out=self._room)
        return self._collide(q0, q1, fractions, keys, qs)

    def _collide(self, q0: FloatArray, q1: FloatArray, fractions: FloatArray, keys: list[int],
                 qs: FloatArray | None = None) -> tuple[int, int] | None:
        """Coal's collision test at each sorted key i * n_pairs + k: configuration i, pair k."""
        if not keys:
            return None
        if qs is None:
            qs = q0 + fractions[:, None] * (q1 - q0)
        n, placed = self._n_pairs, -1
        for key in keys:
            i, k = divmod(key, n)
            if i != placed:
                pin.updateGeometryPlacements(self._model, self._data, self._gmodel, self._gdata, qs[i])
                placed = i
            if pin.computeCollision(self._gmodel, self._gdata, k):
                return k, i
        return None
