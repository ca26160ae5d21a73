"""Per-step cost of telemetry on the control loop's thread, and state latency to a station.

    python bench/telemetry.py --steps 1500 --hz 50

A robot session (loopback peer, the default robot ACL) runs `TelemetrySink.step` at
`--hz` on synthetic steps that carry a confidence reading and a supervisor state (so every
per-step message goes out); a station in another process subscribes to the whole fleet and
measures arrival minus the state's `wall` stamp. Prints:
`telemetry_step_p50_us`, `telemetry_step_p99_us` (loop-thread cost of one step: encoding
and queueing, never a zenoh call), `state_latency_p50_us`, `state_latency_p99_us`,
`states_received`, `states_sent`, `dropped`.
"""

from __future__ import annotations

import argparse
import multiprocessing as mp
import socket
import time
from multiprocessing.connection import Connection

import numpy as np
import zenoh

from vlaconf.policies.base import Observation
from vlaconf.runtime.episode import Command, EpisodeResult, EpisodeSpec, StepRecord
from vlaconf.runtime.fleet import robot_config, station_config, to_zenoh
from vlaconf.runtime.sources import ScheduledConfidence
from vlaconf.runtime.telemetry import RobotTelemetry, TappedConfidence, TelemetrySink
from vlaconf.runtime.telemetry_codec import decode_state, fleet_key
from vlaconf.supervisor.config import load_supervisor_config
from vlaconf.supervisor.handoff import Handoff
from vlaconf.supervisor.trigger import Trigger


class Supervisor:
    def __init__(self) -> None:
        cfg = load_supervisor_config()
        self.handoff, self.trigger = Handoff(cfg.handoff), Trigger(cfg.trigger, tau=0.3)


def station(endpoint: str, pipe: Connection) -> None:
    lat: list[float] = []
    session = zenoh.open(to_zenoh(station_config(connect=[endpoint])))

    def on_state(sample: zenoh.Sample) -> None:
        lat.append(time.time() - decode_state(sample.payload.to_bytes()).wall)

    subs = [session.declare_subscriber(fleet_key("state"), on_state)]
    subs += [session.declare_subscriber(fleet_key(t), lambda s: None) for t in ("confidence", "supervisor")]
    pipe.send("ready")
    pipe.recv()  # the robot is done
    time.sleep(0.5)
    pipe.send(lat)
    for s in subs:
        s.undeclare()
    session.close()


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--steps", type=int, default=1500)
    ap.add_argument("--hz", type=float, default=50.0)
    args = ap.parse_args()
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        endpoint = f"tcp/127.0.0.1:{s.getsockname()[1]}"
    session = zenoh.open(to_zenoh(robot_config("bench", listen=[endpoint])))
    tel = RobotTelemetry(session, "bench")
    ours, theirs = mp.Pipe()
    proc = mp.get_context("spawn").Process(target=station, args=(endpoint, theirs))
    proc.start()
    assert ours.recv() == "ready"
    deadline = time.monotonic() + 10
    while not tel.watched("state") and time.monotonic() < deadline:
        time.sleep(0.01)
    conf = TappedConfidence(ScheduledConfidence([(0, args.steps)], p_low=0.5))
    sink = TelemetrySink(tel, supervisor=Supervisor(), confidence=conf, heartbeat_steps=1)
    q = np.zeros(7)
    spec = EpisodeSpec(index=0, seed=0, task="bench", instruction="bench", start_pose=q, time_limit_s=1e3)
    sink.start_episode(spec)
    period, t_next = 1.0 / args.hz, time.monotonic()
    for step in range(args.steps):
        obs = Observation(q=q + 1e-4 * step, dq=q, gripper_width=0.04, gripper_command=0.0, instruction="bench",
                          step=step, timestamp=step * period)
        conf.reading(obs)
        cmd = Command(q=obs.q, gripper=0.0, source="policy")
        sink.step(StepRecord(step=step, t=step * period, obs=obs, action=np.zeros(8), command=cmd,
                             starved=False, cycle_ms=1.0, success=False))
        t_next += period
        time.sleep(max(0.0, t_next - time.monotonic()))
    us = np.asarray(sink.publish_us)
    sink.end_episode(EpisodeResult(spec=spec, success=None, first_success_step=None, steps=args.steps,
                                   sim_duration_s=0.0, wall_duration_s=0.0, reason="time_limit"))
    tel.flush()
    ours.send("done")
    lat = np.asarray(ours.recv()) * 1e6
    proc.join()
    print(f"telemetry_step_p50_us={np.percentile(us, 50):.1f}")
    print(f"telemetry_step_p99_us={np.percentile(us, 99):.1f}")
    print(f"state_latency_p50_us={np.percentile(lat, 50):.0f}")
    print(f"state_latency_p99_us={np.percentile(lat, 99):.0f}")
    print(f"states_received={lat.size}")
    print(f"states_sent={args.steps}")
    print(f"dropped={tel.dropped}")
    tel.close()
    session.close()


if __name__ == "__main__":
    main()
