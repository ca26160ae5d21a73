"""The built-in VLA: a small flow-matching vision-language-action model in torch.

Tokens (batch B, width D = `d_model`):
  visual: a stem of stride-2 convs turns a (B, 3, S, S) image in [0, 1] (S = `image_size`,
    64 by default) into (S/P)^2 patch tokens (P = `patch`; 64 tokens at 64 px, P = 8);
  keypoints: a spatial softmax over the first conv's stride-2 map gives K expected
    (x, y) positions, embedded into the head's context (not a trunk token);
  language: a learned embedding over a word vocabulary (built from the shipped task
    instructions and paraphrases, `vlaconf.policies.vla_vocab`), `max_words` tokens with a
    validity mask (unknown words map to <unk>, padding is masked out of attention);
  proprio: one token from the normalised state (q1..q7, gripper width; with the
    tcp_delta action space also the TCP pose and its lag behind the command, 20 values).
The trunk is a pre-norm transformer encoder over [visual | language | proprio]; its
output at `tap_layer` (0 = embeddings, L = last layer) is what `FeatureTap` exposes.
The action head is an MLP velocity field v(x_t, t | context) over the flattened,
normalised (H, A) action chunk (A = 8 joint deltas + closure, or 7 TCP motion + closure;
rectified flow: x_t = (1 - t) noise + t x, target v = x - noise); sampling integrates N
Euler steps from t = 0 (noise) to 1. With `aux_points`, a small head regresses the task's
key points from the keypoint coordinates during training (an auxiliary loss only).
"""

from __future__ import annotations

import itertools
import math
from dataclasses import dataclass

import torch
from torch import Tensor, nn

# Re-exported: the model's shape lives in vla_config.py, imported from here by most callers.
from .vla_config import ACTION_DIM as ACTION_DIM
from .vla_config import ACTION_SPACES as ACTION_SPACES
from .vla_config import LEARNED_PARTS as LEARNED_PARTS
from .vla_config import STATE_DIM as STATE_DIM
from .vla_config import VLAConfig as VLAConfig
from .vla_config import check_learned_parts as check_learned_parts


@dataclass(frozen=True)
class TrunkOutput:
    """context: (B, C) head conditioning (mean visual state, proprio state and, with
    keypoints, their embedding: C = 3D, else 2D); visual, language: (B, N, D) states at the tap
    layer; language_mask: (B, N_l) bool, True = valid word."""

    context: Tensor
    visual: Tensor
    language: Tensor
    language_mask: Tensor
    keypoint_xy: Tensor | None = None  # (B, 2K) in [-1, 1]; None without keypoints
    key_points: Tensor | None = None  # (B, 3 * aux_points) predicted, normalised


# Unit [m] of the relative read-out's targets: the hand-object offsets the head acts on
# are centimetres to a few decimetres.
RELATIVE_SCALE = 0.1


def key_point_loss(pred: Tensor, env: Tensor) -> Tensor:
    """Mean squared error over the finite entries of `env` (B, 3 * aux_points), normalised
    key points with NaN where a task has fewer points; 0 when none is finite."""
    pred = pred.float()
    have = torch.isfinite(env)
    if not bool(have.any()):
        return pred.sum() * 0.0
    diff = torch.where(have, pred - torch.nan_to_num(env), torch.zeros_like(pred))
    return (diff ** 2).sum() / have.sum()


def _time_embedding(t: Tensor, dim: int) -> Tensor:
    """Sinusoidal embedding of flow time t in [0, 1]: (B,) -> (B, dim)."""
    half = dim // 2
    freqs = torch.exp(-math.log(10000.0) * torch.arange(half, device=t.device) / half)
    ang = (t.float() * 1000.0)[:, None] * freqs[None, :]
    return torch.cat([ang.sin(), ang.cos()], dim=-1)


def _nhwc(x: Tensor) -> Tensor:
    """The conv stems run channels-last: oneDNN's CPU convs take it without reordering, and
    the dilated keypoint stem's forward and backward ran in half the time (1037 -> 494 ms for
    96 frames at 128 px on two AVX2 cores, 2026-12-23); the values are the same up to
    float rounding."""
    return x.contiguous(memory_format=torch.channels_last)


def _block(cin: int, cout: int, groups: int = 8) -> list[nn.Module]:
    """A stride-2 4 x 4 conv halving the map's side, then GroupNorm and GELU."""
    return [nn.Conv2d(cin, cout, 4, stride=2, padding=1), nn.GroupNorm(groups, cout), nn.GELU()]


def _dilated(ch: int, dilation: int) -> list[nn.Module]:
    """A 3 x 3 conv keeping the map's size, then GroupNorm and GELU."""
    return [nn.Conv2d(ch, ch, 3, padding=dilation, dilation=dilation), nn.GroupNorm(4, ch), nn.GELU()]


class VLAModel(nn.Module):
    """Trunk + flow-matching head. Inputs are already normalised (see `vla_data`)."""

    def __init__(self, cfg: VLAConfig):
        super().__init__()
        self.cfg = cfg
        d = cfg.d_model
        chans = cfg.stem_channels
        self.stem_fine = nn.Sequential(*_block(3, chans[0]))  # stride 2: the keypoints' map
        rest: list[nn.Module] = []
        for cin, cout in itertools.pairwise(chans):
            rest += _block(cin, cout)
        self.stem = nn.Sequential(*rest, nn.Conv2d(chans[-1], d, 4, stride=2, padding=1))
        k = cfg.keypoints
        # Narrow (16 channels): at 64 x 64 cells a 3 x 3 conv of 32 channels cost half the
        # training rate; 16 costs about a fifth.
        self.keypoint_stem = (nn.Sequential(*_block(3, 16), *(m for dil in cfg.keypoint_dilations
                                                            for m in _dilated(16, dil)))
                              if cfg.keypoint_image else None)
        # Its own attribute, so that checkpoints without the branch load as they were saved.
        self.keypoint_coarse = (
            nn.Sequential(*_block(16, 16, groups=4),
                          *(m for dil in cfg.keypoint_coarse_dilations for m in _dilated(16, dil)))
            if cfg.keypoint_coarse_dilations else None)
        kp_in = 16 if cfg.keypoint_image else chans[0]
        self.keypoint_maps = nn.Conv2d(kp_in, k, 1) if k else None
        self.keypoint_proj = nn.Sequential(nn.Linear(2 * k, d), nn.GELU(), nn.Linear(d, d)) if k else None
        side = cfg.input_size // 2
        grid = (torch.arange(side, dtype=torch.float32) + 0.5) / side * 2.0 - 1.0
        self.register_buffer("_grid", grid, persistent=False)
        self.visual_pos = nn.Parameter(torch.randn(1, cfg.n_visual, d) * 0.02)
        self.word_emb = nn.Embedding(cfg.vocab_size, d)
        self.word_pos = nn.Parameter(torch.randn(1, cfg.max_words, d) * 0.02)
        self.proprio = nn.Linear(cfg.state_dim, d)
        self.type_emb = nn.Parameter(torch.randn(3, d) * 0.02)
        self.layers = nn.ModuleList(
            nn.TransformerEncoderLayer(d, cfg.n_heads, d * cfg.ff_mult, cfg.dropout,
                                       activation="gelu", batch_first=True, norm_first=True)
            for _ in range(cfg.n_layers))
        self.final_norm = nn.LayerNorm(d)
        # Auxiliary: normalised key-point positions from the keypoint coordinates.
        self.aux_head = (nn.Sequential(nn.Linear(2 * k, 256), nn.GELU(), nn.Linear(256, 3 * cfg.aux_points))
                         if cfg.aux_points else None)
        flat = cfg.chunk * cfg.action_dim
        head: list[nn.Module] = []
        width = flat + cfg.time_dim + self.context_dim
        for _ in range(cfg.head_layers - 1):
            head += [nn.Linear(width, cfg.head_hidden), nn.GELU()]
            width = cfg.head_hidden
        head.append(nn.Linear(width, flat))
        self.head = nn.Sequential(*head)
        self.relative_head = (nn.Linear(self.learned_dim, 3 * cfg.aux_points)
                              if cfg.relative_points else None)

    @property
    def learned_dim(self) -> int:
        """Columns of the context's learned parts (LEARNED_PARTS present), which lead it."""
        return (3 if self.cfg.keypoints else 2) * self.cfg.d_model

    @property
    def context_dim(self) -> int:
        cfg = self.cfg
        extra = 3 * cfg.aux_points + cfg.state_dim if cfg.aux_in_context else 0
        return self.learned_dim + extra

    def _keypoint_features(self, x_in: Tensor) -> Tensor:
        """(B, 3, S, S) in [-1, 1] -> (B, 16, S/2, S/2): the separate keypoint stem, plus the
        coarse branch upsampled where there is one."""
        assert self.keypoint_stem is not None
        fine: Tensor = self.keypoint_stem(_nhwc(x_in))
        if self.keypoint_coarse is None:
            return fine
        coarse = nn.functional.interpolate(self.keypoint_coarse(fine), size=fine.shape[-2:],
                                           mode="bilinear", align_corners=False)
        return fine + coarse

    def _keypoint_xy(self, fine: Tensor) -> Tensor:
        """(B, C, S/2, S/2) stride-2 features -> (B, 2K): the K expected (x, y) in [-1, 1]
        image coordinates of a softmax over each keypoint map."""
        assert self.keypoint_maps is not None and self.keypoint_proj is not None
        maps = self.keypoint_maps(fine).float()
        b, k, h, w = maps.shape
        prob = torch.softmax(maps.flatten(2), dim=-1).view(b, k, h, w)
        grid = self._grid
        assert isinstance(grid, Tensor)
        return torch.cat([(prob.sum(2) * grid).sum(-1), (prob.sum(3) * grid).sum(-1)], dim=-1)

    def trunk(self, image: Tensor, words: Tensor, word_mask: Tensor, state: Tensor) -> TrunkOutput:
        """image (B, 3, S, S) float in [0, 1], S = `input_size`; words (B, W) int64; word_mask
        (B, W) bool; state (B, state_dim) normalised. One pass; the tap is read from it."""
        cfg = self.cfg
        x_in = image * 2.0 - 1.0
        tokens_in = x_in
        if cfg.keypoint_image:
            tokens_in = nn.functional.avg_pool2d(x_in, cfg.keypoint_image // cfg.image_size)
        fine = self.stem_fine(_nhwc(tokens_in))
        v = self.stem(fine).flatten(2).transpose(1, 2) + self.visual_pos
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
        parts = [x[:, :nv].mean(dim=1), x[:, -1]]
        xy = None
        if self.cfg.keypoints:
            assert self.keypoint_proj is not None
            xy = self._keypoint_xy(self._keypoint_features(x_in)
                                   if self.keypoint_stem is not None else fine)
            parts.append(self.keypoint_proj(xy.to(fine.dtype)).to(x.dtype))
        points = self.aux_head(xy) if self.aux_head is not None and xy is not None else None
        if cfg.aux_in_context and points is not None:
            parts += [points.to(x.dtype), state.to(x.dtype)]
        context = torch.cat(parts, dim=-1)
        return TrunkOutput(context=context, visual=tapped[:, :nv],
                           language=tapped[:, nv: nv + nw], language_mask=word_mask,
                           keypoint_xy=xy, key_points=points)

    def locate(self, image: Tensor) -> Tensor:
        """image (B, 3, S, S) in [0, 1] -> (B, 3 * aux_points) normalised key points, by the
        keypoint path alone (no token stem, no transformer): what `trunk` puts in
        `key_points`, for the auxiliary loss on frames without actions (scene layouts)."""
        if self.aux_head is None:
            raise ValueError("locate needs a model with aux_points > 0")
        x_in = image * 2.0 - 1.0  # without keypoint_image the input is the token stem's size
        feat = (self._keypoint_features(x_in) if self.keypoint_stem is not None
                else self.stem_fine(_nhwc(x_in)))
        out: Tensor = self.aux_head(self._keypoint_xy(feat))
        return out

    def keypoint_path(self) -> list[nn.Module]:
        """The modules `locate` runs: the separate keypoint stem, its coarse branch, the
        keypoint maps and the auxiliary head (what `freeze_keypoints` freezes)."""
        if self.keypoint_stem is None or self.aux_head is None:
            raise ValueError("the keypoint path is separate only with keypoint_image > 0 and "
                             "aux_points > 0 (otherwise the token stem's first block is shared)")
        mods = [self.keypoint_stem, self.keypoint_coarse, self.keypoint_maps, self.aux_head]
        return [m for m in mods if m is not None]

    def freeze_keypoints(self) -> None:
        """Stop training the keypoint path: its parameters get no gradient, so a trunk pass
        runs it forward only (no backward through the 128 px stem: a training step about
        half the cost, docs/benchmarks.md) and AdamW skips them."""
        for m in self.keypoint_path():
            m.requires_grad_(False)

    def keypoints_frozen(self) -> bool:
        return self.keypoint_stem is not None and not any(
            p.requires_grad for m in self.keypoint_path() for p in m.parameters())

    def drop_learned_context(self, context: Tensor, p: float,
                             generator: torch.Generator | None = None,
                             keep: tuple[str, ...] = ()) -> Tensor:
        """context (B, C) with the learned features (pooled visual tokens, proprio token,
        keypoint projection) zeroed on a random share `p` of the rows, leaving the predicted
        key points and the raw proprio of `aux_in_context`: modality dropout, so the head
        must also act from the points and cannot lean on the learned features alone.
        `keep` names learned parts left in place (of LEARNED_PARTS: "visual", "proprio",
        "keypoints"), e.g. the proprio token, the trunk's summary of the task's stage."""
        if not self.cfg.aux_in_context:
            raise ValueError("context dropout needs model.aux_in_context (the key points and "
                             "proprio the head keeps); see vlaconf-policy add-context")
        if not 0.0 <= p <= 1.0:
            raise ValueError(f"context dropout must be in [0, 1], got {p}")
        check_learned_parts(keep)
        learned = self.context_dim - 3 * self.cfg.aux_points - self.cfg.state_dim
        drop = torch.rand(context.shape[0], generator=generator, device=context.device) < p
        mask = torch.ones_like(context)
        mask[drop, :learned] = 0.0
        d = self.cfg.d_model
        for name in keep:  # the parts' order in `trunk`'s context
            i = LEARNED_PARTS.index(name)
            mask[:, i * d: (i + 1) * d] = 1.0
        return context * mask

    def relative_out(self, context: Tensor) -> Tensor:
        """(B, C) context -> (B, 3 * aux_points) key point minus TCP [RELATIVE_SCALE m], the
        linear read-out of its learned parts (relative_points models). Training only: the
        loss runs it, `trunk` and inference do not."""
        if self.relative_head is None:
            raise ValueError("relative_out needs a relative_points model")
        out: Tensor = self.relative_head(context[:, : self.learned_dim])
        return out

    def velocity(self, x_t: Tensor, t: Tensor, context: Tensor) -> Tensor:
        """x_t (B, H, A) noisy normalised chunk; t (B,) in [0, 1]; context (B, C) -> (B, H, A)."""
        b = x_t.shape[0]
        h = torch.cat([x_t.reshape(b, -1), _time_embedding(t, self.cfg.time_dim).to(x_t.dtype),
                       context.to(x_t.dtype)], dim=-1)
        out: Tensor = self.head(h)
        return out.reshape(b, self.cfg.chunk, self.cfg.action_dim)

    def loss(self, image: Tensor, words: Tensor, word_mask: Tensor, state: Tensor,
             actions: Tensor, action_valid: Tensor, generator: torch.Generator | None = None,
             *, flow_samples: int = 1, env: Tensor | None = None, aux_weight: float = 1.0,
             context_dropout: float = 0.0, context_keep: tuple[str, ...] = (),
             relative: Tensor | None = None, relative_weight: float = 1.0) -> Tensor:
        """Flow-matching MSE (+ the auxiliary key-point loss). actions (B, H, A) normalised;
        action_valid (B, H) bool marks rows inside the episode (padding rows past the end
        are down-weighted, not dropped: they repeat the last action, i.e. 'stay').
        flow_samples: (noise, t) draws per sample on one trunk pass (the head is cheap, the
        trunk is not). env (B, 3 * aux_points) normalised key points, NaN where absent.
        context_dropout: the share of samples whose head sees only the key points and the
        raw proprio (`drop_learned_context`; `context_keep` the learned parts it leaves); 0
        draws nothing, so the loss is as before. relative (B, 3 * aux_points): key points
        minus the TCP [RELATIVE_SCALE m], NaN where absent, the read-out's target
        (relative_points models), weighted by `relative_weight`."""
        out = self.trunk(image, words, word_mask, state)
        n = max(1, flow_samples)
        context = out.context
        if context_dropout > 0:
            context = self.drop_learned_context(context, context_dropout, generator,
                                                context_keep)
        ctx = context.repeat(n, 1)
        target = actions.repeat(n, 1, 1)
        b = target.shape[0]
        noise = torch.randn(target.shape, generator=generator, device=actions.device)
        t = torch.rand(b, generator=generator, device=actions.device)
        x_t = (1 - t[:, None, None]) * noise + t[:, None, None] * target
        err = (self.velocity(x_t, t, ctx).float() - (target - noise)) ** 2
        weight = torch.where(action_valid, 1.0, 0.5).repeat(n, 1)[:, :, None]
        loss = (err * weight).sum() / (weight.sum() * self.cfg.action_dim)
        if env is not None and out.key_points is not None:
            loss = loss + aux_weight * key_point_loss(out.key_points, env)
        if relative is not None and self.relative_head is not None:
            loss = loss + relative_weight * key_point_loss(self.relative_out(out.context), relative)
        return loss

    @torch.no_grad()
    def sample(self, context: Tensor, steps: int, generator: torch.Generator | None = None,
               noise_scale: float = 1.0) -> Tensor:
        """Integrate the velocity field from noise: context (B, C) -> (B, H, A) normalised.
        noise_scale scales the starting noise (0: start at the origin, one chunk per context)."""
        b = context.shape[0]
        x = noise_scale * torch.randn((b, self.cfg.chunk, self.cfg.action_dim),
                                      generator=generator, device=context.device)
        dt = 1.0 / steps
        for k in range(steps):
            t = torch.full((b,), k * dt, device=context.device)
            x = x + dt * self.velocity(x, t, context)
        return x
