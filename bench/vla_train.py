"""Built-in VLA: one training step on CPU, per attention backend and per precision, measured
in the same run.

    python bench/vla_train.py [--steps 15] [--threads 1] [--batch 64] [--rounds 3]
                              [--dilations 1 2 4 8] [--coarse-dilations 1 2 4] [--layouts 32]
                              [--profile | --stems 1,2,4,8 1/1,2,4 ... | --loop DIR ...]

One step = the model's loss on a batch of the training shapes (128 px image, 16 words, the
tcp_delta proprio, a 16-row chunk, key points; 4 flow samples as `TrainConfig`), backward,
gradient clip and AdamW; the default `VLAConfig`, or its keypoint stem with `--dilations`.
`--layouts N` adds the key-point loss of N rendered-layout frames through the keypoint path
(`VLAModel.locate`), as `vlaconf-policy train --layouts` does (`TrainConfig.layout_batch`
is 32). Random data: the cost does not depend on the values. The variants alternate in `--rounds`
rounds of `--steps` steps (after a warm-up step each), so load from other jobs falls on all
alike.

Prints `vla_train_step_ms_<backend>_<precision>=<median ms>` for the backends `default`
(torch's SDPA dispatch; on CPU its fused flash kernel) and `math` (`SDPBackend.MATH`) in
bf16 autocast, and `math` in fp32; `vla_train_math_speedup=<default / math>` (bf16),
`vla_train_bf16_speedup=<fp32 / bf16>` (math) and `native_bf16=<0|1>` (what
`TrainConfig(bf16=None)` picks on this CPU). `TrainConfig.attention` picks the backend.
Where the CPU has no native bf16 a bf16 step is about 10x an fp32 one (docs/benchmarks.md):
`--rounds 1 --steps 2` keeps the run to a few minutes there.

`--stems SPEC ...` instead times keypoint stems against each other in the same run, the
variant training picks here (`math`, bf16 only where native), the first SPEC the baseline: a
SPEC is the fine dilations, optionally `/` and the coarse branch's
(`VLAConfig.keypoint_coarse_dilations`), e.g. `1,2,4,8` or `1/1,2,4`. Prints
`vla_train_step_ms_stem_<spec>=<median ms>` and `vla_train_stem_speedup_<spec>=<baseline / it>`
(`,` and `/` written `-` and `_` in the names).

`--loop DIR ...` instead runs `--steps` steps of the real training loop (`vla_train.train`:
batches drawn from those demo directories, `--layout-file` rendered layouts, the weight
average, the progress bar) with the stem of `--dilations`/`--coarse-dilations`, then as many
steps of that model on fixed random tensors, and prints `vla_train_loop_step_ms=`,
`vla_train_bench_step_ms=` and `vla_train_loop_overhead=<loop / bench>`: what the loop adds
to the model's own step. Demo loading is outside both.

`--stages` instead times the steps of two-stage training (`vlaconf-policy train
--keypoint-share`) against the end-to-end step of the same stem in the same run: stage one
(the keypoint path alone on the demo frames' and `--layouts` frames' key points), stage two
(the path frozen, so forward only, and no layouts) with 8 and with 16 px patches. Prints
`vla_train_step_ms_<variant>=<ms>` and `vla_train_stage_cost_<variant>=<it / end-to-end>`.

`--profile` instead runs `--steps` steps of the variant training would pick on this CPU
(`math`, bf16 only where native) under torch.profiler and prints where a step goes:
`vla_train_profile_step_ms=<ms>` and, per operator by self CPU time,
`vla_train_op_ms_<op>=<ms per step>` with its share of the step.
"""

from __future__ import annotations

import argparse
import statistics
import time
from dataclasses import replace
from pathlib import Path

import torch

from vlaconf.policies.vla_model import VLAConfig, VLAModel, key_point_loss
from vlaconf.policies.vla_train import attention_context, native_bf16


def batch(cfg: VLAConfig, b: int, layouts: int = 0) -> dict[str, torch.Tensor]:
    g = torch.Generator().manual_seed(0)
    extra = {"layout_image": torch.rand(layouts, 3, cfg.input_size, cfg.input_size, generator=g),
             "layout_env": torch.randn(layouts, 3 * cfg.aux_points, generator=g)} if layouts else {}
    return {**extra, "image": torch.rand(b, 3, cfg.input_size, cfg.input_size, generator=g),
            "words": torch.randint(0, cfg.vocab_size, (b, cfg.max_words), generator=g),
            "word_mask": torch.arange(cfg.max_words)[None].expand(b, -1) < 9,
            "state": torch.randn(b, cfg.state_dim, generator=g),
            "actions": torch.randn(b, cfg.chunk, cfg.action_dim, generator=g),
            "action_valid": torch.ones(b, cfg.chunk, dtype=torch.bool),
            "env": torch.randn(b, 3 * cfg.aux_points, generator=g)}


def step_ms(model: VLAModel, opt: torch.optim.Optimizer, data: dict[str, torch.Tensor],
            backend: str, bf16: bool, *, keypoints_only: bool = False) -> float:
    """One optimiser step [ms]: the flow loss (+ key points while the keypoint path trains,
    + layouts where `data` has them), or with `keypoints_only` the key-point loss alone
    (`TrainConfig.keypoint_share`'s stage one)."""
    t0 = time.perf_counter()
    with attention_context(backend), torch.autocast("cpu", dtype=torch.bfloat16, enabled=bf16):
        if keypoints_only:
            loss = key_point_loss(model.locate(data["image"]), data["env"])
        else:
            loss = model.loss(data["image"], data["words"], data["word_mask"], data["state"],
                              data["actions"], data["action_valid"], flow_samples=4,
                              env=None if model.keypoints_frozen() else data["env"])
        if "layout_image" in data and not model.keypoints_frozen():
            loss = loss + key_point_loss(model.locate(data["layout_image"]), data["layout_env"])
    opt.zero_grad(set_to_none=True)
    loss.backward()  # type: ignore[no-untyped-call]  # the forward's kernel picks its backward
    torch.nn.utils.clip_grad_norm_(model.parameters(), 1.0)
    opt.step()
    return (time.perf_counter() - t0) * 1e3


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--steps", type=int, default=15)
    p.add_argument("--rounds", type=int, default=3)
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--batch", type=int, default=64)
    p.add_argument("--dilations", type=int, nargs="+", default=None,
                   help="the keypoint stem's dilations (VLAConfig.keypoint_dilations)")
    p.add_argument("--coarse-dilations", type=int, nargs="+", default=None,
                   help="the keypoint stem's coarse branch (VLAConfig.keypoint_coarse_dilations)")
    p.add_argument("--stems", nargs="+", default=None,
                   help="compare keypoint stems: FINE[/COARSE] dilations, comma-separated")
    p.add_argument("--layouts", type=int, default=0,
                   help="layout frames per step through the keypoint path (training's --layouts: 32)")
    p.add_argument("--loop", type=Path, nargs="+", default=None,
                   help="demo directories: time the real training loop against the bench step")
    p.add_argument("--layout-file", type=Path, default=None,
                   help="with --loop: rendered layouts (vlaconf-policy layouts)")
    p.add_argument("--stages", action="store_true",
                   help="time two-stage training's steps against the end-to-end step")
    p.add_argument("--profile", action="store_true",
                   help="profile the variant training picks here instead of timing all three")
    a = p.parse_args()
    torch.set_num_threads(a.threads)
    torch.manual_seed(0)
    if a.stems:
        compare_stems(a.stems, a.batch, a.layouts, a.rounds, a.steps)
        return
    cfg = replace(VLAConfig(), **{k: tuple(v) for k, v in (("keypoint_dilations", a.dilations),
                                                          ("keypoint_coarse_dilations",
                                                           a.coarse_dilations)) if v})
    if a.stages:
        compare_stages(cfg, a.batch, a.layouts, a.rounds, a.steps)
        return
    if a.loop:
        compare_loop(cfg, a.loop, a.layout_file, a.batch, a.steps)
        return
    model = VLAModel(cfg).train()
    opt = torch.optim.AdamW(model.parameters(), lr=1e-4)
    data = batch(cfg, a.batch, a.layouts)
    if a.profile:
        profile(model, opt, data, a.steps)
        return
    variants = {("default", True): "default_bf16", ("math", True): "math_bf16",
                ("math", False): "math_fp32"}
    times: dict[str, list[float]] = {name: [] for name in variants.values()}
    for _ in range(a.rounds):
        for (backend, bf16), name in variants.items():
            step_ms(model, opt, data, backend, bf16)  # warm-up: first call per variant
            times[name] += [step_ms(model, opt, data, backend, bf16) for _ in range(a.steps)]
    med = {k: statistics.median(v) for k, v in times.items()}
    for k, v in med.items():
        print(f"vla_train_step_ms_{k}={v:.1f}")
    print(f"vla_train_math_speedup={med['default_bf16'] / med['math_bf16']:.3f}")
    print(f"vla_train_bf16_speedup={med['math_fp32'] / med['math_bf16']:.3f}")
    print(f"native_bf16={int(native_bf16())}")
    print(f"# {a.rounds} rounds x {a.steps} steps per variant, batch {a.batch}, "
          f"{a.threads} thread(s), keypoint dilations {cfg.keypoint_dilations}, coarse "
          f"{cfg.keypoint_coarse_dilations}, "
          f"{a.layouts} layout frames")


def stem_config(spec: str) -> VLAConfig:
    """`1,2,4,8` or `1/1,2,4` -> the default config with that keypoint stem."""
    fine, _, coarse = spec.partition("/")
    try:
        return replace(VLAConfig(),
                       keypoint_dilations=tuple(int(d) for d in fine.split(",")),
                       keypoint_coarse_dilations=tuple(int(d) for d in coarse.split(",") if d))
    except ValueError as exc:  # not integers, or dilations VLAConfig refuses
        raise SystemExit(f"--stems: {spec!r} is not FINE[/COARSE] comma-separated positive "
                         f"dilations ({exc})") from None


def compare_stems(specs: list[str], b: int, layouts: int, rounds: int, steps: int) -> None:
    """Time each stem's training step in alternating rounds; print medians and speedups."""
    bf16 = native_bf16()
    runs = []
    for spec in specs:
        torch.manual_seed(0)
        cfg = stem_config(spec)
        model = VLAModel(cfg).train()
        runs.append((spec, model, torch.optim.AdamW(model.parameters(), lr=1e-4),
                     batch(cfg, b, layouts)))
    times: dict[str, list[float]] = {spec: [] for spec in specs}
    for _ in range(rounds):
        for spec, model, opt, data in runs:
            step_ms(model, opt, data, "math", bf16)  # warm-up: oneDNN primitive caches
            times[spec] += [step_ms(model, opt, data, "math", bf16) for _ in range(steps)]
    med = {k: statistics.median(v) for k, v in times.items()}
    base = med[specs[0]]
    for spec, ms in med.items():
        name = spec.replace(",", "-").replace("/", "_")
        print(f"vla_train_step_ms_stem_{name}={ms:.1f}")
        print(f"vla_train_stem_speedup_{name}={base / ms:.3f}")
    print(f"# {rounds} rounds x {steps} steps per stem, batch {b}, {layouts} layout frames, "
          f"{'bf16' if bf16 else 'fp32'}, math attention, baseline {specs[0]}")


def compare_stages(cfg: VLAConfig, b: int, layouts: int, rounds: int, steps: int) -> None:
    """`TrainConfig.keypoint_share`'s steps against the end-to-end one, in alternating rounds:
    stage one (the keypoint path alone, demo frames and layouts), stage two (the path
    frozen, no layouts) with 8 px patches (64 visual tokens) and with 16 px (16)."""
    bf16 = native_bf16()
    p16 = replace(cfg, patch=16, stem_channels=(32, 64, 128))
    variants = {"end_to_end": (cfg, False, False), "keypoints_alone": (cfg, False, True),
                "frozen": (cfg, True, False), "frozen_patch16": (p16, True, False)}
    runs = []
    for name, (c, frozen, alone) in variants.items():
        torch.manual_seed(0)
        model = VLAModel(c).train()
        if frozen:
            model.freeze_keypoints()
        data = batch(c, b, 0 if frozen else layouts)
        runs.append((name, model, torch.optim.AdamW(model.parameters(), lr=1e-4), data, alone))
    times: dict[str, list[float]] = {name: [] for name in variants}
    for _ in range(rounds):
        for name, model, opt, data, alone in runs:
            step_ms(model, opt, data, "math", bf16, keypoints_only=alone)  # warm-up
            times[name] += [step_ms(model, opt, data, "math", bf16, keypoints_only=alone)
                            for _ in range(steps)]
    med = {k: statistics.median(v) for k, v in times.items()}
    for name, ms in med.items():
        print(f"vla_train_step_ms_{name}={ms:.1f}")
        print(f"vla_train_stage_cost_{name}={ms / med['end_to_end']:.3f}")
    print(f"# {rounds} rounds x {steps} steps each, batch {b}, {layouts} layout frames (not in "
          f"the frozen steps), {'bf16' if bf16 else 'fp32'}, keypoint dilations "
          f"{cfg.keypoint_dilations}, coarse {cfg.keypoint_coarse_dilations}; cost = step / "
          "end-to-end step")


def compare_loop(cfg: VLAConfig, demos: list[Path], layout_file: Path | None, b: int,
                 steps: int) -> None:
    """Steps of `train` on real demos against bench steps of the model it trained."""
    import tempfile

    from vlaconf.policies.vla_train import TrainConfig, train

    tcfg = TrainConfig(model=cfg, batch=b, minutes=None, max_steps=steps + 1,
                       layouts=(layout_file,) if layout_file else (), progress=True)
    with tempfile.TemporaryDirectory() as tmp:
        res = train(demos, Path(tmp) / "loop.safetensors", tcfg)
    # The first step (oneDNN's primitive caches) is in the rate: steps + 1 amortise it.
    loop_ms = b / res.samples_per_s * 1e3
    torch.manual_seed(0)
    model = VLAModel(cfg).train()
    opt = torch.optim.AdamW(model.parameters(), lr=1e-4)
    data = batch(cfg, b, tcfg.layout_batch if layout_file else 0)
    step_ms(model, opt, data, "math", native_bf16())
    bench_ms = statistics.median(step_ms(model, opt, data, "math", native_bf16())
                                 for _ in range(steps))
    print(f"vla_train_loop_step_ms={loop_ms:.1f}")
    print(f"vla_train_bench_step_ms={bench_ms:.1f}")
    print(f"vla_train_loop_overhead={loop_ms / bench_ms:.3f}")
    print(f"# {steps} steps each, batch {b}, demos {[str(d) for d in demos]}, layouts "
          f"{layout_file}, keypoint dilations {cfg.keypoint_dilations}, coarse "
          f"{cfg.keypoint_coarse_dilations}")


def profile(model: VLAModel, opt: torch.optim.Optimizer, data: dict[str, torch.Tensor],
            steps: int, top: int = 15) -> None:
    """Print the step time and the `top` operators by self CPU time, per step."""
    from torch.profiler import ProfilerActivity
    from torch.profiler import profile as torch_profile

    bf16 = native_bf16()
    for _ in range(2):
        step_ms(model, opt, data, "math", bf16)  # warm-up: oneDNN primitive caches
    with torch_profile(activities=[ProfilerActivity.CPU]) as prof:
        wall = [step_ms(model, opt, data, "math", bf16) for _ in range(steps)]
    step = statistics.median(wall)
    print(f"vla_train_profile_step_ms={step:.1f}")
    ops = sorted(prof.key_averages(), key=lambda e: -e.self_cpu_time_total)
    for e in ops[:top]:
        ms = e.self_cpu_time_total / 1e3 / steps
        name = e.key.removeprefix("aten::").replace(" ", "_").replace(":", "_")[:48]
        print(f"vla_train_op_ms_{name}={ms:.1f}  # {100 * ms / step:.1f} % of a step, "
              f"{e.count // steps} calls")
    print(f"# {steps} profiled steps, {'bf16' if bf16 else 'fp32'}, math attention; an operator's "
          "self time is its wall time on the calling thread, intra-op threads inside it; the "
          "profiler's own overhead is in the step time")


if __name__ == "__main__":
    main()
