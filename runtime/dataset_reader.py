"""Reads a VLAConf recording: episode list, per-step columns and video frames.

Every file is validated against ``meta/info.json`` and ``meta/vlaconf.json``;
anything bad or foreign raises :class:`DatasetFormatError`, whose message names the
file and the field (``path: field 'name': problem``).
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import av
import numpy as np
from numpy.typing import NDArray

from .dataset_episodes import EpisodeInfo, read_episodes
from .dataset_meta import (
    INFLIGHT_DIR,
    INFO_PATH,
    DatasetFormatError,
    Layout,
    read_json,
    read_layout,
    read_parquet,
    read_tasks,
)
from .dataset_schema import StepSchema, VideoKey, table_columns
from .dataset_video import decode

__all__ = ["DatasetFormatError", "DatasetReader", "EpisodeInfo"]


class DatasetReader:
    """Read-only view of the recording at ``root``.

    Only committed episodes are listed; an episode a crashed writer left behind
    appears in :meth:`pending` until :func:`vlaconf.runtime.dataset_writer.recover`
    (or the next writer) commits it.
    """

    def __init__(self, root: str | Path) -> None:
        self.root = Path(root)
        if not self.root.is_dir():
            raise DatasetFormatError(self.root, "<directory>", "does not exist")
        self.layout: Layout = read_layout(self.root)
        self.tasks: tuple[str, ...] = tuple(read_tasks(self.root))
        self.episodes: tuple[EpisodeInfo, ...] = tuple(read_episodes(self.root, self.layout))
        self._check_totals()

    @property
    def schema(self) -> StepSchema:
        """The per-step columns."""
        return self.layout.schema

    @property
    def fps(self) -> int:
        """Control and video rate [Hz]."""
        return self.layout.fps

    @property
    def video_keys(self) -> tuple[VideoKey, ...]:
        """The camera streams."""
        return self.layout.videos

    def __len__(self) -> int:
        return len(self.episodes)

    def episode(self, index: int) -> EpisodeInfo:
        """Metadata of episode ``index``."""
        if not 0 <= index < len(self.episodes):
            raise IndexError(f"episode {index} not in 0..{len(self.episodes) - 1}")
        return self.episodes[index]

    def pending(self) -> list[Path]:
        """In-flight directories of episodes not committed yet (a crash or a live writer)."""
        return sorted((self.root / INFLIGHT_DIR).glob("episode-*"))

    def read_steps(self, index: int) -> dict[str, NDArray[Any]]:
        """Every column of episode ``index``: (T, n) for vectors, (T,) for scalars and strings."""
        episode = self.episode(index)
        path = self.root / self.layout.data_path(index)
        table = read_parquet(path)
        for column in self.schema.columns:
            if column.name not in table.column_names:
                raise DatasetFormatError(path, column.name, "column missing")
            actual = table.schema.field(column.name).type
            if actual != column.arrow_type():
                raise DatasetFormatError(path, column.name,
                                         f"type {actual}, expected {column.arrow_type()}")
        if table.num_rows != episode.length:
            raise DatasetFormatError(path, "<rows>", f"{table.num_rows} rows, episode metadata "
                                     f"says length {episode.length}")
        columns = table_columns(table, self.schema)
        expected = {"episode_index": np.full(episode.length, index),
                    "frame_index": np.arange(episode.length),
                    "index": episode.dataset_from_index + np.arange(episode.length)}
        for name, values in expected.items():
            if not np.array_equal(columns[name], values):
                raise DatasetFormatError(path, name, f"does not match episode {index}")
        return columns

    def read_frames(self, index: int, key: str) -> NDArray[np.uint8]:
        """All frames of camera ``key`` in episode ``index``: (T, H, W, 3) uint8 RGB."""
        episode = self.episode(index)
        videos = {v.name: v for v in self.video_keys}
        if key not in videos:
            raise KeyError(f"no video key {key!r}; keys are {sorted(videos)}")
        path = self.root / self.layout.video_path(key, index)
        if not path.is_file():
            raise DatasetFormatError(path, "<file>", "missing")
        try:
            frames = decode(path)
        except av.FFmpegError as exc:
            raise DatasetFormatError(path, "<file>", f"not a decodable video ({exc})") from exc
        if len(frames) != episode.length or frames.shape[1:] != videos[key].shape:
            raise DatasetFormatError(path, "frames", f"{frames.shape}, expected "
                                     f"({episode.length}, *{videos[key].shape})")
        return frames

    def _check_totals(self) -> None:
        path = self.root / INFO_PATH
        info = read_json(path)
        wanted = {"total_episodes": len(self.episodes),
                  "total_frames": sum(e.length for e in self.episodes),
                  "total_tasks": len(self.tasks)}
        for name, value in wanted.items():
            if info.get(name) != value:
                raise DatasetFormatError(path, name, f"is {info.get(name)!r}, the episodes say "
                                         f"{value} (interrupted write? run recover())")
