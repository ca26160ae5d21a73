"""Training loop of the built-in VLA: time-bounded behaviour cloning with flow matching.

AdamW (linear warm-up, then cosine decay over the budget), gradient clipping at 1,
optional bf16 autocast on CPU, on by default where the CPU has native bf16 (`native_bf16`),
and an exponential moving average of the weights (`vla_ema`), which the checkpoint holds. A
checkpoint plus its training state (`vla_checkpoint`: the optimised weights and AdamW's
moments) is written every `save_every_s` and at the end, so `resume=True` continues an
interrupted or extended run.
"""

from __future__ import annotations

import contextlib
import math
import time
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np
import torch
from rich.progress import BarColumn, Progress, TextColumn, TimeElapsedColumn

from . import vla_checkpoint as ck
from .vla_data import SCENE_KEY, DemoSet, load_demos
from .vla_ema import WeightAverage
from .vla_kinematics import TcpKinematics
from .vla_layouts import LayoutBatcher, Layouts
from .vla_model import VLAConfig, VLAModel, check_learned_parts, key_point_loss
from .vla_schedule import KeypointStage, StepSampler
from .vla_targets import Batcher, ChunkSpace, Normaliser
from .vla_vocab import Vocab

ATTENTION = ("math", "default")


def attention_context(backend: str) -> contextlib.AbstractContextManager[None]:
    """The SDPA backend for the ops run inside (`TrainConfig.attention`)."""
    if backend == "default":
        return contextlib.nullcontext()
    from torch.nn.attention import SDPBackend, sdpa_kernel

    return sdpa_kernel(SDPBackend.MATH)


def native_bf16() -> bool:
    """Whether this CPU has bf16 arithmetic (AVX512-BF16 or AMX tiles), as torch sees it."""
    import torch

    probes = ("_is_avx512_bf16_supported", "_is_amx_tile_supported")
    return any(bool(getattr(torch.cpu, name, lambda: False)()) for name in probes)


@dataclass(frozen=True, kw_only=True)
class TrainConfig:
    """minutes: wall-clock budget [min] (None = until max_steps); batch: samples per step;
    lr: peak AdamW learning rate; bf16: autocast on CPU (None: where native); record_size: (W, H) the demo
    frames were recorded at (only used for inference-time resizing)."""

    minutes: float | None = 20.0
    max_steps: int | None = None
    batch: int = 64
    lr: float = 6e-4
    final_lr_frac: float = 0.1  # cosine decay to lr/10 at the end of the budget
    # Random image shift [px]. Off by default: the camera is fixed, so an object's pixel
    # position *is* its table position; a +-4 px shift at 128 px taught the model that
    # the cup may be 4 cm from where it is seen.
    shift_px: int = 0
    weight_decay: float = 1e-4
    warmup_steps: int = 100
    # bf16 autocast; None: on where the CPU computes bf16 natively (`native_bf16`). Without
    # AVX512-BF16 or AMX oneDNN emulates it: on two AVX2 cores a step took 7.7 s against
    # 0.68 s in fp32 (bench/vla_train.py, 2026-12-23); with AVX512-BF16 it ran 1.9x fp32.
    bf16: bool | None = None
    # (noise, t) draws per sample on one trunk pass: the MLP head costs a few per cent of
    # the trunk, so 4 draws give the head 4x the flow-matching signal at ~10 % more time.
    flow_samples: int = 4
    aux_weight: float = 1.0  # auxiliary key-point loss (models with aux_points > 0)
    relative_weight: float = 1.0  # the relative read-out's loss (relative_points models)
    # Share of samples whose head sees only the key points and raw proprio (aux_in_context
    # models), to make a head that ignored them (z1: the same on the true points) use them.
    # Off by default: 0.5 on z1's resume lost the towel (0.45 -> 0.05) and the duck gained
    # nothing, even on the true points (docs/policy_runs.md, "What the head does ...").
    context_dropout: float = 0.0
    # Learned parts the dropout leaves in place (vla_model.LEARNED_PARTS). "proprio" keeps
    # the proprio token, the trunk's summary of the scene: with nothing kept a head trained
    # half on the points alone could not open the lid from the true points (0/20).
    context_keep: tuple[str, ...] = ()
    # Decay of the weight average the checkpoint holds (0 = the last step's weights). With
    # the warm-up of `vla_ema` a run of a few thousand steps averages its last few hundred:
    # the 60-minute runs on two cores are 3-6 k steps of batch 64.
    ema: float = 0.999
    # Rendered scene layouts (`vla_layouts`): each step adds the key-point loss of
    # `layout_batch` layout frames (keypoint path only, about a tenth of a demo sample's
    # cost), so the path sees thousands of object placements rather than one per demo.
    layouts: tuple[Path, ...] = ()
    layout_batch: int = 32
    layout_weight: float = 1.0
    seed: int = 0
    save_every_s: float = 120.0
    camera: str = SCENE_KEY
    record_size: tuple[int, int] = (320, 180)
    control_hz: float = 15.0
    max_episodes: int | None = None
    progress: bool = True
    # SDPA backend for the trunk's attention: "math" or "default" (torch's dispatch: on CPU
    # its fused flash kernel, whose backward was 29 % of a step in a profile).
    # `bench/vla_train.py` measures both in one run (docs/benchmarks.md).
    attention: str = "math"
    # Draw each sample's task uniformly, then a step of that task: with sampling uniform
    # over steps the task with the fewest demo steps (the towel: 127 of 767 episodes in
    # the 2026-12-14 run, 0/20 there) got the fewest updates though it is the hardest.
    task_balance: bool = True
    # Relative draw weight of a task under task_balance, (name, weight) pairs; a task not
    # named weighs 1 (() = each task a third). The cup was above the band in every recent
    # run while the duck and the towel gained with training minutes (docs/policy_runs.md),
    # so a lighter cup gives the other two more of the same budget.
    task_weights: tuple[tuple[str, float], ...] = ()
    # Share of the budget (time or max_steps, as the schedule's) that trains the keypoint
    # path alone on the key-point loss (demo frames and layouts), before it is frozen and
    # the rest trains on the flow loss (0 = one stage, everything end to end). The 128 px
    # keypoint stem's backward and the layouts were 40 % of a step: frozen, a step costs
    # 0.60x, 0.36x with 16 px patches (docs/benchmarks.md, "Two-stage training").
    keypoint_share: float = 0.0
    # On resume of a run whose keypoint path is frozen: train it again, end to end with the
    # trunk and head (flow loss + key-point loss of demo frames and layouts). The frozen path
    # of a short stage one placed the duck 5 cm off once the lid stood open, and a path
    # trained longer on the key-point loss alone gave worse control (docs/policy_runs.md).
    unfreeze_keypoints: bool = False
    # Share of each task's draws taken from its DAgger correction steps (0 = as any other
    # step). Two rounds of 30 assisted cup rollouts were 3 % of the cup's steps: drawn in
    # proportion, a 15-minute resume showed each correction a few times (docs/policy_runs.md).
    correction_share: float = 0.0
    model: VLAConfig = field(default_factory=VLAConfig)

    def __post_init__(self) -> None:
        if self.bf16 is None:  # resolved once, so the checkpoint records what ran
            object.__setattr__(self, "bf16", native_bf16())
        if self.layouts and self.layout_batch < 1:
            raise ValueError(f"TrainConfig.layout_batch must be >= 1 with layouts, got {self.layout_batch}")
        if not 0.0 <= self.ema < 1.0:
            raise ValueError(f"TrainConfig.ema must be in [0, 1), got {self.ema}")
        if not 0.0 <= self.correction_share < 1.0:
            raise ValueError(f"TrainConfig.correction_share must be in [0, 1), got {self.correction_share}")
        if not 0.0 <= self.keypoint_share < 1.0:
            raise ValueError(f"TrainConfig.keypoint_share must be in [0, 1), got {self.keypoint_share}")
        if self.unfreeze_keypoints and self.keypoint_share > 0.0:
            raise ValueError("TrainConfig.unfreeze_keypoints ends the two-stage schedule: it "
                             f"takes no keypoint_share (got {self.keypoint_share})")
        names = [t for t, _ in self.task_weights]
        if len(set(names)) < len(names):
            raise ValueError(f"TrainConfig.task_weights names a task twice: {names}")
        bad = {t: w for t, w in self.task_weights if not (math.isfinite(w) and w > 0)}
        if bad:
            raise ValueError(f"TrainConfig.task_weights must be positive and finite, got {bad}")
        if self.task_weights and not self.task_balance:
            raise ValueError("TrainConfig.task_weights need task_balance (they weigh the "
                             "per-task draw)")
        if self.attention not in ATTENTION:
            raise ValueError(f"TrainConfig.attention must be one of {ATTENTION}, "
                             f"got {self.attention!r}")


@dataclass(frozen=True)
class TrainResult:
    """steps, samples: totals over every (resumed) run; samples_per_s of this run;
    first_loss, last_loss: mean loss of this run's first and last 20 steps."""

    steps: int
    samples: int
    samples_per_s: float
    first_loss: float
    last_loss: float
    checkpoint: Path


def _keypoint_stage(cfg: TrainConfig, model: VLAModel, demos: DemoSet,
                    provenance: dict[str, Any], step0: int) -> KeypointStage:
    frozen_at = provenance.get("keypoints_frozen_at")
    if cfg.unfreeze_keypoints:
        if frozen_at is None:
            raise ValueError("--unfreeze-keypoints (TrainConfig.unfreeze_keypoints) needs "
                             "--resume of a checkpoint whose keypoint path is frozen")
        # From here on the run is end to end; later resumes keep it so.
        provenance["keypoints_frozen_at_before"] = provenance.pop("keypoints_frozen_at")
        provenance["keypoints_unfrozen_at"] = step0
        frozen_at = None
    stage = KeypointStage(cfg.keypoint_share, None if frozen_at is None else int(frozen_at))
    if stage.share > 0.0 or stage.frozen_at is not None:
        try:
            model.keypoint_path()
        except ValueError as exc:  # a model whose keypoints come from the token stem
            raise ValueError(f"--keypoint-share (TrainConfig.keypoint_share): {exc}") from None
        if demos.env is None or not np.isfinite(demos.env).any():
            raise ValueError("--keypoint-share needs demos with observation.environment_state "
                             "(stage one trains on their key points)")
    if stage.frozen_at is not None:
        model.freeze_keypoints()
    return stage


def chunk_kinematics(mcfg: VLAConfig, robot: str) -> TcpKinematics | None:
    """The TCP kinematics a tcp_delta model's chunks need (None for joint deltas)."""
    if mcfg.action_space != "tcp_delta":
        return None
    from .vla_kinematics import kinematics

    return kinematics(robot)


def _layout_batcher(cfg: TrainConfig, mcfg: VLAConfig, norm: Normaliser,
                    tasks: list[str]) -> LayoutBatcher | None:
    if not cfg.layouts:
        return None
    if not mcfg.aux_points:
        raise ValueError("--layouts need a model with aux_points > 0 (a resumed checkpoint "
                         "without the auxiliary head cannot use them)")
    lay = Layouts.concat([Layouts.load(p) for p in cfg.layouts])
    extra = sorted(set(lay.tasks.tolist()) - set(tasks))
    if extra:  # their key points have no statistics in the normaliser
        raise ValueError(f"--layouts of tasks the demos lack: {extra} (demos: {sorted(set(tasks))})")
    if norm.env_mean is None:
        raise ValueError("--layouts need demos with observation.environment_state (the "
                         "normaliser has no key-point statistics)")
    env = norm.norm_env(lay.env)[:, : 3 * mcfg.aux_points]
    return LayoutBatcher(lay, env, input_size=mcfg.input_size)


def _step_loss(model: VLAModel, b: dict[str, torch.Tensor], cfg: TrainConfig,
               gen: torch.Generator, layouts: LayoutBatcher | None, rng: np.random.Generator,
               *, keypoints_only: bool) -> torch.Tensor:
    """One step's loss: the flow loss (+ the key-point loss of the demo frames and layouts
    while the keypoint path trains), or in stage one the key-point loss alone."""
    frozen = model.keypoints_frozen()
    if keypoints_only:
        loss = key_point_loss(model.locate(b["image"]), b["env"])
    else:
        loss = model.loss(b["image"], b["words"], b["word_mask"], b["state"], b["actions"],
                          b["action_valid"], generator=gen, flow_samples=cfg.flow_samples,
                          env=None if frozen else b.get("env"), aux_weight=cfg.aux_weight,
                          context_dropout=cfg.context_dropout, context_keep=cfg.context_keep,
                          relative=b.get("relative"), relative_weight=cfg.relative_weight)
    if layouts is not None and not frozen:
        img, env = layouts.batch(rng, cfg.layout_batch)
        loss = loss + cfg.layout_weight * key_point_loss(model.locate(img), env)
    return loss


def train(demo_dirs: list[Path], out: Path, cfg: TrainConfig, *, resume: bool = False,
          command: str = "", corrections: list[Path] | None = None) -> TrainResult:
    """Train on every usable episode under `demo_dirs` and the intervention runs of the
    assisted rollouts under `corrections` (DAgger); write `out` (and its train state)."""
    fixes = tuple(corrections or ())
    if cfg.correction_share > 0 and not fixes:  # it would silently draw as without it
        raise ValueError("--correction-share needs --corrections (assisted rollouts to draw from)")
    torch.manual_seed(cfg.seed)
    if resume and out.is_file():
        loaded = ck.load(out)
        model, vocab, norm = loaded.model, loaded.vocab, loaded.norm
        provenance = dict(loaded.train)
    else:
        model = None
        provenance = {}
    if not 0.0 <= cfg.context_dropout <= 1.0:
        raise ValueError(f"context_dropout must be in [0, 1], got {cfg.context_dropout}")
    check_learned_parts(cfg.context_keep)
    if cfg.context_keep and not cfg.context_dropout:
        raise ValueError("context_keep names what --context-dropout leaves; it needs a dropout > 0")
    if cfg.context_dropout and not (model.cfg if model else cfg.model).aux_in_context:
        raise ValueError(f"--context-dropout {cfg.context_dropout} needs a model whose head takes "
                         "the key points (model.aux_in_context; vlaconf-policy add-context)")
    demos = load_demos(demo_dirs, (model.cfg if model else cfg.model).input_size,
                       camera=cfg.camera, max_episodes=cfg.max_episodes, corrections=fixes)
    if model is None:
        vocab = Vocab.from_texts([*Vocab.from_tasks().words[2:], *demos.instructions])
        mcfg = cfg.model if len(vocab) <= cfg.model.vocab_size else replace(
            cfg.model, vocab_size=len(vocab))
        model = VLAModel(mcfg)
    space = ChunkSpace(demos, model.cfg.chunk, chunk_kinematics(model.cfg, demos.robot))
    if not resume or not out.is_file():
        norm = Normaliser.fit(demos, model.cfg.chunk, space=space)
    model.train()
    opt = torch.optim.AdamW(model.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay)
    progress: dict[str, Any] = {"step": 0, "samples": 0, "elapsed_s": 0.0}
    # Made before the train state replaces the (averaged) checkpoint weights of a resumed
    # run with the optimised ones: the average goes on from where it was.
    average = WeightAverage(model, cfg.ema) if cfg.ema else None
    if resume and ck.train_state_path(out).is_file():
        progress.update(ck.load_train_state(out, opt, model))
    if average is not None:
        average.updates = int(progress.get("ema_updates", 0))
    step0, samples0 = int(progress["step"]), int(progress["samples"])
    batcher = Batcher(demos, norm, vocab, horizon=model.cfg.chunk, max_words=model.cfg.max_words,
                      shift=cfg.shift_px, space=space, aux_points=model.cfg.aux_points,
                      relative=model.cfg.relative_points)
    rng = np.random.default_rng(cfg.seed + step0)
    layouts = _layout_batcher(cfg, model.cfg, norm, demos.tasks)
    sampler = StepSampler(demos, balanced=cfg.task_balance, correction_share=cfg.correction_share,
                          weights=cfg.task_weights)
    stage = _keypoint_stage(cfg, model, demos, provenance, step0)
    gen = torch.Generator().manual_seed(cfg.seed + step0)
    history = [*provenance.get("history", []), {"command": command, "from_step": step0}]
    provenance.update({"command": command, "history": history, "seed": cfg.seed,
                       "demos": [str(d) for d in demo_dirs],
                       "corrections": [str(d) for d in fixes], "episodes": len(demos.tasks),
                       "steps_in_demos": len(demos), "tasks": sorted(set(demos.tasks)),
                       "batch": cfg.batch, "lr": cfg.lr, "bf16": cfg.bf16,
                       "flow_samples": cfg.flow_samples, "aux_weight": cfg.aux_weight,
                       "relative_weight": cfg.relative_weight,
                       "context_dropout": cfg.context_dropout,
                       "context_keep": list(cfg.context_keep),
                       "attention": cfg.attention, "task_balance": sampler.balanced,
                       "task_weights": sampler.weights,
                       "layouts": [str(p) for p in cfg.layouts],
                       "layout_frames": 0 if layouts is None else len(layouts.frames),
                       "layout_batch": cfg.layout_batch, "layout_weight": cfg.layout_weight,
                       "ema": cfg.ema, "weights": "ema" if average is not None else "raw",
                       "keypoint_share": cfg.keypoint_share,
                       "unfreeze_keypoints": cfg.unfreeze_keypoints,
                       "correction_share": cfg.correction_share,
                       "gripper_levels": demos.closure_levels(),
                       "gripper_levels_by_instruction": demos.closure_levels_by_instruction(),
                       "steps_per_task": {t: len(g) for t, g in
                                          zip(sampler.tasks, sampler.groups, strict=True)}})

    def checkpoint(step: int, elapsed: float) -> None:
        provenance.update({"train_steps": step, "train_samples": samples0 + (step - step0)
                           * cfg.batch, "train_minutes": round(elapsed / 60, 2)})
        ck.save(ck.VLACheckpoint(model=average.model if average is not None else model,
                                 vocab=vocab, norm=norm, camera=cfg.camera,
                                 record_size=cfg.record_size, control_hz=cfg.control_hz,
                                 train=provenance, robot=demos.robot), out)
        ck.save_train_state(out, opt, model, {"step": step, "samples": provenance[
            "train_samples"], "elapsed_s": elapsed,
            "ema_updates": average.updates if average is not None else 0})

    losses: list[float] = []
    start = time.perf_counter()
    last_save = start
    deadline = start + cfg.minutes * 60 if cfg.minutes is not None else float("inf")
    step = step0
    columns = (TextColumn("[bold]VLA train"), BarColumn(), TextColumn("{task.description}"),
               TimeElapsedColumn())
    total = cfg.max_steps if cfg.max_steps is not None else None
    with Progress(*columns, disable=not cfg.progress) as bar:
        job = bar.add_task("", total=total)
        while time.perf_counter() < deadline and (cfg.max_steps is None
                                                  or step - step0 < cfg.max_steps):
            idx = sampler.draw(rng, cfg.batch)
            b = batcher.batch(idx, rng)
            now = time.perf_counter()
            frac = max((now - start) / (deadline - start) if cfg.minutes is not None else 0.0,
                       (step - step0) / cfg.max_steps if cfg.max_steps else 0.0)
            if stage.switch(step, frac):
                model.freeze_keypoints()
                provenance["keypoints_frozen_at"] = step
                if average is not None:  # the trunk and head start training now: warm up
                    average.updates = 0
            for g in opt.param_groups:
                g["lr"] = stage.lr(step, cfg, frac)
            with (attention_context(cfg.attention),
                  torch.autocast("cpu", dtype=torch.bfloat16, enabled=bool(cfg.bf16))):
                loss = _step_loss(model, b, cfg, gen, layouts, rng,
                                  keypoints_only=stage.stage_one(frac))
            opt.zero_grad(set_to_none=True)
            loss.backward()  # type: ignore[no-untyped-call]  # the forward's kernel picks its own
            torch.nn.utils.clip_grad_norm_(model.parameters(), 1.0)
            opt.step()
            if average is not None:
                average.update(model)
            losses.append(float(loss.detach()))
            step += 1
            rate = (step - step0) * cfg.batch / (time.perf_counter() - start)
            label = "keypoints " if stage.stage_one(frac) else ""
            bar.update(job, advance=1, description=f"{label}step {step} loss "
                       f"{np.mean(losses[-20:]):.4f} {rate:.0f} samples/s")
            if time.perf_counter() - last_save > cfg.save_every_s:
                checkpoint(step, float(progress["elapsed_s"]) + time.perf_counter() - start)
                last_save = time.perf_counter()
    elapsed = time.perf_counter() - start
    checkpoint(step, float(progress["elapsed_s"]) + elapsed)
    model.eval()
    n = step - step0
    return TrainResult(steps=step, samples=samples0 + n * cfg.batch,
                       samples_per_s=n * cfg.batch / max(elapsed, 1e-9),
                       first_loss=float(np.mean(losses[:20])) if losses else float("nan"),
                       last_loss=float(np.mean(losses[-20:])) if losses else float("nan"),
                       checkpoint=out)
