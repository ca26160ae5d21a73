"""The `Policy` protocol: an observation in, an action chunk and the backbone's features out.

Actions are absolute joint targets: an (H, 8) float array, columns q1..q7 [rad]
and gripper closure in [0, 1] (1 = closed), row i meant for the control step i
steps after the observation was taken, at the control rate the policy was
trained for. `infer` is synchronous and may be slow; the control loop runs it off
the loop and keeps executing the previous chunk meanwhile.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Protocol, runtime_checkable

import numpy as np
import numpy.typing as npt

from vlaconf.confidence.tap import FeatureTap

ACTION_DIM = 8  # 7 joint targets + gripper closure


@dataclass(frozen=True, kw_only=True)
class Observation:
    """What a policy sees at one control step.

    q, dq: (7,) [rad, rad/s]; gripper_width [m]; images: camera name -> (H, W, 3)
    uint8; depth: camera name -> (H, W) uint16 Z16 counts; step: control step index
    within the episode (0-based); timestamp [s] on the robot's clock.
    """

    q: npt.NDArray[np.float64]
    dq: npt.NDArray[np.float64]
    gripper_width: float
    gripper_command: float
    instruction: str
    step: int
    timestamp: float
    images: dict[str, npt.NDArray[np.uint8]] = field(default_factory=dict)
    depth: dict[str, npt.NDArray[np.uint16]] = field(default_factory=dict)
    # Privileged simulator state taken with the observation (sim only; empty on hardware).
    # Scripted experts read it here, never from the live world: inference runs off the loop
    # while physics advances, so a live read would be torn and nondeterministic.
    sim_state: dict[str, npt.NDArray[np.float64]] = field(default_factory=dict)
    # The last joint target the loop sent (after the supervisor) [rad], None before the first
    # one or after a hold: planners continue from it rather than from the lagging measured q.
    commanded_q: npt.NDArray[np.float64] | None = None

    @property
    def state(self) -> npt.NDArray[np.float32]:
        """The proprio vector recorded and fed to estimators: q (7) and gripper width (1)."""
        return np.concatenate([self.q, [self.gripper_width]]).astype(np.float32)


class RemotePolicyError(RuntimeError):
    """A remote policy gave no usable action chunk (disconnect, timeout, malformed reply);
    nothing from this request may be executed. The loop holds and alerts rather than abort."""


@dataclass(frozen=True, kw_only=True)
class PolicyOutput:
    """actions: (H, 8); features: the frozen backbone's states (empty without a backbone)."""

    actions: npt.NDArray[np.float64]
    features: FeatureTap = field(default_factory=FeatureTap.empty)

    def __post_init__(self) -> None:
        a = self.actions
        if a.ndim != 2 or a.shape[1] != ACTION_DIM or a.shape[0] < 1:
            raise ValueError(f"PolicyOutput.actions must be (H, {ACTION_DIM}), got {a.shape}")


@dataclass(frozen=True, kw_only=True)
class PolicyMetadata:
    """name; chunk: H rows per chunk; control_hz: the rate the chunk's rows are meant for;
    uses_images: whether `infer` reads `Observation.images` (the loop skips rendering if not)."""

    name: str
    chunk: int
    control_hz: float
    uses_images: bool


@runtime_checkable
class Policy(Protocol):
    @property
    def metadata(self) -> PolicyMetadata: ...

    def reset(self, *, instruction: str, seed: int) -> None: ...

    def infer(self, obs: Observation) -> PolicyOutput: ...
