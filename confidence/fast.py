"""Batch-1 numpy fast path of `VLAConfNet`, exact up to float32 rounding.

Three exact rewrites make it cheap on one core:
- the input normalisation is folded into the first linear maps;
- M_mix's last Linear and W_proj's Linear (no activation between) are one matrix;
- the step conditioning depends only on k_hat in [0, K), so (1 + gamma), beta and
  the gate, with the post-LN affine folded in, are tables of shape (K, nb, proj_dim);
and the trained and prior branches run stacked (nb = 2) in one batched matmul.
The prior's output normalisation is folded into its last coin layer.
"""

from __future__ import annotations

from typing import cast

import numpy as np
import numpy.typing as npt
import torch
from torch import nn

from .config import HeadConfig
from .model import Branch, VLAConfNet

F32 = npt.NDArray[np.float32]
_LN_EPS = 1e-5  # torch.nn.LayerNorm's default eps, used by every LN in Branch


def _np(t: torch.Tensor) -> npt.NDArray[np.float64]:
    return t.detach().to(torch.float64).cpu().numpy()


def _linear(m: nn.Module) -> tuple[npt.NDArray[np.float64], npt.NDArray[np.float64]]:
    assert isinstance(m, nn.Linear)
    assert m.bias is not None
    return _np(m.weight), _np(m.bias)


def _branch_arrays(
    br: Branch, cfg: HeadConfig, mean: npt.NDArray[np.float64], std: npt.NDArray[np.float64]
) -> dict[str, npt.NDArray[np.float64]]:
    """float64 folded weights of one branch (normalisation folded into layer 1)."""
    vl = cfg.visual_dim + cfg.language_dim
    out: dict[str, npt.NDArray[np.float64]] = {}
    w, b = _linear(br.state[0])
    w_n = w / std[vl:]
    out["s1_w"], out["s1_b"] = w_n, b - w_n @ mean[vl:]
    out["s2_w"], out["s2_b"] = _linear(br.state[2])
    w, b = _linear(br.mix[0])
    w_vl = w[:, :vl] / std[:vl]
    out["vl_w"], out["vl_b"] = w_vl, b - w_vl @ mean[:vl]
    out["mx_w"] = w[:, vl:]
    w2, b2 = _linear(br.mix[2])
    wp, bp = _linear(br.proj[0])
    out["pm_w"], out["pm_b"] = wp @ w2, wp @ b2 + bp
    ln = br.proj[1]
    assert isinstance(ln, nn.LayerNorm)
    out["ln_w"], out["ln_b"] = _np(ln.weight), _np(ln.bias)
    out["c1_w"], out["c1_b"] = _linear(br.coin[0])
    out["c2_w"], out["c2_b"] = _linear(br.coin[2])
    if cfg.use_step:
        with torch.no_grad():
            steps = torch.arange(1, cfg.step_horizon + 1)
            gamma, beta, eta = (_np(t) for t in br.conditioning(steps))
        pw, pb = _np(br.post_ln.weight), _np(br.post_ln.bias)
        out["t_g"], out["t_b"] = 1.0 + gamma, beta
        out["t_ew"], out["t_eb"], out["t_c"] = eta * pw, eta * pb, 1.0 - eta
    return out


def _block_diag(blocks: list[npt.NDArray[np.float64]]) -> npt.NDArray[np.float64]:
    """Block-diagonal matrix of per-branch weights (each (out, in))."""
    rows = sum(b.shape[0] for b in blocks)
    cols = sum(b.shape[1] for b in blocks)
    out = np.zeros((rows, cols))
    r = c = 0
    for b in blocks:
        out[r : r + b.shape[0], c : c + b.shape[1]] = b
        r, c = r + b.shape[0], c + b.shape[1]
    return out


def _centre(
    w: npt.NDArray[np.float64], b: npt.NDArray[np.float64]
) -> tuple[npt.NDArray[np.float64], npt.NDArray[np.float64]]:
    """Fold LayerNorm's mean subtraction into the Linear (w, b) that feeds it."""
    return w - w.mean(axis=0, keepdims=True), b - b.mean()


def _f32(a: npt.NDArray[np.float64]) -> F32:
    return np.ascontiguousarray(a, dtype=np.float32)


class FastScorer:
    """s_k for one observation of pooled features, in numpy float32.

    Branch activations are flat (nb * width,) vectors (the LayerNorm / FiLM section
    works on (nb, proj_dim) views of them) and every per-branch Linear is one
    block-diagonal matvec; biases ride along as a last weight column against a
    constant 1 kept at the end of preallocated activation buffers. numpy's per-call
    overhead (~0.5 us), not arithmetic, dominates at these sizes: a step is about 35
    numpy calls. Not thread-safe (the buffers): one instance per control loop.
    """

    def __init__(self, net: VLAConfNet) -> None:
        cfg = net.cfg
        self.cfg = cfg
        mean, std = _np(net.in_mean), _np(net.in_std)
        brs = [_branch_arrays(net.head, cfg, mean, std)]
        if cfg.use_prior:
            prior = _branch_arrays(net.prior, cfg, mean, std)
            mu, sd = _np(net.prior_mean), _np(net.prior_std)
            prior["c2_w"] = prior["c2_w"] / sd[:, None]
            prior["c2_b"] = (prior["c2_b"] - mu) / sd
            brs.append(prior)
        self.nb = nb = len(brs)
        self._vl = vl = cfg.visual_dim + cfg.language_dim
        pd = cfg.proj_dim
        self._avg = np.full((pd, 1), 1.0 / pd, dtype=np.float32)
        self._centre = _f32(np.eye(pd) - 1.0 / pd)

        def cat(key: str) -> npt.NDArray[np.float64]:
            return np.concatenate([b[key] for b in brs])

        def aug(w: npt.NDArray[np.float64], bias: npt.NDArray[np.float64]) -> F32:
            return _f32(np.concatenate([w, bias[:, None]], axis=1))

        self.s1_w, self.s1_b = _f32(cat("s1_w")), _f32(cat("s1_b"))
        self.s2_w = aug(_block_diag([b["s2_w"] for b in brs]), cat("s2_b"))
        # m1 = [W_vl | blockdiag(W_mx) | b] @ [vl; s2; 1]: the pooled input is shared.
        w_vl = cat("vl_w")
        self.m1_w = aug(np.concatenate([w_vl, _block_diag([b["mx_w"] for b in brs])], axis=1),
                        cat("vl_b"))
        centred = [_centre(b["pm_w"], b["pm_b"]) for b in brs]
        self.pm_w = aug(_block_diag([w for w, _ in centred]), np.concatenate([c for _, c in centred]))
        self.ln_w, self.ln_b = _f32(cat("ln_w")), _f32(cat("ln_b"))
        self.c1_w = aug(_block_diag([b["c1_w"] for b in brs]), cat("c1_b"))
        # The branches' coin outputs are summed: [W_head | W_prior | b] @ [c1_h; c1_p; 1].
        c2_b = sum((b["c2_b"] for b in brs), np.zeros(cfg.coin_dim))
        self.c2_w = aug(np.concatenate([b["c2_w"] for b in brs], axis=1), c2_b)
        # activation buffers, each with a constant 1 at the end
        self._h1 = np.ones(nb * cfg.state_hidden + 1, np.float32)
        self._m_in = np.ones(vl + nb * cfg.state_hidden + 1, np.float32)
        self._m1 = np.ones(nb * cfg.mix_hidden + 1, np.float32)
        self._c_in = np.ones(nb * pd + 1, np.float32)
        self._c1 = np.ones(nb * cfg.head_hidden + 1, np.float32)
        # (nb, proj_dim) views for the LayerNorm / FiLM section
        self.ln_w2, self.ln_b2 = self.ln_w.reshape(nb, pd), self.ln_b.reshape(nb, pd)
        self._c_in2 = self._c_in[:-1].reshape(nb, pd)
        if cfg.use_step:
            # (K, nb, proj_dim) tables indexed by k_hat. beta is stored centred, since the
            # post-affine LN subtracts the mean of (1 + gamma) * h + beta; (1 + gamma) and
            # (1 - eta) share one table so one multiply gives both products with h.
            def table(key: str) -> npt.NDArray[np.float64]:
                return np.concatenate([b[key] for b in brs], axis=1).reshape(-1, nb, pd)

            self.t_gc = _f32(np.stack([table("t_g"), table("t_c")], axis=1))
            t_b = table("t_b")
            self.t_bc = _f32(t_b - t_b.mean(axis=2, keepdims=True))
            self.t_ew, self.t_eb = _f32(table("t_ew")), _f32(table("t_eb"))

    def _inv_std(self, hc: F32) -> F32:
        """(nb, 1) LayerNorm 1/sqrt(var + eps) of already-centred (nb, n) rows."""
        return cast(F32, ((hc * hc) @ self._avg + _LN_EPS) ** -0.5)

    @property
    def visual_in(self) -> F32:
        """(D_v,) view of the input buffer: pool h^v straight into it, then `score_buffered`."""
        return self._m_in[: self.cfg.visual_dim]

    @property
    def language_in(self) -> F32:
        """(D_l,) view of the input buffer for h^l."""
        return self._m_in[self.cfg.visual_dim : self._vl]

    def coin(self, vl: F32, proprio: F32, step: int) -> F32:
        """v_k (d,) from the raw pooled [h^v; h^l] (D_v + D_l,), proprio (D_p,), 1-based step."""
        self._m_in[: self._vl] = vl
        return self.coin_buffered(proprio, step)

    def coin_buffered(self, proprio: F32, step: int) -> F32:
        """v_k (d,) with [h^v; h^l] already written to `visual_in` / `language_in`."""
        h1, m_in, m1, c_in, c1 = self._h1, self._m_in, self._m1, self._c_in, self._c1
        np.maximum(self.s1_w @ proprio + self.s1_b, 0.0, out=h1[:-1])
        np.maximum(self.s2_w @ h1, 0.0, out=m_in[self._vl : -1])
        np.maximum(self.m1_w @ m_in, 0.0, out=m1[:-1])
        p = (self.pm_w @ m1).reshape(self.nb, -1)  # centred: the mean is folded into pm_w
        h = np.tanh(p * self._inv_std(p) * self.ln_w2 + self.ln_b2)
        if self.cfg.use_step:
            k = min(max(int(step) - 1, 0), self.cfg.step_horizon - 1)
            gc = self.t_gc[k] * h  # [(1 + gamma) * h, (1 - eta) * h]
            g = gc[0] @ self._centre + self.t_bc[k]
            np.add(self.t_ew[k] * (g * self._inv_std(g)) + self.t_eb[k], gc[1], out=self._c_in2)
        else:
            self._c_in2[:] = h
        np.maximum(self.c1_w @ c_in, 0.0, out=c1[:-1])
        return cast(F32, self.c2_w @ c1)

    def score(self, vl: F32, proprio: F32, step: int) -> float:
        """s_k = ||v_k||^2 (a float, no unit) for one observation."""
        v = self.coin(vl, proprio, step)
        return float(v @ v)

    def score_buffered(self, proprio: F32, step: int) -> float:
        """s_k with the pooled inputs already in `visual_in` / `language_in`."""
        v = self.coin_buffered(proprio, step)
        return float(v @ v)
