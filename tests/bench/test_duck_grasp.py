"""bench/duck_grasp.py: the first low close of a trace, measured against the duck."""

from __future__ import annotations

import sys
from pathlib import Path
from typing import Any

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[2] / "bench"))
from duck_grasp import first_grasp, slope
from vla_trace import grasp_yaw_error


def _row(step: int, tcp: list[float], command: float, width: float = 0.08) -> dict[str, Any]:
    duck = np.array([0.45, 0.20, 0.02])
    return {"step": step, "tcp": tcp, "command": command, "width": width,
            "tcp-duck": (np.asarray(tcp) - duck).tolist(), "err-duck": [0.01, 0.0, 0.0],
            "yaw-duck": -0.5}


def test_the_knob_close_above_is_skipped_and_the_low_one_measured() -> None:
    rows = [_row(0, [0.3, 0.0, 0.5], 0.0), _row(5, [0.5, -0.2, 0.14], 1.0),  # the knob
            _row(10, [0.5, -0.2, 0.3], 0.0), _row(15, [0.47, 0.17, 0.03], 0.0),
            _row(20, [0.47, 0.17, 0.02], 1.0, 0.05)] + [_row(25, [0.47, 0.17, 0.1], 1.0, 0.03)] * 5
    m = first_grasp(rows, below=0.1)
    assert m is not None and m["step"] == 20
    np.testing.assert_allclose(m["off_mm"], [20.0, -30.0, 0.0], atol=1e-6)
    np.testing.assert_allclose(m["aim_mm"], [10.0, -30.0, 0.0], atol=1e-6)
    assert m["err_mm"] == 10.0 and m["width_mm"] == 30.0
    assert abs(m["yaw_deg"] - np.degrees(-0.5)) < 1e-9
    assert first_grasp(rows[:4], below=0.1) is None
    for r in rows:
        r["tcp-knob"], r["err-knob"] = (np.asarray(r["tcp"]) - [0.5, -0.21, 0.13]).tolist(), [0.0] * 3
    knob = first_grasp(rows, below=0.1, point="knob")
    assert knob is not None and knob["step"] == 5 and np.isnan(knob["yaw_deg"])
    np.testing.assert_allclose(knob["off_mm"], [0.0, 10.0, 10.0], atol=1e-6)


def test_slope_is_one_for_a_grasp_that_follows_and_zero_for_one_that_does_not() -> None:
    x = np.array([0.40, 0.45, 0.50, 0.60])
    assert abs(slope(x, x + 0.01) - 1.0) < 1e-9
    assert abs(slope(x, np.full(4, 0.5))) < 1e-9
    assert np.isnan(slope(x[:2], x[:2]))


def _rz(yaw: float) -> np.ndarray:
    c, s = np.cos(yaw), np.sin(yaw)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def test_the_yaw_error_is_the_closing_axis_against_the_narrow_axis_modulo_a_half_turn() -> None:
    down = np.diag([1.0, -1.0, -1.0])  # hand pointing down: its y (closing) axis is world -y
    duck = _rz(0.3)  # the duck's narrow (body y) axis at 0.3 + pi/2 in the world
    hand = _rz(0.3 + 0.2) @ down  # closing axis at 0.5 - pi/2: the same line, 0.2 rad on
    assert abs(grasp_yaw_error(hand, duck.ravel()) - 0.2) < 1e-9
    assert abs(grasp_yaw_error(_rz(np.pi) @ hand, duck) - 0.2) < 1e-9  # a half turn: the same
    assert abs(grasp_yaw_error(_rz(0.3 - 1.4) @ down, duck) + 1.4) < 1e-9
    assert abs(grasp_yaw_error(_rz(0.3 + 1.7) @ down, duck) - (1.7 - np.pi)) < 1e-9
    assert -np.pi / 2 <= grasp_yaw_error(_rz(0.3 + np.pi / 2) @ down, duck) < np.pi / 2
