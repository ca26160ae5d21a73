"""The built-in VLA: a small flow-matching vision-language-action model in torch.

Tokens (batch B, width D = `d_model`):
  visual: a 4-conv stride-2 stem turns a (B, 3, S, S) image in [0, 1] (S = `image_size`,
    128 by default) into (S/16)^2 patch tokens (64 at 128x128);
  language: a learned embedding over a word vocabulary (built from the shipped task
    instructions and paraphrases, `vlaconf.policies.vla_vocab`), `max_words` tokens with a
    validity mask (unknown words map to <unk>, padding is masked out of attention);
  proprio: one token from the normalised state (q1..q7, gripper width).
The trunk is a pre-norm transformer encoder over [visual | language | proprio]; its
output at `tap_layer` (0 = embeddings, L = last layer) is what `FeatureTap` exposes.
The action head is an MLP velocity field v(x_t, t | context) over the flattened,
normalised (H, 8) action chunk (rectified flow: x_t = (1 - t) noise + t x, target
v = x - noise); sampling integrates N Euler steps from t = 0 (noise) to 1.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, fields
from typing import Any

import torch
from torch import Tensor, nn

STATE_DIM = 8
ACTION_DIM = 8


@dataclass(frozen=True, kw_only=True)
class VLAConfig:
    """Model shape. `chunk`: H rows per action chunk; `tap_layer` in 0..n_layers."""

    image_size: int = 128
    stem_channels: tuple[int, ...] = (32, 64, 128)
    d_model: int = 256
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

    def __post_init__(self) -> None:
        if self.image_size % 16:
            raise ValueError(f"image_size must be a multiple of 16, got {self.image_size}")
        if len(self.stem_channels) != 3:
            raise ValueError("stem_channels must list the first 3 conv widths")
        if not 0 <= self.tap_layer <= self.n_layers:
            raise ValueError(f"tap_layer {self.tap_layer} not in 0..{self.n_layers}")
        if self.d_model % self.n_heads:
            raise ValueError("d_model must be divisible by n_heads")

    @property
    def n_visual(self) -> int:
        return (self.image_size // 16) ** 2

    def to_json(self) -> dict[str, Any]:
        d = asdict(self)
        d["stem_channels"] = list(self.stem_channels)
        return d

    @classmethod
    def from_json(cls, d: dict[str, Any]) -> VLAConfig:
        names = {f.name for f in fields(cls)}
        unknown = sorted(set(d) - names)
        if unknown:
            raise ValueError(f"unknown model field {unknown[0]!r}")
        kw = dict(d)
        if "stem_channels" in kw:
            kw["stem_channels"] = tuple(kw["stem_channels"])
        return cls(**kw)


@dataclass(frozen=True)
class TrunkOutput:
    """context: (B, 2D) head conditioning; visual, language: (B, N, D) states at the tap
    layer; language_mask: (B, N_l) bool, True = valid word."""

    context: Tensor
    visual: Tensor
    language: Tensor
    language_mask: Tensor


def _time_embedding(t: Tensor, dim: int) -> Tensor:
    """Sinusoidal embedding of flow time t in [0, 1]: (B,) -> (B, dim)."""
    half = dim // 2
    freqs = torch.exp(-math.log(10000.0) * torch.arange(half, device=t.device) / half)
    ang = (t.float() * 1000.0)[:, None] * freqs[None, :]
    return torch.cat([ang.sin(), ang.cos()], dim=-1)


class VLAModel(nn.Module):
    """Trunk + flow-matching head. Inputs are already normalised (see `vla_data`)."""

    def __init__(self, cfg: VLAConfig):
        super().__init__()
        self.cfg = cfg
        d = cfg.d_model
        c1, c2, c3 = cfg.stem_channels
        layers: list[nn.Module] = []
        for cin, cout in ((3, c1), (c1, c2), (c2, c3)):
            layers += [nn.Conv2d(cin, cout, 4, stride=2, padding=1), nn.GroupNorm(8, cout),
                       nn.GELU()]
        layers.append(nn.Conv2d(c3, d, 4, stride=2, padding=1))
        self.stem = nn.Sequential(*layers)
        self.visual_pos = nn.Parameter(torch.randn(1, cfg.n_visual, d) * 0.02)
        self.word_emb = nn.Embedding(cfg.vocab_size, d)
        self.word_pos = nn.Parameter(torch.randn(1, cfg.max_words, d) * 0.02)
        self.proprio = nn.Linear(STATE_DIM, d)
        self.type_emb = nn.Parameter(torch.randn(3, d) * 0.02)
        self.layers = nn.ModuleList(
            nn.TransformerEncoderLayer(d, cfg.n_heads, d * cfg.ff_mult, cfg.dropout,
                                       activation="gelu", batch_first=True, norm_first=True)
            for _ in range(cfg.n_layers))
        self.final_norm = nn.LayerNorm(d)
        flat = cfg.chunk * ACTION_DIM
        head: list[nn.Module] = []
        width = flat + cfg.time_dim + 2 * d
        for _ in range(cfg.head_layers - 1):
            head += [nn.Linear(width, cfg.head_hidden), nn.GELU()]
            width = cfg.head_hidden
        head.append(nn.Linear(width, flat))
        self.head = nn.Sequential(*head)

    def trunk(self, image: Tensor, words: Tensor, word_mask: Tensor, state: Tensor) -> TrunkOutput:
        """image (B, 3, S, S) float in [0, 1]; words (B, W) int64; word_mask (B, W) bool;
        state (B, 8) normalised. One pass; the tap is read from the same pass."""
        cfg = self.cfg
        v = self.stem(image * 2.0 - 1.0).flatten(2).transpose(1, 2) + self.visual_pos
        w = self.word_emb(words) + self.word_pos[:, : words.shape[1]]
        p = self.proprio(state)[:, None, :]
        x = torch.cat([v + self.type_emb[0], w + self.type_emb[1], p + self.type_emb[2]], dim=1)
        nv, nw = v.shape[1], w.shape[1]
        valid = torch.cat([torch.ones(x.shape[0], nv, dtype=torch.bool, device=x.device),
                           word_mask,
                           torch.ones(x.shape[0], 1, dtype=torch.bool, device=x.device)], dim=1)
        pad = ~valid
        tapped = x
        for i, layer in enumerate(self.layers):
            x = layer(x, src_key_padding_mask=pad)
            if i + 1 == cfg.tap_layer:
                tapped = x
        x = self.final_norm(x)
        context = torch.cat([x[:, :nv].mean(dim=1), x[:, -1]], dim=-1)
        return TrunkOutput(context=context, visual=tapped[:, :nv],
                           language=tapped[:, nv: nv + nw], language_mask=word_mask)

    def velocity(self, x_t: Tensor, t: Tensor, context: Tensor) -> Tensor:
        """x_t (B, H, 8) noisy normalised chunk; t (B,) in [0, 1]; context (B, 2D) -> (B, H, 8)."""
        b = x_t.shape[0]
        h = torch.cat([x_t.reshape(b, -1), _time_embedding(t, self.cfg.time_dim).to(x_t.dtype),
                       context.to(x_t.dtype)], dim=-1)
        out: Tensor = self.head(h)
        return out.reshape(b, self.cfg.chunk, ACTION_DIM)

    def loss(self, image: Tensor, words: Tensor, word_mask: Tensor, state: Tensor,
             actions: Tensor, action_valid: Tensor, generator: torch.Generator | None = None
             ) -> Tensor:
        """Flow-matching MSE. actions (B, H, 8) normalised; action_valid (B, H) bool marks
        rows inside the episode (padding rows past the end are down-weighted, not dropped:
        they repeat the last action, i.e. 'stay')."""
        ctx = self.trunk(image, words, word_mask, state).context
        b = actions.shape[0]
        noise = torch.randn(actions.shape, generator=generator, device=actions.device)
        t = torch.rand(b, generator=generator, device=actions.device)
        x_t = (1 - t[:, None, None]) * noise + t[:, None, None] * actions
        err = (self.velocity(x_t, t, ctx).float() - (actions - noise)) ** 2
        weight = torch.where(action_valid, 1.0, 0.5)[:, :, None]
        return (err * weight).sum() / (weight.sum() * ACTION_DIM)

    @torch.no_grad()
    def sample(self, context: Tensor, steps: int, generator: torch.Generator | None = None
               ) -> Tensor:
        """Integrate the velocity field from noise: context (B, 2D) -> (B, H, 8) normalised."""
        b = context.shape[0]
        x = torch.randn((b, self.cfg.chunk, ACTION_DIM), generator=generator,
                        device=context.device)
        dt = 1.0 / steps
        for k in range(steps):
            t = torch.full((b,), k * dt, device=context.device)
            x = x + dt * self.velocity(x, t, context)
        return x
