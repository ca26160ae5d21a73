"""Per-step cost of the online estimator on one CPU core.

Prints estimator_step_p50_us=, estimator_step_p99_us= (the numpy fast path:
`Estimator.update` with token pooling, scoring, prefix aggregation and Platt) and
eager_torch_p99_us= (the same network in eager torch at batch 1), measured in the
same run, pinned to one core with one BLAS / torch thread.

    python bench/estimator.py [--steps 20000] [--visual-tokens 64] [--dim 256]
    python bench/estimator.py --baseline 44c3eb8   # also the estimator as of that commit

With --baseline REV, `confidence/fast.py` and `confidence/estimator.py` are also loaded
as they were at git revision REV and run on the same checkpoint and taps, in blocks
interleaved with the current code (so both see the same load), and baseline_* figures
and the ratios current / baseline are printed too.
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
import time
import types
from pathlib import Path
from typing import Any

import numpy as np
import torch
from threadpoolctl import threadpool_limits

from vlaconf.confidence.checkpoint import Checkpoint
from vlaconf.confidence.config import Calibration, HeadConfig, PlattParams, TrainConfig
from vlaconf.confidence.estimator import Estimator
from vlaconf.confidence.model import VLAConfNet
from vlaconf.confidence.tap import FeatureTap

ROOT = Path(__file__).resolve().parents[1]
BLOCK = 500  # steps per interleaved block with --baseline


def load_revision(rev: str, modules: list[tuple[str, str]]) -> dict[str, types.ModuleType]:
    """Modules (name, path in the repository) as they were at git revision `rev`, loaded in
    order, each seeing the earlier ones under their real names; sys.modules is restored."""
    saved = {name: sys.modules.get(name) for name, _ in modules}
    out: dict[str, types.ModuleType] = {}
    try:
        for name, path in modules:
            src = subprocess.run(["git", "show", f"{rev}:{path}"], cwd=ROOT, check=True,
                                 capture_output=True, text=True).stdout
            mod = types.ModuleType(name)
            mod.__package__ = name.rpartition(".")[0]
            mod.__file__ = f"{rev}:{path}"
            sys.modules[name] = mod
            exec(compile(src, mod.__file__, "exec"), mod.__dict__)
            out[name] = mod
    finally:
        for name, old in saved.items():
            if old is None:
                sys.modules.pop(name, None)
            else:
                sys.modules[name] = old
    return out


def _percentiles(ns: np.ndarray) -> tuple[float, float]:
    us = ns / 1e3
    return float(np.percentile(us, 50)), float(np.percentile(us, 99))


def _run(ests: list[Any], taps: list[FeatureTap], props: np.ndarray, steps: int) -> list[np.ndarray]:
    """Per-step ns of each estimator, in blocks of BLOCK steps taking turns."""
    times = [np.empty(steps, dtype=np.int64) for _ in ests]
    step = [0] * len(ests)
    for start in range(0, steps, BLOCK):
        for e, est in enumerate(ests):
            for i in range(start, min(start + BLOCK, steps)):
                if i % 300 == 0:
                    est.reset()
                    step[e] = 0
                step[e] += 1
                tap, x = taps[i % len(taps)], props[i % len(taps)]
                t0 = time.perf_counter_ns()
                est.update(tap, x, step[e])
                times[e][i] = time.perf_counter_ns() - t0
    return times


def _eager(net: VLAConfNet, taps: list[FeatureTap], props: np.ndarray, n: int) -> np.ndarray:
    eager = np.empty(n, dtype=np.int64)
    with torch.no_grad():
        for i in range(n):
            tap = taps[i % len(taps)]
            t0 = time.perf_counter_ns()
            vt = torch.from_numpy(tap.visual)
            lt = torch.from_numpy(tap.language)
            vm = torch.from_numpy(tap.visual_mask).to(torch.float32)
            lm = torch.from_numpy(tap.language_mask).to(torch.float32)
            v = (vm @ vt / vm.sum())[None]
            lg = (lm @ lt / lm.sum())[None]
            net(v, lg, torch.from_numpy(props[i % len(taps)])[None], torch.tensor([i % 300 + 1]))
            eager[i] = time.perf_counter_ns() - t0
    return eager


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--steps", type=int, default=20000)
    p.add_argument("--visual-tokens", type=int, default=64)
    p.add_argument("--language-tokens", type=int, default=16)
    p.add_argument("--dim", type=int, default=256, help="token width (the built-in VLA's d)")
    p.add_argument("--proprio", type=int, default=8)
    p.add_argument("--taps", type=int, default=16,
                   help="distinct taps cycled through (fresh memory each step, as from a VLA)")
    p.add_argument("--verbose", action="store_true", help="print more percentiles")
    p.add_argument("--mix-hidden", type=int, default=0, help="override HeadConfig.mix_hidden")
    p.add_argument("--baseline", metavar="REV", help="also time the estimator as of git revision REV")
    a = p.parse_args()
    os.sched_setaffinity(0, {sorted(os.sched_getaffinity(0))[-1]})
    torch.set_num_threads(1)
    threadpool_limits(1)
    torch.manual_seed(0)
    rng = np.random.default_rng(0)
    widths = {"mix_hidden": a.mix_hidden} if a.mix_hidden else {}
    cfg = HeadConfig(visual_dim=a.dim, language_dim=a.dim, proprio_dim=a.proprio, **widths)
    net = VLAConfNet(cfg).eval()
    n = 512
    vis, lang = torch.randn(n, a.dim), torch.randn(n, a.dim)
    prop, steps = torch.randn(n, a.proprio), torch.randint(1, 300, (n,))
    net.set_input_stats(torch.zeros(cfg.input_dim), torch.ones(cfg.input_dim))
    net.set_prior_stats(vis, lang, prop, steps)
    cal = Calibration(pre=PlattParams(a=0.1, b=1.0), online=PlattParams(a=0.1, b=1.0))
    ckpt = Checkpoint(net=net, train=TrainConfig(), calibration=cal)
    ests: list[Any] = [Estimator(ckpt)]
    if a.baseline:
        old = load_revision(a.baseline, [("vlaconf.confidence.fast", "confidence/fast.py"),
                                         ("vlaconf.confidence.estimator", "confidence/estimator.py")])
        ests.append(old["vlaconf.confidence.estimator"].Estimator(ckpt))
    taps = [
        FeatureTap(
            visual=rng.standard_normal((a.visual_tokens, a.dim)).astype(np.float32),
            visual_mask=np.arange(a.visual_tokens) < a.visual_tokens - 4,
            language=rng.standard_normal((a.language_tokens, a.dim)).astype(np.float32),
            language_mask=np.arange(a.language_tokens) < a.language_tokens - 3,
        )
        for _ in range(a.taps)
    ]
    props = rng.standard_normal((a.taps, a.proprio)).astype(np.float32)
    times = [t[1000:] for t in _run(ests, taps, props, a.steps)]
    eager = _eager(net, taps, props, max(2000, a.steps // 10))[200:]
    print(f"load_average_1min={os.getloadavg()[0]:.2f} cores={os.cpu_count()}")
    print(f"config visual={a.visual_tokens}x{a.dim} language={a.language_tokens}x{a.dim} "
          f"proprio={a.proprio} mix_hidden={cfg.mix_hidden} prior={cfg.use_prior}")
    for name, t in zip(["estimator_step", f"baseline_{a.baseline}_estimator_step"], times, strict=False):
        if a.verbose:
            print(f"{name} percentiles 50,90,95,98,99,99.9 [us]:",
                  np.percentile(t / 1e3, [50, 90, 95, 98, 99, 99.9]).round(1).tolist())
        p50, p99 = _percentiles(t)
        print(f"{name}_p50_us={p50:.1f}")
        print(f"{name}_p99_us={p99:.1f}")
    if a.baseline:
        (n50, n99), (b50, b99) = _percentiles(times[0]), _percentiles(times[1])
        print(f"ratio_p50_current_over_baseline={n50 / b50:.3f}")
        print(f"ratio_p99_current_over_baseline={n99 / b99:.3f}")
    e50, e99 = _percentiles(eager)
    print(f"eager_torch_p50_us={e50:.1f}")
    print(f"eager_torch_p99_us={e99:.1f}")


if __name__ == "__main__":
    main()
