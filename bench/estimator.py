"""Per-step cost of the online estimator on one CPU core.

Prints estimator_step_p50_us=, estimator_step_p99_us= (the numpy fast path:
`Estimator.update` with token pooling, scoring, prefix aggregation and Platt) and
eager_torch_p99_us= (the same network in eager torch at batch 1), measured in the
same run, pinned to one core with one BLAS / torch thread.

    python bench/estimator.py [--steps 20000] [--visual-tokens 64] [--dim 256]
"""

from __future__ import annotations

import argparse
import os
import time

import numpy as np
import torch
from threadpoolctl import threadpool_limits

from vlaconf.confidence.checkpoint import Checkpoint
from vlaconf.confidence.config import Calibration, HeadConfig, PlattParams, TrainConfig
from vlaconf.confidence.estimator import Estimator
from vlaconf.confidence.model import VLAConfNet
from vlaconf.confidence.tap import FeatureTap


def _percentiles(ns: np.ndarray) -> tuple[float, float]:
    us = ns / 1e3
    return float(np.percentile(us, 50)), float(np.percentile(us, 99))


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
    est = Estimator(Checkpoint(net=net, train=TrainConfig(), calibration=cal))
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
    fast = np.empty(a.steps, dtype=np.int64)
    step = 0
    for i in range(a.steps):
        if i % 300 == 0:
            est.reset()
            step = 0
        step += 1
        tap, x = taps[i % a.taps], props[i % a.taps]
        t0 = time.perf_counter_ns()
        est.update(tap, x, step)
        fast[i] = time.perf_counter_ns() - t0
    n_torch = max(2000, a.steps // 10)
    eager = np.empty(n_torch, dtype=np.int64)
    with torch.no_grad():
        for i in range(n_torch):
            tap = taps[i % a.taps]
            t0 = time.perf_counter_ns()
            vt = torch.from_numpy(tap.visual)
            lt = torch.from_numpy(tap.language)
            vm = torch.from_numpy(tap.visual_mask).to(torch.float32)
            lm = torch.from_numpy(tap.language_mask).to(torch.float32)
            v = (vm @ vt / vm.sum())[None]
            lg = (lm @ lt / lm.sum())[None]
            net(v, lg, torch.from_numpy(props[i % a.taps])[None], torch.tensor([i % 300 + 1]))
            eager[i] = time.perf_counter_ns() - t0
    p50, p99 = _percentiles(fast[1000:])
    if a.verbose:
        print("estimator percentiles 50,90,95,98,99,99.9 [us]:",
              np.percentile(fast[1000:] / 1e3, [50, 90, 95, 98, 99, 99.9]).round(1).tolist())
    _, t99 = _percentiles(eager[200:])
    print(f"load_average_1min={os.getloadavg()[0]:.2f} cores={os.cpu_count()}")
    print(f"config visual={a.visual_tokens}x{a.dim} language={a.language_tokens}x{a.dim} "
          f"proprio={a.proprio} mix_hidden={cfg.mix_hidden} prior={cfg.use_prior}")
    print(f"estimator_step_p50_us={p50:.1f}")
    print(f"estimator_step_p99_us={p99:.1f}")
    print(f"eager_torch_p50_us={_percentiles(eager[200:])[0]:.1f}")
    print(f"eager_torch_p99_us={t99:.1f}")


if __name__ == "__main__":
    main()
