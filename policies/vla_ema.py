"""An exponential moving average of the built-in VLA's weights: what its checkpoint deploys.

Flow-matching and diffusion policies are usually run from an average of their recent
weights rather than the last optimiser step's: the last step carries the noise of one
batch, and in closed loop a chunk's small bias compounds over a whole episode. The shadow
copy is updated after every optimiser step,

    w_ema <- d * w_ema + (1 - d) * w,   d = min(decay, (1 + n) / (10 + n)),

n the number of updates so far: the warm-up lets the average follow the fast early
training instead of dragging the random initialisation along (at n = 3,000, d = 0.997,
an average over the last ~330 steps). Updating costs one lerp per parameter tensor, well
under 1 % of a training step.
"""

from __future__ import annotations

import copy

import torch

from .vla_model import VLAModel


class WeightAverage:
    """The averaged copy of `model` (in eval mode, no gradients). decay in [0, 1)."""

    def __init__(self, model: VLAModel, decay: float, *, updates: int = 0) -> None:
        if not 0.0 <= decay < 1.0:
            raise ValueError(f"EMA decay must be in [0, 1), got {decay}")
        self.decay = decay
        self.updates = updates
        self.model = copy.deepcopy(model).eval()
        for p in self.model.parameters():
            p.requires_grad_(False)

    def rate(self) -> float:
        """The decay d the next update uses."""
        n = self.updates
        return min(self.decay, (1.0 + n) / (10.0 + n))

    @torch.no_grad()
    def update(self, model: VLAModel) -> None:
        """Move the average towards `model`'s current parameters (same architecture)."""
        d = self.rate()
        for avg, live in zip(self.model.parameters(), model.parameters(), strict=True):
            avg.lerp_(live.detach(), 1.0 - d)
        self.updates += 1
