"""Clocks injected into the control loop.

- `LockstepClock`: the simulation advances only when the loop has sent its
  command (`tick` steps physics by one control period). Deterministic and faster
  than real time; used for data collection and tests.
- `RealtimeClock`: `tick` sleeps until the next wall-clock deadline (no drift:
  deadlines are `start + k * period`); a cycle whose work overran its period is
  counted and the schedule restarts from now instead of bursting to catch up.

Both report `now()` in the robot's time base (simulation time in sim).
"""

from __future__ import annotations

import asyncio
import time
from collections.abc import Callable
from typing import Protocol


class Clock(Protocol):
    period: float

    @property
    def realtime(self) -> bool: ...

    def now(self) -> float: ...

    def start(self) -> None: ...

    async def tick(self) -> None: ...

    @property
    def overruns(self) -> int: ...


class LockstepClock:
    """`advance(dt)` is the world's physics step (e.g. `SimWorld.advance`)."""

    def __init__(self, period: float, advance: Callable[[float], None], now: Callable[[], float]):
        self.period = period
        self._advance = advance
        self._now = now

    @property
    def realtime(self) -> bool:
        return False

    @property
    def overruns(self) -> int:
        return 0

    def now(self) -> float:
        return self._now()

    def start(self) -> None:
        """Nothing to start: lockstep time is the world's, advanced only by `tick`."""

    async def tick(self) -> None:
        self._advance(self.period)


class RealtimeClock:
    def __init__(self, period: float, now: Callable[[], float] | None = None):
        self.period = period
        self._now = now or time.monotonic
        self._next = 0.0
        self._overruns = 0

    @property
    def realtime(self) -> bool:
        return True

    @property
    def overruns(self) -> int:
        return self._overruns

    def now(self) -> float:
        return self._now()

    def start(self) -> None:
        self._next = time.perf_counter() + self.period
        self._overruns = 0

    async def tick(self) -> None:
        delay = self._next - time.perf_counter()
        if delay > 0:
            await asyncio.sleep(delay)
            self._next += self.period
        else:
            self._overruns += 1
            await asyncio.sleep(0)
            self._next = time.perf_counter() + self.period
