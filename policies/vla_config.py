"""`VLAConfig`: the built-in VLA's shape, validated on construction and stored in the
checkpoint header (`to_json` / `from_json`); the model itself is `vla_model.VLAModel`."""

from __future__ import annotations

from dataclasses import asdict, dataclass, fields
from typing import Any

STATE_DIM = 8  # joint_delta action space: q1..q7, gripper width
ACTION_DIM = 8
ACTION_SPACES = ("joint_delta", "tcp_delta")
# The head context's learned parts, d_model wide each, in `VLAModel.trunk`'s order.
LEARNED_PARTS = ("visual", "proprio", "keypoints")


def check_learned_parts(parts: tuple[str, ...]) -> None:
    """Raise ValueError naming any of `parts` that is not one of LEARNED_PARTS."""
    unknown = sorted(set(parts) - set(LEARNED_PARTS))
    if unknown:
        raise ValueError(f"context_keep {unknown}: not learned parts {list(LEARNED_PARTS)}")


@dataclass(frozen=True, kw_only=True)
class VLAConfig:
    """Model shape. `chunk`: H rows per action chunk; `tap_layer` in 0..n_layers."""

    # 64 px, 8 px patches: 64 visual tokens. On two CPU cores the training rate, not the
    # resolution, limited the 128 px / 16 px model (FACTS.md): at 64 px the cup is still
    # a 3 x 5 px blob, which the keypoints locate to well under a pixel.
    image_size: int = 64
    patch: int = 8  # 8 or 16 px: stride-2 conv blocks of `stem_channels`, then one to d_model
    stem_channels: tuple[int, ...] = (32, 64)
    d_model: int = 128  # 2.2x the training rate of d = 256 on two cores
    n_layers: int = 4
    n_heads: int = 4
    ff_mult: int = 4
    vocab_size: int = 64
    max_words: int = 16
    chunk: int = 16
    head_hidden: int = 512
    head_layers: int = 3
    time_dim: int = 64
    tap_layer: int = 4
    dropout: float = 0.0
    # Spatial-softmax keypoints over the first stem block's stride-2 feature map (0 = off).
    # The expected (x, y) of each learned map localises objects to a fraction of a cell;
    # mean-pooled tokens alone could not place the gripper on a 7 cm cup from a few
    # thousand demo frames (2 % success). They enter the head's context only.
    keypoints: int = 32
    # "tcp_delta" (v3): proprio adds the TCP pose and chunks are TCP motions relative to it
    # (`vla_kinematics`); "joint_delta" (v2): joint states, joint-delta chunks.
    action_space: str = "tcp_delta"
    # Task key points the first keypoints are trained to locate (auxiliary loss from the
    # demos' observation.environment_state; 0 = off). Unused at inference.
    aux_points: int = 4
    # Input size [px] of a separate keypoint stem (0 = keypoints from the token stem's first
    # block at image_size). At 128 px the stride-2 keypoint map is 64 x 64 cells, 3 cm of
    # table each instead of 6 cm at 64 px; the token stem then sees the input 2x2-averaged.
    keypoint_image: int = 128
    # Dilations of the keypoint stem's 3 x 3 convs after its stride-2 block, 16 channels each
    # at 64 x 64 cells. (1,): an 8 px receptive field at 128 px, enough for a coloured cup
    # blob but not for a towel's corner or the knob on a lid, which need the shape around
    # them (a 2026-12-21 multi-task checkpoint placed them 2-8 cm off on in-distribution
    # frames); (1, 2, 4): 32 px, about a quarter of the image.
    keypoint_dilations: tuple[int, ...] = (1,)
    # Dilations of 3 x 3 convs on a coarse branch: a stride-2 conv from the 64 x 64 map to
    # 32 x 32 cells, these convs (16 channels), then bilinear upsampling added to the fine
    # map before the keypoint maps (() = off). A conv there costs a quarter of one at
    # 64 x 64: (1,) + coarse (1, 2, 4) reach as far as (1, 2, 4, 8), a training step 1.3x
    # faster, and placed every key point but the pot closer (docs/policy_runs.md).
    keypoint_coarse_dilations: tuple[int, ...] = ()
    # The head's context also gets the predicted key points and the normalised proprio
    # as they are: the experts move the TCP towards an object, a difference of the two
    # that an MLP forms from raw coordinates far more easily than from 32 embedded
    # keypoints and a transformer state (v3 runs: 0.6 cm median localisation on demo
    # frames, yet the arm stopped 5-10 cm from the cup).
    aux_in_context: bool = False
    # A linear read-out of the head's learned context (pooled visual tokens, proprio token,
    # keypoint projection) is trained to give each key point minus the TCP position
    # (`VLAModel.relative_loss`). That context, which the head acts on, placed the cup to
    # 0.7 cm of the hand and the duck only to 4 cm (z1's ridge probe), while the head
    # followed little of the points it was handed: the true ones bought z1's duck nothing
    # and f1's two seeds in 20 (docs/policy_runs.md).
    relative_points: bool = False

    def __post_init__(self) -> None:
        if self.aux_in_context and not self.aux_points:
            raise ValueError("aux_in_context needs aux_points > 0")
        if self.relative_points and (not self.aux_points or self.action_space != "tcp_delta"):
            raise ValueError("relative_points needs aux_points > 0 and the tcp_delta action "
                             "space (its proprio holds the TCP position)")
        object.__setattr__(self, "keypoint_dilations", tuple(self.keypoint_dilations))  # JSON: a list
        object.__setattr__(self, "keypoint_coarse_dilations", tuple(self.keypoint_coarse_dilations))
        if not self.keypoint_dilations or any(d < 1 for d in self.keypoint_dilations):
            raise ValueError(f"keypoint_dilations must be one or more positive integers, "
                             f"got {self.keypoint_dilations}")
        if any(d < 1 for d in self.keypoint_coarse_dilations):
            raise ValueError(f"keypoint_coarse_dilations must be positive integers, "
                             f"got {self.keypoint_coarse_dilations}")
        if (self.keypoint_dilations != (1,) or self.keypoint_coarse_dilations) and not self.keypoint_image:
            raise ValueError("keypoint_dilations and keypoint_coarse_dilations shape the separate "
                             "keypoint stem: they need keypoint_image > 0")
        if self.keypoint_image and (self.keypoint_image % self.image_size or not self.keypoints):
            raise ValueError(f"keypoint_image {self.keypoint_image} must be a multiple of "
                             f"image_size {self.image_size}, with keypoints > 0")
        if self.action_space not in ACTION_SPACES:
            raise ValueError(f"action_space must be one of {ACTION_SPACES}, got {self.action_space!r}")
        if self.aux_points and not self.keypoints:
            raise ValueError("aux_points needs keypoints > 0 (the auxiliary head reads them)")
        if self.patch not in (8, 16):
            raise ValueError(f"patch must be 8 or 16, got {self.patch}")
        if self.image_size % self.patch:
            raise ValueError(f"image_size must be a multiple of patch {self.patch}, "
                             f"got {self.image_size}")
        want = 2 if self.patch == 8 else 3
        if len(self.stem_channels) != want:
            raise ValueError(f"stem_channels must list {want} conv widths for patch {self.patch}")
        if not 0 <= self.tap_layer <= self.n_layers:
            raise ValueError(f"tap_layer {self.tap_layer} not in 0..{self.n_layers}")
        if self.d_model % self.n_heads:
            raise ValueError("d_model must be divisible by n_heads")

    @property
    def input_size(self) -> int:
        """Side [px] of the square image the model takes."""
        return self.keypoint_image or self.image_size

    @property
    def state_dim(self) -> int:
        return 20 if self.action_space == "tcp_delta" else STATE_DIM

    @property
    def action_dim(self) -> int:
        """Columns of a chunk row: 7 (TCP motion + closure) or 8 (joint deltas + closure)."""
        return 7 if self.action_space == "tcp_delta" else ACTION_DIM

    @property
    def n_visual(self) -> int:
        return (self.image_size // self.patch) ** 2

    def to_json(self) -> dict[str, Any]:
        d = asdict(self)
        d["stem_channels"] = list(self.stem_channels)
        d["keypoint_dilations"] = list(self.keypoint_dilations)
        d["keypoint_coarse_dilations"] = list(self.keypoint_coarse_dilations)
        return d

    @classmethod
    def from_json(cls, d: dict[str, Any]) -> VLAConfig:
        names = {f.name for f in fields(cls)}
        unknown = sorted(set(d) - names)
        if unknown:
            raise ValueError(f"unknown model field {unknown[0]!r}")
        # Fields added with v3 whose defaults changed: a header without them is a v2 model.
        kw = {"action_space": "joint_delta", "aux_points": 0, "keypoint_image": 0, **d}
        if "stem_channels" in kw:
            kw["stem_channels"] = tuple(kw["stem_channels"])
        return cls(**kw)
