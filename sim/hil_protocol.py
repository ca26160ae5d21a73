"""The HIL server's wire protocol: zenoh key space, session config, camera frame codec.

Shared by `sim/hil_server.py` (publisher) and the runtime's zenoh camera and HIL
environment (subscribers), so both ends read one definition.
"""

from __future__ import annotations

import json
import struct
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt
import zenoh

from vlaconf.sim.l515_model import DEPTH_SCALE

FRAME_VERSION = 1
STATUS_VERSION = 1
SCENE_CAMERA = "scene"


def sim_key(robot: str, *parts: str) -> str:
    return "/".join(("vlaconf", robot, "sim", *parts))


# --- zenoh ----------------------------------------------------------------------------


def zenoh_config(*, mode: str = "peer", listen: Sequence[str] = (), connect: Sequence[str] = (),
                 multicast_scouting: bool = False) -> zenoh.Config:
    """A zenoh config with explicit endpoints (e.g. `tcp/127.0.0.1:7447`); scouting off by default."""
    cfg = zenoh.Config()
    cfg.insert_json5("mode", json.dumps(mode))
    cfg.insert_json5("listen/endpoints", json.dumps(list(listen)))
    cfg.insert_json5("connect/endpoints", json.dumps(list(connect)))
    cfg.insert_json5("scouting/multicast/enabled", json.dumps(multicast_scouting))
    return cfg


# --- frame codec ----------------------------------------------------------------------

_LEN = struct.Struct("<I")


def encode_frame(*, camera: str, index: int, wall_time: float, sim_time: float,
                 rgb: npt.NDArray[np.uint8], depth: npt.NDArray[np.uint16] | None,
                 depth_scale: float = DEPTH_SCALE) -> bytes:
    """`<u32 header length><UTF-8 JSON header><RGB8 H*W*3 bytes><Z16 little-endian H*W*2 bytes, if depth>`.

    Header: `{"v": 1, "camera", "index", "wall_time" (capture, Unix s), "sim_time",
    "height", "width", "depth": bool, "depth_scale" (m per count)}`.
    """
    h, w = rgb.shape[:2]
    header = json.dumps({"v": FRAME_VERSION, "camera": camera, "index": index,
                         "wall_time": wall_time, "sim_time": sim_time, "height": h, "width": w,
                         "depth": depth is not None, "depth_scale": depth_scale}).encode()
    parts = [_LEN.pack(len(header)), header, np.ascontiguousarray(rgb, dtype=np.uint8).tobytes()]
    if depth is not None:
        parts.append(np.ascontiguousarray(depth, dtype="<u2").tobytes())
    return b"".join(parts)


@dataclass(frozen=True, kw_only=True)
class DecodedFrame:
    camera: str
    index: int
    wall_time: float
    sim_time: float
    depth_scale: float
    rgb: npt.NDArray[np.uint8]
    depth: npt.NDArray[np.uint16] | None


def decode_frame(payload: bytes) -> DecodedFrame:
    """Inverse of `encode_frame`; `ValueError` naming what is wrong for a malformed payload."""
    if len(payload) < _LEN.size:
        raise ValueError(f"frame payload of {len(payload)} bytes has no header")
    (n,) = _LEN.unpack_from(payload)
    try:
        header = json.loads(payload[_LEN.size:_LEN.size + n])
    except (UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise ValueError(f"frame header is not JSON: {exc}") from exc
    if not isinstance(header, dict) or header.get("v") != FRAME_VERSION:
        raise ValueError(f"frame header version {header.get('v') if isinstance(header, dict) else header!r}"
                         f" is not {FRAME_VERSION}")
    h, w = int(header["height"]), int(header["width"])
    start = _LEN.size + n
    rgb_end = start + h * w * 3
    depth_end = rgb_end + (h * w * 2 if header["depth"] else 0)
    if len(payload) != depth_end:
        raise ValueError(f"frame payload is {len(payload)} bytes, header says {depth_end}")
    rgb = np.frombuffer(payload, dtype=np.uint8, count=h * w * 3, offset=start).reshape(h, w, 3)
    depth = None
    if header["depth"]:
        depth = np.frombuffer(payload, dtype="<u2", count=h * w, offset=rgb_end).reshape(h, w)
        depth = depth.astype(np.uint16)
    return DecodedFrame(camera=str(header["camera"]), index=int(header["index"]),
                        wall_time=float(header["wall_time"]), sim_time=float(header["sim_time"]),
                        depth_scale=float(header["depth_scale"]), rgb=rgb.copy(), depth=depth)
