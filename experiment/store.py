"""Where the study keeps what it has run, so an interrupted run resumes where it stopped.

- `RunLog`: one JSON line per finished episode (task, suite, seed, mode, help step, outcome),
  appended and flushed as each block finishes; a torn last line (killed mid-write) is
  dropped on read and that episode simply runs again.
- Passive episodes with features go to the estimator's dataset format
  (`confidence/dataset.py`), one dataset per finished block under `<stage>/shards/`,
  written to a temporary name and renamed, so a shard on disk is always complete.
"""

from __future__ import annotations

import json
import os
from collections.abc import Iterable
from dataclasses import asdict
from pathlib import Path

from vlaconf.confidence import dataset
from vlaconf.confidence.episodes import Episode

from .rollouts import Run


def run_key(task: str, suite: str, mode: str, seed: int, help_step: int | None) -> str:
    return f"{task}|{suite}|{mode}|{seed}|{'' if help_step is None else help_step}"


class RunLog:
    def __init__(self, path: Path):
        self.path = path
        self.runs: dict[str, Run] = {}
        if path.is_file():
            for line in path.read_text().splitlines():
                try:
                    row = json.loads(line)
                except json.JSONDecodeError:
                    continue  # the torn last line of a killed run
                mode = row.pop("mode")
                run = Run(**row)
                self.runs[run_key(run.task, run.suite, mode, run.seed, run.help_step)] = run

    def get(self, task: str, suite: str, mode: str, seed: int, help_step: int | None) -> Run | None:
        return self.runs.get(run_key(task, suite, mode, seed, help_step))

    def add(self, mode: str, runs: Iterable[Run]) -> None:
        self.path.parent.mkdir(parents=True, exist_ok=True)
        with self.path.open("a") as f:
            for r in runs:
                row = {k: v for k, v in asdict(r).items() if k != "episode"}
                f.write(json.dumps({**row, "mode": mode}) + "\n")
                self.runs[run_key(r.task, r.suite, mode, r.seed, r.help_step)] = r
            f.flush()
            os.fsync(f.fileno())


def write_shard(root: Path, name: str, episodes: list[Episode]) -> None:
    """One complete dataset at root/shards/name (atomic rename)."""
    final = root / "shards" / name
    tmp = root / "shards" / f".{name}.tmp"
    if tmp.exists():
        import shutil

        shutil.rmtree(tmp)
    dataset.write(tmp, episodes)
    tmp.rename(final)


def read_shards(root: Path) -> list[Episode]:
    """Every episode of every complete shard under root/shards, by (task, suite, seed)."""
    shards = sorted(p for p in (root / "shards").glob("*") if not p.name.startswith("."))
    eps = [e for s in shards for e in dataset.read(s)]

    def key(e: Episode) -> tuple[str, str, int]:
        task, suite, seed = e.uid.rsplit("/", 2)
        return task, suite, int(seed)

    return sorted(eps, key=key)
