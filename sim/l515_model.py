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


def apply_noise(rgb: npt.NDArray[np.uint8], depth_m: npt.NDArray[np.floating] | None,
                noise: NoiseModel, rng: np.random.Generator
                ) -> tuple[npt.NDArray[np.uint8], npt.NDArray[np.uint16] | None]:
    """Noisy colour and Z16 depth (depth None stays None)."""
    if noise.rgb_std > 0:
        jitter = rng.normal(0.0, noise.rgb_std, size=rgb.shape)
        rgb = np.clip(rgb.astype(np.float32) + jitter, 0, 255).astype(np.uint8)
    if depth_m is None:
        return rgb, None
    d = depth_m.astype(np.float64)
    if noise.depth_std_m > 0 or noise.depth_std_rel > 0:
        d = d + rng.normal(0.0, 1.0, size=d.shape) * (noise.depth_std_m + noise.depth_std_rel * d)
    z16 = to_z16(d)
    if noise.dropout > 0:
        z16[rng.random(size=z16.shape) < noise.dropout] = 0
    return rgb, z16
