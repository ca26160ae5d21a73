"""Cost of the online estimator on one CPU core, split as the loop runs it.

The policy's features change once per action chunk, proprio and the step every control
step. So the loop calls `Estimator.prepare(tap)` once per chunk, on the inference thread,
and `Estimator.update(prepared, proprio, step)` every step, on the control thread. This
prints, all from one run pinned to one core with one BLAS / torch thread:

- estimator_step_p50_us=, estimator_step_p99_us=: the per-step `update` on prepared taps,
  a new prepared tap every `--execute-steps` steps (the control thread's cost);
- estimator_prepare_p50_us=, estimator_prepare_p99_us=: `prepare`, once per chunk (the
  inference thread's cost, not the control loop's);
- estimator_step_raw_tap_p50_us=, ..._p99_us=: `update` on the raw tap (the old API: it
  pools and prepares inside every step);
- eager_torch_p50_us=, eager_torch_p99_us=: the same network in eager torch at batch 1,
  with torch pooling, every step.

Shapes default to the built-in VLA's (`VLAConfig()`: d_model, visual and language tokens;
8 proprio), masks on both streams (the costlier pooling path); the cadence defaults to
`LoopConfig().execute_steps`.

    python bench/estimator.py [--steps 20000] [--dim D] [--visual-tokens N] [--verbose]
    python bench/estimator.py --baseline 3b0f9b0   # also the estimator as of that commit

With --baseline REV, `confidence/fast.py` and `confidence/estimator.py` are also loaded
as they were at git revision REV and run on the same checkpoint and taps, in blocks
interleaved with the current code (so both see the same load): its raw-tap `update`
(and, if REV has `prepare`, its prepared one too), with baseline_* figures and the ratios
current / baseline.
"""

from __future__ import annotations

import argparse
import os
import time
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch
from revision import load_revision
from threadpoolctl import threadpool_limits

from vlaconf.confidence.checkpoint import Checkpoint
from vlaconf.confidence.config import Calibration, HeadConfig, PlattParams, TrainConfig
from vlaconf.confidence.estimator import Estimator
from vlaconf.confidence.model import VLAConfNet
from vlaconf.confidence.tap import FeatureTap
from vlaconf.policies.vla_model import STATE_DIM, VLAConfig
from vlaconf.runtime.config import LoopConfig

BLOCK = 512  # steps per interleaved block (a multiple of the chunk cadence keeps blocks aligned)
EPISODE = 300  # steps per episode: reset() after each
WARMUP = 1000  # first steps of each run left out


@dataclass
class Run:
    """One way of driving one estimator: `prepared` (prepare once per chunk) or raw taps."""

    name: str
    est: Any
    prepared: bool
    step_ns: np.ndarray
    prepare_ns: list[int]
    step: int = 0
    current: Any = None  # the chunk's prepared tap


def _drive(run: Run, taps: list[FeatureTap], props: np.ndarray, start: int, stop: int,
           every: int) -> None:
    """Steps start..stop-1 of `run`: a new tap every `every` steps, reset every EPISODE."""
    est, times = run.est, run.step_ns
    for i in range(start, stop):
        if i % EPISODE == 0:
            est.reset()
            run.step = 0
        run.step += 1
        chunk = i // every
        tap = taps[chunk % len(taps)]
        if run.prepared and (i % every == 0 or run.current is None):
            t0 = time.perf_counter_ns()
            run.current = est.prepare(tap)
            run.prepare_ns.append(time.perf_counter_ns() - t0)
        features = run.current if run.prepared else tap
        x = props[i % len(props)]
        t0 = time.perf_counter_ns()
        est.update(features, x, run.step)
        times[i] = time.perf_counter_ns() - t0


def _interleaved(runs: list[Run], taps: list[FeatureTap], props: np.ndarray, steps: int,
                 every: int) -> None:
    for start in range(0, steps, BLOCK):
        for run in runs:
            _drive(run, taps, props, start, min(start + BLOCK, steps), every)


def _eager(net: VLAConfNet, taps: list[FeatureTap], props: np.ndarray, n: int) -> np.ndarray:
    eager = np.empty(n, dtype=np.int64)
    with torch.no_grad():
        for i in range(n):
            tap = taps[i % len(taps)]
            assert tap.visual is not None and tap.language is not None
            assert tap.visual_mask is not None and tap.language_mask is not None
            t0 = time.perf_counter_ns()
            vt = torch.from_numpy(tap.visual)
            lt = torch.from_numpy(tap.language)
            vm = torch.from_numpy(tap.visual_mask).to(torch.float32)
            lm = torch.from_numpy(tap.language_mask).to(torch.float32)
            v = (vm @ vt / vm.sum())[None]
            lg = (lm @ lt / lm.sum())[None]
            net(v, lg, torch.from_numpy(props[i % len(props)])[None], torch.tensor([i % EPISODE + 1]))
            eager[i] = time.perf_counter_ns() - t0
    return eager


def _pcts(ns: np.ndarray | list[int]) -> tuple[float, float]:
    us = np.asarray(ns) / 1e3
    return float(np.percentile(us, 50)), float(np.percentile(us, 99))


def _print(name: str, ns: np.ndarray | list[int], verbose: bool, note: str = "") -> None:
    if verbose:
        print(f"{name} percentiles 50,90,95,98,99,99.9 [us]:",
              np.percentile(np.asarray(ns) / 1e3, [50, 90, 95, 98, 99, 99.9]).round(1).tolist())
    p50, p99 = _pcts(ns)
    print(f"{name}_p50_us={p50:.1f}{note}")
    print(f"{name}_p99_us={p99:.1f}{note}")


def _args() -> argparse.Namespace:
    vla = VLAConfig()
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--steps", type=int, default=20000, help="control steps per way of running")
    p.add_argument("--visual-tokens", type=int, default=vla.n_visual,
                   help="visual tokens (default: the built-in VLA's, VLAConfig().n_visual)")
    p.add_argument("--language-tokens", type=int, default=vla.max_words,
                   help="language tokens (default: VLAConfig().max_words)")
    p.add_argument("--dim", type=int, default=vla.d_model,
                   help="token width (default: the built-in VLA's VLAConfig().d_model)")
    p.add_argument("--proprio", type=int, default=STATE_DIM)
    p.add_argument("--execute-steps", type=int, default=LoopConfig().execute_steps,
                   help="control steps per action chunk: a new tap, and one prepare, this often")
    p.add_argument("--taps", type=int, default=16,
                   help="distinct taps cycled through, chunk by chunk (fresh memory, as from a VLA)")
    p.add_argument("--verbose", action="store_true", help="print more percentiles")
    p.add_argument("--mix-hidden", type=int, default=0, help="override HeadConfig.mix_hidden")
    p.add_argument("--baseline", metavar="REV", help="also time the estimator as of git revision REV")
    a = p.parse_args()
    if a.steps <= WARMUP:
        p.error(f"--steps must be more than the {WARMUP} warm-up steps")
    if a.execute_steps < 1 or BLOCK % a.execute_steps:
        p.error(f"--execute-steps must divide the block of {BLOCK} steps")
    return a


def _setup(a: argparse.Namespace) -> tuple[VLAConfNet, Checkpoint]:
    torch.manual_seed(0)
    widths = {"mix_hidden": a.mix_hidden} if a.mix_hidden else {}
    cfg = HeadConfig(visual_dim=a.dim, language_dim=a.dim, proprio_dim=a.proprio, **widths)
    net = VLAConfNet(cfg).eval()
    n = 512
    vis, lang = torch.randn(n, a.dim), torch.randn(n, a.dim)
    prop, steps = torch.randn(n, a.proprio), torch.randint(1, EPISODE, (n,))
    net.set_input_stats(torch.zeros(cfg.input_dim), torch.ones(cfg.input_dim))
    net.set_prior_stats(vis, lang, prop, steps)
    cal = Calibration(pre=PlattParams(a=0.1, b=1.0), online=PlattParams(a=0.1, b=1.0))
    return net, Checkpoint(net=net, train=TrainConfig(), calibration=cal)


def main() -> None:
    a = _args()
    os.sched_setaffinity(0, {sorted(os.sched_getaffinity(0))[-1]})
    torch.set_num_threads(1)
    threadpool_limits(1)
    net, ckpt = _setup(a)
    rng = np.random.default_rng(0)

    def run(name: str, est: Any, prepared: bool) -> Run:
        return Run(name, est, prepared, np.empty(a.steps, np.int64), [])

    runs = [run("estimator_step", Estimator(ckpt), True),
            run("estimator_step_raw_tap", Estimator(ckpt), False)]
    if a.baseline:
        old = load_revision(a.baseline, [("vlaconf.confidence.fast", "confidence/fast.py"),
                                         ("vlaconf.confidence.estimator", "confidence/estimator.py")])
        old_est = old["vlaconf.confidence.estimator"].Estimator
        runs.append(run(f"baseline_{a.baseline}_estimator_step_raw_tap", old_est(ckpt), False))
        if hasattr(old_est, "prepare"):
            runs.append(run(f"baseline_{a.baseline}_estimator_step", old_est(ckpt), True))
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
    _interleaved(runs, taps, props, a.steps, a.execute_steps)
    eager = _eager(net, taps, props, max(2000, a.steps // 10))[200:]
    print(f"load_average_1min={os.getloadavg()[0]:.2f} cores={os.cpu_count()} "
          f"pinned_cpu={sorted(os.sched_getaffinity(0))}")
    print(f"config visual={a.visual_tokens}x{a.dim} language={a.language_tokens}x{a.dim} (masked) "
          f"proprio={a.proprio} execute_steps={a.execute_steps} mix_hidden={net.cfg.mix_hidden} "
          f"prior={net.cfg.use_prior}")
    for r in runs:
        _print(r.name, r.step_ns[WARMUP:], a.verbose)
        if r.prepared:
            skip = WARMUP // a.execute_steps
            _print(r.name.replace("_step", "_prepare"), r.prepare_ns[skip:], a.verbose,
                   "   # inference thread, once per chunk")
    if a.baseline:
        base = {r.name.removeprefix(f"baseline_{a.baseline}_"): r for r in runs[2:]}
        ref = base["estimator_step_raw_tap"]
        b50, b99 = _pcts(ref.step_ns[WARMUP:])
        for r in runs[:2]:
            n50, n99 = _pcts(r.step_ns[WARMUP:])
            what = r.name.removeprefix("estimator_step").removeprefix("_") or "prepared"
            print(f"ratio_p50_{what}_over_baseline_raw_tap={n50 / b50:.3f}")
            print(f"ratio_p99_{what}_over_baseline_raw_tap={n99 / b99:.3f}")
    _print("eager_torch", eager, a.verbose)


if __name__ == "__main__":
    main()
