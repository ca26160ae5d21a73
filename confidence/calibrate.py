"""Prefix aggregation (running mean / max) and constrained Platt scaling.

u_t = phi(s_1..s_t) with phi the running mean or the running max; u_1 = s_1 for
pre-execution. h(u) = sigmoid(-a * u + b) with a = softplus(a_raw) >= 0, fit by
L-BFGS on (optionally weighted) binary cross-entropy; the CFN head stays fixed.
"""

from __future__ import annotations

import math
from typing import cast

import numpy as np
import numpy.typing as npt
import torch

from .config import Aggregate, PlattParams

FloatArray = npt.NDArray[np.float64]


class PrefixAggregator:
    """O(1)-per-step running mean and running max of the step scores s_k."""

    __slots__ = ("count", "max", "total")

    def __init__(self) -> None:
        self.count = 0
        self.total = 0.0
        self.max = -math.inf

    def reset(self) -> None:
        self.count, self.total, self.max = 0, 0.0, -math.inf

    def push(self, s: float) -> tuple[float, float]:
        """Add s_t; return (running mean, running max) of s_1..s_t."""
        self.count += 1
        self.total += s
        if s > self.max:
            self.max = s
        return self.total / self.count, self.max


def aggregate(scores: npt.ArrayLike, how: Aggregate) -> FloatArray:
    """(T,) prefix aggregates u_1..u_T of step scores (T,): running mean or max."""
    s = np.asarray(scores, dtype=np.float64)
    if how == "max":
        return cast(FloatArray, np.maximum.accumulate(s))
    if how == "mean":
        return np.cumsum(s) / np.arange(1, len(s) + 1)
    raise ValueError(f"unknown aggregate {how!r} (expected 'mean' or 'max')")


def platt_apply(params: PlattParams, u: npt.ArrayLike) -> FloatArray:
    """p = sigmoid(-a * u + b), elementwise, float64."""
    z = -params.a * np.asarray(u, dtype=np.float64) + params.b
    return cast(FloatArray, np.exp(-np.logaddexp(0.0, -z)))  # overflow-free sigmoid


def platt_scalar(params: PlattParams, u: float) -> float:
    """The same map for one float (no numpy call: the online path)."""
    z = -params.a * u + params.b
    if z >= 0:
        return 1.0 / (1.0 + math.exp(-z))
    e = math.exp(z)
    return e / (1.0 + e)


def fit_platt(
    u: npt.ArrayLike,
    success: npt.ArrayLike,
    weight: npt.ArrayLike | None = None,
    *,
    iterations: int = 200,
) -> PlattParams:
    """Fit (a >= 0, b) by weighted BCE of sigmoid(-a u + b) against success in {0,1}.

    u: (N,) aggregated scores; success: (N,) labels (1 = task success); weight:
    (N,) non-negative sample weights (default 1). The score is divided by its scale
    during the fit for conditioning and a is mapped back, so a is in 1/score units.
    """
    x = np.asarray(u, dtype=np.float64)
    y = np.asarray(success, dtype=np.float64)
    w = np.ones_like(x) if weight is None else np.asarray(weight, dtype=np.float64)
    if x.shape != y.shape or x.shape != w.shape or x.ndim != 1 or len(x) == 0:
        raise ValueError("fit_platt needs 1-D u, success and weight of one non-zero length")
    if not np.isfinite(x).all():
        raise ValueError("fit_platt: u has non-finite values")
    scale = float(np.std(x)) or 1.0
    centre = float(np.mean(x))
    xt = torch.as_tensor((x - centre) / scale)
    yt, wt = torch.as_tensor(y), torch.as_tensor(w / w.sum())
    rate = float(np.clip((w * y).sum() / w.sum(), 1e-4, 1 - 1e-4))
    a_raw = torch.tensor(0.0, dtype=torch.float64, requires_grad=True)
    b = torch.tensor(math.log(rate / (1 - rate)), dtype=torch.float64, requires_grad=True)
    opt = torch.optim.LBFGS([a_raw, b], max_iter=iterations, line_search_fn="strong_wolfe")

    def closure() -> torch.Tensor:
        opt.zero_grad()
        logits = -torch.nn.functional.softplus(a_raw) * xt + b
        loss = (
            wt * torch.nn.functional.binary_cross_entropy_with_logits(logits, yt, reduction="none")
        ).sum()
        loss.backward()  # type: ignore[no-untyped-call]
        return loss

    opt.step(closure)  # type: ignore[no-untyped-call]
    a_std = float(torch.nn.functional.softplus(a_raw).item())
    # sigmoid(-a_std (u - c)/scale + b) = sigmoid(-(a_std/scale) u + b + a_std c/scale)
    return PlattParams(a=a_std / scale, b=float(b.item()) + a_std * centre / scale)
