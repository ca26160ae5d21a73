"""The on-disk state of a recording and the finalising of episodes (normal or recovered).

An episode in progress lives in ``.inflight/episode-NNNNNN/``: ``episode.json``
(start metadata, written atomically before the first step), ``steps.arrows`` (an
Arrow IPC stream, one record batch per step, written unbuffered) and one fragmented
MP4 per camera. Finalising writes the data parquet and the mp4 files (each via a
temporary file and a rename), then the episodes parquet (the commit point), then
the derived ``info.json`` and ``stats.json``, and finally removes the in-flight
directory. Any crash leaves either the in-flight directory or a committed episode;
:func:`recover_inflight` turns the former into an episode marked ``interrupted``.
"""

from __future__ import annotations

import fcntl
import json
import os
import shutil
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import av
import pyarrow as pa

from .dataset_episodes import EpisodeInfo, episodes_table, read_episodes
from .dataset_meta import (
    EPISODES_PATH,
    INFLIGHT_DIR,
    INFO_PATH,
    STATS_PATH,
    TASKS_PATH,
    VLACONF_PATH,
    DatasetFormatError,
    Layout,
    atomic_write,
    build_info,
    build_vlaconf,
    read_json,
    read_layout,
    read_tasks,
    tasks_table,
    write_json,
    write_parquet,
)
from .dataset_schema import VideoKey, table_columns
from .dataset_stats import Stats, aggregate, episode_stats, stats_json
from .dataset_video import rebuild, remux

START_FILE = "episode.json"
LOG_FILE = "steps.arrows"


def inflight_dir(root: Path, index: int) -> Path:
    """The in-flight directory of episode ``index``."""
    return Path(root, INFLIGHT_DIR, f"episode-{index:06d}")


def read_log(path: Path, layout: Layout) -> Any:
    """Every complete step batch of an Arrow IPC step log, stopping at a cut-off tail."""
    batches: list[Any] = []
    try:
        with pa.OSFile(str(path)) as source:
            reader = pa.ipc.open_stream(source)
            if not reader.schema.equals(layout.schema.arrow_schema()):
                raise DatasetFormatError(path, "<schema>", "step log schema differs from info.json")
            batches.extend(reader)
    except (pa.ArrowInvalid, OSError):
        pass  # a missing, empty or cut log keeps the batches read so far
    return pa.Table.from_batches(batches, schema=layout.schema.arrow_schema())


class DirectoryLock:
    """An exclusive ``flock`` on ``.inflight/lock`` so only one writer owns a dataset."""

    def __init__(self, root: Path) -> None:
        directory = root / INFLIGHT_DIR
        directory.mkdir(parents=True, exist_ok=True)
        self._fd = os.open(directory / "lock", os.O_RDWR | os.O_CREAT, 0o644)
        try:
            fcntl.flock(self._fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            os.close(self._fd)
            raise RuntimeError(f"{root}: another DatasetWriter is recording here") from None

    def release(self) -> None:
        """Drop the lock (idempotent)."""
        if self._fd >= 0:
            os.close(self._fd)
            self._fd = -1


class Store:
    """Committed episodes and tasks of one dataset, and how to add to them."""

    def __init__(self, root: Path, layout: Layout, video_options: Mapping[str, str]) -> None:
        self.root = root
        self.layout = layout
        self.video_options = dict(video_options)
        self.episodes: list[EpisodeInfo] = read_episodes(root, layout)
        self.tasks: list[str] = read_tasks(root)
        if (root / STATS_PATH).exists():
            read_json(root / STATS_PATH)  # validated: a corrupt stats.json is reported, not lost

    @classmethod
    def create(cls, root: Path, layout: Layout, video_options: Mapping[str, str]) -> Store:
        """Initialise an empty dataset at ``root``."""
        write_json(root / VLACONF_PATH, build_vlaconf(layout))
        write_parquet(root / TASKS_PATH, tasks_table(()))
        write_json(root / INFO_PATH, build_info(layout, total_episodes=0, total_frames=0,
                                                total_tasks=0))
        return cls(root, read_layout(root), video_options)

    @property
    def total_frames(self) -> int:
        """Steps in all committed episodes."""
        return sum(e.length for e in self.episodes)

    def task_index(self, instruction: str) -> int:
        """The task_index of ``instruction``, adding it to ``meta/tasks.parquet`` if new."""
        if instruction not in self.tasks:
            self.tasks.append(instruction)
            write_parquet(self.root / TASKS_PATH, tasks_table(self.tasks))
        return self.tasks.index(instruction)

    def commit(self, directory: Path, start: Mapping[str, Any], steps: Any, *, clean: bool,
               image_stats: Stats, success: bool | None,
               first_success_step: int | None, extra: Mapping[str, Any]) -> EpisodeInfo:
        """Finalise the in-flight ``directory`` holding ``steps`` into a committed episode.

        ``clean`` says the episode ended normally (its videos are remuxed); otherwise the
        videos are rebuilt from what survived and the episode is marked interrupted.
        """
        index, length = int(start["episode_index"]), steps.num_rows
        video_stats, lost = self._finish_videos(directory, index, length, clean, image_stats)
        write_parquet(self.root / self.layout.data_path(index), steps)
        stats = episode_stats(table_columns(steps, self.layout.schema), self.layout.schema)
        episode = EpisodeInfo(
            index=index, task=start["task"], instruction=start["instruction"],
            seed=start["seed"], success=success, first_success_step=first_success_step,
            length=length, interrupted=not clean, lost_video_frames=lost,
            dataset_from_index=self.total_frames, extra={**start["extra"], **extra},
            stats=stats | video_stats)
        write_parquet(self.root / EPISODES_PATH,
                      episodes_table([*self.episodes, episode], self.layout))
        self.episodes.append(episode)
        self.write_derived()
        return episode

    def _finish_videos(self, directory: Path, index: int, length: int, clean: bool,
                       image_stats: Stats) -> tuple[Stats, int]:
        stats: Stats = {}
        lost = 0
        for video in self.layout.videos:
            src = directory / f"{video.name}.mp4"
            dst = self.root / self.layout.video_path(video.name, index)
            if clean and _remux_into(src, dst) == length:
                stats[video.name] = image_stats[video.name]
                continue
            filled, rebuilt_stats = _rebuild_into(src, dst, video, self.layout.fps, length,
                                                  self.video_options)
            stats[video.name] = rebuilt_stats
            lost = max(lost, filled)
        return stats, lost

    def write_derived(self) -> None:
        """Rewrite ``info.json`` and ``stats.json`` from the committed episodes."""
        info = build_info(self.layout, total_episodes=len(self.episodes),
                          total_frames=self.total_frames, total_tasks=len(self.tasks))
        write_json(self.root / INFO_PATH, info)
        stats = aggregate([e.stats for e in self.episodes])
        write_json(self.root / STATS_PATH, stats_json(stats, self.layout.videos))


def _remux_into(src: Path, dst: Path) -> int:
    """Remux ``src`` into ``dst`` atomically; the frame count, or -1 when it fails."""
    counts: list[int] = []
    try:
        atomic_write(dst, lambda path: counts.append(remux(src, path)))
    except av.FFmpegError:
        return -1
    return counts[0]


def _rebuild_into(src: Path, dst: Path, video: VideoKey, fps: int, length: int,
                  options: Mapping[str, str]) -> tuple[int, dict[str, list[float]]]:
    """Rebuild ``src`` into ``dst`` atomically (see :func:`rebuild`)."""
    out: list[tuple[int, dict[str, list[float]]]] = []
    atomic_write(dst, lambda path: out.append(rebuild(src, path, video, fps=fps, length=length,
                                                      options=options)))
    return out[0]


def recover_inflight(store: Store) -> list[int]:
    """Commit every interrupted in-flight episode of ``store`` (caller holds the lock).

    An episode whose start file is missing or unreadable, or that has no complete
    step, is discarded; one that was already committed only has its leftovers removed.
    Returns the indices of the recovered episodes.
    """
    recovered: list[int] = []
    for stale in store.root.rglob(".*.tmp"):
        stale.unlink()
    for directory in sorted((store.root / INFLIGHT_DIR).glob("episode-*")):
        start = _read_start(directory)
        if start is not None and int(start["episode_index"]) >= len(store.episodes):
            if int(start["episode_index"]) != len(store.episodes):
                raise DatasetFormatError(directory / START_FILE, "episode_index",
                                         f"is {start['episode_index']}, next episode is "
                                         f"{len(store.episodes)}")
            steps = read_log(directory / LOG_FILE, store.layout)
            if steps.num_rows:
                store.commit(directory, start, steps, clean=False, image_stats={},
                             success=None, first_success_step=None, extra={})
                recovered.append(int(start["episode_index"]))
        shutil.rmtree(directory)
    store.write_derived()
    return recovered


def _read_start(directory: Path) -> dict[str, Any] | None:
    try:
        start = json.loads((directory / START_FILE).read_text())
    except (OSError, json.JSONDecodeError):
        return None
    return start if isinstance(start, dict) else None
