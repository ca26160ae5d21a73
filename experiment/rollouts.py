"""Simulated rollouts for the study: passive (labelled, with features), assisted, expert-only.

Every episode is a lockstep episode of the real control loop (`runtime/loop.py`) on the
MuJoCo stack, with the safety filter last, as `vlaconf-deploy` runs it:

- `passive`: the policy alone; each step keeps the proprio (`Observation.state`) and the
  pooled features of the newest installed chunk (`LatestTap`), exactly what
  `EstimatorConfidence` scores online, so an offline replay of the estimator on the
  recorded `Episode` gives the online p_t.
- `assisted`: the same seed with help requested at a given control step: the supervisor
  (`AssistHook`) alerts there, the simulated teleoperator (the scripted expert on a leader
  arm) claims after its 0.5 s reaction time, drives for at most K = 4 chunks of 8 steps
  and hands back; one handoff per episode (the paper's setting), no session budget.
- `expert`: the scripted expert alone (the Expert-only reference).
- `demo`: the scripted expert acting, with the policy's features of the same observations
  (the estimator's demos): the noisy expert at zero noise, or for the built-in VLA its
  trunk run beside the expert (`FeatureShadow`).

Why a help *step* and not a live trigger: lockstep episodes are deterministic (same seed,
same commands, same physics), so until its first alert an assisted episode is its passive
one. Any causal trigger therefore fires at the first step its passive risk crosses the
threshold, and the assisted outcome depends on (seed, help step) only. The pipeline computes
each method's help step from its passive scores and runs each distinct (seed, step) once
(`test_rollouts.py` checks a live VLAConf trigger against its replayed help step).
"""

from __future__ import annotations

import asyncio
import logging
import os
from collections.abc import Callable, Sequence
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import dataclass, field, replace
from typing import Any, Literal, cast

import numpy as np

from vlaconf.confidence.episodes import Episode

Mode = Literal["demo", "passive", "assisted", "expert"]
NEVER = 10**9  # a help step past any episode: the assisted run is the passive one


@dataclass(frozen=True, kw_only=True)
class Block:
    """One worker's job: `seeds` of one task and suite in one mode (`help_steps` per seed,
    0-based control steps, for `assisted`), with `policy` ('noisy' at `noise_rad`, or
    'builtin' from `checkpoint`)."""

    task: str
    suite: str
    mode: Mode
    seeds: tuple[int, ...]
    noise_rad: float
    help_steps: tuple[int, ...] = ()
    policy: Literal["noisy", "builtin"] = "noisy"
    checkpoint: str | None = None


@dataclass
class Run:
    """One episode's outcome; `episode` (features) for passive runs only."""

    task: str
    suite: str
    seed: int
    success: bool
    steps: int
    help_step: int | None = None
    alert_step: int | None = None
    handoffs: int = 0
    teleop_steps: int = 0
    episode: Episode | None = field(default=None, repr=False)


class StepTrace:
    """Step sink: each step's proprio and pooled features, as the online estimator sees them."""

    def __init__(self, taps: Any) -> None:
        self.taps = taps
        self.rows: list[tuple[np.ndarray, np.ndarray, np.ndarray]] = []

    def start_episode(self, spec: Any) -> None:
        self.rows = []

    def step(self, record: Any) -> None:
        r = self.taps.row()
        self.rows.append((record.obs.state, r["features.visual"], r["features.language"]))

    def end_episode(self, result: Any) -> None:
        return None

    def close(self) -> None:
        return None

    def episode(self, uid: str, task: str, success: bool) -> Episode | None:
        if not self.rows:
            return None
        p, v, la = (np.stack(x).astype(np.float32) for x in zip(*self.rows, strict=True))
        return Episode(uid=uid, task=task, success=success,
                       first_success_step=len(p) if success else None, visual=v, language=la,
                       proprio=p)


def uid(task: str, suite: str, seed: int) -> str:
    """The episode id: stable across runs (it seeds the CFN codes and the Random trigger)."""
    return f"{task}/{suite}/{seed}"


def block_policy(block: Block, stack: Any, robot: Any) -> Any:
    """The policy a block runs: see the module docstring for each mode."""
    from pathlib import Path

    from vlaconf.policies.builtin_vla import BuiltinVLA
    from vlaconf.policies.noisy_expert import ExpertNoise
    from vlaconf.policies.shadow import FeatureShadow
    from vlaconf.runtime.sim_stack import build_policy

    if block.mode == "expert":
        return build_policy("scripted", stack, robot)
    if block.policy == "noisy":
        std = 0.0 if block.mode == "demo" else block.noise_rad
        return build_policy("noisy", stack, robot, expert_noise=ExpertNoise(std_rad=std))
    if block.checkpoint is None:
        raise ValueError(f"block of {block.task}: policy {block.policy!r} needs a checkpoint")
    vla = cast(BuiltinVLA, build_policy("builtin", stack, robot, checkpoint=Path(block.checkpoint)))
    if block.mode == "demo":
        return FeatureShadow(build_policy("scripted", stack, robot), vla)
    return vla


def _supervisor() -> Any:
    from vlaconf.supervisor.config import load_supervisor_config

    cfg = load_supervisor_config()
    # One handoff per episode and no session cap: the study sets who is helped, not a budget.
    trig = cfg.trigger.model_copy(update={"max_handoffs_per_episode": 1,
                                          "session_help_budget": 1.0, "min_step": 1})
    return cfg.model_copy(update={"trigger": trig})


def run_block(block: Block, *, source: Any = None, tau: float = 0.5) -> list[Run]:
    """Run one block in this process (one torch thread); outcomes in seed order.

    `source` (assisted mode, in-process only): a live `ConfidenceSource` with threshold
    `tau` instead of the help-step schedule, to check the two agree."""
    import torch

    from vlaconf.drivers.description import load_robot
    from vlaconf.runtime.assist import AssistHook
    from vlaconf.runtime.config import load_loop_config
    from vlaconf.runtime.episode import EpisodeSpec
    from vlaconf.runtime.features import LatestTap, tap_dims
    from vlaconf.runtime.loop import ControlLoop
    from vlaconf.runtime.sim_stack import build_sim_stack, sim_leader
    from vlaconf.runtime.sources import ScheduledConfidence
    from vlaconf.sim.task_config import load_task
    from vlaconf.supervisor.safety import SafetyFilter, SafetyFilterHook

    torch.set_num_threads(1)
    logging.getLogger("vlaconf").setLevel(logging.ERROR)  # clamps are counted in the notes
    robot, loop_cfg = load_robot("fr3"), load_loop_config("default")
    task = load_task(block.task, block.suite)
    stack = build_sim_stack(robot, task, loop_cfg, realtime=False)
    policy = block_policy(block, stack, robot)
    dims = tap_dims(policy)
    taps = LatestTap(dims) if dims is not None else None
    cfg = _supervisor()
    safety = SafetyFilter(robot, cfg.safety, period_s=loop_cfg.period)
    schedule = ScheduledConfidence([(NEVER, NEVER)])
    hooks: list[Any] = [] if taps is None else [taps]
    assist = None
    if block.mode == "assisted":
        assist = AssistHook(cfg, robot.limits, sim_leader(stack, robot),
                            schedule if source is None else source, period_s=loop_cfg.period,
                            tau=tau, safety=safety)  # the schedule reads 0 < tau from its step
        hooks.append(assist)
    hooks.append(SafetyFilterHook(safety))
    trace = StepTrace(taps) if taps is not None and block.mode in ("passive", "demo") else None
    loop = ControlLoop(arm=stack.arm, gripper=stack.gripper, cameras=stack.cameras, policy=policy,
                       clock=stack.clock, env=stack.env, config=loop_cfg, hooks=hooks,
                       sinks=[] if trace is None else [trace], record_images=False)
    steps = block.help_steps or (None,) * len(block.seeds)
    out = []
    try:
        for i, (seed, at) in enumerate(zip(block.seeds, steps, strict=True)):
            schedule.windows = [(NEVER, NEVER)] if at is None else [(int(at), NEVER)]
            spec = EpisodeSpec(index=i, seed=seed, task=task.name,
                               instruction=task.instruction_for(seed), start_pose=robot.home,
                               time_limit_s=task.time_limit_s)
            r = asyncio.run(loop.run_episode(spec))
            run = Run(task=block.task, suite=block.suite, seed=seed, success=bool(r.success),
                      steps=r.steps, help_step=at)
            notes = r.notes.get("assist")
            if isinstance(notes, dict):
                alerts = [e[0] for e in notes["events"] if e[3] == "alert"]
                run.alert_step = alerts[0] if alerts else None
                run.handoffs, run.teleop_steps = int(notes["handoffs"]), int(notes["teleop_steps"])
            if trace is not None:
                run.episode = trace.episode(uid(block.task, block.suite, seed), block.task,
                                            run.success)
            out.append(run)
    finally:
        loop.close()
        stack.close()
    return out


def split_blocks(block: Block, size: int) -> list[Block]:
    """`block` cut into blocks of at most `size` seeds (the unit of work and of progress)."""
    out = []
    for lo in range(0, len(block.seeds), size):
        hs = block.help_steps[lo:lo + size] if block.help_steps else ()
        out.append(replace(block, seeds=block.seeds[lo:lo + size], help_steps=hs))
    return out


def run_many(blocks: Sequence[Block], *, workers: int,
             done: Callable[[Block, list[Run]], None]) -> None:
    """Run blocks on `workers` processes (1: in this process); `done` gets each block's runs
    as it finishes, so a caller can store them before the next one (resumable)."""
    if workers <= 1:
        for b in blocks:
            done(b, run_block(b))
        return
    # Fresh interpreters: MuJoCo/EGL and torch state must not be forked from this process.
    import multiprocessing as mp

    os.environ.setdefault("MUJOCO_GL", "egl")
    with ProcessPoolExecutor(max_workers=workers, mp_context=mp.get_context("spawn")) as pool:
        futures = {pool.submit(run_block, b): b for b in blocks}
        for f in as_completed(futures):
            done(futures[f], f.result())
