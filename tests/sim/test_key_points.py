"""Task key points recorded as `observation.environment_state` with sim demos."""

from __future__ import annotations

import numpy as np
import pytest

from vlaconf.sim.key_points import SIZE, environment_state


def test_cup_fills_the_first_point_and_pads_with_nan() -> None:
    out = environment_state({"cup_pos": np.array([0.5, 0.1, 0.045]), "cup_rot": np.eye(3).ravel()})
    assert out.shape == (SIZE,) and out.dtype == np.float32
    np.testing.assert_allclose(out[:3], [0.5, 0.1, 0.045], rtol=1e-6)
    assert np.isnan(out[3:]).all()


def test_duck_and_towel_orders() -> None:
    duck = environment_state({"duck_pos": np.ones(3), "knob_pos": 2 * np.ones(3),
                              "pot_pos": 3 * np.ones(3), "lid_angle": np.zeros(1)})
    assert duck[:9].tolist() == [1.0] * 3 + [2.0] * 3 + [3.0] * 3 and np.isnan(duck[9:]).all()
    corners = np.arange(12, dtype=np.float64).reshape(4, 3)
    towel = environment_state({"towel_corners": corners, "towel_verts": np.zeros((100, 3))})
    np.testing.assert_array_equal(towel, corners.ravel())


def test_too_many_points_is_an_error_naming_the_keys() -> None:
    with pytest.raises(ValueError, match="cup_pos"):
        environment_state({"cup_pos": np.zeros(3), "towel_corners": np.zeros((4, 3))})
    assert np.isnan(environment_state({})).all()
