"""`FeatureShadow`: the actor's chunk goes out, the tapped VLA's trunk states come back."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from vlaconf.policies.base import Observation, PolicyMetadata, PolicyOutput
from vlaconf.policies.builtin_vla import BuiltinVLA
from vlaconf.policies.shadow import FeatureShadow
from vlaconf.tests.policies.test_vla_policy import observation, tiny_checkpoint


class Fixed:
    """An actor that sends one known chunk and counts its resets."""

    def __init__(self, hz: float = 15.0) -> None:
        self.chunk = np.tile(np.linspace(0.0, 0.7, 8), (16, 1))
        self.hz, self.resets = hz, 0

    @property
    def metadata(self) -> PolicyMetadata:
        return PolicyMetadata(name="fixed", chunk=16, control_hz=self.hz, uses_images=False)

    def reset(self, *, instruction: str, seed: int) -> None:
        self.resets += 1

    def infer(self, obs: Observation) -> PolicyOutput:
        return PolicyOutput(actions=self.chunk.copy())


@pytest.fixture(autouse=True)
def _one_thread() -> None:
    torch.set_num_threads(1)


def test_actor_acts_and_the_vla_trunk_taps_the_same_observation() -> None:
    vla = BuiltinVLA(tiny_checkpoint(), flow_steps=3)
    actor = Fixed()
    shadow = FeatureShadow(actor, vla)
    shadow.reset(instruction="put the cup on the black area of the table", seed=4)
    assert actor.resets == 1
    obs = observation(seed=1)
    out = shadow.infer(obs)
    np.testing.assert_array_equal(out.actions, actor.chunk)
    # The same trunk pass the VLA's own infer taps: same states, same mask, same layer.
    own = vla.infer(obs).features
    np.testing.assert_array_equal(out.features.visual, own.visual)
    np.testing.assert_array_equal(out.features.language, own.language)
    np.testing.assert_array_equal(out.features.language_mask, own.language_mask)
    assert out.features.layer == own.layer
    # The loop must render for the tapped trunk even though the actor reads no image.
    assert shadow.metadata.uses_images and shadow.tap_widths == vla.tap_widths


def test_rates_must_agree() -> None:
    with pytest.raises(ValueError, match="30.0 Hz"):
        FeatureShadow(Fixed(hz=30.0), BuiltinVLA(tiny_checkpoint(), flow_steps=3))
