"""`vlaconf-policy`: train and inspect the built-in VLA.

    python -m vlaconf.policies.vla_cli train --demos DIR [DIR ...] --out CKPT [--minutes M]
        [--resume] [--seed S] [--batch B] [--bf16 | --no-bf16] [--max-steps N] [--threads T]
        [--layouts FILE ...] [--layout-batch B] [--ema DECAY]
    python -m vlaconf.policies.vla_cli raw CKPT --out OUT
        (the optimised weights of CKPT's run, from its train state, not the average)
    python -m vlaconf.policies.vla_cli add-context CKPT --out OUT
        (a copy whose head also takes the predicted key points, zero-initialised: vla_widen.py)
    python -m vlaconf.policies.vla_cli layouts --tasks T [T ...] --count N --out FILE [--seed S]
        [--size PX] [--articulated-share P]    (rendered scene layouts for the key-point
        loss, vla_layouts.py)
    python -m vlaconf.policies.vla_cli info CKPT
    python -m vlaconf.policies.vla_cli serve --policy CKPT [--host H] [--port P] [--flow-steps N]
        [--threads T]    (openpi's websocket protocol, docs/openpi.md)
"""

from __future__ import annotations

import argparse
import json
import shlex
import sys
from dataclasses import replace
from pathlib import Path

import torch

from .vla_checkpoint import VLACheckpointError, load, raw_checkpoint
from .vla_data import DemoFormatError
from .vla_layouts import Layouts, render_layouts
from .vla_model import LEARNED_PARTS, VLAConfig
from .vla_train import TrainConfig, train


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="vlaconf-policy", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = p.add_subparsers(dest="cmd", required=True)
    t = sub.add_parser("train", help="train the built-in VLA on recorded demos")
    t.add_argument("--demos", type=Path, nargs="+", required=True, help="dataset directories")
    t.add_argument("--corrections", type=Path, nargs="*", default=[],
                   help="assisted-rollout datasets (DAgger): only their intervention runs are used")
    t.add_argument("--out", type=Path, required=True, help="checkpoint path (.safetensors)")
    t.add_argument("--minutes", type=float, default=20.0, help="wall-clock budget [min]")
    t.add_argument("--max-steps", type=int, default=None, help="stop after N optimiser steps")
    t.add_argument("--resume", action="store_true", help="continue from --out and its state")
    t.add_argument("--seed", type=int, default=0)
    t.add_argument("--batch", type=int, default=64)
    t.add_argument("--lr", type=float, default=6e-4, help="peak AdamW learning rate")
    prec = t.add_mutually_exclusive_group()
    prec.add_argument("--bf16", dest="bf16", action="store_true", default=None,
                      help="bf16 autocast (default: where the CPU has native bf16)")
    prec.add_argument("--no-bf16", dest="bf16", action="store_false", help="train in fp32")
    t.add_argument("--tap-layer", type=int, default=None, help="trunk layer of the FeatureTap")
    t.add_argument("--max-episodes", type=int, default=None, help="use at most N episodes")
    t.add_argument("--no-task-balance", action="store_true",
                   help="sample steps uniformly (default: a task uniformly, then its step)")
    t.add_argument("--task-weights", nargs="+", default=[], metavar="TASK=W",
                   help="relative draw weights of tasks under task balance (unnamed: 1), "
                        "e.g. cup_on_table=0.5")
    t.add_argument("--threads", type=int, default=None, help="torch threads (default: torch's)")
    t.add_argument("--action-space", choices=("joint_delta", "tcp_delta"), default=None,
                   help="chunk targets: joint deltas or TCP motions (docs/policy.md)")
    t.add_argument("--image-size", type=int, choices=(64, 128), default=None,
                   help="model input [px]; 128 uses 16 px patches (64 tokens either way)")
    t.add_argument("--aux-points", type=int, default=None,
                   help="task key points the keypoints learn to locate (auxiliary loss, 0-4)")
    t.add_argument("--keypoint-image", type=int, choices=(0, 128), default=None,
                   help="input size [px] of a separate keypoint stem (0 = off)")
    t.add_argument("--keypoint-dilations", type=int, nargs="+", default=None,
                   help="dilations of the keypoint stem's 3x3 convs (default 1; docs/policy.md)")
    t.add_argument("--keypoint-coarse-dilations", type=int, nargs="+", default=None,
                   help="dilations of 3x3 convs on the keypoint stem's half-size branch (default none)")
    t.add_argument("--aux-in-context", action="store_true",
                   help="give the head the predicted key points and the raw proprio")
    t.add_argument("--relative-points", action="store_true",
                   help="train a linear read-out of the head's learned context to give each "
                        "key point minus the TCP (tcp_delta models with key points)")
    t.add_argument("--context-dropout", type=float, default=None, metavar="P",
                   help="share of samples whose head sees only the key points and raw proprio "
                        "(aux_in_context models; docs/policy.md)")
    t.add_argument("--context-keep", nargs="+", default=[], choices=LEARNED_PARTS,
                   help="learned parts --context-dropout leaves in place (proprio: the proprio "
                        "token, the trunk's summary of the scene)")
    t.add_argument("--flow-samples", type=int, default=None,
                   help="flow-matching draws per sample and trunk pass")
    t.add_argument("--attention", choices=("math", "default"), default=None,
                   help="SDPA backend of the trunk (default: TrainConfig's, bench/vla_train.py)")
    t.add_argument("--layouts", type=Path, nargs="+", default=[],
                   help="rendered layout files (vlaconf-policy layouts): key-point loss on them too")
    t.add_argument("--layout-batch", type=int, default=None, help="layout frames per step")
    t.add_argument("--keypoint-share", type=float, default=None,
                   help="share of the budget that trains the keypoint path alone before it is "
                        "frozen (TrainConfig.keypoint_share; 0 = end to end)")
    t.add_argument("--unfreeze-keypoints", action="store_true",
                   help="with --resume of a two-stage run: train its frozen keypoint path "
                        "again, end to end (TrainConfig.unfreeze_keypoints)")
    t.add_argument("--correction-share", type=float, default=None,
                   help="share of a task's draws from its --corrections steps (default: in "
                        "proportion to their count)")
    t.add_argument("--patch", type=int, choices=(8, 16), default=None,
                   help="token stem patch [px]: 16 gives a quarter of the visual tokens")
    t.add_argument("--ema", type=float, default=None,
                   help="decay of the weight average the checkpoint holds (0: the last step's)")
    r = sub.add_parser("raw", help="write the optimised weights of a run, not its average")
    r.add_argument("checkpoint", type=Path, help="a checkpoint with its .train.safetensors")
    r.add_argument("--out", type=Path, required=True, help="output checkpoint")
    w = sub.add_parser("add-context", help="a copy whose head also takes the predicted key "
                       "points and raw proprio (aux_in_context), zero-initialised: the same "
                       "function until --resume trains it (vla_widen.py)")
    w.add_argument("checkpoint", type=Path, help="a checkpoint with aux_points > 0")
    w.add_argument("--out", type=Path, required=True, help="output checkpoint")
    lay = sub.add_parser("layouts", help="render scene layouts and their key points")
    lay.add_argument("--tasks", nargs="+", required=True, help="task names")
    lay.add_argument("--count", type=int, required=True, help="layouts per task")
    lay.add_argument("--seed", type=int, default=100_000,
                     help="first reset seed (default apart from the demos' 1000-9999)")
    lay.add_argument("--size", type=int, default=128, help="frame size [px]: the model's input")
    lay.add_argument("--articulated-share", type=float, default=0.0,
                     help="share of layouts in an articulated state a reset never draws "
                          "(the duck's lid open at a random angle; 0: as reset)")
    lay.add_argument("--near-share", type=float, default=0.0,
                     help="share of layouts with the hand hovering near one of the task's key "
                          "points (within 9 cm, 2-15 cm above it) instead of anywhere")
    lay.add_argument("--near-points", nargs="+", default=[],
                     help="the key points to hover near (sim/key_points.py names, e.g. duck); "
                          "default all of the task's")
    lay.add_argument("--out", type=Path, required=True, help="output file (.npz)")
    i = sub.add_parser("info", help="print a checkpoint's header")
    i.add_argument("checkpoint", type=Path)
    s = sub.add_parser("serve", help="serve a checkpoint over openpi's websocket protocol")
    s.add_argument("--policy", type=Path, required=True, help="built-in VLA checkpoint")
    s.add_argument("--host", default="127.0.0.1", help="bind address (0.0.0.0: the lab network)")
    s.add_argument("--port", type=int, default=8000, help="TCP port (openpi's default; 0 = any)")
    s.add_argument("--flow-steps", type=int, default=10, help="Euler steps per chunk")
    s.add_argument("--threads", type=int, default=None, help="torch threads (default: torch's)")
    return p


def _model_config(args: argparse.Namespace) -> VLAConfig:
    kw: dict[str, object] = {}
    if args.tap_layer is not None:
        kw["tap_layer"] = args.tap_layer
    if args.action_space is not None:
        kw["action_space"] = args.action_space
    if args.aux_points is not None:
        if not 0 <= args.aux_points <= 4:
            raise ValueError(f"--aux-points must be in 0..4, got {args.aux_points}")
        kw["aux_points"] = args.aux_points
    if args.aux_in_context:
        kw["aux_in_context"] = True
    if args.relative_points:
        kw["relative_points"] = True
    if args.keypoint_image is not None:
        kw["keypoint_image"] = args.keypoint_image
    if args.keypoint_dilations is not None:
        kw["keypoint_dilations"] = tuple(args.keypoint_dilations)
    if args.keypoint_coarse_dilations is not None:
        kw["keypoint_coarse_dilations"] = tuple(args.keypoint_coarse_dilations)
    if args.image_size == 128:
        kw.update(image_size=128, patch=16, stem_channels=(32, 64, 64))
    elif args.image_size == 64:
        kw.update(image_size=64, patch=8, stem_channels=(32, 64))
    if args.patch is not None:
        size = kw.get("image_size", VLAConfig().image_size)
        kw.update(patch=args.patch, stem_channels=(32, 64) if args.patch == 8 else (32, 64, 128))
        if size % args.patch:
            raise ValueError(f"--patch {args.patch} does not divide the image size {size}")
    return replace(VLAConfig(), **kw)  # type: ignore[arg-type]


def _task_weights(items: list[str]) -> tuple[tuple[str, float], ...]:
    """["cup_on_table=0.5", ...] -> (("cup_on_table", 0.5), ...); the values are checked by
    `TrainConfig`, before any demo loads."""
    out: list[tuple[str, float]] = []
    for item in items:
        name, eq, value = item.partition("=")
        try:
            weight = float(value) if eq and name else None
        except ValueError:
            weight = None
        if weight is None:
            raise ValueError(f"--task-weights {item!r}: want TASK=W with W a number")
        out.append((name, weight))
    return tuple(out)


def _layouts(args: argparse.Namespace) -> int:
    if args.count < 1:
        raise ValueError(f"--count must be >= 1, got {args.count}")
    if args.size not in (64, 128):
        raise ValueError(f"--size must be a model input size (64 or 128), got {args.size}")
    for flag, share in (("--articulated-share", args.articulated_share),
                        ("--near-share", args.near_share)):
        if not 0.0 <= share <= 1.0:
            raise ValueError(f"{flag} must be in [0, 1], got {share}")
    seeds = list(range(args.seed, args.seed + args.count))
    lay = Layouts.concat([render_layouts(t, seeds, args.size, articulated_share=args.articulated_share,
                                         near_share=args.near_share, near_points=args.near_points)
                          for t in args.tasks])
    lay.save(args.out)
    print(f"layouts={len(lay)} tasks={','.join(args.tasks)} size={args.size} out={args.out}")
    return 0


def main(argv: list[str] | None = None) -> int:
    args = _parser().parse_args(argv)
    try:
        if args.cmd == "info":
            ck = load(args.checkpoint)
            n = sum(p.numel() for p in ck.model.parameters())
            print(json.dumps({"model": ck.model.cfg.to_json(), "parameters": n,
                              "vocab_words": len(ck.vocab), "camera": ck.camera,
                              "train": ck.train}, indent=2))
            return 0
        if args.cmd == "serve":
            from .serve import serve_checkpoint  # the openpi extra (websockets, msgpack)

            try:
                serve_checkpoint(args.policy, host=args.host, port=args.port,
                                 flow_steps=args.flow_steps, threads=args.threads)
            except OSError as exc:  # the port is taken, or the address is not this machine's
                raise ValueError(f"cannot serve on {args.host}:{args.port}: {exc}") from exc
            return 0
        if args.cmd == "layouts":
            return _layouts(args)
        if args.cmd == "raw":
            c = raw_checkpoint(args.checkpoint, args.out)
            print(f"weights=raw train_steps={c.train.get('train_steps')} out={args.out}")
            return 0
        if args.cmd == "add-context":
            from .vla_widen import add_context

            c = add_context(args.checkpoint, args.out)
            print(f"aux_in_context=true columns={c.train['aux_in_context_from']['columns']} "
                  f"out={args.out}")
            return 0
        if args.threads is not None:
            torch.set_num_threads(args.threads)
        cfg = TrainConfig(minutes=args.minutes, max_steps=args.max_steps, batch=args.batch,
                          lr=args.lr, bf16=args.bf16, seed=args.seed,
                          max_episodes=args.max_episodes, task_balance=not args.no_task_balance,
                          model=_model_config(args))
        if args.flow_samples is not None:
            cfg = replace(cfg, flow_samples=args.flow_samples)
        if args.context_dropout is not None:
            if not 0.0 <= args.context_dropout <= 1.0:
                raise ValueError(f"--context-dropout must be in [0, 1], got {args.context_dropout}")
            cfg = replace(cfg, context_dropout=args.context_dropout)
        if args.context_keep:
            cfg = replace(cfg, context_keep=tuple(args.context_keep))
        if args.task_weights:
            cfg = replace(cfg, task_weights=_task_weights(args.task_weights))
        if args.attention is not None:
            cfg = replace(cfg, attention=args.attention)
        if args.layouts:
            cfg = replace(cfg, layouts=tuple(args.layouts))
        if args.layout_batch is not None:
            cfg = replace(cfg, layout_batch=args.layout_batch)
        if args.ema is not None:
            cfg = replace(cfg, ema=args.ema)
        if args.correction_share is not None:
            cfg = replace(cfg, correction_share=args.correction_share)
        if args.keypoint_share is not None:
            cfg = replace(cfg, keypoint_share=args.keypoint_share)
        if args.unfreeze_keypoints:
            cfg = replace(cfg, unfreeze_keypoints=True)
        command = shlex.join(["vlaconf-policy", *(sys.argv[1:] if argv is None else argv)])
        res = train(list(args.demos), args.out, cfg, resume=args.resume, command=command,
                    corrections=list(args.corrections))
    except (VLACheckpointError, DemoFormatError, ValueError) as exc:  # LayoutsError included
        print(f"vlaconf-policy: error: {exc}", file=sys.stderr)
        return 2
    print(f"train_steps={res.steps} train_samples={res.samples} "
          f"train_samples_per_s={res.samples_per_s:.1f} loss_first={res.first_loss:.4f} "
          f"loss_last={res.last_loss:.4f} checkpoint={res.checkpoint}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
