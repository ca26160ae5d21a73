"""`FeatureTap`: the frozen VLA representation a policy hands to the estimator.

A policy with a backbone fills either the token states with their validity masks
(the estimator mean-pools them) or already-pooled vectors; a policy without a
backbone (a scripted expert) gives `FeatureTap.empty()`. Arrays are float32,
host memory, one observation (no batch axis).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

FloatArray = npt.NDArray[np.float32]
BoolArray = npt.NDArray[np.bool_]


@dataclass(frozen=True, kw_only=True)
class FeatureTap:
    """Hidden states of one forward pass of a frozen VLA.

    visual: (N_v, D_v) visual token states, or (D_v,) already pooled.
    visual_mask: (N_v,) True where a visual token is valid; None = all valid or pooled.
    language: (N_l, D_l) language token states, or (D_l,) already pooled.
    language_mask: (N_l,) True where a language token is valid.
    layer: which trunk layer the states come from (for the checkpoint header).
    """

    visual: FloatArray | None = None
    visual_mask: BoolArray | None = None
    language: FloatArray | None = None
    language_mask: BoolArray | None = None
    layer: int | None = None

    def __post_init__(self) -> None:
        for name, states, mask in (
            ("visual", self.visual, self.visual_mask),
            ("language", self.language, self.language_mask),
        ):
            if states is None:
                if mask is not None:
                    raise ValueError(f"FeatureTap.{name}_mask given without {name} states")
                continue
            if states.ndim not in (1, 2):
                raise ValueError(
                    f"FeatureTap.{name} must be (N, D) tokens or (D,) pooled, "
                    f"got shape {states.shape}"
                )
            if mask is not None:
                if states.ndim != 2 or mask.shape != (states.shape[0],):
                    raise ValueError(
                        f"FeatureTap.{name}_mask shape {mask.shape} does not match "
                        f"{name} tokens {states.shape}"
                    )
                if not mask.any():
                    raise ValueError(f"FeatureTap.{name}_mask has no valid token")

    @classmethod
    def empty(cls) -> FeatureTap:
        """The tap of a policy without a backbone: nothing for the estimator to read."""
        return cls()

    @property
    def is_empty(self) -> bool:
        return self.visual is None and self.language is None
