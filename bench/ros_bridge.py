"""What the ROS 2 bridge costs the real-time control loop: the same run without and with it.

    python bench/ros_bridge.py [--seconds 30]

The real-time cup task at 15 Hz with the scripted policy, the scene camera read every
cycle and the safety filter on, as `bench/loop.py`; then again with `RosBridge` as
the loop's sink (images at 5 Hz downscaled to 480 px) and a subscriber to every
topic in a child process, so Fast DDS really delivers. Localhost discovery on a
random domain. Prints `loop_overhead_p50_ms=` / `_p99_ms=` for both runs, the bridge's
control-thread cost per step `bridge_step_p50_us=` / `_p99_us=`, and what the child
received.
"""

from __future__ import annotations

import argparse
import asyncio
import os
import random
import subprocess
import sys
import textwrap
import time

import numpy as np

from vlaconf.drivers.description import RobotDescription, load_robot
from vlaconf.runtime.config import LoopConfig
from vlaconf.runtime.episode import EpisodeSpec, StepSink
from vlaconf.runtime.loop import ControlLoop
from vlaconf.runtime.ros_bridge import RosBridge
from vlaconf.runtime.ros_env import RosBridgeConfig
from vlaconf.runtime.sim_stack import build_hooks, build_policy, build_sim_stack
from vlaconf.runtime.timing import CycleStats
from vlaconf.sim.task_config import load_task

CHILD = """
import select, sys, rclpy
from rclpy.node import Node
from rclpy.qos import qos_profile_sensor_data, QoSProfile, DurabilityPolicy
from sensor_msgs.msg import JointState, Image
from diagnostic_msgs.msg import DiagnosticArray
rclpy.init(domain_id={domain})
node, counts = Node("bench_listener"), dict(js=0, img=0, diag=0)
def count(key):
    def cb(msg):
        counts[key] += 1
    return cb
node.create_subscription(JointState, "/vlaconf/fr3/joint_states", count("js"), 10)
node.create_subscription(Image, "/vlaconf/fr3/camera/scene/image_raw", count("img"), qos_profile_sensor_data)
node.create_subscription(DiagnosticArray, "/diagnostics", count("diag"),
                         QoSProfile(depth=10, durability=DurabilityPolicy.TRANSIENT_LOCAL))
print("ready", flush=True)
while not select.select([sys.stdin], [], [], 0)[0]:  # until the parent writes a line
    rclpy.spin_once(node, timeout_sec=0.05)
print(counts["js"], counts["img"], counts["diag"], flush=True)
"""


def run(robot: RobotDescription, seconds: float, sink: StepSink | None) -> CycleStats:
    task, cfg = load_task("cup_on_table"), LoopConfig()
    stack = build_sim_stack(robot, task, cfg, realtime=True)
    loop = ControlLoop(arm=stack.arm, gripper=stack.gripper, cameras=stack.cameras,
                       policy=build_policy("scripted", stack, robot), clock=stack.clock, env=stack.env,
                       config=cfg, hooks=build_hooks(robot, cfg), sinks=[sink] if sink else [],
                       record_images=True)
    total, episodes, t_end = CycleStats(), 0, time.perf_counter() + seconds
    try:
        while time.perf_counter() < t_end:
            left = t_end - time.perf_counter()
            spec = EpisodeSpec(index=episodes, seed=episodes, task=task.name, instruction=task.instruction,
                               start_pose=robot.home, time_limit_s=max(1.0, min(task.time_limit_s, left)))
            total.add(asyncio.run(loop.run_episode(spec)).stats)
            episodes += 1
    finally:
        loop.close()
        stack.close()
    return total


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    p.add_argument("--seconds", type=float, default=30.0)
    args = p.parse_args()
    robot = load_robot("fr3")
    domain = random.SystemRandom().randint(1, 101)
    os.environ.update(ROS_AUTOMATIC_DISCOVERY_RANGE="LOCALHOST", RMW_IMPLEMENTATION="rmw_fastrtps_cpp")
    base = run(robot, args.seconds, None)
    child = subprocess.Popen([sys.executable, "-c", textwrap.dedent(CHILD.format(domain=domain))],
                             stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True)
    assert child.stdout is not None and child.stdin is not None
    assert child.stdout.readline().strip() == "ready"
    bridge = RosBridge(RosBridgeConfig(domain_id=domain), robot)
    try:
        deadline = time.monotonic() + 10
        while min(bridge.matched().values()) == 0 and time.monotonic() < deadline:
            time.sleep(0.05)
        with_bridge = run(robot, args.seconds, bridge)
        bridge.flush()
        report = bridge.report()
    finally:
        bridge.close()
        child.stdin.write("stop\n")
        child.stdin.flush()
        received = child.communicate(timeout=10)[0].split()
    for name, stats in (("without_bridge", base), ("with_bridge", with_bridge)):
        print(f"loop_overhead_p50_ms_{name}={np.percentile(stats.overhead_ms, 50):.3f}")
        print(f"loop_overhead_p99_ms_{name}={np.percentile(stats.overhead_ms, 99):.3f}")
    print(f"bridge_step_p50_us={report['step_cost_p50_us']:.1f}")
    print(f"bridge_step_p99_us={report['step_cost_p99_us']:.1f}")
    print(f"published_joint_states={report['joint_states']:.0f} images={report['images']:.0f} "
          f"diagnostics={report['diagnostics']:.0f} dropped={report['dropped_steps']:.0f} "
          f"errors={report['errors']:.0f}")
    print(f"received_joint_states={received[0]} images={received[1]} diagnostics={received[2]}")


if __name__ == "__main__":
    main()
