"""The VLAConf scoring network in torch (paper Sec. IV-B/IV-C, plus the CFN prior).

Inputs are batches of pooled features: visual (B, D_v), language (B, D_l),
proprio (B, D_p) and 1-based steps k (B,) int64. The output is the coin vector
v_k (B, d) and the inverse success-support score s_k = ||v_k||^2 (B,).

With `use_prior`, v_k = q_phi(z~_k) + (prior(x, k) - mu_p) / sigma_p, where
`prior` is a frozen, randomly initialised copy of the same branch and (mu_p,
sigma_p) are its per-dimension statistics on the training steps. The trained head
learns to cancel the prior where successful data is dense, so inputs off the
support keep a large score (FACTS.md, "The CFN needs its random prior").
"""

from __future__ import annotations

import torch
from torch import Tensor, nn

from .config import HeadConfig


def step_index(step: Tensor, horizon: int) -> Tensor:
    """k_hat = clip(k - 1, 0, K - 1) for 1-based steps k (any shape, int64)."""
    return torch.clamp(step.long() - 1, 0, horizon - 1)


class Branch(nn.Module):
    """E_x, M_mix, step encoder, W_proj, A_cond, FiLM + gate, post-LN and q_phi."""

    def __init__(self, cfg: HeadConfig) -> None:
        super().__init__()
        self.cfg = cfg
        self.state = nn.Sequential(
            nn.Linear(cfg.proprio_dim, cfg.state_hidden),
            nn.ReLU(),
            nn.Linear(cfg.state_hidden, cfg.state_hidden),
            nn.ReLU(),
        )
        mix_in = cfg.visual_dim + cfg.language_dim + cfg.state_hidden
        self.mix = nn.Sequential(
            nn.Linear(mix_in, cfg.mix_hidden), nn.ReLU(), nn.Linear(cfg.mix_hidden, cfg.feature_dim)
        )
        self.proj = nn.Sequential(
            nn.Linear(cfg.feature_dim, cfg.proj_dim), nn.LayerNorm(cfg.proj_dim), nn.Tanh()
        )
        if cfg.use_step:
            self.embed = nn.Embedding(cfg.step_horizon, cfg.step_embed_dim)
            self.cond = nn.Sequential(
                nn.Linear(cfg.step_embed_dim + 1, cfg.cond_hidden),
                nn.ReLU(),
                nn.Linear(cfg.cond_hidden, cfg.cond_hidden),
            )
            self.film = nn.Linear(cfg.cond_hidden, 2 * cfg.proj_dim)
            self.gate = nn.Linear(cfg.cond_hidden, cfg.proj_dim)
            self.post_ln = nn.LayerNorm(cfg.proj_dim)
        self.coin = nn.Sequential(
            nn.Linear(cfg.proj_dim, cfg.head_hidden),
            nn.ReLU(),
            nn.Linear(cfg.head_hidden, cfg.coin_dim),
        )

    def features(self, x: Tensor) -> Tensor:
        """z_k (B, feature_dim) from the normalised input x = [h^v; h^l; x_k] (B, D)."""
        vl_dim = self.cfg.visual_dim + self.cfg.language_dim
        hx = self.state(x[:, vl_dim:])
        return self.mix(torch.cat([x[:, :vl_dim], hx], dim=1))  # type: ignore[no-any-return]

    def conditioning(self, step: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        """(gamma, beta, eta), each (B, proj_dim), from 1-based steps (B,)."""
        k_hat = step_index(step, self.cfg.step_horizon)
        k_bar = k_hat.to(torch.float32) / float(self.cfg.step_horizon - 1)
        psi = torch.cat([self.embed(k_hat), k_bar[:, None]], dim=1)
        chi = self.cond(psi)
        gamma, beta = self.film(chi).chunk(2, dim=1)
        return gamma, beta, torch.sigmoid(self.gate(chi))

    def forward(self, x: Tensor, step: Tensor) -> Tensor:
        """Coin vector (B, d) from normalised input (B, D) and 1-based steps (B,)."""
        h = self.proj(self.features(x))
        if self.cfg.use_step:
            gamma, beta, eta = self.conditioning(step)
            h_tilde = self.post_ln((1.0 + gamma) * h + beta)
            h = eta * h_tilde + (1.0 - eta) * h
        return self.coin(h)  # type: ignore[no-any-return]


class VLAConfNet(nn.Module):
    """Input normalisation, trained branch and frozen prior branch.

    Buffers: in_mean, in_std (D,) input statistics; prior_mean, prior_std (d,)
    prior-output statistics (identity until `set_prior_stats`).
    """

    in_mean: Tensor
    in_std: Tensor
    prior_mean: Tensor
    prior_std: Tensor

    def __init__(self, cfg: HeadConfig) -> None:
        super().__init__()
        self.cfg = cfg
        self.head = Branch(cfg)
        self.register_buffer("in_mean", torch.zeros(cfg.input_dim))
        self.register_buffer("in_std", torch.ones(cfg.input_dim))
        if cfg.use_prior:
            gen_state = torch.random.get_rng_state()
            torch.manual_seed(cfg.prior_seed)
            self.prior = Branch(cfg)
            torch.random.set_rng_state(gen_state)
            self.prior.requires_grad_(False)
            self.register_buffer("prior_mean", torch.zeros(cfg.coin_dim))
            self.register_buffer("prior_std", torch.ones(cfg.coin_dim))

    def normalise(self, visual: Tensor, language: Tensor, proprio: Tensor) -> Tensor:
        """(B, D) z-scored concatenation of the three pooled streams."""
        x = torch.cat([visual, language, proprio], dim=1)
        return (x - self.in_mean) / self.in_std

    def prior_out(self, x: Tensor, step: Tensor) -> Tensor:
        """Normalised prior output (B, d) for normalised input x (B, D)."""
        raw: Tensor = self.prior(x, step)
        return (raw - self.prior_mean) / self.prior_std

    def coin(self, visual: Tensor, language: Tensor, proprio: Tensor, step: Tensor) -> Tensor:
        """v_k (B, d)."""
        x = self.normalise(visual, language, proprio)
        v = self.head(x, step)
        if self.cfg.use_prior:
            v = v + self.prior_out(x, step)
        return v  # type: ignore[no-any-return]

    def forward(self, visual: Tensor, language: Tensor, proprio: Tensor, step: Tensor) -> Tensor:
        """s_k = ||v_k||^2 (B,)."""
        v = self.coin(visual, language, proprio, step)
        return (v * v).sum(dim=1)

    @torch.no_grad()
    def set_input_stats(self, mean: Tensor, std: Tensor) -> None:
        """Set the (D,) input normalisation statistics."""
        self.in_mean.copy_(mean)
        self.in_std.copy_(std)

    @torch.no_grad()
    def set_prior_stats(
        self, visual: Tensor, language: Tensor, proprio: Tensor, step: Tensor
    ) -> None:
        """Fix (mu_p, sigma_p) as the prior's output statistics on these training steps."""
        if not self.cfg.use_prior:
            return
        x = self.normalise(visual, language, proprio)
        raw = torch.cat(
            [self.prior(x[i : i + 4096], step[i : i + 4096]) for i in range(0, len(x), 4096)]
        )
        self.prior_mean.copy_(raw.mean(dim=0))
        self.prior_std.copy_(raw.std(dim=0).clamp_min(1e-6))
