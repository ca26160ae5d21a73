"""The operator station's answer time and leader stream rate, on loopback.

    python bench/station.py --claims 20

A robot's zenoh side (telemetry, control plane, remote leader; no control loop) publishes
the follower's state at 15 Hz; a `StationApp` with the simulated device answers each of
`--claims` alerts with the `c` key, streams for 0.5 s, and releases. Prints
`claim_reply_p50_ms`, `claim_reply_p99_ms` (key press until the robot's arbiter has granted
the claim: the verb worker, the zenoh query and the decision), `stream_live_p50_ms` (key press until the robot's
`RemoteLeader.claimed`, i.e. a fresh reading from the holder), `stream_hz` (readings
published per second while holding, nominal 50).
"""

from __future__ import annotations

import argparse
import socket
import threading
import time
from collections.abc import Callable

import numpy as np
import zenoh

from vlaconf.runtime.control_plane import ControlPlane, RemoteLeader
from vlaconf.runtime.fleet import robot_config, station_config, to_zenoh
from vlaconf.runtime.station import StationClient
from vlaconf.runtime.telemetry import RobotTelemetry
from vlaconf.runtime.telemetry_codec import StateMsg
from vlaconf.teleop.station_app import AppConfig, StationApp
from vlaconf.teleop.station_events import RobotPresence
from vlaconf.teleop.station_sim_device import SimJogDevice

Q = np.array([0.0, -0.4, 0.1, -2.0, 0.0, 1.6, 0.8])


def until(cond: Callable[[], bool], timeout_s: float = 10.0) -> None:
    deadline = time.monotonic() + timeout_s
    while not cond():
        if time.monotonic() > deadline:
            raise SystemExit("bench/station.py: timed out (is the machine overloaded?)")
        time.sleep(0.001)


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--claims", type=int, default=20)
    args = ap.parse_args()
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        endpoint = f"tcp/127.0.0.1:{s.getsockname()[1]}"
    robot_session = zenoh.open(to_zenoh(robot_config("fr3", listen=[endpoint])))
    tel = RobotTelemetry(robot_session, "fr3")
    control = ControlPlane(tel)
    leader = RemoteLeader(control)
    station_session = zenoh.open(to_zenoh(station_config(connect=[endpoint])))
    client = StationClient(station_session, "desk-1")
    stop = threading.Event()

    def follower() -> None:
        step = 0
        while not stop.wait(1 / 15):
            tel.publish("state", StateMsg(
                episode=0, step=step, source="policy", starved=False, success=False, t=step / 15,
                wall=time.time(), q=Q, dq=np.zeros(7), gripper_width=0.08, gripper_command=0.0, target=Q,
                gripper_target=0.0, cycle_ms=1.0))
            step += 1

    threading.Thread(target=follower, daemon=True).start()
    app = StationApp(client, SimJogDevice(), AppConfig(station="desk-1"),
                     presence=RobotPresence(station_session))
    app.start()
    reply, live, rates = [], [], []
    try:
        until(lambda: (v := client.view("fr3")) is not None and v.state is not None)
        for i in range(args.claims):
            tel.raise_alert(step=40 + i, p=0.1, tau=0.5)
            until(lambda: (v := app.views().get("fr3")) is not None and v.alert is not None)
            t0 = time.perf_counter()
            app.key("c")
            until(lambda: control.arbiter.holder == "desk-1")
            reply.append(time.perf_counter() - t0)
            until(lambda: leader.claimed)
            live.append(time.perf_counter() - t0)
            sent, t1 = app.counters.sent, time.perf_counter()
            time.sleep(0.5)
            rates.append((app.counters.sent - sent) / (time.perf_counter() - t1))
            app.key("r")
            assert app.idle()
            leader.notify("returning", 99)
            leader.notify("autonomous", 100)  # the supervisor is back: control returns
            until(lambda: app.status().streaming is None)
    finally:
        stop.set()
        app.close()
        client.close()
        control.close()
        tel.close()
        station_session.close()
        robot_session.close()
    ms = np.asarray(reply) * 1e3
    print(f"claim_reply_p50_ms={np.percentile(ms, 50):.1f}")
    print(f"claim_reply_p99_ms={np.percentile(ms, 99):.1f}")
    print(f"stream_live_p50_ms={np.percentile(np.asarray(live) * 1e3, 50):.1f}")
    print(f"stream_hz={np.median(rates):.1f}")


if __name__ == "__main__":
    main()
