"""The wire codec against openpi-client's own `msgpack_numpy` (frames cross in both ways)."""

from __future__ import annotations

import msgpack
import numpy as np
import pytest

from vlaconf.policies.openpi_wire import packb, reply_timing, unpackb

ARRAYS = {
    "image": np.arange(2 * 3 * 3, dtype=np.uint8).reshape(2, 3, 3),
    "q": np.linspace(-1, 1, 7),
    "f32": np.array([[1.5, -2.0]], np.float32),
    "mask": np.array([True, False, True]),
    "ids": np.array([3, -4], np.int64),
    "big_endian": np.array([1.0, 2.0], ">f8"),
    "empty": np.zeros((0, 8), np.float32),
}
SCALARS = {"f": np.float32(0.25), "i": np.int64(-3), "b": np.bool_(True)}


def _check_same(a: object, b: object) -> None:
    if isinstance(a, dict):
        assert isinstance(b, dict) and set(a) == set(b)
        for k in a:
            _check_same(a[k], b[k])
    elif isinstance(a, np.ndarray):
        assert isinstance(b, np.ndarray) and a.dtype == b.dtype and a.shape == b.shape
        np.testing.assert_array_equal(a, b)
    else:
        assert type(a) is type(b) and a == b


def test_round_trip_keeps_dtype_shape_and_values() -> None:
    msg = {**ARRAYS, **SCALARS, "prompt": "put the cup", "nested": {"x": [1, 2.5, None]}}
    back = unpackb(packb(msg))
    _check_same(msg, back)
    assert back["q"].flags.writeable  # decoded arrays are copies, safe to modify


def test_frames_cross_with_openpi_client_msgpack_numpy() -> None:
    mn = pytest.importorskip("openpi_client.msgpack_numpy")
    msg = {**ARRAYS, **SCALARS, "prompt": "fold the towel", "nested": {"a": ARRAYS["q"]}}
    _check_same(msg, mn.unpackb(packb(msg)))  # ours -> openpi
    _check_same(msg, unpackb(mn.Packer().pack(msg)))  # openpi -> ours
    assert packb(msg) == mn.packb(msg)  # byte for byte the same frame


def test_refuses_object_and_complex_arrays() -> None:
    for bad in (np.array([object()]), np.array([1 + 2j])):
        with pytest.raises(TypeError, match="cannot send"):
            packb({"x": bad})
    with pytest.raises(TypeError, match="set"):
        packb({"x": {1, 2}})


@pytest.mark.parametrize("frame", [
    b"\xc1",  # a byte msgpack never uses
    packb({"a": 1}) + b"\x00",  # trailing data
    msgpack.packb({b"__ndarray__": True, b"data": b"\x00" * 3, b"dtype": "<f8", b"shape": [1]}),
    msgpack.packb({b"__ndarray__": True, b"data": b"", b"dtype": "|O", b"shape": [0]}),
    msgpack.packb({b"__ndarray__": True, b"dtype": "<f8", b"shape": [1]}),
])
def test_bad_frames_raise_value_error(frame: bytes) -> None:
    with pytest.raises(ValueError):
        unpackb(frame)


def test_timing_fields_are_read_leniently() -> None:
    t = reply_timing({"server_timing": {"infer_ms": 12.5, "prev_total_ms": 14},
                      "policy_timing": {"infer_ms": np.float64(9.0)}}, round_trip_ms=20.0)
    assert (t.server_infer_ms, t.server_prev_total_ms, t.policy_infer_ms) == (12.5, 14.0, 9.0)
    t = reply_timing({"server_timing": "fast", "policy_timing": {"infer_ms": True}}, 1.0)
    assert (t.round_trip_ms, t.server_infer_ms, t.policy_infer_ms) == (1.0, None, None)
