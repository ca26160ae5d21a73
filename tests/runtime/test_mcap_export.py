"""MCAP export of recorded episodes, read back with mcap's reader and mcap-ros2-support's decoder."""

from __future__ import annotations

from collections import defaultdict
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import pytest

pytest.importorskip("mcap_ros2", reason="the ros extra (mcap-ros2-support) is not installed")

from mcap.reader import make_reader
from mcap_ros2.decoder import DecoderFactory

from vlaconf.runtime.dataset_schema import CONFIDENCE, SUPERVISOR_STATE, VideoKey, base_schema
from vlaconf.runtime.dataset_writer import DatasetWriter
from vlaconf.runtime.mcap_export import ExportError, ExportOptions, export_episode, main
from vlaconf.runtime.ros_msgdefs import MessageDefinitionError, definition, field_types

try:
    definition("sensor_msgs/msg/JointState")
except MessageDefinitionError:
    pytest.skip("the ROS interface wheels (ros-jazzy-sensor-msgs ...) are not installed",
                allow_module_level=True)

N, H, W = 20, 48, 64
STATES = ["autonomous"] * 8 + ["alert"] * 3 + ["teleop"] * 6 + ["safe_stop"] * 3
SOURCES = ["policy"] * 8 + ["policy"] * 3 + ["teleop"] * 6 + ["hold"] * 3
NS = "/vlaconf/fr3"


def colour(i: int) -> tuple[int, int, int]:
    return (10 * i, 200 - 5 * i, 60)


def row(i: int) -> dict[str, Any]:
    q = np.linspace(-1.0, 1.0, 7) + 0.01 * i
    hold = SOURCES[i] == "hold"
    action = np.full(8, np.nan) if hold else np.concatenate([q + 0.002, [0.25]])
    return {"observation.state": np.concatenate([q, [0.03]]), "action": action,
            "elapsed_s": i / 15 + 0.001 * (i % 3), "command_source": SOURCES[i],
            "cycle_time_ms": 1.5, "starved": hold, "intervention": SOURCES[i] == "teleop",
            "confidence": float("nan") if i < 2 else 0.9 - 0.04 * i, "supervisor_state": STATES[i]}


@pytest.fixture(scope="module")
def dataset(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """Two episodes recorded with the project's writer: video, confidence and supervisor columns."""
    root = tmp_path_factory.mktemp("rec")
    schema = base_schema().with_columns(CONFIDENCE, SUPERVISOR_STATE)
    key = VideoKey(name="observation.images.scene", height=H, width=W)
    with DatasetWriter(root, schema=schema, fps=15, robot_type="fr3", video_keys=(key,)) as w:
        for ep in range(2):
            w.start_episode(task="cup_on_table", instruction="put the cup on the black table", seed=ep)
            for i in range(N - 5 * ep):
                w.add_step(row(i), {key.name: np.full((H, W, 3), colour(i), dtype=np.uint8)})
            w.end_episode(success=ep == 0, first_success_step=15 if ep == 0 else None,
                          extra={"assist": {"tau": 0.5, "confidence_source": "schedule"}})
    return root


def read(path: Path) -> dict[str, list[tuple[int, int, Any]]]:
    """topic -> [(log time, publish time, decoded message)] in log-time order."""
    out: dict[str, list[tuple[int, int, Any]]] = defaultdict(list)
    with path.open("rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        assert reader.get_header().profile == "ros2"
        for _, channel, message, msg in reader.iter_decoded_messages(log_time_order=True):
            assert channel.message_encoding == "cdr"
            out[channel.topic].append((message.log_time, message.publish_time, msg))
    return dict(out)


def test_export_topics_counts_fields_and_times(dataset: Path, tmp_path: Path) -> None:
    out = tmp_path / "ep0.mcap"
    start = 1_700_000_000_000_000_000
    counts = export_episode(dataset, 0, out, ExportOptions(start_ns=start))
    got = read(out)
    img_topic = f"{NS}/camera/scene/image_raw/compressed"
    assert counts == {f"{NS}/joint_states": N, f"{NS}/joint_commands": N - 3, "/diagnostics": N,
                      img_topic: N}
    assert {t: len(v) for t, v in got.items()} == counts
    times = [start + round((i / 15 + 0.001 * (i % 3)) * 1e9) for i in range(N)]
    joints = [f"fr3_joint{k}" for k in range(1, 8)]
    for i, (log, pub, js) in enumerate(got[f"{NS}/joint_states"]):
        assert abs(log - times[i]) < 100 and pub == log  # elapsed_s is float32: about 10 ns here
        assert js.header.stamp.sec * 1_000_000_000 + js.header.stamp.nanosec == log
        assert list(js.name) == joints and list(js.velocity) == []
        np.testing.assert_allclose(js.position, np.linspace(-1.0, 1.0, 7) + 0.01 * i, atol=1e-6)
    for (log, _, cmd), i in zip(got[f"{NS}/joint_commands"], range(N - 3), strict=True):
        assert abs(log - times[i]) < 100
        np.testing.assert_allclose(cmd.position, np.linspace(-1.0, 1.0, 7) + 0.01 * i + 0.002, atol=1e-6)
    for i, (_, _, arr) in enumerate(got["/diagnostics"]):
        sup, conf = arr.status
        values = {kv.key: kv.value for kv in sup.values}
        assert (sup.message, values["step"], values["command_source"]) == (STATES[i], str(i), SOURCES[i])
        assert sup.level == {"autonomous": 0, "alert": 1, "teleop": 1, "safe_stop": 2}[STATES[i]]
        cv = {kv.key: kv.value for kv in conf.values}
        assert (cv["tau"], cv["source"]) == ("0.5000", "schedule")
        if i < 2:
            assert conf.level == 3 and cv["p_success"] == "nan"
        else:
            p = 0.9 - 0.04 * i
            assert float(cv["p_success"]) == pytest.approx(p, abs=1e-4)
            assert conf.level == (1 if p < 0.5 else 0)
    for i, (_, _, img) in enumerate(got[img_topic]):
        assert img.format == "jpeg" and img.header.frame_id == "scene_camera_color_optical_frame"
        bgr = cv2.imdecode(np.frombuffer(bytes(img.data), np.uint8), cv2.IMREAD_COLOR)
        rgb = bgr[..., ::-1].reshape(-1, 3).mean(axis=0)
        np.testing.assert_allclose(rgb, colour(i), atol=6)  # h264 then JPEG: a few levels off


def test_raw_images_and_metadata(dataset: Path, tmp_path: Path) -> None:
    out = tmp_path / "ep1.mcap"
    counts = export_episode(dataset, 1, out, ExportOptions(images="raw", namespace="/lab/arm_a"))
    assert counts["/lab/arm_a/camera/scene/image_raw"] == N - 5
    got = read(out)
    img = got["/lab/arm_a/camera/scene/image_raw"][3][2]
    assert (img.height, img.width, img.encoding, img.step) == (H, W, "rgb8", W * 3)
    px = np.frombuffer(bytes(img.data), np.uint8).reshape(H, W, 3)
    np.testing.assert_allclose(px.reshape(-1, 3).mean(axis=0), colour(3), atol=6)
    with out.open("rb") as f:
        meta = {m.name: m.metadata for m in make_reader(f).iter_metadata()}
    ep = meta["vlaconf.episode"]
    assert (ep["episode_index"], ep["length"], ep["success"], ep["task"]) == ("1", str(N - 5), "False",
                                                                              "cup_on_table")


def test_no_optional_columns_and_no_images(tmp_path: Path) -> None:
    root = tmp_path / "plain"
    with DatasetWriter(root, schema=base_schema(), fps=15, robot_type="fr3") as w:
        w.start_episode(task="cup_on_table", instruction="x", seed=0)
        for i in range(4):
            r = row(i)
            w.add_step({k: v for k, v in r.items() if k not in ("confidence", "supervisor_state")})
        w.end_episode(success=None, first_success_step=None)
    out = tmp_path / "plain.mcap"
    counts = export_episode(root, 0, out, ExportOptions(images="none"))
    assert set(counts) == {f"{NS}/joint_states", f"{NS}/joint_commands", "/diagnostics"}
    sup, conf = read(out)["/diagnostics"][0][2].status
    assert (sup.message, conf.level, conf.message) == ("autonomous", 3, "no estimate")


def test_errors_name_what_is_wrong(dataset: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(ExportError, match=r"rec\d*: no episode 5 \(the dataset has episodes 0..1\)"):
        export_episode(dataset, 5, tmp_path / "x.mcap")
    assert not (tmp_path / "x.mcap").exists()
    missing = tmp_path / "nowhere"
    assert main([str(missing), "--episode", "0", "--out", str(tmp_path / "y.mcap")]) == 2
    err = capsys.readouterr().err
    assert f"{missing}" in err and "does not exist" in err
    assert main([str(dataset), "--episode", "-1", "--out", str(tmp_path / "y.mcap")]) == 2
    assert "no episode -1" in capsys.readouterr().err
    assert not list(tmp_path.glob("*.mcap")) and not list(tmp_path.glob(".*partial"))
    with pytest.raises(ExportError, match="namespace"):
        export_episode(dataset, 0, tmp_path / "z.mcap", ExportOptions(namespace="lab arm"))


def test_cli_writes_and_refuses_to_overwrite(dataset: Path, tmp_path: Path,
                                             capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "cli.mcap"
    assert main([str(dataset), "--episode", "0", "--out", str(out), "--start-time", "12.5"]) == 0
    assert f"{NS}/joint_states {N}" in capsys.readouterr().out
    assert read(out)[f"{NS}/joint_states"][0][0] == 12_500_000_000
    assert main([str(dataset), "--episode", "0", "--out", str(out)]) == 2
    assert "exists (use --force" in capsys.readouterr().err
    assert main([str(dataset), "--episode", "1", "--out", str(out), "--force"]) == 0
    assert len(read(out)[f"{NS}/joint_states"]) == N - 5


def test_definitions_come_from_the_installed_msg_files() -> None:
    text = definition("sensor_msgs/msg/JointState")
    assert "float64[] position" in text.split("=" * 80)[0]  # the main type comes first
    blocks = [b.split("\n", 1)[0] for b in text.split("=" * 80 + "\n")[1:]]
    assert blocks == ["MSG: std_msgs/Header", "MSG: builtin_interfaces/Time"]
    assert field_types("diagnostic_msgs", "byte OK=0\nKeyValue[] values\nstring<=8 s # c\n") == [
        ("diagnostic_msgs", "KeyValue")]
    with pytest.raises(MessageDefinitionError, match="no_such_msgs/msg/Thing not found"):
        definition("no_such_msgs/msg/Thing")


def test_rclpy_deserialises_what_the_export_wrote(dataset: Path, tmp_path: Path) -> None:
    """The CDR bytes are what a ROS 2 node reads: rclpy's own deserialiser takes every message."""
    pytest.importorskip("rclpy", reason="rclpy is not installed")
    from diagnostic_msgs.msg import DiagnosticArray
    from rclpy.serialization import deserialize_message
    from sensor_msgs.msg import Image, JointState

    types = {"sensor_msgs/msg/JointState": JointState, "sensor_msgs/msg/Image": Image,
             "diagnostic_msgs/msg/DiagnosticArray": DiagnosticArray}

    out = tmp_path / "cdr.mcap"
    export_episode(dataset, 0, out, ExportOptions(images="raw"))
    seen: dict[str, int] = defaultdict(int)
    with out.open("rb") as f:
        for schema, _, message in make_reader(f).iter_messages():
            assert schema is not None and schema.encoding == "ros2msg"
            msg = deserialize_message(message.data, types[schema.name])
            assert msg.header.stamp.sec * 1_000_000_000 + msg.header.stamp.nanosec == message.log_time
            seen[schema.name] += 1
    assert dict(seen) == {"sensor_msgs/msg/JointState": 2 * N - 3, "sensor_msgs/msg/Image": N,
                          "diagnostic_msgs/msg/DiagnosticArray": N}
