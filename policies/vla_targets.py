"""The built-in VLA's training targets: demos seen in the model's action space, normalised.

`ChunkSpace` gives, per demo step i, the proprio features and the (H, A) chunk target:
  joint_delta: state (8,) as recorded; rows q_{i+k} - q_i (rad) and the closure;
  tcp_delta: state (20,) with the TCP pose and its lag; rows are TCP motions relative
    to the base (the target in force at step i) and the closure (`vla_kinematics`; TCP
    poses are computed once at load).
`Normaliser` holds per-feature and per-(row, column) statistics and the joint bounds the
policy clips to; `Batcher` turns step indices into model tensors.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
import numpy.typing as npt
import torch

from .vla_data import ENV_SIZE, F32, DemoSet
from .vla_kinematics import TCP_POSITION, TcpKinematics, proprio_features
from .vla_model import RELATIVE_SCALE
from .vla_vocab import Vocab


def chunk_targets(state: F32, chunk: F32) -> F32:
    """joint_delta: state (N, 8), absolute chunk (N, H, 8) -> joint deltas, gripper as is."""
    out = chunk.copy()
    out[..., :7] -= state[:, None, :7]
    return out


class ChunkSpace:
    """A `DemoSet` in one action space; `kin` given = tcp_delta, None = joint_delta."""

    def __init__(self, demos: DemoSet, horizon: int, kin: TcpKinematics | None = None):
        self.demos, self.kin = demos, kin
        self.chunk_idx, self.valid = demos.chunk_indices(horizon)
        if kin is None:
            self.state: F32 = demos.state
            return
        assert demos.commanded is not None
        self._pos, self._rot = kin.poses(demos.commanded)  # the base
        self._apos, self._arot = kin.poses(demos.action[:, :7])
        # The very function inference uses, so the two cannot drift apart.
        self.state = proprio_features(kin, demos.state, demos.commanded)

    def targets(self, idx: npt.NDArray[np.int64]) -> F32:
        """(B,) step indices -> (B, H, A) un-normalised chunk targets."""
        ci = self.chunk_idx[idx]
        if self.kin is None:
            return chunk_targets(self.demos.state[idx], self.demos.action[ci])
        return self.kin.chunk_targets(self._pos[idx], self._rot[idx], self._apos[ci],
                                      self._arot[ci], self.demos.action[ci][..., 7])


@dataclass(frozen=True)
class Normaliser:
    """state_mean/std (S,); action_mean/std (H, A) of the chunk targets; action_low/high
    (8,) absolute joint and closure bounds the policy clips to; env_mean/std (12,) of the
    key points (training only; zeros and ones when no demo recorded them)."""

    state_mean: F32
    state_std: F32
    action_mean: F32
    action_std: F32
    action_low: F32
    action_high: F32
    env_mean: F32 | None = None
    env_std: F32 | None = None

    @classmethod
    def fit(cls, demos: DemoSet, horizon: int, margin: float = 0.05, *,
            space: ChunkSpace | None = None) -> Normaliser:
        space = space or ChunkSpace(demos, horizon)
        target = np.concatenate([space.targets(part) for part in
                                 np.array_split(np.arange(len(demos)), max(1, len(demos) // 4096))])
        low = demos.action.min(0) - margin
        high = demos.action.max(0) + margin
        low[7], high[7] = 0.0, 1.0
        env = demos.env if demos.env is not None else np.full((len(demos), ENV_SIZE), np.nan)
        seen = np.isfinite(env).any(0)
        with np.errstate(invalid="ignore"):
            env_mean = np.where(seen, np.nanmean(np.where(seen, env, 0.0), 0), 0.0)
            env_std = np.where(seen, np.nanstd(np.where(seen, env, 0.0), 0) + 1e-3, 1.0)
        # Floors: the TCP features (m, rotation-matrix entries) of a hand held down barely
        # vary in the demos; dividing by their ~1e-3 spread would amplify closed-loop IK
        # tracking error 500x into the proprio token.
        floor = np.full(space.state.shape[1], 1e-3, np.float32)
        floor[8:] = 1e-2
        return cls(state_mean=space.state.mean(0), state_std=np.maximum(space.state.std(0), floor),
                   action_mean=target.mean(0), action_std=target.std(0) + 1e-3,
                   action_low=low.astype(np.float32), action_high=high.astype(np.float32),
                   env_mean=env_mean.astype(np.float32), env_std=env_std.astype(np.float32))

    def to_json(self) -> dict[str, Any]:
        return {k: np.asarray(getattr(self, k)).tolist() for k in self.__dataclass_fields__
                if getattr(self, k) is not None}

    @classmethod
    def from_json(cls, d: dict[str, Any], horizon: int, *, state_dim: int = 8,
                  action_dim: int = 8) -> Normaliser:
        shapes = {"state_mean": (state_dim,), "state_std": (state_dim,),
                  "action_mean": (horizon, action_dim), "action_std": (horizon, action_dim),
                  "action_low": (8,), "action_high": (8,)}
        optional = {"env_mean": (ENV_SIZE,), "env_std": (ENV_SIZE,)}
        out = {}
        for name, shape in {**shapes, **optional}.items():
            if name not in d:
                if name in optional:
                    continue
                raise ValueError(f"field 'normalisation.{name}': missing")
            arr = np.asarray(d[name], dtype=np.float32)
            if arr.shape != shape or not np.isfinite(arr).all():
                raise ValueError(f"field 'normalisation.{name}': shape {arr.shape} "
                                 f"(want {shape}) or non-finite values")
            out[name] = arr
        return cls(**out)

    def norm_state(self, state: F32) -> F32:
        out: F32 = ((state - self.state_mean) / self.state_std).astype(np.float32)
        return out

    def norm_actions(self, target: F32) -> F32:
        out: F32 = ((target - self.action_mean) / self.action_std).astype(np.float32)
        return out

    def norm_env(self, env: F32) -> F32:
        if self.env_mean is None or self.env_std is None:
            return np.full_like(env, np.nan, dtype=np.float32)
        out: F32 = ((env - self.env_mean) / self.env_std).astype(np.float32)
        return out

    def denorm_actions(self, normed: F32) -> npt.NDArray[np.float64]:
        """(..., H, A) normalised -> un-normalised chunk targets."""
        out: npt.NDArray[np.float64] = (normed * self.action_std + self.action_mean).astype(np.float64)
        return out

    def absolute(self, normed: F32, state: F32) -> npt.NDArray[np.float64]:
        """joint_delta: (..., H, 8) normalised chunk + (..., 8) observed state -> absolute,
        clipped."""
        out = self.denorm_actions(normed)
        out[..., :7] += state[..., None, :7]
        return self.clip(out)

    def clip(self, joints: npt.NDArray[np.float64]) -> npt.NDArray[np.float64]:
        """(..., 8) absolute joint targets and closure, clipped to the demos' range."""
        return np.clip(joints, self.action_low, self.action_high)


def image_tensor(frames: npt.NDArray[np.uint8]) -> torch.Tensor:
    """(B, S, S, 3) uint8 frames -> (B, 3, S, S) float in [0, 1], the model's image input."""
    return torch.from_numpy(frames).permute(0, 3, 1, 2).float().div_(255.0)


class Batcher:
    """Turns step indices into model tensors (see `VLAModel.loss` for the shapes)."""

    def __init__(self, demos: DemoSet, norm: Normaliser, vocab: Vocab, *, horizon: int,
                 max_words: int, shift: int = 4, space: ChunkSpace | None = None,
                 aux_points: int = 0, relative: bool = False):
        self.demos, self.norm, self.horizon, self.shift = demos, norm, horizon, shift
        self.space = space or ChunkSpace(demos, horizon)
        self.valid = self.space.valid
        self.aux = 3 * aux_points
        if relative and (self.space.kin is None or not aux_points):
            raise ValueError("relative targets need the tcp_delta space (the TCP position) "
                             "and aux_points > 0")
        self.relative = relative
        enc = [vocab.encode(t, max_words) for t in demos.instructions]
        self.words = np.stack([e[0] for e in enc])
        self.word_mask = np.stack([e[1] for e in enc])

    def batch(self, idx: npt.NDArray[np.int64], rng: np.random.Generator | None
              ) -> dict[str, torch.Tensor]:
        """rng given: random +-`shift` pixel translation per sample (edge padding)."""
        d = self.demos
        img = d.frames[idx]
        if rng is not None and self.shift:
            s, n = self.shift, img.shape[1]
            padded = np.pad(img, ((0, 0), (s, s), (s, s), (0, 0)), mode="edge")
            off = rng.integers(0, 2 * s + 1, size=(len(idx), 2))
            img = np.stack([p[y: y + n, x: x + n] for p, (y, x) in zip(padded, off, strict=True)])
        ins = d.instruction[idx]
        out = {
            "image": image_tensor(img),
            "words": torch.from_numpy(self.words[ins]),
            "word_mask": torch.from_numpy(self.word_mask[ins]),
            "state": torch.from_numpy(self.norm.norm_state(self.space.state[idx])),
            "actions": torch.from_numpy(self.norm.norm_actions(self.space.targets(idx))),
            "action_valid": torch.from_numpy(self.valid[idx]),
        }
        if self.aux and d.env is not None:
            out["env"] = torch.from_numpy(self.norm.norm_env(d.env[idx])[:, : self.aux])
            if self.relative:
                out["relative"] = torch.from_numpy(self.relative_targets(idx))
        return out

    def relative_targets(self, idx: npt.NDArray[np.int64]) -> F32:
        """(B, 3 * aux_points) each key point minus the TCP position [RELATIVE_SCALE m],
        world frame (the robot's base is the world origin), NaN where a task has no point."""
        assert self.demos.env is not None
        n = self.aux // 3
        points = self.demos.env[idx, : self.aux].reshape(-1, n, 3)
        tcp = self.space.state[idx, TCP_POSITION]
        return ((points - tcp[:, None, :]) / RELATIVE_SCALE).reshape(-1, self.aux).astype(np.float32)
