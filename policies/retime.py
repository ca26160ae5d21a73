"""`Retimed`: a policy wrapper that re-times each chunk's joint path within velocity and
acceleration limits, continuing from the velocity its previous chunk commanded.

A scripted expert decides *where* to go and how fast it would like to; this wrapper
only slows it down where the joints cannot follow. The chunk's rows (absolute joint
targets, row 0 = the target due at the observation step) form a polyline in joint
space, walked at a fraction sigma in [0, 1] of the planned pace: capped where a joint
would exceed its velocity limit, changed by no more than keeps it inside its
acceleration limit, and brought to zero where the planned motion stops. The geometry
is the expert's; only the timing changes. The gripper column follows the path point.

Without it, a chunk that starts moving from rest at full speed, or turns the wrist
faster than the joint allows, is a velocity step the safety filter has to clamp.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import numpy.typing as npt

from vlaconf.policies.base import Observation, Policy, PolicyMetadata, PolicyOutput

FloatArray = npt.NDArray[np.float64]


def retime(rows: FloatArray, v_start: FloatArray, dq_max: FloatArray, ddq_max: FloatArray,
           dt: float) -> FloatArray:
    """The same path (rows (H, 8), row 0 = start) re-timed, never faster than planned.

    The path parameter is the row index (the planned timing); each step advances it by
    sigma rows, sigma <= 1. Sigma is capped where a segment would need a joint faster
    than `dq_max`, changes by at most what keeps joints inside `ddq_max`, and falls to
    zero where the planned motion ends. v_start: (7,) joint velocity commanded at row 0
    [rad/s]; dq_max, ddq_max: (7,) [rad/s, rad/s^2]; dt: control period [s]. Returns (H, 8).
    """
    q = rows[:, :7]
    steps = np.abs(np.diff(q, axis=0))  # (H-1, 7) joint motion per planned row [rad]
    moving = np.flatnonzero(steps.max(axis=1) > 1e-9)
    out = np.array(rows, dtype=np.float64)
    if moving.size == 0:
        out[:, :7] = q[0]
        return out
    end = float(moving[-1] + 1)  # the planned motion stops at this row
    big = np.maximum(steps, 1e-12)
    cap = np.minimum(1.0, np.min(dq_max * dt / big, axis=1))  # sigma allowed per segment
    gain = np.min(ddq_max * dt * dt / big, axis=1)  # sigma change per step per segment
    first = steps[moving[0]]
    sigma = float(min(1.0, np.max(np.abs(v_start) * dt / np.maximum(first, 1e-9))))
    if np.dot(v_start, q[moving[0] + 1] - q[moving[0]]) <= 0:
        sigma = 0.0  # at rest, or moving the other way: start from rest
    s = 0.0
    for i in range(1, len(rows)):
        k = min(int(s), len(cap) - 1)
        brake = float(np.sqrt(2.0 * gain[k] * max(0.0, end - s)))
        sigma = max(0.0, min(cap[k], sigma + gain[k], brake))
        s = min(end, s + sigma)
        out[i] = _at(rows, s)
    return out


def _at(rows: FloatArray, s: float) -> FloatArray:
    """The path at row parameter s (linear between rows; the gripper switches at half way)."""
    k = min(int(s), len(rows) - 2)
    frac = s - k
    point: FloatArray = rows[k] + frac * (rows[k + 1] - rows[k])
    point[7] = rows[k + 1, 7] if frac > 0.5 else rows[k, 7]
    return point


class Retimed:
    """Wraps a `Policy`; its chunks come out re-timed (see the module docstring)."""

    def __init__(self, inner: Policy, *, dq_max: FloatArray, ddq_max: FloatArray):
        self.inner = inner
        self._dq_max = np.asarray(dq_max, dtype=np.float64)
        self._ddq_max = np.asarray(ddq_max, dtype=np.float64)
        self._last: tuple[int, FloatArray] | None = None

    @property
    def metadata(self) -> PolicyMetadata:
        return self.inner.metadata

    @property
    def phase(self) -> str:
        return str(getattr(self.inner, "phase", ""))

    def reset(self, *, instruction: str, seed: int) -> None:
        self._last = None
        self.inner.reset(instruction=instruction, seed=seed)

    def infer(self, obs: Observation) -> PolicyOutput:
        # The inner policy plans from the target *due at this step*: the row of the previous
        # re-timed chunk for it (what the loop is sending), not the last one sent (a step
        # behind, which would make every new chunk start by stepping back).
        due = self._row_at(obs.step)
        if due is not None:
            obs = dataclasses.replace(obs, commanded_q=due)
        out = self.inner.infer(obs)
        dt = 1.0 / self.metadata.control_hz
        path = out.actions.copy()
        if due is not None:
            # The path starts where the arm is being sent, whatever the inner policy's row 0
            # (an IK re-solve of the same pose can land elsewhere in the null space).
            path[0, :7] = due
        rows = retime(path, self._velocity_at(obs.step, dt), self._dq_max, self._ddq_max, dt)
        self._last = (obs.step, rows)
        return PolicyOutput(actions=rows, features=out.features)

    def follow(self, step: int, rows: FloatArray) -> None:
        """Take `rows`, a chunk inferred at `step` by another policy and sent in place of this
        one's, as the chunk in force: the next `infer` plans from the target the loop is
        actually sending (a labeller running beside the sender, `MissedGraspExpert`)."""
        self._last = (step, np.array(rows, dtype=np.float64))

    def _row_at(self, step: int) -> FloatArray | None:
        if self._last is None:
            return None
        origin, rows = self._last
        i = step - origin
        return rows[i, :7].copy() if 0 <= i < len(rows) else None

    def _velocity_at(self, step: int, dt: float) -> FloatArray:
        if self._last is None:
            return np.zeros(7)
        origin, rows = self._last
        i = step - origin
        if not 0 <= i < len(rows) - 1:
            return np.zeros(7)
        v: FloatArray = (rows[i + 1, :7] - rows[i, :7]) / dt
        return v
