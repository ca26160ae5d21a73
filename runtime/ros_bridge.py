"""`RosBridge`: a `StepSink` publishing every control step to ROS 2 Jazzy through rclpy.

Topics (absolute, under the namespace `/vlaconf/<robot>` by default; docs/ros2.md):

| topic | type | rate | QoS |
|---|---|---|---|
| `<ns>/joint_states` | sensor_msgs/JointState | every step | reliable, volatile, last 10 |
| `<ns>/joint_commands` | sensor_msgs/JointState | steps with a target | reliable, volatile, last 10 |
| `<ns>/camera/<camera>/image_raw` | sensor_msgs/Image rgb8 | `image_hz` cap | sensor data (best effort) |
| `/diagnostics` | diagnostic_msgs/DiagnosticArray | `diagnostics_hz` cap + changes | reliable, latched |

("latched": transient local durability, keep last 10.)

QoS: joint states are small and their usual readers (robot_state_publisher, RViz,
Foxglove) subscribe reliable, which a best-effort writer would not match; with keep
last the writer never blocks. Images are large and only the newest matters: best
effort drops a late frame instead of resending it. Diagnostics carry the supervisor
state, which must not be lost, and transient local gives an operator who joins late
the last statuses at once.

Timing: the control thread only reads the status feed, stamps the step with the
wall clock and appends it to a bounded queue, then triggers a guard condition.
Messages are built, images downscaled and everything published on the bridge's
own executor thread. When the queue is full the oldest step is dropped and
counted; the bridge never raises into the loop (errors are logged and counted).
`report()` gives the counts and the control thread's cost per step.
"""

from __future__ import annotations

import array
import logging
import threading
import time
from collections import deque
from dataclasses import dataclass
from typing import Any

import cv2
import numpy as np

from vlaconf.drivers.description import RobotDescription
from vlaconf.runtime.episode import EpisodeResult, EpisodeSpec, StepRecord
from vlaconf.runtime.ros_env import RosBridgeConfig, load_rclpy, namespace_for, resolve_environment
from vlaconf.runtime.ros_status import Status, StatusFeed, StepStatus, Topics, step_statuses

log = logging.getLogger(__name__)


@dataclass(frozen=True, kw_only=True)
class _Sample:
    """One step handed from the control thread to the bridge's thread."""

    stamp_ns: int  # wall clock when the loop emitted the step [ns since the Unix epoch]
    record: StepRecord
    status: StepStatus
    image: np.ndarray | None  # a reference to the frame; the bridge never writes to it
    diagnostics: bool


def _stamp(ns: int) -> Any:
    from builtin_interfaces.msg import Time

    return Time(sec=ns // 1_000_000_000, nanosec=ns % 1_000_000_000)


def _fit_width(rgb: np.ndarray, max_width: int | None) -> np.ndarray:
    """Downscale (area filter) to at most `max_width` px wide, keeping the aspect ratio."""
    h, w = rgb.shape[:2]
    if max_width is None or w <= max_width:
        return np.ascontiguousarray(rgb)
    size = (max_width, max(1, round(h * max_width / w)))
    out: np.ndarray = cv2.resize(rgb, size, interpolation=cv2.INTER_AREA)
    return out


class RosBridge:
    """Publishes joint states, joint commands, a camera and supervisor/confidence diagnostics."""

    def __init__(self, config: RosBridgeConfig, robot: RobotDescription, feed: StatusFeed | None = None):
        """Starts an rclpy context (own domain id, no signal handlers), node and executor thread.

        Raises `RosUnavailableError` when rclpy cannot run here or the environment conflicts
        with the config (see `ros_env.resolve_environment`).
        """
        self.config, self.robot = config, robot
        self.feed = feed or StatusFeed()
        self.domain_id, self.discovery = resolve_environment(config)
        load_rclpy()
        import rclpy
        from rclpy.context import Context
        from rclpy.executors import SingleThreadedExecutor
        from rclpy.node import Node
        from rclpy.signals import SignalHandlerOptions

        self.topics = Topics(namespace=namespace_for(config, robot.name), camera=config.camera)
        self._context = Context()
        args = [] if config.ros_log_files else ["--ros-args", "--disable-external-lib-logs"]
        rclpy.init(args=args, context=self._context, domain_id=self.domain_id,
                   signal_handler_options=SignalHandlerOptions.NO)  # Ctrl-C belongs to the loop
        try:
            self.node = Node(config.node_name, context=self._context)
            self._make_publishers()
            self._wake = self.node.create_guard_condition(self._drain)
            self._executor = SingleThreadedExecutor(context=self._context)
            self._executor.add_node(self.node)
        except Exception:
            rclpy.shutdown(context=self._context)
            raise
        self._queue: deque[_Sample] = deque()
        self._pending = 0  # queued or being published, under _lock
        self._lock = threading.Lock()
        self._episode, self._last_state = 0, ""
        self._next_image = self._next_diag = 0.0  # [s, time.monotonic]
        self.counts = {"joint_states": 0, "joint_commands": 0, "images": 0, "diagnostics": 0,
                       "dropped_steps": 0, "errors": 0, "missing_images": 0}
        self._cost_ns: deque[int] = deque(maxlen=10_000)  # the control thread's cost of step()
        self._closed = False
        self._thread = threading.Thread(target=self._spin, name="ros-bridge", daemon=True)
        self._thread.start()
        log.info("ROS bridge %s on domain %d, discovery %s", self.topics.namespace, self.domain_id,
                 self.discovery)

    def _make_publishers(self) -> None:
        from diagnostic_msgs.msg import DiagnosticArray
        from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy, qos_profile_sensor_data
        from sensor_msgs.msg import Image, JointState

        reliable = QoSProfile(depth=10, reliability=ReliabilityPolicy.RELIABLE,
                              durability=DurabilityPolicy.VOLATILE)
        latched = QoSProfile(depth=10, reliability=ReliabilityPolicy.RELIABLE,
                             durability=DurabilityPolicy.TRANSIENT_LOCAL)
        n, t = self.node, self.topics
        self._pub_js = n.create_publisher(JointState, t.joint_states, reliable)
        self._pub_cmd = n.create_publisher(JointState, t.joint_commands, reliable)
        self._pub_diag = n.create_publisher(DiagnosticArray, t.diagnostics, latched)
        self._pub_img = (None if t.camera is None
                         else n.create_publisher(Image, t.image(), qos_profile_sensor_data))

    # --- StepSink (control thread) -----------------------------------------------------

    @property
    def publishes_images(self) -> bool:
        """Whether the loop must read the camera every cycle for this bridge (a camera topic)."""
        return self.config.camera is not None

    def start_episode(self, spec: EpisodeSpec) -> None:
        self._episode, self._last_state = spec.index, ""

    def step(self, record: StepRecord) -> None:
        """Hand one cycle to the bridge's thread; never blocks on ROS (cost: docs/ros2.md)."""
        t0 = time.perf_counter_ns()
        try:
            self._enqueue(record)
        except Exception:  # telemetry must never stop the robot's loop
            self.counts["errors"] += 1
            log.exception("ROS bridge: step %d not queued", record.step)
        self._cost_ns.append(time.perf_counter_ns() - t0)

    def end_episode(self, result: EpisodeResult) -> None:
        """Adds `notes["ros"]` (counts, step cost) to the result; put the bridge before the recorder."""
        result.notes["ros"] = self.report()

    # --- control thread internals --------------------------------------------------------

    def _enqueue(self, record: StepRecord) -> None:
        f, obs, now = self.feed, record.obs, time.monotonic()
        state = f.state_at(record.step) if f.state_at is not None else None
        status = StepStatus(
            robot=self.robot.name, episode=self._episode, step=record.step, t=record.t,
            command_source=record.command.source, starved=record.starved,
            gripper_width=obs.gripper_width, gripper_command=record.command.gripper, state=state,
            p_success=f.confidence_at(record.step) if f.confidence_at is not None else None,
            tau=f.tau, confidence_source=f.source)
        image = None
        cam = self.config.camera
        if cam is not None and now >= self._next_image:
            image = obs.images.get(cam)
            if image is None:
                self.counts["missing_images"] += 1  # the loop reads cameras only when asked to
            else:
                self._next_image = now + 1.0 / self.config.image_hz
        changed = (state or "autonomous") != self._last_state
        diagnostics = changed or now >= self._next_diag
        if diagnostics:
            self._next_diag, self._last_state = now + 1.0 / self.config.diagnostics_hz, state or "autonomous"
        sample = _Sample(stamp_ns=time.time_ns(), record=record, status=status, image=image,
                         diagnostics=diagnostics)
        with self._lock:
            if len(self._queue) >= self.config.queue_steps:
                self._queue.popleft()
                self.counts["dropped_steps"] += 1
                self._pending -= 1
            self._queue.append(sample)
            self._pending += 1
        self._wake.trigger()

    # --- bridge thread -------------------------------------------------------------------

    def _spin(self) -> None:
        try:
            self._executor.spin()
        except Exception:  # a context shut down under the executor ends the thread, nothing else
            if not self._closed:
                log.exception("ROS bridge executor stopped")

    def _drain(self) -> None:
        while True:
            with self._lock:
                if not self._queue:
                    return
                sample = self._queue.popleft()
            try:
                self._publish(sample)
            except Exception:
                self.counts["errors"] += 1
                log.exception("ROS bridge: step %d not published", sample.record.step)
            finally:
                with self._lock:
                    self._pending -= 1

    def _publish(self, s: _Sample) -> None:
        from sensor_msgs.msg import JointState

        stamp, rec = _stamp(s.stamp_ns), s.record
        names = list(self.robot.joints)
        js = JointState(name=names, position=rec.obs.q.tolist(), velocity=rec.obs.dq.tolist())
        js.header.stamp = stamp
        self._pub_js.publish(js)
        self.counts["joint_states"] += 1
        if rec.command.q is not None:
            cmd = JointState(name=names, position=np.asarray(rec.command.q, dtype=float).tolist())
            cmd.header.stamp = stamp
            self._pub_cmd.publish(cmd)
            self.counts["joint_commands"] += 1
        if s.image is not None and self._pub_img is not None:
            self._pub_img.publish(self._image(s.image, stamp))
            self.counts["images"] += 1
        if s.diagnostics:
            self._pub_diag.publish(self._diagnostics(step_statuses(s.status), stamp))
            self.counts["diagnostics"] += 1

    def _image(self, rgb: np.ndarray, stamp: Any) -> Any:
        from sensor_msgs.msg import Image

        if rgb.dtype != np.uint8 or rgb.ndim != 3 or rgb.shape[2] != 3:
            raise ValueError(f"camera {self.config.camera!r}: expected (H, W, 3) uint8 RGB, got "
                             f"{rgb.shape} {rgb.dtype}")
        img = _fit_width(rgb, self.config.image_max_width)
        h, w = img.shape[:2]
        # An array.array is taken as is; any other sequence is checked element by element in
        # Python when ROS_PYTHON_CHECK_FIELDS=1 (seconds for a frame).
        data = array.array("B")
        data.frombytes(np.ascontiguousarray(img).data)
        msg = Image(height=h, width=w, encoding="rgb8", is_bigendian=0, step=w * 3, data=data)
        msg.header.stamp = stamp
        msg.header.frame_id = f"{self.config.camera}_camera_color_optical_frame"
        return msg

    def _diagnostics(self, statuses: tuple[Status, ...], stamp: Any) -> Any:
        from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue

        arr = DiagnosticArray(status=[
            DiagnosticStatus(level=bytes([s.level]), name=s.name, message=s.message,
                             hardware_id=s.hardware_id,
                             values=[KeyValue(key=k, value=v) for k, v in s.values])
            for s in statuses])
        arr.header.stamp = stamp
        return arr

    # --- lifetime ------------------------------------------------------------------------

    def matched(self) -> dict[str, int]:
        """Matched subscriptions per topic (for tests and start-up checks)."""
        pubs = {self.topics.joint_states: self._pub_js, self.topics.joint_commands: self._pub_cmd,
                self.topics.diagnostics: self._pub_diag}
        if self._pub_img is not None:
            pubs[self.topics.image()] = self._pub_img
        return {t: p.get_subscription_count() for t, p in pubs.items()}

    def report(self) -> dict[str, float]:
        """Counts so far and the control thread's cost of `step()` [µs]."""
        cost = np.asarray(self._cost_ns, dtype=np.float64) / 1e3
        out: dict[str, float] = {k: float(v) for k, v in self.counts.items()}
        out["step_cost_p50_us"] = float(np.percentile(cost, 50)) if cost.size else float("nan")
        out["step_cost_p99_us"] = float(np.percentile(cost, 99)) if cost.size else float("nan")
        return out

    def flush(self, timeout_s: float = 2.0) -> bool:
        """Wait until every queued step is published (False on timeout)."""
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            with self._lock:
                if self._pending == 0:
                    return True
            time.sleep(0.002)
        return False

    def close(self) -> None:
        """Publish what is queued, stop the executor thread, destroy the node and the context."""
        if self._closed:
            return
        import rclpy

        self.flush(timeout_s=1.0)
        self._closed = True
        self._executor.shutdown(timeout_sec=2.0)
        self._thread.join(timeout=2.0)
        self.node.destroy_node()
        rclpy.shutdown(context=self._context)

    def __enter__(self) -> RosBridge:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
