"""A simulated station device: the follower's own pose, nudged by keys (no hardware, no person).

`SimJogDevice` lets a station run, claim and stream without a leader arm: it is a
stand-in, named and shown as simulated, and it never pretends to be an operator. It
decides nothing by itself; every claim, release and nudge comes from a key.

- Not holding: it mirrors the follower's newest measured pose (`track`, from the
  robot's `state` topic), so its reading is always where the follower is.
- `hold(True)` (a claim is about to be sent): it anchors at that pose, which must be
  at most `stale_s` old, so the supervisor's ENGAGING sees a leader within its 0.8 rad
  window and converges at once; from then on the follower state is ignored (mirroring
  it while driving would chase itself).
- Holding: reading = anchor + jog offsets. A jog key moves one joint's setpoint by
  `step_rad`; the offset follows its setpoint at `rate_rad_s` at most (no jumps), and
  each offset is capped at `max_offset_rad` (well inside the engage window: a nudge,
  not a motion plan). The gripper toggles between open and closed at `gripper_rate_s`.
- `hold(False)`: back to mirroring, offsets cleared.

Readings are stamped with this host's monotonic clock at the time of the read.
"""

from __future__ import annotations

import threading
import time
from dataclasses import dataclass

import numpy as np

from vlaconf.teleop.leader import FloatArray, LeaderError, LeaderReading


@dataclass(frozen=True, kw_only=True)
class SimJogConfig:
    rate_hz: float = 50.0  # readings streamed per second (a GELLO reads at 30-100 Hz)
    stale_s: float = 0.5  # [s] a follower pose older than this cannot be anchored (robot's limit)
    step_rad: float = 0.02  # [rad] one jog key press (about 1 degree)
    rate_rad_s: float = 0.25  # [rad/s] how fast an offset follows its setpoint
    max_offset_rad: float = 0.4  # [rad] per joint; half the supervisor's 0.8 rad engage window
    gripper_rate_s: float = 2.0  # [1/s] closure change per second when the gripper is toggled

    def __post_init__(self) -> None:
        for name in ("rate_hz", "stale_s", "step_rad", "rate_rad_s", "max_offset_rad", "gripper_rate_s"):
            if not getattr(self, name) > 0:
                raise ValueError(f"SimJogConfig.{name} must be positive, got {getattr(self, name)}")


class SimJogDevice:
    """The simulated station device (thread-safe: keys and the streamer call it concurrently)."""

    name = "sim-jog"
    simulated = True

    def __init__(self, config: SimJogConfig | None = None):
        self.config = config or SimJogConfig()
        self.period_s = 1.0 / self.config.rate_hz
        self._lock = threading.Lock()
        self._follower: tuple[FloatArray, float, float] | None = None  # q, gripper, at
        self._anchor: FloatArray | None = None
        self._setpoint = np.zeros(7)
        self._offset = np.zeros(7)
        self._grip_set = 0.0
        self._grip = 0.0
        self._last = 0.0  # [s] monotonic time of the last read (offsets move from there)

    # --- StationDevice --------------------------------------------------------------

    def start(self) -> None:
        return None

    def track(self, q: FloatArray, gripper: float, at: float) -> None:
        q = np.asarray(q, dtype=np.float64)
        if q.shape != (7,) or not np.all(np.isfinite(q)):
            return  # a follower pose it cannot mirror; the claim will say there is none
        with self._lock:
            self._follower = (q.copy(), float(np.clip(gripper, 0.0, 1.0)), at)

    def hold(self, on: bool) -> None:
        with self._lock:
            if not on:
                self._anchor = None
                return
            q, g = self._fresh_follower(time.monotonic())
            self._anchor = q.copy()
            self._setpoint[:], self._offset[:] = 0.0, 0.0
            self._grip_set = self._grip = g
            self._last = time.monotonic()

    def read(self) -> LeaderReading:
        now = time.monotonic()
        with self._lock:
            if self._anchor is None:
                q, g = self._fresh_follower(now)
                return LeaderReading(q=q.copy(), gripper=g, timestamp=now)
            self._advance(now)
            return LeaderReading(q=self._anchor + self._offset, gripper=self._grip, timestamp=now)

    def close(self) -> None:
        self.hold(False)

    # --- keys -----------------------------------------------------------------------

    @property
    def holding(self) -> bool:
        with self._lock:
            return self._anchor is not None

    def jog(self, joint: int, steps: int) -> float:
        """Move joint `joint` (0-based) by `steps` x step_rad; returns its new setpoint [rad]."""
        if not 0 <= joint < 7:
            raise ValueError(f"joint index {joint} outside 0..6")
        with self._lock:
            if self._anchor is None:
                raise LeaderError("simulated leader: jog works while holding a robot (claim first)")
            cap = self.config.max_offset_rad
            self._setpoint[joint] = float(np.clip(self._setpoint[joint] + steps * self.config.step_rad,
                                                  -cap, cap))
            return float(self._setpoint[joint])

    def zero(self) -> None:
        """Every setpoint back to the anchor (reached at rate_rad_s)."""
        with self._lock:
            self._setpoint[:] = 0.0

    def toggle_gripper(self) -> float:
        """Open <-> closed; returns the closure now aimed at."""
        with self._lock:
            self._grip_set = 0.0 if self._grip_set >= 0.5 else 1.0
            return self._grip_set

    def offsets(self) -> FloatArray:
        """The offsets from the anchor now [rad] (what the view shows)."""
        with self._lock:
            return self._offset.copy()

    # --- internals (lock held) --------------------------------------------------------

    def _fresh_follower(self, now: float) -> tuple[FloatArray, float]:
        if self._follower is None:
            raise LeaderError("simulated leader: no follower state received yet, nothing to mirror")
        q, g, at = self._follower
        if now - at > self.config.stale_s:
            raise LeaderError(f"simulated leader: the follower's state is {now - at:.1f} s old "
                              f"(limit {self.config.stale_s} s), nothing fresh to mirror")
        return q, g

    def _advance(self, now: float) -> None:
        dt = max(0.0, now - self._last)
        self._last = now
        step = self.config.rate_rad_s * dt
        self._offset += np.clip(self._setpoint - self._offset, -step, step)
        gstep = self.config.gripper_rate_s * dt
        self._grip = float(np.clip(self._grip + np.clip(self._grip_set - self._grip, -gstep, gstep), 0.0, 1.0))
