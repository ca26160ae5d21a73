"""ROS 2 message definitions (`ros2msg` schema text) read from the installed interface packages.

An MCAP file with the `ros2` profile carries, per schema, the message's `.msg` text
followed by every type it uses, each after a line of `=` and `MSG: pkg/Type`
(the concatenated form rosbag2 writes and Foxglove reads). The texts come from the
`share/<pkg>/msg/<Type>.msg` files the `ros-jazzy-*-msgs` wheels install, found
on `AMENT_PREFIX_PATH` and then under `sys.prefix`, so nothing is written by hand.
"""

from __future__ import annotations

import os
import re
import sys
from functools import cache
from pathlib import Path

PRIMITIVES = frozenset({"bool", "byte", "char", "float32", "float64", "int8", "uint8", "int16",
                        "uint16", "int32", "uint32", "int64", "uint64", "string", "wstring"})
SEPARATOR = "=" * 80


class MessageDefinitionError(LookupError):
    """A message definition the export needs is not installed; the message names the file."""


def _prefixes() -> list[Path]:
    env = [Path(p) for p in os.environ.get("AMENT_PREFIX_PATH", "").split(os.pathsep) if p]
    return [*env, Path(sys.prefix)]


def split_type(name: str) -> tuple[str, str]:
    """`sensor_msgs/msg/JointState` or `sensor_msgs/JointState` -> (`sensor_msgs`, `JointState`)."""
    parts = name.split("/")
    if len(parts) == 3 and parts[1] == "msg":
        return parts[0], parts[2]
    if len(parts) == 2:
        return parts[0], parts[1]
    raise MessageDefinitionError(f"not a message type name like sensor_msgs/msg/Image: {name!r}")


@cache
def msg_text(package: str, message: str) -> str:
    """The text of `<prefix>/share/<package>/msg/<message>.msg`."""
    tried = [p / "share" / package / "msg" / f"{message}.msg" for p in _prefixes()]
    for path in tried:
        if path.is_file():
            return path.read_text(encoding="utf-8")
    raise MessageDefinitionError(
        f"message definition {package}/msg/{message} not found (looked for {', '.join(map(str, tried))}); "
        f"install the ROS interface wheels: pip install -c constraints/dev.txt -e '.[ros]'")


def field_types(package: str, text: str) -> list[tuple[str, str]]:
    """The (package, type) of every non-primitive field in `text`, in order, without repeats."""
    out: list[tuple[str, str]] = []
    for raw in text.splitlines():
        tokens = raw.split("#", 1)[0].split()
        if len(tokens) < 2:  # blank or comment line
            continue
        # "float64[] position", "string<=8 name", "uint8[4] ip", "byte OK=0" (a constant)
        base = re.split(r"[\[<]", tokens[0], maxsplit=1)[0]
        if base in PRIMITIVES:
            continue
        dep = split_type(base) if "/" in base else (package, base)
        if dep not in out:
            out.append(dep)
    return out


@cache
def definition(type_name: str) -> str:
    """The concatenated `ros2msg` definition of `type_name` (e.g. `sensor_msgs/msg/Image`)."""
    package, message = split_type(type_name)
    order: list[tuple[str, str]] = []
    stack = list(reversed(field_types(package, msg_text(package, message))))
    while stack:  # depth first, each type once, in the order the fields use them
        dep = stack.pop()
        if dep in order:
            continue
        order.append(dep)
        stack.extend(reversed(field_types(dep[0], msg_text(*dep))))
    parts = [msg_text(package, message).rstrip("\n")]
    for pkg, msg in order:
        parts.append(f"{SEPARATOR}\nMSG: {pkg}/{msg}\n{msg_text(pkg, msg).rstrip(chr(10))}")
    return "\n".join(parts) + "\n"
