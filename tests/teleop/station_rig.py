"""A robot's zenoh side without a control loop (real telemetry, control plane and remote leader on
loopback) and a station client connected to it, for the operator-station tests."""

from __future__ import annotations

import threading
import time
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from vlaconf.runtime.control_plane import ControlPlane, ControlPlaneConfig, RemoteLeader
from vlaconf.runtime.fleet import robot_config, station_config
from vlaconf.runtime.station import StationClient
from vlaconf.runtime.telemetry import RobotTelemetry
from vlaconf.runtime.telemetry_codec import StateMsg
from vlaconf.tests.runtime.zenoh_net import Sessions, free_port, wait_for

Q = np.array([0.0, -0.4, 0.1, -2.0, 0.0, 1.6, 0.8])  # a follower pose [rad]


def state(step: int, q: np.ndarray = Q, *, source: str = "policy", episode: int = 0) -> StateMsg:
    return StateMsg(episode=episode, step=step, source=source, starved=False, success=False, t=step / 15.0,
                    wall=time.time(), q=q.copy(), dq=np.zeros(7), gripper_width=0.08, gripper_command=0.0,
                    target=q.copy(), gripper_target=0.0, cycle_ms=1.0)


@dataclass
class Rig:
    pool: Sessions
    endpoint: str
    tel: RobotTelemetry
    control: ControlPlane
    leader: RemoteLeader
    session: Any  # the station's zenoh session
    client: StationClient
    _stop: threading.Event = field(default_factory=threading.Event)

    def station(self, name: str) -> StationClient:
        """Another station on its own session."""
        c = StationClient(self.pool.open(station_config(connect=[self.endpoint])), name)
        self.pool.later(c.close)
        return c

    def stop_state(self) -> None:
        self._stop.set()

    def stream_state(self, q: np.ndarray = Q, hz: float = 15.0) -> None:
        """Publish the follower's state at the control rate until teardown (as a running loop does)."""
        def run() -> None:
            step = 0
            while not self._stop.wait(1.0 / hz):
                self.tel.publish("state", state(step, q))
                step += 1

        t = threading.Thread(target=run, name="rig-state", daemon=True)
        t.start()
        self.pool.later(lambda: (self._stop.set(), t.join(timeout=2.0)))
        wait_for(lambda: (v := self.client.view("fr3")) is not None and v.state is not None,
                 what="the first state at the station")


def make_rig(pool: Sessions, *, robot_closed_by_test: bool = False) -> Rig:
    """robot_closed_by_test: the test closes `control` and `tel` itself (a robot that leaves)."""
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    tel = RobotTelemetry(pool.open(robot_config("fr3", listen=[endpoint])), "fr3")
    control = ControlPlane(tel, ControlPlaneConfig())
    if not robot_closed_by_test:
        pool.later(tel.close)
        pool.later(control.close)
    session = pool.open(station_config(connect=[endpoint]))
    client = StationClient(session, "desk-a")
    pool.later(client.close)
    wait_for(lambda: tel.watched("teleop/holder"), what="the station to subscribe")
    return Rig(pool, endpoint, tel, control, RemoteLeader(control), session, client)
