"""`BuiltinVLA`: the project's own flow-matching VLA as a `Policy`.

Per chunk: one trunk pass over [64 visual | 16 language | 1 proprio] tokens, then
`flow_steps` Euler steps of the MLP head (the trunk is not re-run). The `FeatureTap` is
read from that same trunk pass at the checkpoint's `tap_layer`: visual (64, D) and
language (16, D) token states, float32, with the language validity mask.

Image path: the scene camera frame (e.g. 1280x720 in sim) is first area-resized to the
size the demos were recorded at (320x180), then to S x S, so inference sees what the
training frames went through (minus the video codec).
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import cv2
import numpy as np
import numpy.typing as npt
import torch

from vlaconf.confidence.tap import FeatureTap

from .base import Observation, PolicyMetadata, PolicyOutput
from .motion import plan_start
from .vla_checkpoint import VLACheckpoint, load
from .vla_data import resize
from .vla_kinematics import kinematics, proprio_features
from .vla_model import TrunkOutput
from .vla_vocab import words_of


class BuiltinVLA:
    """checkpoint: path or loaded checkpoint; flow_steps: Euler steps per chunk;
    threads: torch intra-op threads to set (None = leave torch's setting);
    gripper_levels: the closures the demos command, e.g. (0, 0.2, 1) where the towel's
    expert approaches with its fingers at 60 mm; the sampled closure is sent as the nearest.
    None: the levels the checkpoint's training recorded (`train.gripper_levels`), and for a
    checkpoint without them the threshold rule. A checkpoint that recorded them per
    instruction (`train.gripper_levels_by_instruction`) sends each instruction's own, set
    at `reset`, so the duck never gets the towel's 0.2; an instruction it has none for
    gets the levels of all the demos;
    gripper_threshold: that rule, closure above it sent as 1 (closed), else 0, which sends
    the towel's 0.2 as fully open (None = as sampled, recorded levels or not);
    noise_scale: the flow's starting noise (1 = as trained; 0 = from the origin, the same
    chunk for the same observation). 0 by default: on the cup it gave 4/20 against 0/20 at 1
    (DAgger round 2) and 6/20 against 2/20 at 0.5 (round 4), docs/policy_runs.md."""

    def __init__(self, checkpoint: str | Path | VLACheckpoint, *, flow_steps: int = 10,
                 threads: int | None = None, gripper_threshold: float | None = 0.5,
                 noise_scale: float = 0.0, gripper_levels: Sequence[float] | None = None):
        if gripper_threshold is not None and not 0.0 < gripper_threshold < 1.0:
            raise ValueError(f"gripper_threshold must be in (0, 1) or None, got {gripper_threshold}")
        if not 0.0 <= noise_scale <= 1.0:
            raise ValueError(f"noise_scale must be in [0, 1], got {noise_scale}")
        self.noise_scale = noise_scale
        if flow_steps < 1:
            raise ValueError(f"flow_steps must be >= 1, got {flow_steps}")
        self.ckpt = checkpoint if isinstance(checkpoint, VLACheckpoint) else load(checkpoint)
        self.model = self.ckpt.model.eval()
        self.cfg = self.model.cfg
        self.flow_steps = flow_steps
        # The demos command a few closures, never a blend: a sampled 0.35 where the flow is
        # unsure of the timing half-closed the hand over the cup, and the next chunk read the
        # narrower fingers as a grasp (measured, docs/policy.md). The cup's and the duck's
        # experts command 0 or 1; the towel's also 0.2, which the threshold sends as 0.
        self.gripper_threshold = gripper_threshold
        self._fixed_levels, self._levels_by_instruction = self._closure_levels(gripper_levels)
        self.gripper_levels = self._fixed_levels
        if threads is not None:
            torch.set_num_threads(threads)
        self.camera = self.ckpt.camera.removeprefix("observation.images.")
        self._gen = torch.Generator().manual_seed(0)
        self._words = torch.zeros(1, self.cfg.max_words, dtype=torch.int64)
        self._mask = torch.zeros(1, self.cfg.max_words, dtype=torch.bool)
        self._kin = kinematics(self.ckpt.robot) if self.cfg.action_space == "tcp_delta" else None
        self.reset(instruction="", seed=0)

    @property
    def metadata(self) -> PolicyMetadata:
        return PolicyMetadata(name="builtin-vla", chunk=self.cfg.chunk,
                              control_hz=self.ckpt.control_hz, uses_images=True)

    @property
    def tap_widths(self) -> tuple[int, int]:
        """(visual, language) widths of the pooled tap: the trunk's width, both."""
        return self.cfg.d_model, self.cfg.d_model

    def reset(self, *, instruction: str, seed: int) -> None:
        """Tokenise the instruction, pick its closure levels and reseed the flow noise (same
        seed, same chunks)."""
        words, mask = self.ckpt.vocab.encode(instruction, self.cfg.max_words)
        self._words = torch.from_numpy(words)[None]
        self._mask = torch.from_numpy(mask)[None]
        self._gen = torch.Generator().manual_seed(int(seed))
        self.gripper_levels = self._levels_by_instruction.get(_words(instruction),
                                                              self._fixed_levels)

    def _closure_levels(self, given: Sequence[float] | None) -> tuple[
            npt.NDArray[np.float64] | None, dict[str, npt.NDArray[np.float64]]]:
        """(levels for any instruction, levels by normalised instruction) under the
        constructor's rule; the recorded ones are validated here, naming the field."""
        if given is not None:
            return _levels(given), {}
        recorded = self.ckpt.train.get("gripper_levels")
        if self.gripper_threshold is None or not recorded or len(recorded) < 2:
            return None, {}
        try:
            fixed = _levels(recorded)
        except ValueError as exc:
            raise ValueError(f"checkpoint field 'train.gripper_levels': {exc}") from None
        by_text: dict[str, npt.NDArray[np.float64]] = {}
        for text, levels in (self.ckpt.train.get("gripper_levels_by_instruction") or {}).items():
            if len(levels) < 2:  # an instruction whose demos never opened: all the demos'
                continue
            try:
                by_text[_words(text)] = _levels(levels)
            except ValueError as exc:
                raise ValueError(f"checkpoint field 'train.gripper_levels_by_instruction' "
                                 f"[{text!r}]: {exc}") from None
        return fixed, by_text

    def _image(self, obs: Observation) -> torch.Tensor:
        if self.camera not in obs.images:
            raise ValueError(f"BuiltinVLA needs camera {self.camera!r} in Observation.images "
                             f"(have {sorted(obs.images)})")
        frame = obs.images[self.camera]
        w, h = self.ckpt.record_size
        if frame.shape[0] > h and frame.shape[1] > w:
            frame = np.asarray(cv2.resize(frame, (w, h), interpolation=cv2.INTER_AREA), np.uint8)
        img = resize(frame, self.cfg.input_size)
        return torch.from_numpy(np.ascontiguousarray(img)).permute(2, 0, 1)[None].float() / 255.0

    def _trunk(self, obs: Observation) -> tuple[TrunkOutput, np.ndarray]:
        """One trunk pass over `obs`; returns its output and the chunk's base (the target in
        force, as the demos' chunks start)."""
        base = plan_start(obs, None)
        feats = proprio_features(self._kin, obs.state[None], base[None])[0]
        s = torch.from_numpy(self.ckpt.norm.norm_state(feats))[None]
        return self.model.trunk(self._image(obs), self._words, self._mask, s), base

    def _tap(self, out: TrunkOutput) -> FeatureTap:
        return FeatureTap(visual=out.visual[0].float().numpy().copy(), visual_mask=None,
                          language=out.language[0].float().numpy().copy(),
                          language_mask=out.language_mask[0].numpy().copy(),
                          layer=self.cfg.tap_layer)

    @torch.inference_mode()
    def features(self, obs: Observation) -> FeatureTap:
        """The tap of `obs` alone: one trunk pass, no flow steps (`FeatureShadow`)."""
        return self._tap(self._trunk(obs)[0])

    @torch.inference_mode()
    def infer(self, obs: Observation) -> PolicyOutput:
        """actions (H, 8): absolute joint targets [rad] and gripper closure in [0, 1],
        clipped to the demos' joint range (plus a 0.05 rad margin). A tcp_delta model's
        chunk (TCP motions from the observed pose) goes through IK first."""
        norm = self.ckpt.norm
        out, base = self._trunk(obs)
        normed = self.model.sample(out.context, self.flow_steps, generator=self._gen,
                                   noise_scale=self.noise_scale)[0].numpy()
        if self._kin is None:
            actions = norm.absolute(normed, obs.state)
        else:
            actions = norm.clip(self._kin.to_joints(base, norm.denorm_actions(normed)))
        if self.gripper_levels is not None:
            near = np.abs(actions[:, 7, None] - self.gripper_levels[None, :]).argmin(axis=1)
            actions[:, 7] = self.gripper_levels[near]
        elif self.gripper_threshold is not None:
            actions[:, 7] = (actions[:, 7] > self.gripper_threshold).astype(np.float64)
        return PolicyOutput(actions=actions, features=self._tap(out))


def _words(text: str) -> str:
    """An instruction as the level table keys it: its vocabulary words, space-joined."""
    return " ".join(words_of(text))


def _levels(levels: Sequence[float]) -> npt.NDArray[np.float64]:
    out = np.unique(np.asarray(levels, np.float64))
    if len(out) < 2 or out[0] < 0.0 or out[-1] > 1.0:
        raise ValueError(f"gripper_levels must be two or more closures in [0, 1], got {list(levels)}")
    return out
