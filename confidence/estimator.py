"""The online estimator: `reset()` at episode start, `update(features, proprio, step)` per step.

The work is split by how often its input changes. The policy's `FeatureTap` changes once
per action chunk: `prepare(tap)` pools its token states (masked mean) and computes the
one term of the network that depends only on them (see `fast.py`), giving an immutable
`PreparedTap`; call it on the inference thread, off the control loop. Proprio and the
step index change every step: `update(prepared, proprio, step)` runs the rest of the
numpy fast path, pushes s_k into the running mean / max and maps the configured
aggregate through the stored Platt calibration. O(1) per step, batch 1, one core.
`update(tap, ...)` with a raw tap prepares it on the spot and gives the same bits.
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


@dataclass(frozen=True, slots=True, eq=False)
class PreparedTap:
    """One `FeatureTap` after `Estimator.prepare`: all of the estimator's work that depends
    only on the policy's features, done once per action chunk.

    pooled: (D_v + D_l,) float32, the masked-mean-pooled [h^v; h^l] (raw, not normalised).
    mix_vl: (nb * mix_hidden,) float32, W_vl @ norm([h^v; h^l]) + b of M_mix's first layer,
    the trained head's block then (with the prior) the prior's.

    Immutable, so safe to hand between threads: the dataclass is frozen, both arrays are
    read-only views of one fresh array (their writeable flag cannot be set again), and
    it keeps no reference to the tap's arrays, so a policy that reuses its buffers for the
    next forward pass cannot change it. Make it on the inference thread, right after the
    forward pass, and hand it to the control thread with the chunk (through the
    inference future, or one attribute assignment); no lock is needed, and `prepare`
    touches none of the estimator's per-step buffers. It holds nothing of the episode (no
    step, no prefix): drop it at episode end like the tap it came from. It is valid only
    for the estimator that made it (`update` refuses another's: its weights may differ).
    """

    pooled: F32
    mix_vl: F32
    owner: FastScorer


class Estimator:
    """VLAConf task-success confidence for one running episode.

    Threads: `prepare` may run on any thread at any time (it reads only read-only
    weights); `reset` and `update` belong to one thread, the control loop's.
    """

    def __init__(self, checkpoint: Checkpoint) -> None:
        self.checkpoint = checkpoint
        cfg = checkpoint.net.cfg
        self.cfg = cfg
        self._fast = FastScorer(checkpoint.net)
        # scratch for `update` on a raw tap (control thread only): [h^v; h^l; 1], mix_vl
        self._vl_aug = np.ones(self._fast.vl_dim + 1, np.float32)
        self._mix = np.empty(self._fast.mix_width, np.float32)
        self._agg = PrefixAggregator()
        self._last_step = 0
        self._proprio_shape = (cfg.proprio_dim,)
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

    def _pool(self, tap: FeatureTap, vl_aug: F32) -> None:
        """Pool the tap's streams into vl_aug = [h^v; h^l; 1]."""
        dv = self.cfg.visual_dim
        pool_into(vl_aug[:dv], tap.visual, tap.visual_mask, "visual")
        pool_into(vl_aug[dv:-1], tap.language, tap.language_mask, "language")

    def prepare(self, tap: FeatureTap) -> PreparedTap:
        """The per-chunk part of the work on `tap` (pooling and the features' term of the
        network), for `update`. Safe on any thread, also while `update` runs on another:
        run it on the inference thread when the chunk is made (about 10-20 us on one core at
        the built-in VLA's sizes; see docs/confidence.md). Raises ValueError naming the
        stream on a width mismatch or a missing stream."""
        n = self._fast.vl_dim + 1
        buf = np.ones(n + self._fast.mix_width, np.float32)  # [h^v; h^l; 1 | mix_vl]
        vl_aug, mix = buf[:n], buf[n:]
        self._pool(tap, vl_aug)
        self._fast.mix_vl(vl_aug, mix)
        # The fields are views of `buf` taken after it is made read-only: such a view cannot
        # be made writeable (views taken before would stay writeable).
        buf.flags.writeable = False
        return PreparedTap(pooled=buf[: n - 1], mix_vl=buf[n:], owner=self._fast)

    def update(
        self, features: PreparedTap | FeatureTap, proprio: npt.ArrayLike, step: int
    ) -> ConfidenceReading:
        """Score control step `step` (1-based, strictly increasing within an episode).

        features: the newest chunk's `prepare(tap)` (the fast way), or the raw tap itself
        (prepared here, the same bits); proprio: (D_p,) proprioceptive state. Raises
        ValueError, with the state unchanged, on a step out of order, a wrong proprio
        shape, a bad tap or another estimator's PreparedTap.
        """
        if step <= self._last_step:
            raise ValueError(
                f"step {step} does not follow step {self._last_step}; call reset() first"
            )
        # (np.shape costs ~0.2 us on an ndarray, .shape ~0.05: this runs every step)
        shape = proprio.shape if type(proprio) is np.ndarray else np.shape(proprio)
        if shape != self._proprio_shape:
            raise ValueError(f"proprio has shape {shape}, the estimator expects {self._proprio_shape}")
        if isinstance(features, PreparedTap):
            if features.owner is not self._fast:
                raise ValueError("PreparedTap was made by another Estimator; prepare it with this one")
            mix = features.mix_vl
        else:
            self._pool(features, self._vl_aug)
            mix = self._fast.mix_vl(self._vl_aug, self._mix)
        v = self._fast.coin_prepared(mix, proprio, step)
        s = float(np.dot(v, v))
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
