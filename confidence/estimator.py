"""The online estimator: `reset()` at episode start, `update(tap, proprio, step)` per step.

Each update pools the tap's token states (masked mean), scores the step with the
numpy fast path, pushes s_k into the running mean / max and maps the configured
aggregate through the stored Platt calibration. O(1) per step, batch 1, one core.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
import numpy.typing as npt
import torch

from . import checkpoint as ckpt_io
from .calibrate import PrefixAggregator, platt_scalar
from .checkpoint import Checkpoint
from .fast import FastScorer
from .tap import FeatureTap

F32 = npt.NDArray[np.float32]


@dataclass(frozen=True, kw_only=True, slots=True)
class ConfidenceReading:
    """One step's reading.

    step: k, 1-based control step. score: s_k = ||v_k||^2 (inverse success support,
    unitless; larger = less supported). u_mean, u_max: running mean / max of
    s_1..s_k. p_success: calibrated P(task success | prefix) from the online map on
    the configured aggregate, None when uncalibrated. p_pre_execution: the
    pre-execution map on u_1 = s_1, only at the first update of an episode.
    """

    step: int
    score: float
    u_mean: float
    u_max: float
    p_success: float | None
    p_pre_execution: float | None = None


def _check_stream(states: F32 | None, dim: int, name: str) -> F32 | None:
    if dim == 0:
        return None
    if states is None:
        raise ValueError(f"FeatureTap.{name} is empty but the estimator expects {dim} features")
    if states.shape[-1] != dim:
        raise ValueError(
            f"FeatureTap.{name} has width {states.shape[-1]}, the estimator expects {dim}"
        )
    return states


def pool_into(out: F32, states: F32 | None, mask: npt.NDArray[np.bool_] | None, name: str) -> None:
    """Write the (D,) masked mean of (N, D) token states, or the (D,) pooled vector, to out."""
    st = _check_stream(states, out.shape[0], name)
    if st is None:
        return
    if st.ndim == 1:
        out[:] = st
    elif mask is None:
        np.sum(st, axis=0, out=out)
        out *= np.float32(1.0 / st.shape[0])
    else:  # one matvec with the weights mask / count: ~3x cheaper than a masked mean in numpy
        w = np.multiply(mask, np.float32(1.0 / np.count_nonzero(mask)), dtype=np.float32)
        if st.dtype == np.float32:
            np.dot(w, st, out=out)  # np.dot's out= wants the exact result type
        else:
            np.matmul(w, st, out=out)


def pool(states: F32 | None, mask: npt.NDArray[np.bool_] | None, dim: int, name: str) -> F32:
    """(dim,) masked mean of (N, dim) token states, or the (dim,) pooled vector itself."""
    out = np.zeros(dim, dtype=np.float32)
    pool_into(out, states, mask, name)
    return out


class Estimator:
    """VLAConf task-success confidence for one running episode."""

    def __init__(self, checkpoint: Checkpoint) -> None:
        self.checkpoint = checkpoint
        cfg = checkpoint.net.cfg
        self.cfg = cfg
        self._fast = FastScorer(checkpoint.net)
        self._visual_in, self._language_in = self._fast.visual_in, self._fast.language_in
        self._agg = PrefixAggregator()
        self._last_step = 0
        cal = checkpoint.calibration
        self._online = cal.online
        self._pre = cal.pre
        self._use_max = cal.aggregate == "max"

    @classmethod
    def load(cls, path: str | Path) -> Estimator:
        """An estimator from a checkpoint file (see `checkpoint.py` for the format)."""
        return cls(ckpt_io.load(path))

    def reset(self) -> None:
        """Forget the prefix: call before the first step of every episode."""
        self._agg.reset()
        self._last_step = 0

    def update(self, tap: FeatureTap, proprio: npt.ArrayLike, step: int) -> ConfidenceReading:
        """Score control step `step` (1-based, strictly increasing within an episode).

        tap: this step's frozen VLA features; proprio: (D_p,) proprioceptive state.
        """
        if step <= self._last_step:
            raise ValueError(
                f"step {step} does not follow step {self._last_step}; call reset() first"
            )
        cfg = self.cfg
        x = np.asarray(proprio, dtype=np.float32)
        if x.shape != (cfg.proprio_dim,):
            raise ValueError(
                f"proprio has shape {x.shape}, the estimator expects ({cfg.proprio_dim},)"
            )
        pool_into(self._visual_in, tap.visual, tap.visual_mask, "visual")
        pool_into(self._language_in, tap.language, tap.language_mask, "language")
        s = self._fast.score_buffered(x, step)
        first = self._agg.count == 0
        u_mean, u_max = self._agg.push(s)
        self._last_step = step
        p = None
        if self._online is not None:
            p = platt_scalar(self._online, u_max if self._use_max else u_mean)
        p_pre = platt_scalar(self._pre, s) if first and self._pre is not None else None
        return ConfidenceReading(
            step=step, score=s, u_mean=u_mean, u_max=u_max, p_success=p, p_pre_execution=p_pre
        )


@torch.no_grad()
def score_steps(
    checkpoint: Checkpoint,
    visual: F32,
    language: F32,
    proprio: F32,
    steps: npt.NDArray[np.int64],
    *,
    batch: int = 8192,
) -> npt.NDArray[np.float64]:
    """Offline torch scores s_k (N,) for N pooled steps: visual (N, D_v), language
    (N, D_l), proprio (N, D_p), steps (N,) 1-based."""
    net = checkpoint.net
    out = []
    for i in range(0, len(steps), batch):
        sl = slice(i, i + batch)
        s = net(
            torch.as_tensor(visual[sl]),
            torch.as_tensor(language[sl]),
            torch.as_tensor(proprio[sl]),
            torch.as_tensor(steps[sl]),
        )
        out.append(s.to(torch.float64).numpy())
    return np.concatenate(out) if out else np.zeros(0)
