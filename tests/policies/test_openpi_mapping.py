"""Observation <-> openpi request map, reply actions and features (DROID conventions)."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from vlaconf.confidence.tap import FeatureTap
from vlaconf.policies.base import Observation
from vlaconf.policies.openpi_mapping import (
    GripperConvention,
    OpenPIKeys,
    features_to_wire,
    from_request,
    joint_targets,
    parse_actions,
    parse_features,
    resize_with_pad,
    to_request,
)
from vlaconf.policies.openpi_wire import MalformedReplyError, MissingFeaturesError, RequestError

KEYS, GRIP = OpenPIKeys(), GripperConvention()


def _obs(**kw: object) -> Observation:
    rng = np.random.default_rng(0)
    base = Observation(q=np.linspace(-0.3, 0.3, 7), dq=np.full(7, 0.01), gripper_width=0.02,
                       gripper_command=1.0, instruction="fold the towel", step=5, timestamp=1.25,
                       images={"scene": rng.integers(0, 255, (180, 320, 3), dtype=np.uint8),
                               "wrist": rng.integers(0, 255, (120, 160, 3), dtype=np.uint8)},
                       commanded_q=np.linspace(-0.3, 0.3, 7) + 0.001)
    return replace(base, **kw)  # type: ignore[arg-type]


def test_request_has_droid_keys_and_conventions() -> None:
    req = to_request(_obs(), KEYS, GRIP, image_mode="pad", image_size=(224, 224), seed=4,
                     new_episode=True)
    assert req["observation/exterior_image_1_left"].shape == (224, 224, 3)
    assert req["observation/wrist_image_left"].dtype == np.uint8
    np.testing.assert_array_equal(req["observation/joint_position"], np.linspace(-0.3, 0.3, 7))
    # DROID: 0 = open, 1 = closed; 2 cm of an 8 cm hand open is 75 % closed.
    np.testing.assert_allclose(req["observation/gripper_position"], [0.75])
    assert req["prompt"] == "fold the towel"
    assert req["vlaconf/observation"]["seed"] == 4 and req["vlaconf/observation"]["new_episode"]


def test_server_side_recovers_the_observation() -> None:
    obs = _obs()
    req = to_request(obs, KEYS, GRIP, image_mode="none", image_size=(0, 0), seed=0,
                     new_episode=False)
    back, extra = from_request(req, KEYS, GRIP, step=0, timestamp=0.0)
    for name in ("q", "dq", "commanded_q"):
        np.testing.assert_array_equal(getattr(back, name), getattr(obs, name))
    assert (back.gripper_width, back.gripper_command, back.step, back.timestamp) == (0.02, 1.0, 5, 1.25)
    np.testing.assert_array_equal(back.images["scene"], obs.images["scene"])
    assert extra["new_episode"] is False


def test_plain_openpi_request_without_extras() -> None:
    keys = OpenPIKeys(extras=None)
    req = to_request(_obs(), keys, GRIP, image_mode="pad", image_size=(224, 224), seed=0,
                     new_episode=True)
    assert "vlaconf/observation" not in req
    back, extra = from_request(req, keys, GRIP, step=3, timestamp=0.5)
    assert extra == {} and back.step == 3 and back.timestamp == 0.5
    assert back.gripper_width == pytest.approx(0.02) and not back.dq.any()


@pytest.mark.parametrize(("mutate", "match"), [
    (lambda r: r.pop("prompt"), "'prompt' missing"),
    (lambda r: r.update({"observation/joint_position": np.zeros(6)}), "expected 7 finite"),
    (lambda r: r.update({"observation/joint_position": np.full(7, np.nan)}), "expected 7 finite"),
    (lambda r: r.update({"observation/gripper_position": "open"}), "gripper_position"),
    (lambda r: r.update({"observation/wrist_image_left": np.zeros((4, 4), np.uint8)}), "uint8 RGB"),
    (lambda r: r.update({"vlaconf/observation": {"step": "five"}}), "not a number"),
    (lambda r: r.update({"vlaconf/observation": [1]}), "expected a map"),
])
def test_bad_requests_name_the_key(mutate: object, match: str) -> None:
    req = to_request(_obs(), KEYS, GRIP, image_mode="none", image_size=(0, 0), seed=0,
                     new_episode=False)
    mutate(req)  # type: ignore[operator]
    with pytest.raises(RequestError, match=match):
        from_request(req, KEYS, GRIP, step=0, timestamp=0.0)


def test_missing_camera_is_named_on_the_client() -> None:
    with pytest.raises(RequestError, match="camera 'scene'"):
        to_request(_obs(images={}), KEYS, GRIP, image_mode="pad", image_size=(224, 224), seed=0,
                   new_episode=False)


def test_resize_with_pad_matches_openpi_image_tools() -> None:
    tools = pytest.importorskip("openpi_client.image_tools")
    img = np.random.default_rng(1).integers(0, 255, (180, 320, 3), dtype=np.uint8)
    ours, theirs = resize_with_pad(img, 224, 224), tools.resize_with_pad(img, 224, 224)
    assert ours.shape == theirs.shape == (224, 224, 3)
    rows = np.flatnonzero(theirs.any(axis=(1, 2)))
    np.testing.assert_array_equal(np.flatnonzero(ours.any(axis=(1, 2))), rows)  # same bands
    # Same content up to the two libraries' bilinear filters.
    assert np.abs(ours.astype(int) - theirs.astype(int)).mean() < 25


def test_droid_velocities_integrate_from_the_observed_q() -> None:
    q = np.zeros(7)
    v = np.zeros((3, 8))
    v[:, 0] = 0.5  # half speed: 0.1 rad per step
    v[1, 1] = 4.0  # |v| > 1: the whole row scales down to keep its direction
    v[:, 7] = [0.2, 1.3, -0.1]
    t = joint_targets(v, q, "joint_velocity", 0.2)
    np.testing.assert_allclose(t[:, 0], [0.1, 0.1 + 0.5 / 4 * 0.2, 0.125 + 0.1])
    np.testing.assert_allclose(t[:, 1], [0.0, 0.2, 0.2])
    np.testing.assert_allclose(t[:, 7], [0.2, 1.0, 0.0])  # closure clipped into [0, 1]
    pos = joint_targets(v, q, "joint_position", 0.2)
    np.testing.assert_array_equal(pos[:, :7], v[:, :7])


@pytest.mark.parametrize(("reply", "match"), [
    ({}, "'actions' missing"),
    ({"actions": [[0.0] * 8]}, "numeric array"),
    ({"actions": np.zeros((16, 7))}, r"shape \(H >= 10, 8\)"),
    ({"actions": np.zeros((4, 8))}, r"got \(4, 8\)"),
    ({"actions": np.array([["a"] * 8] * 10)}, "numeric array"),
])
def test_bad_actions_are_malformed_replies(reply: dict[str, object], match: str) -> None:
    with pytest.raises(MalformedReplyError, match=match):
        parse_actions(reply, "actions", 10)


def test_non_finite_action_is_located() -> None:
    a = np.zeros((12, 8))
    a[3, 7] = np.inf
    with pytest.raises(MalformedReplyError, match="row 3, column 7"):
        parse_actions({"actions": a}, "actions", 10)
    assert parse_actions({"actions": np.ones((12, 8), np.float32)}, "actions", 10).shape == (10, 8)


def test_features_round_trip_and_missing_features_say_what_to_add() -> None:
    tap = FeatureTap(visual=np.ones((4, 3), np.float32), language=np.zeros((2, 3), np.float32),
                     language_mask=np.array([True, False]), layer=2)
    back = parse_features({"vlaconf/features": features_to_wire(tap)}, "vlaconf/features", True)
    assert back.layer == 2 and back.visual_mask is None
    assert back.language_mask is not None and back.language_mask.tolist() == [True, False]
    with pytest.raises(MissingFeaturesError, match="must add .* 'vlaconf/features'.*'visual'"):
        parse_features({"actions": 1}, "vlaconf/features", True)
    assert parse_features({}, "vlaconf/features", False).is_empty


@pytest.mark.parametrize(("section", "match"), [
    ([1, 2], "expected a map"),
    ({}, "neither 'visual' nor 'language'"),
    ({"visual": np.ones((2, 3), np.float32), "visual_mask": np.ones(3, bool)}, "does not match"),
    ({"visual": np.ones((2, 3), np.float32), "visual_mask": np.ones(2)}, "expected bool"),
    ({"language": np.full((2, 3), np.nan, np.float32)}, "finite floats"),
    ({"language": "states"}, "expected an array"),
    ({"visual": np.ones(3, np.float32), "layer": 1.5}, "expected an int"),
])
def test_bad_features_are_malformed(section: object, match: str) -> None:
    with pytest.raises(MalformedReplyError, match=match):
        parse_features({"f": section}, "f", True)
