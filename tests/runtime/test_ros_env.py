"""The ROS bridge's config and the environment rclpy reads: defaults, conflicts, library paths."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest

from vlaconf.configs.loader import ConfigError
from vlaconf.runtime.ros_env import RosBridgeConfig, RosUnavailableError, load_ros_config, resolve_environment


def test_environment_defaults_are_written_for_rcl() -> None:
    env: dict[str, str] = {}
    assert resolve_environment(RosBridgeConfig(), env) == (0, "localhost")
    assert env == {"RMW_IMPLEMENTATION": "rmw_fastrtps_cpp", "ROS_AUTOMATIC_DISCOVERY_RANGE": "LOCALHOST"}
    env = {"ROS_DOMAIN_ID": "42", "ROS_AUTOMATIC_DISCOVERY_RANGE": "SUBNET"}
    assert resolve_environment(RosBridgeConfig(static_peers=("10.0.0.5",)), env) == (42, "subnet")
    assert env["ROS_STATIC_PEERS"] == "10.0.0.5"


@pytest.mark.parametrize(("cfg", "env", "names"), [
    (RosBridgeConfig(domain_id=7), {"ROS_DOMAIN_ID": "8"}, "ROS_DOMAIN_ID='8'"),
    (RosBridgeConfig(), {"ROS_DOMAIN_ID": "abc"}, "ROS_DOMAIN_ID='abc'"),
    (RosBridgeConfig(), {"ROS_DOMAIN_ID": "300"}, "0..232"),
    (RosBridgeConfig(), {"RMW_IMPLEMENTATION": "rmw_cyclonedds_cpp"}, "RMW_IMPLEMENTATION"),
    (RosBridgeConfig(), {"ROS_AUTOMATIC_DISCOVERY_RANGE": "LAN"}, "'LAN' is not one of"),
    (RosBridgeConfig(discovery="localhost"), {"ROS_AUTOMATIC_DISCOVERY_RANGE": "SUBNET"}, "discovery"),
    (RosBridgeConfig(discovery="subnet"), {"ROS_LOCALHOST_ONLY": "1"}, "ROS_LOCALHOST_ONLY=1"),
])
def test_environment_conflicts_are_named(cfg: RosBridgeConfig, env: dict[str, str], names: str) -> None:
    with pytest.raises(RosUnavailableError, match=names.replace("(", r"\(")):
        resolve_environment(cfg, env)


def test_config_file_errors_name_the_key(tmp_path: Path) -> None:
    assert load_ros_config("default") == RosBridgeConfig()
    bad = tmp_path / "ros.yaml"
    for text, key in (("namespace: vlaconf/fr3\n", "namespace"), ("domain_id: 300\n", "domain_id"),
                      ("image_hz: 0\n", "image_hz"), ("camera: 'scene cam'\n", "camera"),
                      ("rate: 3\n", "rate")):
        bad.write_text(text)
        with pytest.raises(ConfigError, match=f"ros.yaml: {key}"):
            load_ros_config(bad)


def test_unloadable_libraries_give_the_library_path_to_set() -> None:
    """A child that skipped the bootstrapper's re-exec: the message says what LD_LIBRARY_PATH needs."""
    pytest.importorskip("rclpy", reason="the ros extra is not installed")
    env = {**os.environ, "_ROS_WHEELS_BOOTSTRAP_COMPLETE": "1", "LD_LIBRARY_PATH": ""}
    code = ("from vlaconf.runtime.ros_env import load_rclpy, RosUnavailableError\n"
            "try:\n    load_rclpy()\nexcept RosUnavailableError as e:\n    print(e)\n")
    out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True,
                         timeout=60, check=True).stdout
    assert "libraries do not load" in out and f"LD_LIBRARY_PATH={sys.prefix}/lib" in out
