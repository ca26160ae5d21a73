"""The `Leader` protocol: what the runtime reads from a teleoperator's leader arm.

A leader gives joint positions for the follower to track, a gripper closure and the
time they were measured, and carries the operator's intent: `claimed` (the operator
took the alert and wants control) and `released` (the operator hands back). The
runtime tells the operator what the supervisor is doing with `notify` (an alert, the
follower converging, teleop, hand-back), so an operator station can show it and a
simulated operator can react to it.

Units: q [rad] in the follower's joint convention (7,), gripper closure in [0, 1]
(1 = closed, as the policy's action column), timestamps [s] on the leader's clock
(host monotonic time for a GELLO, simulation time for the simulated leader).

The state names passed to `notify` are the supervisor's (`autonomous`, `alert`,
`engaging`, `teleop`, `returning`, `safe_stop`) as plain strings: `teleop/` never
imports `supervisor/` (docs/teleop.md).
"""

from __future__ import annotations

import threading
from dataclasses import dataclass
from typing import Protocol, runtime_checkable

import numpy as np
import numpy.typing as npt

from vlaconf.policies.base import Observation

FloatArray = npt.NDArray[np.float64]


class LeaderError(RuntimeError):
    """The leader cannot give a reading (device fault, port gone, bad configuration)."""


class LeaderStaleError(LeaderError):
    """The newest leader reading is older than the caller accepts."""

    def __init__(self, name: str, age_s: float, max_age_s: float):
        self.age_s, self.max_age_s = age_s, max_age_s
        super().__init__(f"leader {name!r}: newest reading is {age_s * 1e3:.0f} ms old "
                         f"(limit {max_age_s * 1e3:.0f} ms)")


@dataclass(frozen=True, kw_only=True)
class LeaderReading:
    """q: (7,) [rad]; gripper: closure in [0, 1]; timestamp [s] on the leader's clock."""

    q: FloatArray
    gripper: float
    timestamp: float

    def __post_init__(self) -> None:
        if self.q.shape != (7,) or not np.all(np.isfinite(self.q)):
            raise LeaderError(f"leader reading must be 7 finite joints, got {self.q.tolist()}")
        if not 0.0 <= self.gripper <= 1.0:
            raise LeaderError(f"leader gripper closure {self.gripper} outside [0, 1]")


@runtime_checkable
class Leader(Protocol):
    name: str

    def read(self) -> LeaderReading:
        """The newest reading; `LeaderStaleError` when it is too old, `LeaderError` on a fault."""
        ...

    @property
    def claimed(self) -> bool:
        """The operator has taken the current alert (a key, a pedal, or the simulated operator)."""
        ...

    @property
    def released(self) -> bool:
        """The operator asked to hand control back."""
        ...

    def notify(self, state: str, step: int) -> None:
        """The supervisor's state this control step (operator display; a sim operator reacts)."""
        ...

    def observe(self, obs: Observation) -> None:
        """The follower's observation this step (a human looks at the robot: GELLO ignores it)."""
        ...

    def close(self) -> None: ...


class OperatorIntent:
    """Claim/release flags set from another thread (an operator station's keys or pedal).

    Levels, not edges: `claim()` holds until `release()` or `clear()`; the runtime clears
    the intent when control is back with the policy, so an old claim never takes the
    next alert by itself.
    """

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._claimed = False
        self._released = False

    def claim(self) -> None:
        with self._lock:
            self._claimed, self._released = True, False

    def release(self) -> None:
        with self._lock:
            self._released = True

    def clear(self) -> None:
        with self._lock:
            self._claimed, self._released = False, False

    @property
    def claimed(self) -> bool:
        with self._lock:
            return self._claimed

    @property
    def released(self) -> bool:
        with self._lock:
            return self._released


def check_fresh(name: str, reading: LeaderReading, now: float, max_age_s: float) -> LeaderReading:
    """The reading, or `LeaderStaleError` when it is more than `max_age_s` [s] old at `now`."""
    age = now - reading.timestamp
    if age > max_age_s:
        raise LeaderStaleError(name, age, max_age_s)
    return reading
