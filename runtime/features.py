"""Frozen VLA features for the estimator: the live tap a recording stores, and offline extraction.

The estimator (`confidence/dataset.py`) reads per-step `features.visual` and
`features.language` columns: the masked-mean-pooled visual and language token states
of the built-in VLA's `FeatureTap`. This module writes them, two ways:

- online, `LatestTap` (a `LoopHook`) keeps the pooled tap of the newest *installed*
  chunk; `EpisodeRecorder` stores it with every step (`--record`), together with
  `features.origin`, the `frame_index` of the observation that chunk was inferred from.
- offline, `extract` runs the policy's trunk over a recording and writes a copy of it
  with those columns (`python -m vlaconf.runtime.features --policy CKPT --dataset DIR
  --out DIR2`).

Timing, and why offline extraction mimics the chunk schedule: online the tap is only
refreshed when a chunk is installed, not every step. In lockstep (default loop config:
H = 16 rows, `execute_steps` 8, `lockstep_inference_steps` 2) the chunk of step 0 is
installed at once and later ones are requested 3 steps before the executed rows run out
and installed 2 steps after the request: origins 0, 5, 10, ..., installed at 0, 7, 12,
..., so step k sees the features of the frame and state of step o(k), 2 to 6 steps old,
while its proprio is step k's. `EstimatorConfidence` scores exactly that
(`update(tap, obs.state, obs.step + 1)`). A per-step offline tap (o(k) = k) would train
and calibrate the estimator on fresher features than it ever gets online, so the default
`schedule="chunk"` reproduces o(k) with the loop's own `ChunkSchedule` (or reads the
recorded `features.origin` of an online recording, the only source of truth in real
time); `schedule="step"` is the per-step variant, for analysis only.

Frames: the recording's video frames (record size, e.g. 320 x 180) go through the same
two resizes as `BuiltinVLA._image` (area resize to the checkpoint's record size when
larger, then to S x S). Offline frames have been through the H.264 codec and online
frames have not; that is the one difference left (measured in docs/dataset.md).
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import numpy.typing as npt
import torch
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeRemainingColumn

from vlaconf.confidence.estimator import Estimator, pool
from vlaconf.policies.base import Observation, PolicyOutput
from vlaconf.policies.vla_checkpoint import VLACheckpoint, VLACheckpointError, load
from vlaconf.policies.vla_data import commanded_joints, resize
from vlaconf.policies.vla_kinematics import kinematics, proprio_features
from vlaconf.runtime.chunks import ChunkSchedule
from vlaconf.runtime.config import LoopConfig, load_loop_config
from vlaconf.runtime.dataset_reader import DatasetReader
from vlaconf.runtime.dataset_schema import (
    FEATURES_LANGUAGE,
    FEATURES_ORIGIN,
    FEATURES_VISUAL,
    Column,
    StepSchema,
    policy_feature_columns,
)
from vlaconf.runtime.dataset_writer import DatasetWriter
from vlaconf.runtime.episode import Command, EpisodeResult, EpisodeSpec

F32 = npt.NDArray[np.float32]
VISUAL, LANGUAGE, ORIGIN = FEATURES_VISUAL, FEATURES_LANGUAGE, FEATURES_ORIGIN
FEATURE_COLUMNS = (VISUAL, LANGUAGE, ORIGIN)
SCHEDULES = ("chunk", "step")


@dataclass(frozen=True, kw_only=True)
class TapDims:
    """Widths of the pooled visual and language features [floats]."""

    visual: int
    language: int


def tap_dims(policy: Any) -> TapDims | None:
    """The pooled tap widths of a feature-tapping policy (one declaring `tap_widths`: the
    built-in VLA, `NoisyExpert`, `FeatureShadow`), also inside wrappers that keep it as
    `.policy` or `.inner` (`JudgedPolicy`, `PreparingPolicy`); None for a policy without
    features."""
    while True:
        widths = getattr(policy, "tap_widths", None)
        if widths is not None:
            return TapDims(visual=int(widths[0]), language=int(widths[1]))
        inner = getattr(policy, "policy", None) or getattr(policy, "inner", None)
        if inner is None:
            return None
        policy = inner


def load_estimator(path: str | Path, dims: TapDims | None, *, proprio_dim: int = 8) -> Estimator:
    """The VLAConf estimator at `path`, checked against the policy's tap before anything moves:
    a calibrated online map (an uncalibrated estimator never triggers) and the feature widths.
    Raises ValueError naming the field."""
    from vlaconf.confidence.checkpoint import CheckpointError

    try:
        est = Estimator.load(path)
    except (CheckpointError, OSError) as exc:
        raise ValueError(f"{path}: not a VLAConf estimator checkpoint ({exc})") from exc
    if est.checkpoint.calibration.online is None:
        raise ValueError(f"{path}: field 'calibration.online' is null: calibrate it first "
                         "(vlaconf-confidence calibrate --rollouts DIR --estimator CKPT)")
    cfg = est.cfg
    if dims is None:
        raise ValueError("the policy emits no features for the estimator "
                         "(use --policy builtin or --policy noisy)")
    for name, want, have in (("visual_dim", dims.visual, cfg.visual_dim),
                             ("language_dim", dims.language, cfg.language_dim),
                             ("proprio_dim", proprio_dim, cfg.proprio_dim)):
        if want != have:
            raise ValueError(f"{path}: field 'head.{name}' is {have}, the policy's features are "
                             f"{want} wide (trained on another policy's features?)")
    return est


def feature_columns(dims: TapDims) -> tuple[Column, ...]:
    """The three per-step feature columns of a recording with features."""
    return policy_feature_columns(dims.visual, dims.language)


class LatestTap:
    """`LoopHook` keeping the pooled `FeatureTap` of the newest installed chunk.

    The loop calls `on_chunk(output, obs)` when it installs a chunk, with the observation
    the chunk was inferred from: the stored origin is that `obs.step`. Commands pass
    through unchanged. `row()` gives the feature columns of the current step (NaN and
    origin -1 before the first chunk, or when a chunk carries no features: recorded as
    missing, never dropped).
    """

    def __init__(self, dims: TapDims):
        self.dims = dims
        self._clear()

    def _clear(self) -> None:
        self._visual = np.full(self.dims.visual, np.nan, np.float32)
        self._language = np.full(self.dims.language, np.nan, np.float32)
        self._origin = -1

    def on_episode_start(self, spec: EpisodeSpec) -> None:
        self._clear()

    def on_chunk(self, output: PolicyOutput, obs: Observation) -> None:
        tap = output.features
        if tap.is_empty:
            self._clear()
            return
        self._visual = pool(tap.visual, tap.visual_mask, self.dims.visual, "visual")
        self._language = pool(tap.language, tap.language_mask, self.dims.language, "language")
        self._origin = obs.step

    def on_step(self, obs: Observation, proposed: Command) -> Command:
        return proposed

    def on_episode_end(self, result: EpisodeResult) -> None:
        return None

    def row(self) -> dict[str, Any]:
        return {VISUAL: self._visual.copy(), LANGUAGE: self._language.copy(),
                ORIGIN: self._origin}


def chunk_origins(length: int, *, loop: LoopConfig, chunk: int, judged_last: bool = True
                  ) -> npt.NDArray[np.int64]:
    """(length,) origin step o(k) of the chunk installed at each step k of a lockstep episode.

    Replays `ControlLoop._schedule` in lockstep with the loop's own `ChunkSchedule`: the
    first request is waited for and installed at step 0; a request at step t is installed
    at t + `lockstep_inference_steps`. judged_last: the last row is the loop's judged
    observation (success or time limit), at which no chunk is scheduled.
    """
    if length < 1:
        raise ValueError(f"chunk_origins: length must be >= 1, got {length}")
    sched = ChunkSchedule(period=loop.period, execute=loop.execute_steps)
    pending: int | None = None
    out = np.zeros(length, np.int64)
    actions = np.zeros((chunk, 1))  # only the length matters to the schedule
    scheduled = length - 1 if judged_last and length > 1 else length
    for step in range(scheduled):
        if pending is not None and (sched.chunk is None
                                    or step >= pending + loop.lockstep_inference_steps):
            sched.record_latency(loop.lockstep_inference_steps * loop.period)
            sched.install(actions, pending, step)
            pending = None
        if sched.should_request(step, pending is not None):
            pending = step
            if sched.chunk is None:  # priming: the loop waits for the first chunk
                sched.record_latency(loop.lockstep_inference_steps * loop.period)
                sched.install(actions, pending, step)
                pending = None
        assert sched.chunk is not None
        out[step] = sched.chunk.origin
    out[scheduled:] = out[scheduled - 1]
    return out


class Trunk:
    """Batched trunk passes of a frozen built-in VLA, pooled like the online tap."""

    def __init__(self, ckpt: VLACheckpoint):
        self.ckpt = ckpt
        self.model = ckpt.model.eval()
        self.dims = TapDims(visual=self.model.cfg.d_model, language=self.model.cfg.d_model)
        self.kin = kinematics(ckpt.robot) if self.model.cfg.action_space == "tcp_delta" else None

    def image(self, frame: npt.NDArray[np.uint8]) -> npt.NDArray[np.uint8]:
        """(H, W, 3) camera or recorded frame -> (S, S, 3), as `BuiltinVLA._image` does."""
        w, h = self.ckpt.record_size
        if frame.shape[0] > h and frame.shape[1] > w:
            frame = np.asarray(cv2.resize(frame, (w, h), interpolation=cv2.INTER_AREA), np.uint8)
        return resize(frame, self.model.cfg.input_size)

    @torch.inference_mode()
    def pooled(self, images: npt.NDArray[np.uint8], states: F32, instruction: str,
               base: F32 | None = None) -> tuple[F32, F32]:
        """images (N, S, S, 3) uint8, states (N, 8) [rad x7, m], base (N, 7) the targets in
        force (default: the measured joints) -> pooled (N, D_v), (N, D_l)."""
        cfg = self.model.cfg
        base = states[:, :7] if base is None else base
        words, mask = self.ckpt.vocab.encode(instruction, cfg.max_words)
        n = len(images)
        img = torch.from_numpy(np.ascontiguousarray(images)).permute(0, 3, 1, 2).float() / 255.0
        s = torch.from_numpy(self.ckpt.norm.norm_state(proprio_features(self.kin, states, base)))
        out = self.model.trunk(img, torch.from_numpy(words)[None].expand(n, -1),
                               torch.from_numpy(mask)[None].expand(n, -1), s)
        vis, lang = out.visual.float().numpy(), out.language.float().numpy()
        lmask = out.language_mask.numpy()
        pv = np.stack([pool(v, None, self.dims.visual, "visual") for v in vis])
        pl = np.stack([pool(la, m, self.dims.language, "language")
                       for la, m in zip(lang, lmask, strict=True)])
        return pv, pl


@dataclass(frozen=True, kw_only=True)
class ExtractSummary:
    episodes: int
    steps: int
    trunk_passes: int
    skipped_unlabelled: int


def _origins(cols: dict[str, Any], info: Any, schedule: str, loop: LoopConfig, chunk: int
             ) -> npt.NDArray[np.int64]:
    n = info.length
    if schedule == "step":
        return np.arange(n, dtype=np.int64)
    recorded = cols.get(ORIGIN)
    if recorded is not None and (np.asarray(recorded) >= 0).all():
        return np.asarray(recorded, dtype=np.int64)  # an online recording: what the loop used
    judged = not str(info.extra.get("reason", "")).startswith("aborted")
    return chunk_origins(n, loop=loop, chunk=chunk, judged_last=judged)


def _out_schema(schema: StepSchema, dims: TapDims) -> StepSchema:
    kept = tuple(c for c in schema.columns if c.name not in FEATURE_COLUMNS)
    return StepSchema(columns=kept).with_columns(*feature_columns(dims))


def extract(policy: str | Path, dataset: str | Path, out: str | Path, *, schedule: str = "chunk",
            loop: LoopConfig | None = None, batch: int = 64, progress: bool = True) -> ExtractSummary:
    """Write `out`: every labelled episode of `dataset` with the pooled features of the VLA
    at `policy` (a built-in VLA checkpoint) per step. Videos are not copied."""
    if schedule not in SCHEDULES:
        raise ValueError(f"schedule {schedule!r} not in {SCHEDULES}")
    if batch < 1:
        raise ValueError(f"batch must be >= 1, got {batch}")
    loop = loop or LoopConfig()
    trunk = Trunk(load(policy))
    reader = DatasetReader(dataset)
    key = trunk.ckpt.camera
    if key not in {v.name for v in reader.video_keys}:
        raise ValueError(f"{dataset}: no video {key!r} (the policy's camera); "
                         f"has {sorted(v.name for v in reader.video_keys)}")
    episodes = [e for e in reader.episodes if e.success is not None]
    schema = _out_schema(reader.schema, trunk.dims)
    passes = steps = 0
    columns = [TextColumn("{task.description}"), BarColumn(), MofNCompleteColumn(),
               TextColumn("steps"), TimeRemainingColumn()]
    with DatasetWriter(out, schema=schema, fps=reader.fps, robot_type=reader.layout.robot_type
                       ) as writer, Progress(*columns, disable=not progress) as bar:
        tid = bar.add_task(f"features {Path(dataset).name}", total=sum(e.length for e in episodes))
        for info in episodes:
            cols = reader.read_steps(info.index)
            origins = _origins(cols, info, schedule, loop, trunk.model.cfg.chunk)
            frames = reader.read_frames(info.index, key)
            state = cols["observation.state"].astype(np.float32)
            base = commanded_joints(state, cols["action"].astype(np.float32))
            unique = np.unique(origins)
            vis = np.zeros((info.length, trunk.dims.visual), np.float32)
            lang = np.zeros((info.length, trunk.dims.language), np.float32)
            for i in range(0, len(unique), batch):
                sel = unique[i: i + batch]
                imgs = np.stack([trunk.image(frames[o]) for o in sel])
                pv, pl = trunk.pooled(imgs, state[sel], info.instruction, base[sel])
                for j, o in enumerate(sel):
                    rows = origins == o
                    vis[rows], lang[rows] = pv[j], pl[j]
                passes += len(sel)
            _write_episode(writer, reader, info, cols, vis, lang, origins,
                           {"policy": str(policy), "schedule": schedule,
                            "tap_layer": trunk.model.cfg.tap_layer, "source": str(dataset),
                            "source_episode": info.index})
            steps += info.length
            bar.update(tid, advance=info.length)
    return ExtractSummary(episodes=len(episodes), steps=steps, trunk_passes=passes,
                          skipped_unlabelled=len(reader.episodes) - len(episodes))


def _write_episode(writer: DatasetWriter, reader: DatasetReader, info: Any, cols: dict[str, Any],
                   vis: F32, lang: F32, origins: npt.NDArray[np.int64],
                   provenance: dict[str, Any]) -> None:
    recorded = [c.name for c in reader.schema.recorded if c.name not in FEATURE_COLUMNS]
    uid = info.extra.get("uid") or f"{info.task}/seed{info.seed}/episode{info.index}"
    writer.start_episode(task=info.task, instruction=info.instruction, seed=info.seed,
                         extra={**info.extra, "uid": uid, "features": provenance})
    for t in range(info.length):
        row = {name: cols[name][t] for name in recorded}
        row.update({VISUAL: vis[t], LANGUAGE: lang[t], ORIGIN: int(origins[t])})
        writer.add_step(row)
    writer.end_episode(success=info.success, first_success_step=info.first_success_step)


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m vlaconf.runtime.features",
                                description="Write a copy of a recording with the pooled "
                                "features of a frozen built-in VLA per step (docs/dataset.md).")
    p.add_argument("--policy", required=True, type=Path, help="built-in VLA checkpoint")
    p.add_argument("--dataset", required=True, type=Path, help="recording to read")
    p.add_argument("--out", required=True, type=Path, help="new dataset to write")
    p.add_argument("--schedule", choices=SCHEDULES, default="chunk",
                   help="chunk (default): features of the step whose chunk is installed, as "
                        "online; step: a trunk pass per step (analysis only)")
    p.add_argument("--loop-config", default="default",
                   help="loop settings whose chunk schedule to replay (default: default)")
    p.add_argument("--batch", type=int, default=64, help="trunk batch size (default 64)")
    p.add_argument("--threads", type=int, default=1, help="torch CPU threads (default 1)")
    return p


def main(argv: Sequence[str] | None = None) -> int:
    """Exit status 0 on success, 2 on bad input (the message names the file and field)."""
    args = _parser().parse_args(argv)
    torch.set_num_threads(max(1, args.threads))
    try:
        if (args.out / "meta" / "info.json").exists():
            raise ValueError(f"{args.out}: a dataset already exists there (choose a new --out)")
        s = extract(args.policy, args.dataset, args.out, schedule=args.schedule,
                    loop=load_loop_config(args.loop_config), batch=args.batch)
    except (VLACheckpointError, ValueError, FileNotFoundError) as exc:
        print(f"features: error: {exc}", file=sys.stderr)
        return 2
    print(f"wrote {s.episodes} episodes, {s.steps} steps ({s.trunk_passes} trunk passes) to "
          f"{args.out}; skipped {s.skipped_unlabelled} unlabelled")
    return 0


if __name__ == "__main__":
    sys.exit(main())
