"""The simulated L515's image model: intrinsics, Z16 depth, sensor noise and dropout.

Pure functions on rendered images, so the same processing runs on a MuJoCo
render here and is testable without a renderer. Units: depth in metres before
quantisation, Z16 counts of `DEPTH_SCALE` after; colour uint8 RGB.

Noise model (a LiDAR-like sensor, seeded per frame so an episode replays exactly):
- depth: Gaussian with std `depth_std_m + depth_std_rel * z` [m], then Z16 rounding;
- dropout: a fraction of depth pixels return nothing (0), plus everything closer than
  `MIN_RANGE` or beyond the Z16 range;
- colour: Gaussian per-pixel noise in counts, clipped to 0..255.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import cv2
import numpy as np
import numpy.typing as npt

DEPTH_SCALE = 0.00025  # [m per count] the L515's depth unit (not the D400's 0.001)
MIN_RANGE = 0.25  # [m] the L515's minimum range


@dataclass(frozen=True, kw_only=True)
class Intrinsics:
    """Pinhole intrinsics as `pyrealsense2.intrinsics` exposes them (pixels).

    model "none": no distortion (MuJoCo renders an ideal pinhole); the real L515 colour
    stream reports Brown-Conrady with near-zero coefficients.
    """

    width: int
    height: int
    fx: float
    fy: float
    ppx: float
    ppy: float
    model: str = "none"
    coeffs: tuple[float, float, float, float, float] = (0.0, 0.0, 0.0, 0.0, 0.0)


@dataclass(frozen=True, kw_only=True)
class NoiseModel:
    rgb_std: float = 0.0  # [counts]
    depth_std_m: float = 0.0  # [m]
    depth_std_rel: float = 0.0  # [m per m of range]
    dropout: float = 0.0  # fraction of depth pixels with no return

    @property
    def active(self) -> bool:
        return self.rgb_std > 0 or self.depth_std_m > 0 or self.depth_std_rel > 0 or self.dropout > 0


def pinhole(width: int, height: int, fovy_deg: float) -> Intrinsics:
    """Intrinsics of a MuJoCo camera with vertical field of view `fovy_deg` at this size."""
    f = (height / 2) / math.tan(math.radians(fovy_deg) / 2)
    return Intrinsics(width=width, height=height, fx=f, fy=f, ppx=width / 2, ppy=height / 2)


def to_z16(depth_m: npt.NDArray[np.floating]) -> npt.NDArray[np.uint16]:
    """Metres to L515 Z16 counts; 0 marks no return (too close or beyond range)."""
    counts = np.round(depth_m / DEPTH_SCALE)
    valid = (depth_m >= MIN_RANGE) & (counts <= np.iinfo(np.uint16).max)
    return np.where(valid, counts, 0).astype(np.uint16)


def resize_rgb(rgb: npt.NDArray[np.uint8], width: int, height: int) -> npt.NDArray[np.uint8]:
    if rgb.shape[:2] == (height, width):
        return rgb
    return np.asarray(cv2.resize(rgb, (width, height), interpolation=cv2.INTER_LINEAR), np.uint8)


def resize_depth(depth: npt.NDArray[np.floating], width: int, height: int) -> npt.NDArray[np.floating]:
    """Nearest neighbour: interpolating depth invents surfaces between foreground and background."""
    if depth.shape[:2] == (height, width):
        return depth
    return np.asarray(cv2.resize(depth, (width, height), interpolation=cv2.INTER_NEAREST))


BANK_MARGIN = 64  # [px] the bank is this much larger than a frame: offsets pick the window


class NoiseBank:
    """Standard-normal and uniform fields for one frame size, drawn once per episode.

    Each frame takes a window of the bank at offsets drawn from its own seeded stream:
    every pixel is still N(0, 1) (or U(0, 1)), at a few ms per 1280 x 720 frame instead
    of the ~150 ms that fresh draws cost on this CPU. Consecutive frames use different
    windows, so the noise is not frozen on the image.
    """

    def __init__(self, height: int, width: int, rng: np.random.Generator):
        shape = (height + BANK_MARGIN, width + BANK_MARGIN)
        self.size = (height, width)
        self.rgb = rng.standard_normal((*shape, 3), dtype=np.float32)
        self.depth = rng.standard_normal(shape, dtype=np.float32)
        self.uniform = rng.random(shape, dtype=np.float32)
        self._rgb_counts: tuple[float, npt.NDArray[np.int16]] | None = None

    def rgb_counts(self, std: float) -> npt.NDArray[np.int16]:
        """The colour field scaled to `std` and rounded to counts (integer adds are cheap)."""
        if self._rgb_counts is None or self._rgb_counts[0] != std:
            self._rgb_counts = (std, np.round(self.rgb * np.float32(std)).astype(np.int16))
        return self._rgb_counts[1]

    def window(self, field: npt.NDArray[Any], rng: np.random.Generator) -> npt.NDArray[Any]:
        dy, dx = rng.integers(0, BANK_MARGIN, size=2)
        h, w = self.size
        return field[dy:dy + h, dx:dx + w]


def apply_noise(rgb: npt.NDArray[np.uint8], depth_m: npt.NDArray[np.floating] | None,
                noise: NoiseModel, rng: np.random.Generator, bank: NoiseBank | None = None
                ) -> tuple[npt.NDArray[np.uint8], npt.NDArray[np.uint16] | None]:
    """Noisy colour and Z16 depth (depth None stays None); `bank` makes it cheap (see above)."""
    h, w = rgb.shape[:2]
    if bank is None or bank.size != (h, w):
        bank = NoiseBank(h, w, rng)
    if noise.rgb_std > 0:
        jitter = bank.window(bank.rgb_counts(noise.rgb_std), rng)
        rgb = np.clip(rgb.astype(np.int16) + jitter, 0, 255).astype(np.uint8)
    if depth_m is None:
        return rgb, None
    d = depth_m.astype(np.float32)
    if noise.depth_std_m > 0 or noise.depth_std_rel > 0:
        std = np.float32(noise.depth_std_m) + np.float32(noise.depth_std_rel) * d
        d = d + bank.window(bank.depth, rng) * std
    z16 = to_z16(d)
    if noise.dropout > 0:
        z16[bank.window(bank.uniform, rng) < noise.dropout] = 0
    return rgb, z16
