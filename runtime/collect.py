"""Demo collection: scripted-expert episodes in lockstep, recorded in the project's dataset format.

Workers (separate processes, one sim each) run seeded episodes through the real
control loop and hand each finished episode to the parent, which alone writes the
dataset (the writer holds an exclusive lock). Successful episodes are kept as
demos; with `keep_all` every episode is kept with its label.

Resumable: seeds already in the dataset are skipped, so an interrupted collection
keeps its finished episodes (the writer is crash-safe) and continues where it
stopped. Failed seeds are not recorded without `keep_all`, so a resumed run tries
them again (lockstep is deterministic: they fail again, at the cost of the time).
"""

from __future__ import annotations

import asyncio
import json
import multiprocessing as mp
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import cv2
import numpy as np
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeRemainingColumn

from vlaconf.runtime.dataset_reader import DatasetReader
from vlaconf.runtime.dataset_schema import ACTION_EXPERT, ENVIRONMENT_STATE, base_schema
from vlaconf.runtime.episode import EpisodeResult, EpisodeSpec, StepRecord
from vlaconf.runtime.recorder import EpisodeRecorder
from vlaconf.sim.key_points import environment_state


@dataclass(frozen=True, kw_only=True)
class CollectJob:
    """noise_rad > 0: noise-injected demos (DART). The expert's rows plus a seeded OU joint
    offset (`NoisyExpert`, this std [rad]) are sent, so the arm visits states off the
    expert's path; the expert replans from the target in force and its own rows, recorded
    as `action.expert`, are the corrections the VLA trains on.

    miss_share > 0: missed-grasp demos. Each of the task's grasps is missed on purpose with
    this probability (`MissedGraspExpert`): the rows of an expert aiming beside the target
    are sent, the real expert's rows for the same steps are recorded as `action.expert`, so
    the demos hold the retry after a grasp closed on air."""

    task: str
    suite: str | None
    robot: str
    loop_config: str
    noise_rad: float = 0.0
    miss_share: float = 0.0

    def __post_init__(self) -> None:
        if self.noise_rad > 0 and self.miss_share > 0:
            raise ValueError("CollectJob: --noise and --miss each record their own "
                             "action.expert; collect them into separate directories")

    @property
    def labelled(self) -> bool:
        """Whether the sent rows differ from the expert's, so `action.expert` is recorded."""
        return self.noise_rad > 0 or self.miss_share > 0


@dataclass
class _Buffer:
    """Holds one episode's rows and frames (at record size) until it is judged."""

    sizes: dict[str, tuple[int, int]]
    # (step, the row that was due) -> the expert's own row for that step, the label
    label: Callable[[int, np.ndarray], np.ndarray] | None = None
    steps: list[tuple[dict[str, Any], dict[str, np.ndarray]]] = field(default_factory=list)

    def start_episode(self, spec: EpisodeSpec) -> None:
        self.steps.clear()

    def step(self, record: StepRecord) -> None:
        row = EpisodeRecorder.row(record)
        row[ENVIRONMENT_STATE.name] = environment_state(record.obs.sim_state)
        if self.label is not None:  # a hold's NaN row stays NaN
            due = np.array(record.action, np.float64)
            row[ACTION_EXPERT.name] = self.label(record.step, due).astype(np.float32)
        frames = {c: cv2.resize(record.obs.images[c], (w, h), interpolation=cv2.INTER_AREA)
                  if record.obs.images[c].shape[:2] != (h, w) else record.obs.images[c]
                  for c, (h, w) in self.sizes.items() if c in record.obs.images}
        self.steps.append((row, frames))

    def end_episode(self, result: EpisodeResult) -> None:
        """The worker sends the buffered steps with the loop's result; nothing to do here."""


@dataclass(frozen=True)
class Finished:
    seed: int
    instruction: str
    success: bool | None
    first_success_step: int | None
    reason: str
    steps: list[tuple[dict[str, Any], dict[str, np.ndarray]]]


def record_sizes(task: Any) -> dict[str, tuple[int, int]]:
    """Recorded video size per enabled camera: its render size (the stream upscale adds nothing)."""
    sizes = {}
    for name in ("scene", "wrist"):
        cam = getattr(task.cameras, name)
        if cam.enabled:
            sizes[name] = (cam.render_height, cam.render_width)
    return sizes


def _episodes(job: CollectJob, seeds: list[int]) -> Iterator[Finished]:
    """Run `seeds` in one sim, yielding each episode as it finishes (nothing is held back)."""
    from vlaconf.drivers.description import load_robot
    from vlaconf.policies.noisy_expert import ExpertNoise
    from vlaconf.runtime.config import load_loop_config
    from vlaconf.runtime.loop import ControlLoop
    from vlaconf.runtime.sim_stack import build_policy, build_sim_stack
    from vlaconf.sim.task_config import load_task

    robot, task = load_robot(job.robot), load_task(job.task, job.suite)
    cfg = load_loop_config(job.loop_config)
    stack = build_sim_stack(robot, task, cfg, realtime=False)
    noisy = job.noise_rad > 0
    policy = build_policy("noisy" if noisy else "scripted", stack, robot,
                          expert_noise=ExpertNoise(std_rad=job.noise_rad) if noisy else None)
    if job.miss_share > 0:
        policy = _missing(policy, stack, robot, job.miss_share)
    buffer = _Buffer(record_sizes(task), label=_labeller(policy))
    loop = ControlLoop(arm=stack.arm, gripper=stack.gripper, cameras=stack.cameras,
                       policy=policy, clock=stack.clock,
                       env=stack.env, config=cfg, sinks=[buffer], record_images=True)
    try:
        for seed in seeds:
            spec = EpisodeSpec(index=seed, seed=seed, task=task.name,
                               instruction=task.instruction_for(seed), start_pose=robot.home,
                               time_limit_s=task.time_limit_s)
            r = asyncio.run(loop.run_episode(spec))
            yield Finished(seed, spec.instruction, r.success, r.first_success_step, r.reason,
                           list(buffer.steps))
    finally:
        loop.close()
        stack.close()


def _labeller(policy: Any) -> Callable[[int, np.ndarray], np.ndarray] | None:
    """The label of a row that was due: the row less the injected joint offset (DART), the
    true expert's row (missed grasps), or None for the plain expert (no label column)."""
    from vlaconf.policies.missed_grasp import MissedGraspExpert
    from vlaconf.policies.noisy_expert import NoisyExpert

    if isinstance(policy, MissedGraspExpert):
        return policy.label_for
    if isinstance(policy, NoisyExpert):
        def dart(step: int, due: np.ndarray) -> np.ndarray:
            out = due.copy()
            out[:7] -= policy.offset_at(step)
            return out
        return dart
    return None


def _missing(expert: Any, stack: Any, robot: Any, share: float) -> Any:
    """`expert` labelling the rows of a second instance that misses (`MissedGraspExpert`)."""
    from vlaconf.policies.experts import build_expert
    from vlaconf.policies.missed_grasp import MissedGraspExpert, miss_targets

    aimed = build_expert(stack.world, robot.build_pinocchio(), robot.tcp_frame)
    return MissedGraspExpert(expert, aimed, targets=miss_targets(stack.world.task_config.name),
                             share=share)


def _worker(job: CollectJob, seeds: list[int], out: Any) -> None:
    try:
        for fin in _episodes(job, seeds):
            out.put(fin)
    finally:
        out.put(None)


def _results(job: CollectJob, seeds: list[int], workers: int) -> Iterator[Finished]:
    if workers <= 1:
        # In this process, one episode at a time: each is written before the next runs, so
        # memory stays at one episode's frames and an interruption keeps what finished.
        yield from _episodes(job, seeds)
        return
    ctx = mp.get_context("spawn")  # fresh interpreters: no inherited GL or thread state
    q = ctx.Queue(maxsize=4)
    procs = [ctx.Process(target=_worker, args=(job, seeds[i::workers], q), daemon=True)
             for i in range(workers)]
    for p in procs:
        p.start()
    running = workers
    try:
        while running:
            item = q.get()
            if item is None:
                running -= 1
            else:
                yield item
    finally:
        for p in procs:
            p.join(timeout=5)
            if p.is_alive():
                p.terminate()


def _check_columns(out: Path, extra: tuple[Any, ...]) -> None:
    """Refuse to append to a dataset recorded with or without an action.expert (--noise,
    --miss) the other way."""
    info = out / "meta" / "info.json"
    if not info.is_file():
        return
    have = ACTION_EXPERT.name in json.loads(info.read_text()).get("features", {})
    if have != (ACTION_EXPERT in extra):
        made = "with" if have else "without"
        raise ValueError(f"{out}: recorded {made} --noise/--miss (column {ACTION_EXPERT.name!r}); "
                         "collect the other kind into another directory")


def done_seeds(out: Path) -> set[int]:
    if not (out / "meta" / "info.json").exists():
        return set()
    return {int(e.seed) for e in DatasetReader(out).episodes if e.seed is not None}


def collect(job: CollectJob, *, out: Path, episodes: int, seed: int, workers: int,
            keep_all: bool) -> dict[str, int]:
    """Run `episodes` seeds from `seed`; returns counts: run, kept, skipped (already there)."""
    from vlaconf.runtime.config import load_loop_config
    from vlaconf.sim.task_config import load_task

    task = load_task(job.task, job.suite)
    have = done_seeds(out)
    todo = [s for s in range(seed, seed + episodes) if s not in have]
    counts = {"run": 0, "kept": 0, "succeeded": 0, "skipped": episodes - len(todo)}
    if not todo:
        return counts
    extra_columns = (ENVIRONMENT_STATE, *((ACTION_EXPERT,) if job.labelled else ()))
    _check_columns(out, extra_columns)
    recorder = EpisodeRecorder.open(out, cameras=record_sizes(task),
                                    loop=load_loop_config(job.loop_config), robot=job.robot,
                                    schema=base_schema().with_columns(*extra_columns))
    columns = [TextColumn("{task.description}"), BarColumn(), MofNCompleteColumn(),
               TextColumn("kept {task.fields[kept]}"), TimeRemainingColumn()]
    try:
        with Progress(*columns) as bar:
            tid = bar.add_task(f"collect {job.task}", total=len(todo), kept=0)
            for fin in _results(job, todo, min(workers, len(todo))):
                counts["run"] += 1
                counts["succeeded"] += bool(fin.success)
                if fin.success or keep_all:
                    recorder.write_episode(task=job.task, instruction=fin.instruction,
                                           seed=fin.seed, steps=fin.steps, success=fin.success,
                                           first_success_step=fin.first_success_step,
                                           extra={"reason": fin.reason,
                                                  "suite": job.suite or "standard",
                                                  "expert_noise_rad": job.noise_rad,
                                                  "expert_miss_share": job.miss_share})
                    counts["kept"] += 1
                bar.update(tid, advance=1, kept=counts["kept"])
    finally:
        recorder.close()
    return counts
