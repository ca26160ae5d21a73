"""`FeatureShadow`: one policy acts, another's frozen trunk reads the same observation.

The estimator learns what a policy's features look like on successful demonstrations
(VLAConf: the CFN is fitted on demo states). Recorded demos come from the scripted expert,
which has no backbone, so the features of a demo step are the frozen VLA's token states on
that step's observation, as `runtime/features.py` extracts them offline from a recording.
In a live episode the same thing is this wrapper: the expert's chunk is sent, and the VLA's
`features(obs)` (one trunk pass, no flow steps, nothing of it is executed) is returned
beside it, so `LatestTap` and the estimator see demo features with the loop's own chunk
timing.
"""

from __future__ import annotations

from typing import Protocol

from vlaconf.confidence.tap import FeatureTap

from .base import Observation, Policy, PolicyMetadata, PolicyOutput


class FeatureSource(Protocol):
    """A policy whose frozen trunk can be read without acting (`BuiltinVLA.features`)."""

    @property
    def metadata(self) -> PolicyMetadata: ...

    @property
    def tap_widths(self) -> tuple[int, int]: ...

    def reset(self, *, instruction: str, seed: int) -> None: ...

    def features(self, obs: Observation) -> FeatureTap: ...


class FeatureShadow:
    """`Policy`: `actor`'s chunks with `tapper`'s features of the same observation.

    Timing: one extra trunk pass of `tapper` per chunk, on the inference thread."""

    def __init__(self, actor: Policy, tapper: FeatureSource):
        if actor.metadata.control_hz != tapper.metadata.control_hz:
            raise ValueError(f"FeatureShadow: actor runs at {actor.metadata.control_hz} Hz, "
                             f"the tapped policy at {tapper.metadata.control_hz} Hz")
        self.actor, self.tapper = actor, tapper

    @property
    def metadata(self) -> PolicyMetadata:
        m = self.actor.metadata
        # The tapped trunk reads the camera even when the actor does not.
        return PolicyMetadata(name=f"{m.name}+{self.tapper.metadata.name}-features",
                              chunk=m.chunk, control_hz=m.control_hz, uses_images=True)

    @property
    def tap_widths(self) -> tuple[int, int]:
        """The tapped policy's pooled widths (`runtime.features.tap_dims`)."""
        return self.tapper.tap_widths

    def reset(self, *, instruction: str, seed: int) -> None:
        self.actor.reset(instruction=instruction, seed=seed)
        self.tapper.reset(instruction=instruction, seed=seed)

    def infer(self, obs: Observation) -> PolicyOutput:
        out = self.actor.infer(obs)
        return PolicyOutput(actions=out.actions, features=self.tapper.features(obs))
