"""Export a recorded episode (docs/dataset.md) to MCAP with ROS 2 encodings, for Foxglove.

One file per episode, `ros2` profile, CDR messages written with `mcap-ros2-support`,
schemas from the installed ROS interface packages (`ros_msgdefs`). Topics and
diagnostics are the live bridge's (`ros_bridge.py`, docs/ros2.md):

- `<ns>/joint_states` sensor_msgs/JointState: measured q1..q7 per step (the dataset
  records no joint velocities, so `velocity` is empty);
- `<ns>/joint_commands` sensor_msgs/JointState: the commanded targets of steps that
  sent one (hold steps have NaN actions and no message);
- `<ns>/camera/<cam>/image_raw/compressed` sensor_msgs/CompressedImage (JPEG), or
  `.../image_raw` sensor_msgs/Image rgb8 with `--images raw`, one per step and camera;
- `/diagnostics` diagnostic_msgs/DiagnosticArray: supervisor and confidence statuses
  per step from the `supervisor_state` and `confidence` columns when the dataset has
  them, tau and the confidence source from the episode's assist notes.

Log, publish and header times are `start + elapsed_s` of each step (the control loop's
measured clock since the episode's first step); `start` defaults to 0, so Foxglove
shows episode time from 1970-01-01T00:00:00Z. The file is written beside its target
and renamed into place when complete.
"""

from __future__ import annotations

import argparse
import math
import os
import sys
from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

import cv2
import numpy as np
from mcap_ros2.writer import Writer

from vlaconf.configs.loader import ConfigError
from vlaconf.drivers.description import load_robot
from vlaconf.runtime.dataset_meta import DatasetFormatError
from vlaconf.runtime.dataset_reader import DatasetReader, EpisodeInfo
from vlaconf.runtime.ros_env import check_namespace
from vlaconf.runtime.ros_msgdefs import MessageDefinitionError, definition
from vlaconf.runtime.ros_status import StepStatus, Topics, default_namespace, step_statuses

JOINT_STATE, IMAGE = "sensor_msgs/msg/JointState", "sensor_msgs/msg/Image"
COMPRESSED, DIAGNOSTICS = "sensor_msgs/msg/CompressedImage", "diagnostic_msgs/msg/DiagnosticArray"
VIDEO_PREFIX = "observation.images."


class ExportError(ValueError):
    """The export cannot be done; the message names the dataset, episode or file."""


@dataclass(frozen=True, kw_only=True)
class ExportOptions:
    """images: "jpeg" (CompressedImage), "raw" (Image rgb8) or "none"; jpeg_quality in 1..100;
    start_ns: log time of elapsed 0 [ns since the Unix epoch]; namespace: None = /vlaconf/<robot>;
    robot: joint names from this robot description, None = the dataset's robot_type."""

    images: Literal["jpeg", "raw", "none"] = "jpeg"
    jpeg_quality: int = 90  # OpenCV's default 95 doubles the file for no visible gain
    start_ns: int = 0
    namespace: str | None = None
    robot: str | None = None


def _header(ns: int, frame_id: str = "") -> dict[str, Any]:
    return {"stamp": {"sec": ns // 1_000_000_000, "nanosec": ns % 1_000_000_000}, "frame_id": frame_id}


def _log_times(steps: dict[str, np.ndarray], start_ns: int, where: str) -> np.ndarray:
    elapsed = np.asarray(steps["elapsed_s"], dtype=np.float64)
    if not np.all(np.isfinite(elapsed)) or np.any(np.diff(elapsed) < 0) or (elapsed.size and elapsed[0] < 0):
        raise ExportError(f"{where}: column 'elapsed_s' is not a non-negative, non-decreasing time")
    return start_ns + np.round(elapsed * 1e9).astype(np.int64)


def _episode(reader: DatasetReader, index: int) -> EpisodeInfo:
    n = len(reader)
    if n == 0:
        raise ExportError(f"{reader.root}: the dataset has no episodes")
    if not 0 <= index < n:
        raise ExportError(f"{reader.root}: no episode {index} (the dataset has episodes 0..{n - 1})")
    return reader.episode(index)


def _assist_notes(info: EpisodeInfo) -> tuple[float | None, str | None]:
    assist = info.extra.get("assist") if isinstance(info.extra, dict) else None
    if not isinstance(assist, dict):
        return None, None
    tau, source = assist.get("tau"), assist.get("confidence_source")
    return (float(tau) if isinstance(tau, int | float) else None,
            str(source) if isinstance(source, str) else None)


def _statuses(steps: dict[str, np.ndarray], info: EpisodeInfo, robot: str) -> Iterator[StepStatus]:
    tau, source = _assist_notes(info)
    state, conf = steps.get("supervisor_state"), steps.get("confidence")
    for i in range(info.length):
        grip = float(steps["action"][i, 7])
        p = None if conf is None or not math.isfinite(float(conf[i])) else float(conf[i])
        yield StepStatus(robot=robot, episode=info.index, step=i, t=float(steps["elapsed_s"][i]),
                         command_source=str(steps["command_source"][i]), starved=bool(steps["starved"][i]),
                         gripper_width=float(steps["observation.state"][i, 7]),
                         gripper_command=grip if math.isfinite(grip) else None,
                         state=None if state is None else str(state[i]), p_success=p, tau=tau,
                         confidence_source=source if conf is not None else None)


def _diagnostic_array(status: StepStatus, ns: int) -> dict[str, Any]:
    return {"header": _header(ns), "status": [
        {"level": s.level, "name": s.name, "message": s.message, "hardware_id": s.hardware_id,
         "values": [{"key": k, "value": v} for k, v in s.values]} for s in step_statuses(status)]}


def _image(rgb: np.ndarray, ns: int, frame_id: str, options: ExportOptions) -> dict[str, Any]:
    if options.images == "raw":
        h, w = rgb.shape[:2]
        return {"header": _header(ns, frame_id), "height": h, "width": w, "encoding": "rgb8",
                "is_bigendian": 0, "step": w * 3, "data": np.ascontiguousarray(rgb).tobytes()}
    ok, jpeg = cv2.imencode(".jpg", cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR),
                            [cv2.IMWRITE_JPEG_QUALITY, options.jpeg_quality])
    if not ok:
        raise ExportError(f"frame of shape {rgb.shape} could not be JPEG-encoded")
    return {"header": _header(ns, frame_id), "format": "jpeg", "data": jpeg.tobytes()}


def export_episode(dataset: str | Path, index: int, out: str | Path,
                   options: ExportOptions | None = None) -> dict[str, int]:
    """Write episode `index` of `dataset` to the MCAP file `out`; returns messages per topic.

    Raises `ExportError` (bad index, empty dataset, bad times), `DatasetFormatError` (missing
    or malformed dataset, naming the file and field), `ConfigError` (unknown robot) or
    `MessageDefinitionError` (ROS interface packages not installed).
    """
    opts = options or ExportOptions()
    if not 1 <= opts.jpeg_quality <= 100:
        raise ExportError(f"jpeg_quality must be in 1..100, got {opts.jpeg_quality}")
    if opts.namespace is not None:
        try:
            check_namespace(opts.namespace)
        except ValueError as exc:
            raise ExportError(f"namespace: {exc}") from None
    reader = DatasetReader(dataset)
    info = _episode(reader, index)
    robot = load_robot(opts.robot or reader.layout.robot_type)
    steps = reader.read_steps(index)
    times = _log_times(steps, opts.start_ns, f"{reader.root}: episode {index}")
    cameras = [v.name for v in reader.video_keys if opts.images != "none"]
    kinds = (JOINT_STATE, DIAGNOSTICS, IMAGE if opts.images == "raw" else COMPRESSED)
    schemas = {t: definition(t) for t in kinds}
    target = Path(out)
    partial = target.with_name(f".{target.name}.partial")
    counts: dict[str, int] = {}
    try:
        with partial.open("wb") as f:
            writer = Writer(f)
            registered = {t: writer.register_msgdef(t, text) for t, text in schemas.items()}

            def put(topic: str, kind: str, msg: dict[str, Any], ns: int) -> None:
                writer.write_message(topic, registered[kind], msg, log_time=int(ns), publish_time=int(ns),
                                     sequence=counts.get(topic, 0))
                counts[topic] = counts.get(topic, 0) + 1

            _write_steps(put, steps, info, robot.name, list(robot.joints), times, opts)
            for key in cameras:
                _write_camera(put, reader, index, key, times, opts, robot.name)
            writer.add_metadata("vlaconf.episode", _metadata(reader, info))
            writer.finish()
        os.replace(partial, target)
    finally:
        partial.unlink(missing_ok=True)
    return counts


def _write_steps(put: Any, steps: dict[str, np.ndarray], info: EpisodeInfo, robot: str,
                 joints: list[str], times: np.ndarray, opts: ExportOptions) -> None:
    topics = Topics(namespace=opts.namespace or default_namespace(robot), camera=None)
    for status, ns in zip(_statuses(steps, info, robot), times, strict=True):
        i = status.step
        put(topics.joint_states, JOINT_STATE, {"header": _header(ns), "name": joints,
                                               "position": steps["observation.state"][i, :7].tolist(),
                                               "velocity": [], "effort": []}, ns)
        target = steps["action"][i, :7]
        if np.all(np.isfinite(target)):
            put(topics.joint_commands, JOINT_STATE, {"header": _header(ns), "name": joints,
                                                     "position": target.tolist(), "velocity": [],
                                                     "effort": []}, ns)
        put(topics.diagnostics, DIAGNOSTICS, _diagnostic_array(status, ns), ns)


def _write_camera(put: Any, reader: DatasetReader, index: int, key: str, times: np.ndarray,
                  opts: ExportOptions, robot: str) -> None:
    camera = key.removeprefix(VIDEO_PREFIX).replace(".", "_")
    topics = Topics(namespace=opts.namespace or default_namespace(robot), camera=camera)
    topic = topics.image(compressed=opts.images == "jpeg")
    kind = COMPRESSED if opts.images == "jpeg" else IMAGE
    frame_id = f"{camera}_camera_color_optical_frame"
    for rgb, ns in zip(reader.read_frames(index, key), times, strict=True):
        put(topic, kind, _image(rgb, int(ns), frame_id, opts), int(ns))


def _metadata(reader: DatasetReader, info: EpisodeInfo) -> dict[str, str]:
    return {"dataset": str(reader.root.resolve()), "episode_index": str(info.index), "task": info.task,
            "instruction": info.instruction, "seed": str(info.seed), "success": str(info.success),
            "first_success_step": str(info.first_success_step), "length": str(info.length),
            "interrupted": str(info.interrupted), "fps": str(reader.fps),
            "robot_type": reader.layout.robot_type}


def main(argv: Sequence[str] | None = None) -> int:
    """`export-mcap DATASET --episode N [--out FILE] [--images jpeg|raw|none] ...`; 0 ok, 2 error."""
    p = argparse.ArgumentParser(prog="export-mcap", description="Export a recorded episode to MCAP "
                                "(ROS 2 messages) for Foxglove.")
    p.add_argument("dataset", type=Path, help="recording directory (vlaconf-deploy --record DIR)")
    p.add_argument("--episode", type=int, required=True, help="episode index, from 0")
    p.add_argument("--out", type=Path, help="output file (default: episode_NNNNNN.mcap here)")
    p.add_argument("--images", choices=("jpeg", "raw", "none"), default="jpeg")
    p.add_argument("--jpeg-quality", type=int, default=90)
    p.add_argument("--start-time", type=float, default=0.0,
                   help="Unix time [s] of the episode's first step (default 0)")
    p.add_argument("--namespace", help="topic prefix (default /vlaconf/<robot>)")
    p.add_argument("--robot", help="robot description for joint names (default: the dataset's)")
    p.add_argument("--force", action="store_true", help="overwrite an existing output file")
    a = p.parse_args(argv)
    out = a.out or Path(f"episode_{a.episode:06d}.mcap")
    if out.exists() and not a.force:
        print(f"export-mcap: error: {out} exists (use --force to overwrite)", file=sys.stderr)
        return 2
    opts = ExportOptions(images=a.images, jpeg_quality=a.jpeg_quality, start_ns=round(a.start_time * 1e9),
                         namespace=a.namespace, robot=a.robot)
    try:
        counts = export_episode(a.dataset, a.episode, out, opts)
    except (ExportError, DatasetFormatError, ConfigError, MessageDefinitionError, OSError) as exc:
        print(f"export-mcap: error: {exc}", file=sys.stderr)
        return 2
    print(f"{out}: " + ", ".join(f"{t} {n}" for t, n in sorted(counts.items())))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
