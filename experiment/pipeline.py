"""The study's stages, each resumable from what the output directory already holds.

    out/config.json                    the ExperimentConfig (a resume must match it)
    out/<task>/demos/shards/*          successful expert demos with features
    out/<task>/<suite>/shards/*        passive policy rollouts, labelled, with features
    out/estimators/{vlaconf,nostep}.safetensors   CFN heads on every task's demos
    out/tables/<task>/<suite>/         calibration tables (confidence/report.py) per task, suite
    out/assist/runs.jsonl              every assisted and expert-only episode run
    out/assist/results.json            selective-assistance operating points
    out/results.md, out/*.png          the report (report.py)

A stage skips work whose output exists: rollouts go in fixed blocks of seeds, and a block
is done once its shard (passive) or its log lines (assisted) are on disk.
"""

from __future__ import annotations

import json
import shutil
from collections.abc import Sequence
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

from vlaconf.confidence import baselines, checkpoint, report
from vlaconf.confidence.config import HeadConfig, TrainConfig
from vlaconf.confidence.episodes import Episode, dims, step_samples
from vlaconf.confidence.train import train
from vlaconf.sim.tasks import STANDARD_SUITE

from .config import DEMO_SEED, ROLLOUT_SEED, SUITE_SEED, ExperimentConfig
from .rollouts import Block, Run, run_many, split_blocks
from .store import RunLog, read_shards, write_shard

BLOCK = 10  # seeds per block: the unit of resumption and of progress


def _bar(label: str, enabled: bool) -> Progress:
    return Progress(TextColumn(f"[bold]{label}"), BarColumn(), MofNCompleteColumn(),
                    TextColumn("{task.description}"), TimeElapsedColumn(), disable=not enabled)


@dataclass
class Study:
    cfg: ExperimentConfig
    out: Path
    workers: int = 1
    progress: bool = True

    @property
    def policy(self) -> dict[str, Any]:
        """The Block fields naming the run's policy."""
        return {"policy": self.cfg.policy, "checkpoint": self.cfg.checkpoint}

    # --- rollouts -----------------------------------------------------------------------
    def passive(self, label: str, blocks: Sequence[Block], where: Path) -> list[Episode]:
        """Run every block whose shard is missing; return all episodes under `where`."""
        def name(b: Block) -> str:
            return f"{b.seeds[0]:06d}_{len(b.seeds)}"

        todo = [b for b in blocks if not (where / "shards" / name(b)).exists()]
        with _bar(label, self.progress) as bar:
            job = bar.add_task("", total=sum(len(b.seeds) for b in blocks))
            bar.advance(job, sum(len(b.seeds) for b in blocks) - sum(len(b.seeds) for b in todo))

            def done(b: Block, runs: list[Run]) -> None:
                write_shard(where, name(b), [r.episode for r in runs if r.episode is not None])
                bar.advance(job, len(runs))

            run_many(todo, workers=self.workers, done=done)
        return read_shards(where)

    def demos(self, task: str) -> list[Episode]:
        seeds = tuple(range(DEMO_SEED, DEMO_SEED + self.cfg.demos))
        whole = Block(task=task, suite=STANDARD_SUITE, mode="demo", seeds=seeds, noise_rad=0.0,
                      **self.policy)
        eps = self.passive(f"demos {task}", split_blocks(whole, BLOCK), self.out / task / "demos")
        return [e for e in eps if e.success]

    def rollouts(self, task: str, suite: str) -> list[Episode]:
        n, base = ((self.cfg.rollouts, ROLLOUT_SEED) if suite == STANDARD_SUITE
                   else (self.cfg.suite_rollouts, SUITE_SEED))
        whole = Block(task=task, suite=suite, mode="passive", seeds=tuple(range(base, base + n)),
                      noise_rad=self.cfg.noise_rad[task], **self.policy)
        return self.passive(f"rollouts {task}/{suite}", split_blocks(whole, BLOCK),
                            self.out / task / suite)

    def assisted(self, label: str, wanted: Sequence[tuple[str, int, int | None]], mode: str,
                 log: RunLog) -> None:
        """Run each (task, seed, help step) not yet in `log` (mode 'assisted' or 'expert')."""
        todo = sorted({w for w in wanted if log.get(w[0], STANDARD_SUITE, mode, w[1], w[2]) is None},
                      key=lambda w: (w[0], w[1], -1 if w[2] is None else w[2]))
        blocks: list[Block] = []
        for task in sorted({w[0] for w in todo}):
            mine = [w for w in todo if w[0] == task]
            whole = Block(task=task, suite=STANDARD_SUITE, mode=mode,  # type: ignore[arg-type]
                          seeds=tuple(w[1] for w in mine), noise_rad=self.cfg.noise_rad[task],
                          help_steps=tuple(int(w[2]) for w in mine if w[2] is not None)
                          if mode == "assisted" else (), **self.policy)
            blocks += split_blocks(whole, BLOCK)
        with _bar(label, self.progress) as bar:
            job = bar.add_task("", total=len(todo))

            def done(b: Block, runs: list[Run]) -> None:
                log.add(mode, runs)
                bar.advance(job, len(runs))

            run_many(blocks, workers=self.workers, done=done)

    # --- estimators and tables -----------------------------------------------------------
    def estimators(self, demos: Sequence[Episode]) -> tuple[checkpoint.Checkpoint, checkpoint.Checkpoint]:
        """VLAConf and VLAConf-NoStep on the steps of every task's successful demos."""
        root = self.out / "estimators"
        root.mkdir(parents=True, exist_ok=True)
        dv, dl, dp = dims(demos)
        heads = {}
        for name, use_step in (("vlaconf", True), ("nostep", False)):
            path = root / f"{name}.safetensors"
            if not path.is_file():
                head = HeadConfig(visual_dim=dv, language_dim=dl, proprio_dim=dp, use_step=use_step)
                ck = train(step_samples(demos), head, TrainConfig(steps=self.cfg.estimator_steps),
                           progress=self.progress)
                checkpoint.save(ck, path)
            heads[name] = checkpoint.load(path)
        return heads["vlaconf"], heads["nostep"]

    def methods(self, est: checkpoint.Checkpoint, nostep: checkpoint.Checkpoint) -> list[Any]:
        return [baselines.CFNScore(est, "VLAConf"), baselines.CFNScore(nostep, "VLAConf-NoStep"),
                *baselines.make(list(self.cfg.baselines))]

    def table(self, task: str, suite: str, rollouts: Sequence[Episode], methods: list[Any],
              demos: Sequence[Episode]) -> dict[str, Any]:
        """Every method through every protocol on one task's rollouts of one suite."""
        where = self.out / "tables" / task / suite
        path = where / "results.json"
        if not path.is_file():
            res = report.run(rollouts, methods, demos=demos, seeds=self.cfg.split_seeds,
                             fraction=self.cfg.calib_fraction, progress=self.progress)
            tmp = where.with_name(f".{suite}.tmp")  # whole table or none: renamed when written
            if tmp.exists():
                shutil.rmtree(tmp)
            report.write(res, tmp, notes=[f"{task}, suite {suite}"])
            if where.exists():
                shutil.rmtree(where)
            tmp.rename(where)
        loaded: dict[str, Any] = json.loads(path.read_text())
        return loaded


def save_json(path: Path, obj: Any) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(".tmp")
    tmp.write_text(json.dumps(obj, indent=2, default=lambda o: asdict(o)))
    tmp.rename(path)
