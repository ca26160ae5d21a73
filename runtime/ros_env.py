"""The ROS 2 bridge's config and the process environment rclpy needs.

rclpy reads its middleware settings from environment variables when a context is
initialised: `RMW_IMPLEMENTATION` (which DDS), `ROS_DOMAIN_ID`,
`ROS_AUTOMATIC_DISCOVERY_RANGE` (Jazzy; `ROS_LOCALHOST_ONLY=1` is deprecated but,
when set, overrides it) and `ROS_STATIC_PEERS`. The bridge resolves each from its
config and the environment once, before `rclpy.init`: where both give a value
they must agree (a silent override would put the bridge on another domain or
network than the operator's tools), and what neither gives gets the config default.
The chosen discovery range is written to the environment, because rcl has no
other way in. docs/ros2.md lists every variable.

`LD_LIBRARY_PATH` must hold the wheels' libraries before Python starts (the
dynamic loader reads it only at start-up): the `ros-wheels-bootstrapper` package
that `ros-jazzy-rclpy` depends on re-executes the interpreter with it from a
`.pth` file. `load_rclpy` turns a missing package or library into one message
saying which.
"""

from __future__ import annotations

import os
import re
import sys
from collections.abc import MutableMapping
from pathlib import Path
from typing import Annotated, Literal

from pydantic import Field, field_validator

from vlaconf.configs.loader import StrictModel, builtin_path, load_model

Discovery = Literal["localhost", "subnet", "off", "system_default"]
_NAME = re.compile(r"[A-Za-z_][A-Za-z0-9_]*")
_RANGE_ENV = {"localhost": "LOCALHOST", "subnet": "SUBNET", "off": "OFF", "system_default": "SYSTEM_DEFAULT"}


def check_namespace(v: str) -> str:
    """`v` if it is an absolute ROS namespace like `/vlaconf/fr3`, else ValueError."""
    if not v.startswith("/") or len(v) < 2 or not all(_NAME.fullmatch(p) for p in v.split("/")[1:]):
        raise ValueError(f"not an absolute ROS namespace like /vlaconf/fr3: {v!r}")
    return v


class RosUnavailableError(RuntimeError):
    """rclpy or its middleware cannot be used in this process; the message says why and what to do."""


class RosBridgeConfig(StrictModel):
    # Topic prefix; None = /vlaconf/<robot>, the prefix of the zenoh key space.
    namespace: str | None = None
    node_name: str = "vlaconf_bridge"
    # Camera published as sensor_msgs/Image; None publishes no image topic.
    camera: str | None = "scene"
    # Images at most this often [Hz, wall clock]: a 1280x720 rgb8 frame is 2.7 MB, so 5 Hz
    # (14 MB/s at full size) is plenty for an operator's view and leaves the network alone.
    image_hz: Annotated[float, Field(gt=0, le=30)] = 5.0
    # Wider frames are downscaled (area filter) to this width [px] on the bridge's thread.
    # 480x270 rgb8 (389 KB) fits Fast DDS's default 512 KB shared-memory segment; larger
    # frames go out as UDP fragments, and here best effort then lost a third of 640 px frames
    # and rclpy's publish held the GIL (stalling the loop) 1.5-12 ms. None: full size.
    image_max_width: Annotated[int, Field(ge=16, le=4096)] | None = 480
    # Diagnostics at most this often [Hz, wall clock], and always on a supervisor state change,
    # so a handoff is never missed; 5 Hz is above diagnostic_aggregator's 1 Hz expectation.
    diagnostics_hz: Annotated[float, Field(gt=0, le=100)] = 5.0
    # None: ROS_DOMAIN_ID from the environment, else 0. 232 is the largest id whose RTPS ports
    # (7400 + 250 * id + offsets) fit in 16 bits.
    domain_id: Annotated[int, Field(ge=0, le=232)] | None = None
    # None: ROS_AUTOMATIC_DISCOVERY_RANGE from the environment, else localhost: like the
    # control plane, nothing leaves the machine unless the config or environment says so.
    discovery: Discovery | None = None
    # Hosts to discover beyond the range (ROS_STATIC_PEERS), e.g. an operator station.
    static_peers: tuple[str, ...] = ()
    # The only RMW the project installs (ros-jazzy-rmw-fastrtps-cpp); Jazzy's default too.
    rmw_implementation: Literal["rmw_fastrtps_cpp"] = "rmw_fastrtps_cpp"
    # Steps queued between the control thread and the bridge's thread; when full the oldest
    # is dropped (counted), so a stalled DDS never holds the loop. 64 is 4 s at 15 Hz.
    queue_steps: Annotated[int, Field(ge=1, le=4096)] = 64
    # rcl's spdlog log files under ~/.ros/log; off because the runtime logs through Python
    # logging and a file per process accumulates on robots.
    ros_log_files: bool = False

    @field_validator("namespace")
    @classmethod
    def _namespace(cls, v: str | None) -> str | None:
        return None if v is None else check_namespace(v)

    @field_validator("node_name", "camera")
    @classmethod
    def _name(cls, v: str | None) -> str | None:
        if v is not None and not _NAME.fullmatch(v):
            raise ValueError(f"not a ROS name (letters, digits, underscores): {v!r}")
        return v


def load_ros_config(name_or_path: str | Path = "default") -> RosBridgeConfig:
    """A shipped config by name (`configs/ros/<name>.yaml`) or a YAML file by path."""
    path = Path(name_or_path)
    if path.suffix not in (".yaml", ".yml"):
        path = builtin_path("ros", str(name_or_path))
    return load_model(RosBridgeConfig, path)


def namespace_for(config: RosBridgeConfig, robot: str) -> str:
    """The bridge's namespace: the configured one, or `/vlaconf/<robot>`."""
    if config.namespace is not None:
        return config.namespace
    if not _NAME.fullmatch(robot):
        raise RosUnavailableError(f"robot name {robot!r} is not a ROS name; set namespace in the ROS config")
    return f"/vlaconf/{robot}"


def _agree(what: str, env_var: str, configured: str | None, env_value: str | None) -> str | None:
    if configured is not None and env_value is not None and configured != env_value:
        raise RosUnavailableError(f"{env_var}={env_value!r} in the environment but the ROS config sets "
                                  f"{what} {configured!r}: make them agree or unset {env_var}")
    return configured if configured is not None else env_value


def resolve_environment(config: RosBridgeConfig,
                        env: MutableMapping[str, str] | None = None) -> tuple[int, str]:
    """(domain id, discovery range) for `rclpy.init`, after writing what rcl reads to `env`.

    `env` defaults to `os.environ`. Raises `RosUnavailableError` naming the variable on a
    conflict or a value rcl would misread (it takes an unknown range as localhost, silently).
    """
    env = os.environ if env is None else env
    rmw = _agree("rmw_implementation", "RMW_IMPLEMENTATION", config.rmw_implementation,
                 env.get("RMW_IMPLEMENTATION") or None)
    env["RMW_IMPLEMENTATION"] = str(rmw)
    raw_domain = env.get("ROS_DOMAIN_ID") or None
    if raw_domain is not None and not (raw_domain.isdigit() and int(raw_domain) <= 232):
        raise RosUnavailableError(f"ROS_DOMAIN_ID={raw_domain!r} is not a domain id in 0..232")
    configured = None if config.domain_id is None else str(config.domain_id)
    domain = int(_agree("domain_id", "ROS_DOMAIN_ID", configured, raw_domain) or 0)
    raw_range = env.get("ROS_AUTOMATIC_DISCOVERY_RANGE") or None
    by_env = {v: k for k, v in _RANGE_ENV.items()}
    if raw_range is not None and raw_range not in by_env:
        raise RosUnavailableError(f"ROS_AUTOMATIC_DISCOVERY_RANGE={raw_range!r} is not one of "
                                  f"{', '.join(by_env)}")
    discovery = _agree("discovery", "ROS_AUTOMATIC_DISCOVERY_RANGE", config.discovery,
                       None if raw_range is None else by_env[raw_range]) or "localhost"
    if env.get("ROS_LOCALHOST_ONLY") == "1" and discovery != "localhost":
        raise RosUnavailableError(f"ROS_LOCALHOST_ONLY=1 in the environment overrides discovery "
                                  f"{discovery!r} in rcl: unset ROS_LOCALHOST_ONLY (deprecated in Jazzy)")
    env["ROS_AUTOMATIC_DISCOVERY_RANGE"] = _RANGE_ENV[discovery]
    peers = ";".join(config.static_peers) or None
    chosen = _agree("static_peers", "ROS_STATIC_PEERS", peers, env.get("ROS_STATIC_PEERS") or None)
    if chosen is not None:
        env["ROS_STATIC_PEERS"] = chosen
    return domain, discovery


def library_dirs() -> list[Path]:
    """Where the ROS wheels keep their shared libraries: `<prefix>/lib` and `ros_*.libs`."""
    version = f"python{sys.version_info.major}.{sys.version_info.minor}"
    site = Path(sys.prefix) / "lib" / version / "site-packages"
    return [Path(sys.prefix) / "lib", *sorted(site.glob("ros_*.libs"))]


def load_rclpy() -> None:
    """Import rclpy and its C extension, or raise `RosUnavailableError` saying what is missing."""
    try:
        import rclpy.node  # noqa: F401  (loads the C extension and librcl)
    except ModuleNotFoundError as exc:
        raise RosUnavailableError(
            f"ROS 2 Python packages are not installed (no module {exc.name!r}): "
            "pip install -c constraints/dev.txt -e '.[ros]'") from exc
    except ImportError as exc:
        want = os.pathsep.join(str(p) for p in library_dirs())
        raise RosUnavailableError(
            f"rclpy is installed but its libraries do not load ({exc}). LD_LIBRARY_PATH must hold "
            f"{sys.prefix}/lib and the ros_*.libs folders before Python starts; the "
            "ros-wheels-bootstrapper .pth does that by re-executing Python, which `python -S`, "
            "embedded interpreters and a child started with _ROS_WHEELS_BOOTSTRAP_COMPLETE set but "
            f"LD_LIBRARY_PATH cleared skip. Start the process with LD_LIBRARY_PATH={want}") from exc
