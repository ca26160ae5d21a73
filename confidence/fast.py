"""Batch-1 numpy fast path of `VLAConfNet`, exact up to float32 rounding.

The work is split by what it depends on. `mix_vl` is the only part that reads the
policy's features: the visual/language term of M_mix's first layer, W_vl @ [h^v; h^l] + b
(both branches, normalisation folded in). The features change once per action chunk, so
the estimator computes it once per chunk (`Estimator.prepare`, on the inference thread);
`coin_prepared` is the per-step remainder on proprio and the step index. Splitting the
first layer's matvec is exact: W @ [vl; s2] + b = (W_vl @ vl + b) + W_mx @ s2.

Exact rewrites make it cheap on one core:
- the input normalisation is folded into the first linear maps;
- M_mix's last Linear and W_proj's Linear (no activation between) are one matrix,
  with LayerNorm's mean subtraction folded in (a second, LN-weight-scaled copy of its
  columns cost more in the matvec than the one multiply it saved);
- the step conditioning depends only on k_hat in [0, K), so (1 + gamma), beta and
  the gate, with the post-LN affine folded in, are per-k_hat rows of (nb, 1, proj_dim);
and the trained and prior branches run stacked (nb = 2) as block-diagonal matvecs.
The prior's output normalisation is folded into its last coin layer.

At these sizes numpy's per-call overhead, not arithmetic, is the cost (measured here:
about 0.3 us for a ufunc on same-shape preallocated arrays, 0.6-0.7 us once an operand
broadcasts or a Python scalar or a fresh output is involved, ~0.03 us an attribute
load). So every operand is a preallocated array or view (no scalars, no temporaries),
bound once into tuples the step unpacks, every op writes into its output, and weights
are stored (in, out) so each matvec is `np.dot(x, W)`, OpenBLAS's faster gemv here.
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
# The per-step path calls these 29 times: module globals, not `np.` attribute loads.
_add, _copyto, _dot, _maximum = np.add, np.copyto, np.dot, np.maximum
_multiply, _power, _tanh, _vecdot = np.multiply, np.power, np.tanh, np.vecdot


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


def _frozen(a: F32) -> F32:
    a.flags.writeable = False
    return a


def _f32(a: npt.NDArray[np.float64]) -> F32:
    """A read-only float32 copy: weights and tables are set once and shared between threads."""
    return _frozen(np.array(a, dtype=np.float32, order="C"))


class FastScorer:
    """s_k for one observation of pooled features, in numpy float32.

    Activations are flat (nb * width,) buffers with a constant 1 at the end, so each
    bias rides along as a last weight row; the LayerNorm / FiLM section works on
    (nb, 1, proj_dim) views of them, where per-branch scalars broadcast as (nb, 1, 1).
    A step after `mix_vl` is 29 numpy calls to v_k. The per-step operands are bound once
    into tuples (`_bind`), so the step unpacks a tuple rather than loading ~70 attributes.

    Threads: the weights and tables are read-only arrays, set once here. `mix_vl` reads
    only them and writes a fresh array (or the caller's), so any thread may call it at
    any time; `coin_prepared` and what calls it write the activation buffers: one thread
    (the control loop's) only.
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
        self._rows: list[tuple[F32, F32, F32, F32]] = []
        if cfg.use_step:
            self._tables(brs)
        self._bind()

    def _weights(self, brs: list[dict[str, npt.NDArray[np.float64]]]) -> None:
        """(in [+ 1 for the bias], out) float32 weights of the stacked branches."""
        cfg, pd = self.cfg, self.cfg.proj_dim

        def cat(key: str) -> npt.NDArray[np.float64]:
            return np.concatenate([b[key] for b in brs])

        def aug(w: npt.NDArray[np.float64], bias: npt.NDArray[np.float64]) -> npt.NDArray[np.float64]:
            return np.concatenate([w, bias[:, None]], axis=1)

        self.s1_wt = _f32(aug(cat("s1_w"), cat("s1_b")).T)
        self.s2_wt = _f32(aug(_block_diag([b["s2_w"] for b in brs]), cat("s2_b")).T)
        # m1 = (W_vl @ vl + b) + blockdiag(W_mx) @ s2: the pooled input is shared by the
        # branches, and its term (with M_mix's bias) is `mix_vl`, once per tap.
        self.vl_wt = _f32(aug(cat("vl_w"), cat("vl_b")).T)
        self.mx_wt = _f32(_block_diag([b["mx_w"] for b in brs]).T)
        centred = [_centre(b["pm_w"], b["pm_b"]) for b in brs]
        self.pm_wt = _f32(
            aug(_block_diag([w for w, _ in centred]), np.concatenate([c for _, c in centred])).T)
        # LN's weight with the sqrt(pd) of the sum-based variance (sum instead of mean of
        # squares, so inv_std needs no divide)
        self.ln_sw = _f32(np.sqrt(pd) * cat("ln_w")).reshape(self.nb, 1, pd)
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
        self._s1, self._s2, self._h2, self._mx, self._cz = (
            np.empty(n, f32) for n in (sh, sh, sh, mh, hh))
        self._p = np.empty(nb * pd, f32)  # the centred W_proj output, flat
        self._z_sh, self._z_mh, self._z_hh = (_frozen(np.zeros(n, f32)) for n in (sh, mh, hh))
        self._x = np.ones(cfg.proprio_dim + 1, f32)
        self._h1 = np.ones(sh + 1, f32)
        self._m1 = np.ones(mh + 1, f32)
        self._c_in = np.ones(nb * pd + 1, f32)
        self._c1 = np.ones(hh + 1, f32)
        self._c_in3 = self._c_in[:-1].reshape(nb, 1, pd)
        self._var = np.empty((nb, 1, 1), f32)  # per-branch inv_std, broadcast over (nb, 1, pd)
        self._eps = _frozen(np.full((nb, 1, 1), pd * _LN_EPS, f32))
        self._neg_half = _frozen(np.full((nb, 1, 1), -0.5, f32))
        # without step conditioning the tanh writes straight into the coin head's input
        self._h = np.empty((nb, 1, pd), f32) if cfg.use_step else self._c_in3

    def _tables(self, brs: list[dict[str, npt.NDArray[np.float64]]]) -> None:
        """Per k_hat in [0, K): the rows (t_gc, t_bc, t_ew, t_eb), each (..., nb, 1, proj_dim).

        beta is stored centred, since the post-affine LN subtracts the mean of
        (1 + gamma) * h + beta; (1 + gamma) and (1 - eta) share one table so one multiply
        gives both products with h; t_ew carries the sqrt(pd) of the sum-based inv_std.
        The rows are kept as a list of view tuples: a list index is ~0.04 us, four numpy
        indexings ~0.4 us.
        """
        nb, pd = self.nb, self.cfg.proj_dim

        def table(key: str) -> npt.NDArray[np.float64]:
            return np.concatenate([b[key] for b in brs], axis=1).reshape(-1, nb, 1, pd)

        t_gc = _f32(np.stack([table("t_g"), table("t_c")], axis=1))
        t_b = table("t_b")
        t_bc = _f32(t_b - t_b.mean(axis=3, keepdims=True))
        t_ew, t_eb = _f32(np.sqrt(pd) * table("t_ew")), _f32(table("t_eb"))
        self._rows = [(t_gc[k], t_bc[k], t_ew[k], t_eb[k]) for k in range(self.cfg.step_horizon)]
        self._centre = _f32(np.eye(pd) - 1.0 / pd)  # centres (1 + gamma) * h
        self._gc = np.empty((2, nb, 1, pd), np.float32)
        self._g = np.empty((nb, 1, pd), np.float32)

    def _bind(self) -> None:
        """The per-step operands, in the order `coin_prepared` unpacks them."""
        nb, pd = self.nb, self.cfg.proj_dim
        self._state_ops = (self._x[:-1], self._x, self.s1_wt, self._s1, self._z_sh,
                           self._h1[:-1], self._h1, self.s2_wt, self._s2, self._h2)
        self._mix_ops = (self.mx_wt, self._mx, self._z_mh, self._m1[:-1], self._m1, self.pm_wt,
                         self._p, self._p.reshape(nb, pd), self._p.reshape(nb, 1, pd))
        self._ln_ops = (self._var, self._var.reshape(nb), self._eps, self._neg_half,
                        self.ln_sw, self.ln_b, self._h)
        self._coin_ops = (self._c_in, self.c1_wt, self._cz, self._z_hh, self._c1[:-1],
                          self._c1, self.c2_wt)
        if self.cfg.use_step:
            self._film_ops = (self._gc, self._gc[0].reshape(nb, pd), self._centre, self._g,
                              self._g.reshape(nb, pd), self._gc[1], self._c_in3)

    @property
    def vl_dim(self) -> int:
        """D_v + D_l, the width of the pooled input."""
        return self._vl

    @property
    def mix_width(self) -> int:
        """nb * mix_hidden, the width of `mix_vl`'s output."""
        return int(self.vl_wt.shape[1])

    def mix_vl(self, vl_aug: F32, out: F32 | None = None) -> F32:
        """W_vl @ norm([h^v; h^l]) + b (nb * mix_hidden,) from vl_aug = [h^v; h^l; 1] (D_v + D_l + 1,).

        Into `out` if given, else a fresh array; the same BLAS call either way, so both give
        the same bits. Reads only read-only weights: safe on any thread.
        """
        if out is None:
            out = np.empty(self.mix_width, np.float32)
        np.dot(vl_aug, self.vl_wt, out=out)
        return out

    def coin(self, vl: F32, proprio: F32, step: int) -> F32:
        """v_k (d,) from the raw pooled [h^v; h^l] (D_v + D_l,), proprio (D_p,), 1-based step."""
        aug = np.ones(self._vl + 1, np.float32)
        aug[: self._vl] = vl
        return self.coin_prepared(self.mix_vl(aug), proprio, step)

    def coin_prepared(self, mix_vl: F32, proprio: npt.ArrayLike, step: int) -> F32:
        """v_k (d,), a fresh array, from `mix_vl`'s output, proprio (D_p,) and the 1-based step.

        proprio is cast into a float32 buffer (same-kind casting, no allocation for an
        ndarray); its shape is the caller's to check (a scalar would broadcast).
        """
        x_v, x, w_s1, s1, z_s, h1_v, h1, w_s2, s2, h2 = self._state_ops
        w_mx, mx, z_m, m1_v, m1, w_pm, p, p2, p3 = self._mix_ops
        var, var1, eps, neg_half, ln_sw, ln_b, h = self._ln_ops
        _copyto(x_v, proprio)
        _dot(x, w_s1, s1)  # E_x, normalisation folded in
        _maximum(s1, z_s, out=h1_v)
        _dot(h1, w_s2, s2)
        _maximum(s2, z_s, out=h2)
        _dot(h2, w_mx, mx)  # M_mix layer 1: the per-step part, then the per-tap term
        _add(mx, mix_vl, mx)
        _maximum(mx, z_m, out=m1_v)
        _dot(m1, w_pm, p)  # M_mix layer 2 and W_proj's Linear, centred for the LN
        _vecdot(p2, p2, var1)  # inv_std = 1 / sqrt(sum(p^2) + pd * eps)
        _add(var, eps, var)
        _power(var, neg_half, var)
        _multiply(p3, var, h)
        _multiply(h, ln_sw, h)
        _add(h, ln_b, h)
        _tanh(h, h)
        if self._rows:  # FiLM and gate: eta * post_ln((1 + gamma) * h + beta) + (1 - eta) * h
            t_gc, t_bc, t_ew, t_eb = self._rows[min(max(int(step) - 1, 0), len(self._rows) - 1)]
            gc, gc_g, centre, g, g2, gc_c, c_in3 = self._film_ops
            _multiply(t_gc, h, gc)  # [(1 + gamma) * h, (1 - eta) * h]
            _dot(gc_g, centre, g2)
            _add(g, t_bc, g)
            _vecdot(g2, g2, var1)
            _add(var, eps, var)
            _power(var, neg_half, var)
            _multiply(g, var, g)
            _multiply(g, t_ew, g)
            _add(g, t_eb, g)
            _add(g, gc_c, c_in3)
        c_in, w_c1, cz, z_c, c1_v, c1, w_c2 = self._coin_ops
        _dot(c_in, w_c1, cz)
        _maximum(cz, z_c, out=c1_v)
        return cast(F32, _dot(c1, w_c2))

    def score(self, vl: F32, proprio: F32, step: int) -> float:
        """s_k = ||v_k||^2 (a float, no unit) for one observation."""
        v = self.coin(vl, proprio, step)
        return float(np.dot(v, v))

    def score_prepared(self, mix_vl: F32, proprio: npt.ArrayLike, step: int) -> float:
        """s_k from `mix_vl`'s output (see `coin_prepared`)."""
        v = self.coin_prepared(mix_vl, proprio, step)
        return float(np.dot(v, v))
