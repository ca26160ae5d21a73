"""The ROS 2 bridge against real rclpy subscriber nodes over Fast DDS, localhost only.

Each test module run picks a random ROS_DOMAIN_ID so parallel runs on one machine do
not hear each other; the listeners are ordinary rclpy nodes in their own contexts
(their own DDS participants), one in a child process.
"""

from __future__ import annotations

import os
import random
import subprocess
import sys
import textwrap
import threading
import time
from collections.abc import Callable, Iterator
from typing import Any

import cv2
import numpy as np
import pytest

pytest.importorskip("rclpy", reason="the ros extra is not installed")

from vlaconf.drivers.description import RobotDescription, load_robot
from vlaconf.policies.base import Observation
from vlaconf.runtime.episode import Command, EpisodeResult, EpisodeSpec, StepRecord
from vlaconf.runtime.ros_bridge import RosBridge
from vlaconf.runtime.ros_env import (
    RosBridgeConfig,
)
from vlaconf.runtime.ros_status import StatusFeed

DOMAIN = random.SystemRandom().randint(1, 101)  # 0..101 keep RTPS ports out of the ephemeral range
H, W = 720, 1280


@pytest.fixture(scope="module")
def robot() -> RobotDescription:
    return load_robot("fr3")


@pytest.fixture(autouse=True)
def ros_env(monkeypatch: pytest.MonkeyPatch) -> None:
    """Localhost discovery on this module's domain; nothing inherited from the shell."""
    for var in ("ROS_DOMAIN_ID", "ROS_LOCALHOST_ONLY", "ROS_STATIC_PEERS"):
        monkeypatch.delenv(var, raising=False)
    monkeypatch.setenv("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")
    monkeypatch.setenv("RMW_IMPLEMENTATION", "rmw_fastrtps_cpp")


class Listener:
    """An rclpy node in its own context subscribing to every bridge topic with matching QoS."""

    def __init__(self, namespace: str, camera: str | None = "scene"):
        import rclpy
        from diagnostic_msgs.msg import DiagnosticArray
        from rclpy.executors import SingleThreadedExecutor
        from rclpy.node import Node
        from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy, qos_profile_sensor_data
        from sensor_msgs.msg import Image, JointState

        self.ctx = rclpy.Context()
        rclpy.init(context=self.ctx, domain_id=DOMAIN)
        self.node = Node("listener", context=self.ctx)
        self.msgs: dict[str, list[Any]] = {"js": [], "cmd": [], "img": [], "diag": []}
        reliable = QoSProfile(depth=100, reliability=ReliabilityPolicy.RELIABLE)
        latched = QoSProfile(depth=100, reliability=ReliabilityPolicy.RELIABLE,
                             durability=DurabilityPolicy.TRANSIENT_LOCAL)
        subs = [(JointState, f"{namespace}/joint_states", "js", reliable),
                (JointState, f"{namespace}/joint_commands", "cmd", reliable),
                (DiagnosticArray, "/diagnostics", "diag", latched)]
        if camera is not None:
            subs.append((Image, f"{namespace}/camera/{camera}/image_raw", "img", qos_profile_sensor_data))
        self.subs = [self.node.create_subscription(kind, topic, self.msgs[key].append, qos)
                     for kind, topic, key, qos in subs]
        self.executor = SingleThreadedExecutor(context=self.ctx)
        self.executor.add_node(self.node)
        self.thread = threading.Thread(target=self.executor.spin, daemon=True)
        self.thread.start()

    def matched(self) -> bool:
        """Every subscription has matched a publisher (a reader that has not yet seen the writer
        drops its first samples, even reliable ones)."""
        return all(sub.get_publisher_count() > 0 for sub in self.subs)

    def close(self) -> None:
        import rclpy

        self.executor.shutdown(timeout_sec=2.0)
        self.thread.join(timeout=2.0)
        self.node.destroy_node()
        rclpy.shutdown(context=self.ctx)


def wait_for(pred: Callable[[], bool], timeout: float = 5.0) -> bool:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if pred():
            return True
        time.sleep(0.005)
    return pred()


@pytest.fixture
def bridge_and_listener(robot: RobotDescription) -> Iterator[tuple[RosBridge, Listener, dict[int, str]]]:
    states = {**dict.fromkeys(range(10), "autonomous"), **dict.fromkeys(range(10, 15), "alert"),
              **dict.fromkeys(range(15, 25), "teleop"), **dict.fromkeys(range(25, 30), "safe_stop")}
    feed = StatusFeed(state_at=states.get, confidence_at=lambda s: None if s < 3 else 1.0 - s / 30,
                      tau=0.5, source="schedule")
    cfg = RosBridgeConfig(domain_id=DOMAIN, image_hz=30.0, diagnostics_hz=0.01)
    bridge = RosBridge(cfg, robot, feed)
    listener = Listener(bridge.topics.namespace)
    try:
        assert wait_for(lambda: min(bridge.matched().values()) > 0 and listener.matched()), bridge.matched()
        yield bridge, listener, states
    finally:
        listener.close()
        bridge.close()


def frame(step: int) -> np.ndarray:
    """An L515-sized frame whose pixels encode the step (so a received image names its step)."""
    return np.full((H, W, 3), (step, 255 - step, 7), dtype=np.uint8)


def record(step: int, *, hold: bool = False, image: bool = True) -> StepRecord:
    q = np.linspace(-1.0, 1.0, 7) + 0.01 * step
    obs = Observation(q=q, dq=np.full(7, 0.1 * step), gripper_width=0.04, gripper_command=0.0,
                      instruction="put the cup on the black table", step=step, timestamp=step / 15,
                      images={"scene": frame(step)} if image else {})
    cmd = (Command(q=None, gripper=None, source="hold") if hold
           else Command(q=q + 0.001, gripper=0.5, source="policy"))
    return StepRecord(step=step, t=step / 15, obs=obs, action=np.zeros(8), command=cmd, starved=hold,
                      cycle_ms=1.0, success=False)


class Last:
    """A step sink keeping the newest record (beside the bridge in the loop's sinks)."""

    record: StepRecord | None = None

    def start_episode(self, spec: EpisodeSpec) -> None:
        return None

    def step(self, record: StepRecord) -> None:
        self.record = record

    def end_episode(self, result: EpisodeResult) -> None:
        return None


def spec(index: int = 3) -> EpisodeSpec:
    return EpisodeSpec(index=index, seed=0, task="cup_on_table", instruction="put the cup down",
                       start_pose=np.zeros(7), time_limit_s=10.0)


def test_topics_carry_the_steps(bridge_and_listener: tuple[RosBridge, Listener, dict[int, str]],
                                robot: RobotDescription) -> None:
    bridge, listener, states = bridge_and_listener
    bridge.start_episode(spec(3))
    t0 = time.time_ns()
    for i in range(30):
        bridge.step(record(i, hold=i % 7 == 6))
        time.sleep(0.003)  # well above DDS loopback latency, so reliable readers keep up
    assert bridge.flush()
    t1 = time.time_ns()
    m = listener.msgs
    assert wait_for(lambda: len(m["js"]) == 30 and len(m["cmd"]) == 26 and len(m["diag"]) == 4), {
        k: len(v) for k, v in m.items()}
    for i, js in enumerate(m["js"]):
        assert list(js.name) == list(robot.joints)
        np.testing.assert_allclose(js.position, np.linspace(-1.0, 1.0, 7) + 0.01 * i)
        np.testing.assert_allclose(js.velocity, np.full(7, 0.1 * i))
        stamp = js.header.stamp.sec * 1_000_000_000 + js.header.stamp.nanosec
        assert t0 <= stamp <= t1
    cmd_steps = [i for i in range(30) if i % 7 != 6]
    for i, cmd in zip(cmd_steps, m["cmd"], strict=True):
        np.testing.assert_allclose(cmd.position, np.linspace(-1.0, 1.0, 7) + 0.01 * i + 0.001)
    # Diagnostics: the rate cap (0.01 Hz) leaves exactly the state changes, each at its step.
    levels = {"autonomous": 0, "alert": 1, "teleop": 1, "safe_stop": 2}
    for arr, first in zip(m["diag"], (0, 10, 15, 25), strict=True):
        sup, conf = arr.status
        values = {kv.key: kv.value for kv in sup.values}
        assert sup.name == "vlaconf/fr3/supervisor" and sup.message == states[first]
        assert sup.level == bytes([levels[states[first]]]) and values["step"] == str(first)
        assert values["episode"] == "3" and values["command_source"] == "policy"
        cv = {kv.key: kv.value for kv in conf.values}
        assert conf.name == "vlaconf/fr3/confidence" and cv["source"] == "schedule"
        if first < 3:
            assert conf.level == bytes([3]) and cv["p_success"] == "nan"  # STALE: no estimate
        else:
            p = 1.0 - first / 30
            assert float(cv["p_success"]) == pytest.approx(p, abs=1e-4)
            assert conf.level == bytes([1 if p < 0.5 else 0])
    # Images: capped at 30 Hz of wall clock, downscaled to 480 px wide, pixels of their step.
    assert wait_for(lambda: len(m["img"]) >= 2)
    assert len(m["img"]) <= 30 * (t1 - t0) / 1e9 + 1
    for img in m["img"]:
        assert (img.height, img.width, img.encoding, img.step) == (270, 480, "rgb8", 480 * 3)
        px = np.frombuffer(bytes(img.data), dtype=np.uint8).reshape(270, 480, 3)
        step = int(px[0, 0, 0])
        assert 0 <= step < 30 and img.header.frame_id == "scene_camera_color_optical_frame"
        expected = cv2.resize(frame(step), (480, 270), interpolation=cv2.INTER_AREA)
        np.testing.assert_array_equal(px, expected)
    result = EpisodeResult(spec=spec(3), success=None, first_success_step=None, steps=30,
                           sim_duration_s=2.0, wall_duration_s=0.1, reason="time_limit")
    bridge.end_episode(result)
    notes = result.notes["ros"]
    assert isinstance(notes, dict)
    counts = (notes["joint_states"], notes["diagnostics"], notes["dropped_steps"], notes["errors"])
    assert counts == (30, 4, 0, 0)


def test_full_queue_drops_oldest_and_never_blocks(robot: RobotDescription) -> None:
    """A stalled publisher (DDS blocked) fills the queue: the loop's step() still returns."""
    cfg = RosBridgeConfig(domain_id=DOMAIN, camera=None, queue_steps=4)
    with RosBridge(cfg, robot) as bridge:
        assert not bridge.publishes_images  # no camera topic: no rendering for it
        release, entered = threading.Event(), threading.Event()
        real = bridge._pub_js.publish

        def stalled(msg: Any) -> None:
            entered.set()
            release.wait(5.0)
            real(msg)

        bridge._pub_js.publish = stalled  # type: ignore[method-assign]
        bridge.step(record(0, image=False))
        assert entered.wait(2.0)  # the bridge thread is stuck inside publish
        for i in range(1, 21):
            bridge.step(record(i, image=False))
        release.set()
        assert bridge.flush()
        rep = bridge.report()
        assert rep["joint_states"] == 5 and rep["dropped_steps"] == 20 - 4 and rep["errors"] == 0


def test_missing_camera_image_is_counted_not_raised(robot: RobotDescription) -> None:
    with RosBridge(RosBridgeConfig(domain_id=DOMAIN), robot) as bridge:
        assert bridge.publishes_images  # the loop reads the camera for it
        bridge.step(record(0, image=False))
        assert bridge.flush()
        rep = bridge.report()
        assert (rep["missing_images"], rep["images"], rep["joint_states"]) == (1, 0, 1)


def test_child_process_subscriber_hears_joint_states(robot: RobotDescription) -> None:
    """Another process on this machine (its own participant) over localhost discovery."""
    script = textwrap.dedent(f"""
        import sys, time, rclpy
        from rclpy.node import Node
        from sensor_msgs.msg import JointState
        rclpy.init(domain_id={DOMAIN})
        node = Node("child_listener")
        got = []
        sub = node.create_subscription(JointState, "/vlaconf/fr3/joint_states", got.append, 100)
        print("ready", flush=True)
        deadline = time.monotonic() + 10
        while sub.get_publisher_count() == 0 and time.monotonic() < deadline:
            rclpy.spin_once(node, timeout_sec=0.01)
        print("matched", flush=True)
        while len(got) < 5 and time.monotonic() < deadline:
            rclpy.spin_once(node, timeout_sec=0.05)
        print(len(got), list(got[-1].name) if got else [], flush=True)
    """)
    child = subprocess.Popen([sys.executable, "-c", script], stdout=subprocess.PIPE, text=True,
                             env=dict(os.environ))
    try:
        assert child.stdout is not None and child.stdout.readline().strip() == "ready"
        with RosBridge(RosBridgeConfig(domain_id=DOMAIN, camera=None), robot) as bridge:
            assert child.stdout.readline().strip() == "matched"
            assert wait_for(lambda: bridge.matched()[bridge.topics.joint_states] > 0, 10.0)
            for i in range(5):
                bridge.step(record(i, image=False))
                time.sleep(0.01)
            out, _ = child.communicate(timeout=15)
    finally:
        child.kill()
    count, names = out.split(" ", 1)
    assert int(count) == 5 and names.strip() == str(list(robot.joints))


def test_step_cost_on_the_control_thread(robot: RobotDescription) -> None:
    """Prints the control thread's cost per step with a 1280x720 frame every step (-s shows it)."""
    cfg = RosBridgeConfig(domain_id=DOMAIN, image_hz=30.0)
    with RosBridge(cfg, robot, StatusFeed(state_at=lambda s: "autonomous", confidence_at=lambda s: 0.9,
                                          tau=0.5, source="vlaconf")) as bridge:
        t0 = time.perf_counter()
        for i in range(150):
            bridge.step(record(i % 200))
            time.sleep(1 / 150)
        wall = time.perf_counter() - t0
        assert bridge.flush()
        rep = bridge.report()
    assert rep["joint_states"] == 150 and rep["errors"] == 0 and rep["images"] >= 1
    print(f"\nros bridge step(): p50 {rep['step_cost_p50_us']:.1f} us, p99 {rep['step_cost_p99_us']:.1f} us "
          f"over 150 steps at 150 Hz ({wall:.2f} s), {rep['images']:.0f} images")


@pytest.mark.slow
def test_assisted_episode_publishes_every_handoff_state(robot: RobotDescription) -> None:
    """A lockstep cup episode with a scheduled low-confidence window, the bridge as the loop's sink."""
    import asyncio

    from vlaconf.policies.experts import build_expert
    from vlaconf.runtime.assist import AssistHook
    from vlaconf.runtime.config import LoopConfig
    from vlaconf.runtime.loop import ControlLoop
    from vlaconf.runtime.sim_stack import build_policy, build_sim_stack
    from vlaconf.runtime.sources import ScheduledConfidence, TappedConfidence
    from vlaconf.sim.task_config import load_task
    from vlaconf.supervisor.config import load_supervisor_config
    from vlaconf.supervisor.safety import SafetyFilter, SafetyFilterHook
    from vlaconf.teleop.sim_leader import SimLeader, SimLeaderConfig

    loop_cfg, task, sup = LoopConfig(), load_task("cup_on_table"), load_supervisor_config()
    stack = build_sim_stack(robot, task, loop_cfg, realtime=False)
    leader = SimLeader(build_expert(stack.world, robot.build_pinocchio(), robot.tcp_frame),
                       SimLeaderConfig(reaction_delay_s=0.5))
    tapped = TappedConfidence(ScheduledConfidence.parse("40-45"))
    safety = SafetyFilter(robot, sup.safety, period_s=loop_cfg.period)
    assist = AssistHook(sup, robot.limits, leader, tapped, period_s=loop_cfg.period, safety=safety)
    feed = StatusFeed(state_at=assist.state_at, confidence_at=tapped.reading_at, tau=assist.trigger.tau,
                      source=tapped.name)
    bridge = RosBridge(RosBridgeConfig(domain_id=DOMAIN, camera=None, diagnostics_hz=0.01), robot, feed)
    listener, last = Listener(bridge.topics.namespace, camera=None), Last()
    loop = ControlLoop(arm=stack.arm, gripper=stack.gripper, cameras=stack.cameras,
                       policy=build_policy("scripted", stack, robot), clock=stack.clock, env=stack.env,
                       config=loop_cfg, hooks=[assist, SafetyFilterHook(safety)], sinks=[bridge, last])
    try:
        assert wait_for(lambda: min(bridge.matched().values()) > 0 and listener.matched())
        ep = EpisodeSpec(index=0, seed=0, task=task.name, instruction=task.instruction_for(0),
                         start_pose=robot.home, time_limit_s=task.time_limit_s)
        result = asyncio.run(loop.run_episode(ep))
        assert bridge.flush()
        m = listener.msgs
        # One message per record: every control step plus the final observation the loop records.
        # Lockstep runs at several times real time, faster than a Python reader drains, so keep
        # last 10 may replace a sample a reader has not taken yet; the newest always arrives.
        assert bridge.report()["joint_states"] == result.steps + 1
        assert last.record is not None
        final = last.record.obs.q
        assert wait_for(lambda: len(m["js"]) > 0 and np.allclose(m["js"][-1].position, final, atol=0))
    finally:
        loop.close()
        listener.close()
        bridge.close()
        stack.close()
    notes = result.notes["assist"]
    assert isinstance(notes, dict)
    logged = list(zip(notes["step"], notes["state"], strict=True))
    runs = [(state, step) for i, (step, state) in enumerate(logged) if i == 0 or logged[i - 1][1] != state]
    assert [r[0] for r in runs] == ["autonomous", "alert", "engaging", "teleop", "returning", "autonomous"]
    published = [(arr.status[0].message, int({kv.key: kv.value for kv in arr.status[0].values}["step"]))
                 for arr in m["diag"]]
    assert published == runs  # every state change, at the step the supervisor log has it
    alert = m["diag"][1]
    assert alert.status[0].level == bytes([1]) and alert.status[1].level == bytes([1])  # p 0 < tau
    ros = result.notes["ros"]
    assert isinstance(ros, dict) and ros["dropped_steps"] == 0 and ros["errors"] == 0
