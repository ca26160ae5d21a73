"""What an operator station streams from: the `StationDevice` protocol and the GELLO one.

A station device gives leader readings (q (7,) [rad] in the follower's joint
convention, gripper closure [0, 1], 1 = closed, timestamp [s] on this host's
monotonic clock) that the station streams to the robot it holds. Two kinds:

- `GelloDevice` (this file): a human's hand on a GELLO leader arm (`teleop/gello.py`),
  read by its polling thread; the station streams each new reading, so the stream runs
  at the arm's own read rate (about 37 Hz on the pty bus, up to `poll_hz`).
- `SimJogDevice` (`teleop/station_sim_device.py`): a simulated stand-in for running a
  station without hardware. It is labelled as simulated everywhere it is shown.

`track` gives the device the follower's newest measured joints (from the robot's
`state` topic); `hold(True)` is called just before a claim is sent and must refuse
(`LeaderError`) when the device has nothing fresh to stream, so a station never claims
a robot it cannot drive.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Protocol, runtime_checkable

from vlaconf.teleop.leader import FloatArray, LeaderReading

if TYPE_CHECKING:  # the gello extra (dynamixel-sdk) is needed only with a GELLO at the station
    from vlaconf.teleop.gello import GelloLeader


@runtime_checkable
class StationDevice(Protocol):
    name: str
    simulated: bool  # True: a stand-in for a leader arm, never shown as a person
    period_s: float  # [s] how often the station asks for a reading while streaming

    def start(self) -> None:
        """Open the device (its first reading or its fault, now)."""
        ...

    def track(self, q: FloatArray, gripper: float, at: float) -> None:
        """The follower's measured joints [rad] and gripper closure, received at `at`
        [s, time.monotonic()]; a device that a person moves ignores it."""
        ...

    def hold(self, on: bool) -> None:
        """Streaming for a claim begins (True) or ends (False); `LeaderError` when it cannot."""
        ...

    def read(self) -> LeaderReading:
        """The newest reading; `LeaderStaleError` when too old, `LeaderError` on a fault."""
        ...

    def close(self) -> None: ...


class GelloDevice:
    """A GELLO leader arm at the station: readings come from its bus-polling thread."""

    name = "gello"
    simulated = False

    def __init__(self, leader: GelloLeader):
        self.leader = leader
        # Asked twice per poll period: each new reading goes out within half a period of its read.
        self.period_s = leader.poll_period / 2

    def start(self) -> None:
        self.leader.start()

    def track(self, q: FloatArray, gripper: float, at: float) -> None:
        return None  # the operator looks at the robot and moves the arm

    def hold(self, on: bool) -> None:
        if on:
            self.leader.read()  # stale or faulted: refuse the claim with the driver's reason

    def read(self) -> LeaderReading:
        return self.leader.read()

    def close(self) -> None:
        self.leader.close()
