"""Built-in VLA: inference latency of one chunk on one thread, and closed-loop success in sim.

    python bench/policy.py [--checkpoint CKPT] [--episodes 50] [--seed 0] [--tasks T ...]
                           [--flow-steps 10] [--iters 200] [--no-episodes] [--workers 1]
                           [--noise-scale 0] [--execute-steps 8] [--oracle-points]
                           [--points-only]

Prints `policy_infer_p50_ms=`, `policy_infer_p99_ms=` (one `infer` call: 1280x720 frame
resize, trunk once, `--flow-steps` Euler steps, de-normalisation; batch 1, one torch
thread) and, with a checkpoint, `policy_success_rate_<task>=<x>` over seeded lockstep
episodes of the standard suite through the real control loop (one line per task the
checkpoint was trained on, or `--tasks`). Without a checkpoint the latency is measured on
the default-size model with random weights (same cost) and no episodes are run.
The issue's target band is 50-90 % per task; a rate outside it is printed as measured.
`--workers N` runs the seeds in N processes (one sim and one torch thread each).
`--execute-steps N` overrides the loop's chunk rows executed per inference (default config 8).
Each failed seed is printed as a comment with the task's final judged state (`TaskStatus`:
e.g. the duck's lid angle and position, the towel's mirror and corner distances), so a
rate of 0 says which stage the policy did not reach.
`--oracle-points` is a diagnostic, never a result: the flow head's key-point context is the
simulator's truth instead of the VLA's estimate (`bench/vla_oracle.py`); so is
`--points-only`, which zeroes the head's learned context and leaves it the key points and
the raw proprio (what `--context-dropout` trains it on, on a share of samples).
"""

from __future__ import annotations

import argparse
import asyncio
import multiprocessing as mp
import sys
import time
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
from rich.progress import Progress

from vlaconf.policies.base import Observation, Policy
from vlaconf.policies.builtin_vla import BuiltinVLA
from vlaconf.policies.vla_checkpoint import VLACheckpoint, load
from vlaconf.policies.vla_model import VLAConfig, VLAModel
from vlaconf.policies.vla_targets import Normaliser
from vlaconf.policies.vla_vocab import Vocab


def random_checkpoint() -> VLACheckpoint:
    """The default-size model with random weights (the same cost as a trained one)."""
    cfg = VLAConfig()
    z8, o8 = np.zeros(8, np.float32), np.ones(8, np.float32)
    s, a = cfg.state_dim, cfg.action_dim
    norm = Normaliser(state_mean=np.zeros(s, np.float32), state_std=np.ones(s, np.float32),
                      action_mean=np.zeros((cfg.chunk, a), np.float32),
                      action_std=np.full((cfg.chunk, a), 0.01, np.float32),
                      action_low=z8 - 3, action_high=o8 + 2)
    torch.manual_seed(0)
    return VLACheckpoint(model=VLAModel(cfg).eval(), vocab=Vocab.from_tasks(), norm=norm,
                         camera="observation.images.scene", record_size=(320, 180),
                         control_hz=15.0)


def bench_infer(ckpt: VLACheckpoint, flow_steps: int, iters: int) -> tuple[float, float]:
    policy = BuiltinVLA(ckpt, flow_steps=flow_steps, threads=1)
    policy.reset(instruction="put the cup on the black area of the table", seed=0)
    rng = np.random.default_rng(0)
    obs = Observation(q=np.array([0, -0.785, 0, -2.356, 0, 1.571, 0.785]), dq=np.zeros(7),
                      gripper_width=0.08, gripper_command=0.0, instruction="", step=0,
                      timestamp=0.0,
                      images={"scene": rng.integers(0, 255, (720, 1280, 3), dtype=np.uint8)})
    times = []
    for i in range(iters + 10):
        t0 = time.perf_counter()
        policy.infer(obs)
        if i >= 10:
            times.append((time.perf_counter() - t0) * 1e3)
    return float(np.percentile(times, 50)), float(np.percentile(times, 99))


@dataclass(frozen=True, kw_only=True)
class RunOptions:
    """How the episodes run the policy (picklable: it travels to the worker processes)."""

    flow_steps: int = 10
    noise_scale: float = 0.0  # the flow's starting noise; 0 = from the origin, 1 = as trained
    execute_steps: int | None = None  # chunk rows per inference; None = the loop config's
    gripper_levels: tuple[float, ...] | None = None  # nearest closure sent; None = > 0.5
    oracle_points: bool = False  # the head's key-point context from the sim's truth (vla_oracle)
    points_only: bool = False  # the head's learned context zeroed (vla_oracle.PointsOnly)
    ensemble: float | None = None  # temporal ensembling's decay (vla_ensemble); None = off


def _oracle() -> Any:
    """bench/vla_oracle.py, imported only where `--oracle-points` or `--points-only` asks."""
    sys.path.insert(0, str(Path(__file__).resolve().parent))
    import vla_oracle

    return vla_oracle


def describe(status: object, reason: str) -> str:
    """One line of a failed episode's final `TaskStatus` (floats rounded, mm-scale kept)."""
    parts = [f"reason={reason}"]
    for key, value in asdict(status).items():  # type: ignore[call-overload]
        if key == "success":
            continue
        if isinstance(value, float):
            value = round(value, 3)
        elif isinstance(value, tuple):
            value = tuple(round(float(v), 3) for v in value)
        parts.append(f"{key}={value}")
    return " ".join(parts)


Failure = tuple[int, str]  # (seed, `describe` line)


def run_seeds(ckpt: VLACheckpoint | Path, task_name: str, seeds: list[int], opts: RunOptions,
              progress: bool = True) -> list[Failure]:
    """Run one lockstep episode per seed; returns the failed seeds with their final state."""
    from vlaconf.drivers.description import load_robot
    from vlaconf.runtime.config import LoopConfig
    from vlaconf.runtime.episode import EpisodeSpec
    from vlaconf.runtime.loop import ControlLoop
    from vlaconf.runtime.sim_stack import build_sim_stack
    from vlaconf.sim.task_config import load_task

    torch.set_num_threads(1)
    if isinstance(ckpt, Path):
        ckpt = load(ckpt)
    robot, task = load_robot("fr3"), load_task(task_name)
    cfg = LoopConfig()
    if opts.execute_steps is not None:
        cfg = cfg.model_copy(update={"execute_steps": opts.execute_steps})
    stack = build_sim_stack(robot, task, cfg, realtime=False)
    policy: Policy = BuiltinVLA(ckpt, flow_steps=opts.flow_steps, threads=1,
                                noise_scale=opts.noise_scale, gripper_levels=opts.gripper_levels)
    if opts.oracle_points:
        policy = _oracle().OraclePoints(policy)
    if opts.points_only:
        policy = _oracle().PointsOnly(policy)
    if opts.ensemble is not None:
        sys.path.insert(0, str(Path(__file__).resolve().parent))
        from vla_ensemble import Ensembled

        policy = Ensembled(policy, opts.ensemble)  # type: ignore[arg-type]
    loop = ControlLoop(arm=stack.arm, gripper=stack.gripper, cameras=stack.cameras,
                       policy=policy, clock=stack.clock, env=stack.env, config=cfg)
    failed: list[Failure] = []
    try:
        with Progress(transient=True, disable=not progress) as bar:
            job = bar.add_task(f"{task_name} builtin VLA", total=len(seeds))
            for i, seed in enumerate(seeds):
                spec = EpisodeSpec(index=i, seed=seed, task=task.name,
                                   instruction=task.instruction_for(seed),
                                   start_pose=robot.home, time_limit_s=task.time_limit_s)
                result = asyncio.run(loop.run_episode(spec))
                if not result.success:
                    failed.append((seed, describe(stack.world.status(), result.reason)))
                bar.advance(job)
    finally:
        loop.close()
        stack.close()
    return failed


def _run_part(args: tuple[Path, str, list[int], RunOptions]) -> list[Failure]:
    path, task, seeds, opts = args
    return run_seeds(path, task, seeds, opts, progress=False)


def run_task(ckpt: VLACheckpoint, path: Path, task_name: str, episodes: int, seed: int,
             opts: RunOptions, workers: int) -> tuple[float, list[Failure]]:
    seeds = list(range(seed, seed + episodes))
    if workers <= 1:
        failed = run_seeds(ckpt, task_name, seeds, opts)
    else:
        parts = [(path, task_name, seeds[i::workers], opts) for i in range(workers)]
        with mp.get_context("spawn").Pool(workers) as pool:
            failed = sorted(f for part in pool.map(_run_part, parts) for f in part)
    return 1.0 - len(failed) / episodes, failed


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    p.add_argument("--checkpoint", type=Path, default=None)
    p.add_argument("--episodes", type=int, default=50)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--tasks", nargs="*", default=None)
    p.add_argument("--flow-steps", type=int, default=10)
    p.add_argument("--iters", type=int, default=200)
    p.add_argument("--no-episodes", action="store_true")
    p.add_argument("--workers", type=int, default=1, help="processes for the episodes")
    p.add_argument("--noise-scale", type=float, default=0.0,
                   help="the flow's starting noise (default 0, from the origin; 1 = as trained)")
    p.add_argument("--execute-steps", type=int, default=None,
                   help="chunk rows executed per inference (default: the loop config's)")
    p.add_argument("--gripper-levels", type=float, nargs="+", default=None,
                   help="send the sampled closure as the nearest of these (e.g. 0 0.2 1: the "
                        "towel expert's approach); default: closed above 0.5, else open")
    p.add_argument("--oracle-points", action="store_true",
                   help="diagnostic: the head's key-point context is the simulator's truth "
                        "(bench/vla_oracle.py; needs an aux_in_context checkpoint)")
    p.add_argument("--points-only", action="store_true",
                   help="diagnostic: the head's learned context is zeroed, leaving its key "
                        "points and raw proprio (as --context-dropout trains it)")
    p.add_argument("--ensemble", type=float, default=None, metavar="DECAY",
                   help="diagnostic: temporal ensembling of the chunks' joint targets, weights "
                        "exp(-DECAY k), oldest k = 0 (bench/vla_ensemble.py); with a short "
                        "--execute-steps")
    args = p.parse_args()
    if args.ensemble is not None and args.ensemble < 0:
        p.error(f"--ensemble must be >= 0, got {args.ensemble}")
    opts = RunOptions(flow_steps=args.flow_steps, noise_scale=args.noise_scale,
                      execute_steps=args.execute_steps,
                      gripper_levels=None if args.gripper_levels is None
                      else tuple(args.gripper_levels), oracle_points=args.oracle_points,
                      points_only=args.points_only, ensemble=args.ensemble)
    if opts.gripper_levels is not None:  # the policy's own check, before any episode starts
        BuiltinVLA(random_checkpoint(), gripper_levels=opts.gripper_levels)
    torch.set_num_threads(1)
    ckpt = load(args.checkpoint) if args.checkpoint else random_checkpoint()
    if opts.oracle_points or opts.points_only:  # the refusal before any episode starts
        try:
            _oracle().check(ckpt, "--oracle-points" if opts.oracle_points else "--points-only")
        except ValueError as exc:
            p.error(str(exc))
    p50, p99 = bench_infer(ckpt, args.flow_steps, args.iters)
    print(f"policy_infer_p50_ms={p50:.2f}")
    print(f"policy_infer_p99_ms={p99:.2f}")
    print(f"# one chunk (16x8), {args.flow_steps} Euler steps, 1 thread, {args.iters} calls, "
          f"{'checkpoint ' + str(args.checkpoint) if args.checkpoint else 'random weights'}")
    if args.checkpoint is None or args.no_episodes:
        return
    tasks = args.tasks or list(ckpt.train.get("tasks", []))
    for name in tasks:
        t0 = time.perf_counter()
        rate, failed = run_task(ckpt, args.checkpoint, name, args.episodes, args.seed,
                                opts, args.workers)
        print(f"policy_success_rate_{name}={rate:.3f}")
        band = "inside" if 0.5 <= rate <= 0.9 else "OUTSIDE"
        print(f"# {name}: {args.episodes} episodes from seed {args.seed} in "
              f"{time.perf_counter() - t0:.1f} s, {band} the 50-90 % target band; "
              f"failed seeds: {[s for s, _ in failed] or 'none'}")
        for seed, line in failed:
            print(f"#   {name} seed {seed}: {line}")


if __name__ == "__main__":
    main()
