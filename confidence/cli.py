"""`vlaconf-confidence`: synthesise data, train, calibrate and evaluate the estimator.

  python -m vlaconf.confidence.cli synth --out DIR [--demos] ...
  python -m vlaconf.confidence.cli train --demos DIR --out CKPT [--no-step]
  python -m vlaconf.confidence.cli calibrate --rollouts DIR --estimator CKPT
  python -m vlaconf.confidence.cli evaluate --rollouts DIR --estimator CKPT \
      --baselines all --out REPORT_DIR [--demos DIR] [--nostep CKPT]
  python -m vlaconf.confidence.cli inspect CKPT

Exit status: 0 success, 2 bad input (the message names the file and field).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
from collections.abc import Sequence

import numpy as np
import torch

from . import baselines, checkpoint, dataset, report
from .calibrate import fit_platt
from .config import Calibration, HeadConfig, TrainConfig
from .episodes import Episode, dims, step_samples
from .protocols import shortest_by_task
from .synth import SynthConfig, generate
from .train import train


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="vlaconf-confidence", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--threads", type=int, default=1, help="torch CPU threads (default 1)")
    sub = p.add_subparsers(dest="command", required=True)
    s = sub.add_parser("synth", help="write a synthetic episode dataset with known ground truth")
    s.add_argument("--out", required=True, help="new dataset directory")
    s.add_argument("--demos", action="store_true", help="successful demonstrations only")
    s.add_argument("--episodes", type=int, default=200, help="number of episodes")
    s.add_argument("--tasks", type=int, default=2, help="number of tasks")
    s.add_argument("--task-weights", default=None, help="task mix, e.g. '3,1'")
    s.add_argument("--failure-rate", type=float, default=0.3, help="fraction of failures")
    s.add_argument("--stall-share", type=float, default=0.5,
                   help="share of failures that stall (phase-dependent) instead of drifting")
    s.add_argument("--start-share", type=float, default=0.0,
                   help="share of failures that start off support (visible pre-execution)")
    s.add_argument("--variant-spread", type=float, default=0.1,
                   help="per-episode spread: support density (smaller = denser)")
    s.add_argument("--noise", type=float, default=0.03, help="per-step feature noise")
    s.add_argument("--visual-dim", type=int, default=32)
    s.add_argument("--language-dim", type=int, default=16)
    s.add_argument("--seed", type=int, default=0)
    t = sub.add_parser("train", help="train the CFN head on successful demonstrations")
    t.add_argument("--demos", required=True, help="dataset directory of demonstrations")
    t.add_argument("--out", required=True, help="checkpoint path (.safetensors)")
    t.add_argument("--no-step", action="store_true", help="VLAConf-NoStep ablation")
    t.add_argument("--no-prior", action="store_true", help="drop the CFN random prior (ablation)")
    t.add_argument("--steps", type=int, default=TrainConfig.steps, help="optimisation steps")
    t.add_argument("--batch-size", type=int, default=TrainConfig.batch_size)
    t.add_argument("--seed", type=int, default=0)
    c = sub.add_parser("calibrate", help="fit the Platt maps on labelled rollouts")
    c.add_argument("--rollouts", required=True, help="dataset directory of labelled rollouts")
    c.add_argument("--estimator", required=True, help="checkpoint to calibrate")
    c.add_argument("--out", default=None, help="write here instead of in place")
    c.add_argument("--aggregate", choices=("max", "mean"), default="max",
                   help="online aggregate (the paper's main online results use max)")
    e = sub.add_parser("evaluate", help="Table I, JSON and reliability diagrams")
    e.add_argument("--rollouts", required=True, help="dataset directory of labelled rollouts")
    e.add_argument("--estimator", required=True, help="VLAConf checkpoint")
    e.add_argument("--baselines", default="all",
                   help=f"comma list from {sorted(baselines.BASELINES)}, 'all' or 'none'")
    e.add_argument("--out", required=True, help="report directory")
    e.add_argument("--demos", default=None,
                   help="demonstrations for the feature baselines (and to train NoStep)")
    e.add_argument("--nostep", default=None, help="VLAConf-NoStep checkpoint")
    e.add_argument("--seeds", type=int, default=5, help="repeated splits")
    e.add_argument("--calib-fraction", type=float, default=0.1, help="calibration share")
    i = sub.add_parser("inspect", help="print a checkpoint's header")
    i.add_argument("checkpoint")
    return p


def _synth(a: argparse.Namespace) -> int:
    weights = None if a.task_weights is None else tuple(float(w) for w in a.task_weights.split(","))
    cfg = SynthConfig(episodes=a.episodes, tasks=a.tasks, task_weights=weights,
                      failure_rate=0.0 if a.demos else a.failure_rate, stall_share=a.stall_share,
                      start_share=a.start_share,
                      variant_spread=a.variant_spread, noise=a.noise, visual_dim=a.visual_dim,
                      language_dim=a.language_dim, seed=a.seed)
    episodes, kinds = generate(cfg)
    dataset.write(a.out, episodes)
    counts = {k or "success": kinds.count(k) for k in sorted(set(kinds))}
    print(f"wrote {len(episodes)} episodes to {a.out}: {counts}")
    return 0


def _train(a: argparse.Namespace) -> int:
    demos = dataset.read(a.demos)
    dv, dl, dp = dims(demos)
    head = HeadConfig(visual_dim=dv, language_dim=dl, proprio_dim=dp, use_step=not a.no_step,
                      use_prior=not a.no_prior)
    cfg = TrainConfig(steps=a.steps, batch_size=a.batch_size, seed=a.seed)
    samples = step_samples(demos)
    ckpt = train(samples, head, cfg)
    checkpoint.save(ckpt, a.out)
    print(f"trained on {len(samples)} steps of {sum(e.success for e in demos)} successful "
          f"episodes; wrote {a.out}")
    return 0


def calibrate_checkpoint(ckpt: checkpoint.Checkpoint, rollouts: Sequence[Episode],
                         aggregate: str, window: str = "t_min") -> checkpoint.Checkpoint:
    """Pre-execution map on u_1, and the online map on the aggregate u_t of each episode's
    steps: t <= T_min (`window="t_min"`, the causal protocol: every episode still running),
    or every step the loop scores, all but the judged last (`"alive"`: p(success | still
    running at t, prefix), what a deployed trigger acts on). Episodes weigh equally."""
    if window not in ("t_min", "alive"):
        raise ValueError(f"window must be 't_min' or 'alive', got {window!r}")
    method = baselines.CFNScore(ckpt, "vlaconf")
    scores = [method.scores(e) for e in rollouts]
    y = np.asarray([e.success for e in rollouts], dtype=np.float64)
    pre = fit_platt([s[0] for s in scores], y)
    t_min = shortest_by_task(rollouts)
    ends = ([max(1, len(s) - 1) for s in scores] if window == "alive"
            else [t_min[e.task] for e in rollouts])
    running = (np.maximum.accumulate if aggregate == "max"
               else (lambda a: np.cumsum(a) / np.arange(1, len(a) + 1)))
    u = [running(np.asarray(s[:n], dtype=np.float64)) for s, n in zip(scores, ends, strict=True)]
    flat = np.concatenate(u)
    labels = np.concatenate([np.full(len(a), yi) for a, yi in zip(u, y, strict=True)])
    weights = np.concatenate([np.full(len(a), 1.0 / len(a)) for a in u])
    online = fit_platt(flat, labels, weights)
    cal = Calibration(pre=pre, online=online, aggregate="max" if aggregate == "max" else "mean")
    return dataclasses.replace(ckpt, calibration=cal)


def _calibrate(a: argparse.Namespace) -> int:
    ckpt = checkpoint.load(a.estimator)
    rollouts = dataset.read(a.rollouts)
    ckpt = calibrate_checkpoint(ckpt, rollouts, a.aggregate)
    out = a.out or a.estimator
    checkpoint.save(ckpt, out)
    print(f"calibrated on {len(rollouts)} rollouts: {ckpt.calibration}; wrote {out}")
    return 0


def _evaluate(a: argparse.Namespace) -> int:
    ckpt = checkpoint.load(a.estimator)
    rollouts = dataset.read(a.rollouts)
    demos = dataset.read(a.demos) if a.demos else None
    names = [] if a.baselines == "none" else [n.strip() for n in a.baselines.split(",")]
    methods: list[baselines.Method] = [baselines.CFNScore(ckpt, "VLAConf")]
    notes = []
    if a.nostep:
        methods.append(baselines.CFNScore(checkpoint.load(a.nostep), "VLAConf-NoStep"))
    elif demos is not None and names:
        head = dataclasses.replace(ckpt.net.cfg, use_step=False)
        nostep = train(step_samples(demos), head, ckpt.train)
        methods.append(baselines.CFNScore(nostep, "VLAConf-NoStep"))
        notes.append("VLAConf-NoStep was trained here on --demos with the estimator's configs.")
    elif names:
        notes.append("VLAConf-NoStep skipped: give --nostep CKPT or --demos DIR.")
    methods += baselines.make(names) if names else []
    if demos is None and names:
        notes.append("No --demos: feature baselines were fit on each split's successful "
                     "calibration episodes.")
    results = report.run(rollouts, methods, demos=demos, seeds=a.seeds, fraction=a.calib_fraction)
    report.write(results, a.out, notes=notes)
    print(f"wrote {a.out}/report.md, results.json and reliability plots")
    return 0


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of `vlaconf-confidence`; returns the exit status."""
    args = _parser().parse_args(argv)
    torch.set_num_threads(max(1, args.threads))
    commands = {"synth": _synth, "train": _train, "calibrate": _calibrate,
                "evaluate": _evaluate}
    try:
        if args.command == "inspect":
            print(json.dumps(checkpoint.read_header(args.checkpoint), indent=2)[:20000])
            return 0
        return commands[args.command](args)
    except (dataset.DatasetError, checkpoint.CheckpointError, FileNotFoundError,
            ValueError) as exc:
        print(f"vlaconf-confidence {args.command}: error: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    raise SystemExit(main())
