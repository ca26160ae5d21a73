"""Typed, frozen configuration of the VLAConf estimator (paper Sections IV-B to IV-D).

Every default carries the reason it was chosen. Widths are numbers of features;
steps are control steps (1-based, as in the paper).
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, fields
from typing import Any, Literal

Aggregate = Literal["mean", "max"]


@dataclass(frozen=True, kw_only=True)
class HeadConfig:
    """Shapes of the feature encoder, step encoder, CFN head and random prior."""

    # Pooled visual summary h^v width (D_v); 0 = the tap carries no visual stream.
    visual_dim: int
    # Pooled language summary h^l width (D_l); 0 = no language stream.
    language_dim: int
    # Proprioceptive vector x_k width (joint positions + gripper for the FR3: 8).
    proprio_dim: int
    # E_x width: proprio is a handful of numbers (8 on the FR3); 32 keeps it from
    # dominating z_k.
    state_hidden: int = 32
    # M_mix hidden width. Its first layer reads the whole pooled input and dominates
    # the fast path's memory traffic (2 branches x 64 x (D_v + D_l) floats); 64 keeps
    # the batch-1 step near 40 us at 2 x 256 inputs (128 costs ~6 us more per step).
    mix_hidden: int = 64
    # z_k width: 64 is plenty for a support estimate (the paper does not give it)
    # and keeps the batch-1 step cheap.
    feature_dim: int = 64
    # h_k width after W_proj = Linear -> LN -> Tanh (paper); same reason as feature_dim.
    proj_dim: int = 64
    # K, the step normalisation horizon: the paper uses 256 for both backbones.
    step_horizon: int = 256
    # Emb(k_hat) width: 32 distinguishes 256 phases; the paper does not give it.
    step_embed_dim: int = 32
    # A_cond width (two-layer MLP on psi_k = [e_k; k_bar]); it is tabulated per k_hat
    # in the fast path, so its width costs nothing online.
    cond_hidden: int = 64
    # q_phi hidden width (two-layer coin head); 64 = d, no bottleneck before the codes.
    head_hidden: int = 64
    # d, the Rademacher coin dimension: the paper uses 64.
    coin_dim: int = 64
    # False gives VLAConf-NoStep, the paper's ablation (no step encoder, no FiLM/gate).
    use_step: bool = True
    # The CFN reference's frozen random prior network; FACTS.md: without it
    # nothing makes off-support inputs score high. False only for the ablation.
    use_prior: bool = True
    # Seed of the prior network's random weights (it is never trained).
    prior_seed: int = 0

    def __post_init__(self) -> None:
        for f in fields(self):
            value = getattr(self, f.name)
            if isinstance(value, bool) or not isinstance(value, int):
                continue
            floor = 0 if f.name in ("visual_dim", "language_dim", "prior_seed") else 1
            if value < floor:
                raise ValueError(f"HeadConfig.{f.name} must be >= {floor}, got {value}")
        if self.step_horizon < 2:
            raise ValueError("HeadConfig.step_horizon must be >= 2 (k_bar divides by K-1)")
        if self.visual_dim + self.language_dim + self.proprio_dim == 0:
            raise ValueError("HeadConfig needs at least one input stream")

    @property
    def input_dim(self) -> int:
        """Width of the raw concatenated input [h^v; h^l; x]."""
        return self.visual_dim + self.language_dim + self.proprio_dim


@dataclass(frozen=True, kw_only=True)
class TrainConfig:
    """Optimisation of the CFN head on successful demonstration steps."""

    # The paper trains "for the same number of optimization steps" everywhere.
    steps: int = 3000
    # Mini-batch of step samples; 256 keeps one step ~ms on two CPU cores.
    batch_size: int = 256
    # AdamW (paper); 1e-3 is the usual rate for small MLP heads.
    lr: float = 1e-3
    # Mild decoupled weight decay: larger values shrink the coin means and bias s_k.
    weight_decay: float = 1e-4
    # Seeds the head's initialisation and batch order (the codes are hash-derived).
    seed: int = 0
    # Largest std floor for input normalisation: constant features must not blow up.
    std_floor: float = 1e-3

    def __post_init__(self) -> None:
        if self.steps < 1 or self.batch_size < 1:
            raise ValueError("TrainConfig.steps and batch_size must be >= 1")
        if self.lr <= 0 or self.weight_decay < 0 or self.std_floor <= 0:
            raise ValueError("TrainConfig.lr, std_floor must be > 0 and weight_decay >= 0")


@dataclass(frozen=True, kw_only=True)
class PlattParams:
    """h(u) = sigmoid(-a * u + b), a >= 0 (paper Sec. IV-D)."""

    a: float
    b: float

    def __post_init__(self) -> None:
        if not self.a >= 0.0:
            raise ValueError(f"PlattParams.a must be >= 0, got {self.a}")


@dataclass(frozen=True, kw_only=True)
class Calibration:
    """The calibration maps stored with a checkpoint.

    pre: maps u_1 = s_1 (pre-execution); online: maps the online aggregate.
    """

    pre: PlattParams | None = None
    online: PlattParams | None = None
    # Paper: "the main scalar online results use max aggregation".
    aggregate: Aggregate = "max"


def to_dict(obj: Any) -> dict[str, Any]:
    """A dataclass as a JSON-ready dict."""
    return asdict(obj)
