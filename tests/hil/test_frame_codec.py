"""The HIL camera wire format: round trip, and malformed payloads refused with a reason."""

from __future__ import annotations

import json
import struct

import numpy as np
import pytest

from vlaconf.sim.hil_protocol import decode_frame, encode_frame


def test_round_trip_keeps_pixels_depth_and_stamps() -> None:
    rng = np.random.default_rng(0)
    rgb = rng.integers(0, 256, (6, 8, 3), dtype=np.uint8)
    depth = rng.integers(0, 65535, (6, 8), dtype=np.uint16)
    d = decode_frame(encode_frame(camera="scene", index=7, wall_time=12.5, sim_time=3.25, rgb=rgb, depth=depth))
    assert (d.camera, d.index, d.wall_time, d.sim_time) == ("scene", 7, 12.5, 3.25)
    assert np.array_equal(d.rgb, rgb) and d.depth is not None and np.array_equal(d.depth, depth)
    assert d.depth.dtype == np.uint16 and d.depth_scale == 0.00025
    no_depth = decode_frame(encode_frame(camera="c", index=1, wall_time=0, sim_time=0, rgb=rgb, depth=None))
    assert no_depth.depth is None


def test_malformed_payloads_are_refused() -> None:
    rgb = np.zeros((2, 2, 3), dtype=np.uint8)
    good = encode_frame(camera="c", index=1, wall_time=0, sim_time=0, rgb=rgb, depth=None)
    with pytest.raises(ValueError, match="no header"):
        decode_frame(b"\x01")
    with pytest.raises(ValueError, match="header says"):
        decode_frame(good[:-1])
    header = json.dumps({"v": 99}).encode()
    with pytest.raises(ValueError, match="version 99"):
        decode_frame(struct.pack("<I", len(header)) + header)
