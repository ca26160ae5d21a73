"""Estimator features from the built-in VLA: the codec gap, and a support diagnostic.

    python bench/features.py codec --online ROLL --offline ROLL_OFF --estimator EST
    python bench/features.py support --demos DEMOS_FEAT --holdout 12 --rollouts ROLL_OFF

`codec`: ROLL is a recording made online with features (`--record` of the built-in VLA),
ROLL_OFF its offline extraction (`python -m vlaconf.runtime.features --dataset ROLL`). Same
steps, same origins; the only difference is the H.264 codec in the frames the offline trunk
saw. Prints `feature_gap_visual_p50=`/`_p99=` (relative L2 of the pooled visual vector per
step), `feature_gap_language_max=`, `score_gap_p50=`/`_p99=` (relative |s_online - s_offline|
of the estimator's score) and `score_rank_corr=` (Spearman over all steps).

`support`: a diagnostic, NOT a calibration or an outcome evaluation of one policy: trains
VLAConf (default configs) on all but the last `--holdout` demos and ranks the held-out expert
demos (successes) against the rollouts (labels as recorded), all offline-extracted, by the
episode's max score over t <= T_min (SAFE's truncation), over the first 50 steps, and
pre-execution. Prints `support_auroc_pre=`, `support_auroc_max_50=`, `support_auroc_max_tmin=`.
"""

from __future__ import annotations

import argparse

import numpy as np
import torch

from vlaconf.confidence import checkpoint, dataset
from vlaconf.confidence.config import HeadConfig, TrainConfig
from vlaconf.confidence.episodes import dims, step_samples
from vlaconf.confidence.estimator import score_steps
from vlaconf.confidence.metrics import auroc
from vlaconf.confidence.train import train


def _ranks(x: np.ndarray) -> np.ndarray:
    return np.argsort(np.argsort(x)).astype(np.float64)


def codec(a: argparse.Namespace) -> None:
    on, off = dataset.read(a.online), dataset.read(a.offline)
    ck = checkpoint.load(a.estimator)
    if [(e.length, e.success) for e in on] != [(e.length, e.success) for e in off]:
        raise SystemExit("--online and --offline do not hold the same episodes")
    gv, gl, s_on, s_off = [], [], [], []
    for x, y in zip(on, off, strict=True):
        gv.append(np.linalg.norm(x.visual - y.visual, axis=1) / np.linalg.norm(x.visual, axis=1))
        gl.append(np.linalg.norm(x.language - y.language, axis=1) / np.linalg.norm(x.language, axis=1))
        s_on.append(score_steps(ck, x.visual, x.language, x.proprio, x.steps))
        s_off.append(score_steps(ck, y.visual, y.language, y.proprio, y.steps))
    v, la = np.concatenate(gv), np.concatenate(gl)
    so, sf = np.concatenate(s_on), np.concatenate(s_off)
    ds = np.abs(so - sf) / np.maximum(so, 1e-12)
    print(f"steps={len(v)} feature_gap_visual_p50={np.median(v):.4f} "
          f"feature_gap_visual_p99={np.percentile(v, 99):.4f} feature_gap_language_max={la.max():.4f} "
          f"score_gap_p50={np.median(ds):.4f} score_gap_p99={np.percentile(ds, 99):.4f} "
          f"score_rank_corr={np.corrcoef(_ranks(so), _ranks(sf))[0, 1]:.4f} "
          f"online_score_higher_frac={np.mean(so > sf):.3f}")


def support(a: argparse.Namespace) -> None:
    demos = dataset.read(a.demos)
    if not 0 < a.holdout < len(demos):
        raise SystemExit(f"--holdout must be in 1..{len(demos) - 1}")
    fit, held = demos[: -a.holdout], demos[-a.holdout:]
    dv, dl, dp = dims(demos)
    ck = train(step_samples(fit), HeadConfig(visual_dim=dv, language_dim=dl, proprio_dim=dp),
               TrainConfig(seed=a.seed), progress=False)
    eps = held + dataset.read(a.rollouts)
    t_min = min(e.length for e in eps)
    s = [score_steps(ck, e.visual, e.language, e.proprio, e.steps) for e in eps]
    fail = np.array([not e.success for e in eps])
    if fail.all() or not fail.any():
        raise SystemExit("need both outcomes among held-out demos and rollouts")
    print(f"held_out_demos={len(held)} rollouts={len(eps) - len(held)} failures={int(fail.sum())} "
          f"t_min={t_min} support_auroc_pre={auroc(np.array([x[0] for x in s]), fail):.3f} "
          f"support_auroc_max_50={auroc(np.array([x[:50].max() for x in s]), fail):.3f} "
          f"support_auroc_max_tmin={auroc(np.array([x[:t_min].max() for x in s]), fail):.3f}")


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = p.add_subparsers(dest="command", required=True)
    c = sub.add_parser("codec")
    c.add_argument("--online", required=True)
    c.add_argument("--offline", required=True)
    c.add_argument("--estimator", required=True)
    s = sub.add_parser("support")
    s.add_argument("--demos", required=True)
    s.add_argument("--holdout", type=int, default=12)
    s.add_argument("--rollouts", required=True)
    s.add_argument("--seed", type=int, default=0)
    args = p.parse_args()
    torch.set_num_threads(1)
    if args.command == "codec":
        codec(args)
    else:
        support(args)


if __name__ == "__main__":
    main()
