"""Batch-1 numpy fast path of `VLAConfNet`, exact up to float32 rounding.

Exact rewrites make it cheap on one core:
- the input normalisation is folded into the first linear maps;
- M_mix's last Linear and W_proj's Linear (no activation between) are one matrix,
  with LayerNorm's mean subtraction folded in, and stacked with a copy scaled by
  sqrt(proj_dim) * LN weight, so one matvec gives both the centred h and its affine;
- the step conditioning depends only on k_hat in [0, K), so (1 + gamma), beta and
  the gate, with the post-LN affine folded in, are tables of shape (K, nb, 1, proj_dim);
and the trained and prior branches run stacked (nb = 2) as block-diagonal matvecs.
The prior's output normalisation is folded into its last coin layer.

At these sizes numpy's per-call overhead, not arithmetic, is the cost (measured here:
about 0.3 us for a ufunc on preallocated arrays, 0.5-0.7 us once a Python scalar or a
fresh output is involved). So every operand is a preallocated array or view (no
scalars, no temporaries), every op writes with `out=`, and weights are stored
(in, out) so each matvec is `np.dot(x, W)`, OpenBLAS's faster gemv variant here.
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

    Activations are flat (nb * width,) buffers with a constant 1 at the end, so each
    bias rides along as a last weight row; the LayerNorm / FiLM section works on
    (nb, 1, proj_dim) views of them, where per-branch scalars broadcast as (nb, 1, 1).
    A step is 28 numpy calls. Not thread-safe (the buffers): one instance per loop.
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
        self.nb = len(brs)
        self._vl = cfg.visual_dim + cfg.language_dim
        self._weights(brs)
        self._buffers()
        if cfg.use_step:
            self._tables(brs)

    def _weights(self, brs: list[dict[str, npt.NDArray[np.float64]]]) -> None:
        """(in [+ 1 for the bias], out) float32 weights of the stacked branches."""
        cfg, pd = self.cfg, self.cfg.proj_dim

        def cat(key: str) -> npt.NDArray[np.float64]:
            return np.concatenate([b[key] for b in brs])

        def aug(w: npt.NDArray[np.float64], bias: npt.NDArray[np.float64]) -> npt.NDArray[np.float64]:
            return np.concatenate([w, bias[:, None]], axis=1)

        self.s1_wt, self.s1_b = _f32(cat("s1_w").T), _f32(cat("s1_b"))
        self.s2_wt = _f32(aug(_block_diag([b["s2_w"] for b in brs]), cat("s2_b")).T)
        # m1 = [W_vl | blockdiag(W_mx) | b] @ [vl; s2; 1]: the pooled input is shared.
        w_m1 = np.concatenate([cat("vl_w"), _block_diag([b["mx_w"] for b in brs])], axis=1)
        self.m1_wt = _f32(aug(w_m1, cat("vl_b")).T)
        centred = [_centre(b["pm_w"], b["pm_b"]) for b in brs]
        pm = aug(_block_diag([w for w, _ in centred]), np.concatenate([c for _, c in centred]))
        # rows: the centred h, then sqrt(pd) * ln_w * h (the 1/sqrt(pd) of the mean is in the
        # variance: sum instead of mean of squares, so inv_std needs no divide)
        self.pm_wt = _f32(np.concatenate([pm, (np.sqrt(pd) * cat("ln_w"))[:, None] * pm]).T)
        self.ln_b = _f32(cat("ln_b")).reshape(self.nb, 1, pd)
        self.c1_wt = _f32(aug(_block_diag([b["c1_w"] for b in brs]), cat("c1_b")).T)
        # The branches' coin outputs are summed: [W_head | W_prior | b] @ [c1_h; c1_p; 1].
        c2_b = sum((b["c2_b"] for b in brs), np.zeros(cfg.coin_dim))
        self.c2_wt = _f32(aug(np.concatenate([b["c2_w"] for b in brs], axis=1), c2_b).T)

    def _buffers(self) -> None:
        """Activation buffers (constant 1 last), their views and constant operands."""
        cfg, nb, pd = self.cfg, self.nb, self.cfg.proj_dim
        sh, mh, hh = nb * cfg.state_hidden, nb * cfg.mix_hidden, nb * cfg.head_hidden
        f32 = np.float32
        self._s1, self._s2, self._mx, self._cz = (np.empty(n, f32) for n in (sh, sh, mh, hh))
        self._z_sh, self._z_mh, self._z_hh = (np.zeros(n, f32) for n in (sh, mh, hh))
        self._h1 = np.ones(sh + 1, f32)
        self._m_in = np.ones(self._vl + sh + 1, f32)
        self._m1 = np.ones(mh + 1, f32)
        self._c_in = np.ones(nb * pd + 1, f32)
        self._c1 = np.ones(hh + 1, f32)
        self._h1_v, self._m_in_x, self._m1_v, self._c1_v = (
            self._h1[:-1], self._m_in[self._vl : -1], self._m1[:-1], self._c1[:-1])
        self._c_in3 = self._c_in[:-1].reshape(nb, 1, pd)
        self._y = np.empty(2 * nb * pd, f32)  # [centred h | sqrt(pd) * ln_w * h]
        y = self._y.reshape(2, nb, 1, pd)
        self._p2, self._pw = y[0].reshape(nb, pd), y[1]
        self._var = np.empty((nb, 1, 1), f32)  # per-branch inv_std, broadcast over (nb, 1, pd)
        self._var1 = self._var.reshape(nb)
        self._eps = np.full((nb, 1, 1), pd * _LN_EPS, f32)
        self._neg_half = np.full((nb, 1, 1), -0.5, f32)
        # without step conditioning the tanh writes straight into the coin head's input
        self._h = np.empty((nb, 1, pd), f32) if cfg.use_step else self._c_in3

    def _tables(self, brs: list[dict[str, npt.NDArray[np.float64]]]) -> None:
        """(K, ..., nb, 1, proj_dim) step tables indexed by k_hat, and the FiLM buffers.

        beta is stored centred, since the post-affine LN subtracts the mean of
        (1 + gamma) * h + beta; (1 + gamma) and (1 - eta) share one table so one multiply
        gives both products with h; t_ew carries the sqrt(pd) of the sum-based inv_std.
        """
        nb, pd = self.nb, self.cfg.proj_dim

        def table(key: str) -> npt.NDArray[np.float64]:
            return np.concatenate([b[key] for b in brs], axis=1).reshape(-1, nb, 1, pd)

        self.t_gc = _f32(np.stack([table("t_g"), table("t_c")], axis=1))
        t_b = table("t_b")
        self.t_bc = _f32(t_b - t_b.mean(axis=3, keepdims=True))
        self.t_ew, self.t_eb = _f32(np.sqrt(pd) * table("t_ew")), _f32(table("t_eb"))
        self._centre = _f32(np.eye(pd) - 1.0 / pd)
        self._gc = np.empty((2, nb, 1, pd), np.float32)
        self._gc_g2, self._gc_c = self._gc[0].reshape(nb, pd), self._gc[1]
        self._g = np.empty((nb, 1, pd), np.float32)
        self._g2 = self._g.reshape(nb, pd)

    def _inv_std(self, centred: F32) -> None:
        """self._var = 1 / sqrt(sum(x^2) + pd * eps) per branch of already-centred (nb, pd) rows."""
        np.vecdot(centred, centred, out=self._var1)
        np.add(self._var, self._eps, out=self._var)
        np.power(self._var, self._neg_half, out=self._var)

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
        """v_k (d,), a fresh array, with [h^v; h^l] already in `visual_in` / `language_in`."""
        x = np.asarray(proprio, dtype=np.float32)
        np.dot(x, self.s1_wt, out=self._s1)
        np.add(self._s1, self.s1_b, out=self._s1)
        np.maximum(self._s1, self._z_sh, out=self._h1_v)
        np.dot(self._h1, self.s2_wt, out=self._s2)
        np.maximum(self._s2, self._z_sh, out=self._m_in_x)
        np.dot(self._m_in, self.m1_wt, out=self._mx)
        np.maximum(self._mx, self._z_mh, out=self._m1_v)
        np.dot(self._m1, self.pm_wt, out=self._y)
        h = self._h
        self._inv_std(self._p2)
        np.multiply(self._pw, self._var, out=h)
        np.add(h, self.ln_b, out=h)
        np.tanh(h, out=h)
        if self.cfg.use_step:
            self._film(h, min(max(int(step) - 1, 0), self.cfg.step_horizon - 1))
        np.dot(self._c_in, self.c1_wt, out=self._cz)
        np.maximum(self._cz, self._z_hh, out=self._c1_v)
        return cast(F32, np.dot(self._c1, self.c2_wt))

    def _film(self, h: F32, k: int) -> None:
        """Coin-head input eta * post_ln((1 + gamma) * h + beta) + (1 - eta) * h at k_hat = k."""
        g, g2 = self._g, self._g2
        np.multiply(self.t_gc[k], h, out=self._gc)  # [(1 + gamma) * h, (1 - eta) * h]
        np.dot(self._gc_g2, self._centre, out=g2)
        np.add(g, self.t_bc[k], out=g)
        self._inv_std(g2)
        np.multiply(g, self._var, out=g)
        np.multiply(g, self.t_ew[k], out=g)
        np.add(g, self.t_eb[k], out=g)
        np.add(g, self._gc_c, out=self._c_in3)

    def score(self, vl: F32, proprio: F32, step: int) -> float:
        """s_k = ||v_k||^2 (a float, no unit) for one observation."""
        v = self.coin(vl, proprio, step)
        return float(np.dot(v, v))

    def score_buffered(self, proprio: F32, step: int) -> float:
        """s_k with the pooled inputs already in `visual_in` / `language_in`."""
        v = self.coin_buffered(proprio, step)
        return float(np.dot(v, v))
