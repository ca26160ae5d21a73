"""Episode recorder: writes a LeRobotDataset v3 compatible recording, crash-safely.

Usage from the control loop::

    with DatasetWriter(root, schema=base_schema(), fps=15, robot_type="fr3",
                       video_keys=(VideoKey(name="observation.images.scene",
                                            height=480, width=640),)) as writer:
        writer.start_episode(task="cup_on_table", instruction="put the cup ...", seed=3)
        for each step:
            writer.add_step(row, frames={"observation.images.scene": rgb})
        writer.end_episode(success=True, first_success_step=212)

``add_step`` appends one Arrow record batch to the episode's step log with a single
unbuffered write, so a step is on disk (in the OS page cache, safe against SIGKILL)
when the call returns; video frames are handed to a background encoder thread.
See ``docs/dataset.md`` for the layout and the crash-safety guarantees.
"""

from __future__ import annotations

import json
import numbers
import shutil
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from types import TracebackType
from typing import Any

import numpy as np
import pyarrow as pa
from numpy.typing import NDArray

from .dataset_episodes import EpisodeInfo
from .dataset_meta import (
    INFLIGHT_DIR,
    INFO_PATH,
    Layout,
    check_same_layout,
    read_layout,
    write_json,
)
from .dataset_schema import BOOKKEEPING, Column, StepSchema, VideoKey
from .dataset_store import (
    LOG_FILE,
    START_FILE,
    DirectoryLock,
    Store,
    inflight_dir,
    read_log,
    recover_inflight,
)
from .dataset_video import DEFAULT_OPTIONS, VideoEncoder

_NUMPY = {"float32": np.float32, "int64": np.int64, "bool": np.bool_}


@dataclass
class _Episode:
    """The episode being recorded."""

    index: int
    task_index: int
    start: dict[str, Any]
    directory: Path
    sink: Any
    log: Any
    encoder: VideoEncoder | None
    steps: int = 0


def _scalar(column: Column, value: Any) -> Any:
    """Check one scalar value against its column; returns the value to store."""
    if column.dtype == "string":
        ok = isinstance(value, str) and (column.choices is None or value in column.choices)
    elif column.dtype == "bool":
        ok = isinstance(value, bool | np.bool_)
    elif column.dtype == "int64":
        ok = isinstance(value, int | np.integer) and not isinstance(value, bool | np.bool_)
    else:
        ok = isinstance(value, numbers.Real) and not isinstance(value, bool | np.bool_)
    if not ok:
        allowed = f" in {column.choices}" if column.choices else ""
        raise ValueError(f"column {column.name!r}: expected {column.dtype}{allowed}, got {value!r}")
    return value


def _vector(column: Column, value: Any) -> NDArray[Any]:
    """Check one vector value; returns it as a flat numpy array of the column dtype."""
    array: NDArray[Any] = np.asarray(value, dtype=_NUMPY[column.dtype])
    if array.shape != column.shape:
        raise ValueError(f"column {column.name!r}: expected shape {column.shape}, "
                         f"got {array.shape}")
    return array


class DatasetWriter:
    """Records episodes into ``root``; an existing dataset there is appended to.

    Opening an existing dataset requires the same schema, fps, robot_type and video
    keys (else :class:`DatasetFormatError` naming the field), takes an exclusive lock
    and first recovers any episode a crashed writer left (see :attr:`recovered`).
    """

    def __init__(self, root: str | Path, *, schema: StepSchema, fps: int, robot_type: str,
                 video_keys: Sequence[VideoKey] = (),
                 video_options: Mapping[str, str] | None = None) -> None:
        if not isinstance(fps, int) or fps <= 0:
            raise ValueError(f"fps must be a positive int [Hz], got {fps!r}")
        self.root = Path(root)
        wanted = Layout(schema=schema, fps=fps, robot_type=robot_type, videos=tuple(video_keys))
        _check_target(self.root)
        self._lock = DirectoryLock(self.root)
        try:
            options = {**DEFAULT_OPTIONS, **(video_options or {})}
            self._store = _open_store(self.root, wanted, options)
            self.recovered: tuple[int, ...] = tuple(recover_inflight(self._store))
        except BaseException:
            self._lock.release()
            raise
        self._schema = schema
        self._arrow_schema = schema.arrow_schema()
        self._columns = schema.recorded
        self._keys = frozenset(c.name for c in self._columns)
        self._videos = {v.name: v for v in video_keys}
        self._episode: _Episode | None = None
        self._closed = False

    @property
    def episodes(self) -> tuple[EpisodeInfo, ...]:
        """Every committed episode, oldest first."""
        return tuple(self._store.episodes)

    def start_episode(self, *, task: str, instruction: str, seed: int | None,
                      extra: Mapping[str, Any] | None = None) -> int:
        """Begin an episode; returns its ``episode_index``.

        ``task`` is the task name (e.g. ``cup_on_table``), ``instruction`` the language
        instruction stored as the LeRobot task, ``extra`` JSON-serialisable metadata.
        """
        if self._closed or self._episode is not None:
            raise RuntimeError("start_episode: writer closed or an episode is already open")
        if not instruction or not isinstance(task, str):
            raise ValueError("start_episode: task must be a str and instruction non-empty")
        index = len(self._store.episodes)
        start = {"episode_index": index, "task": task, "instruction": instruction,
                 "seed": seed, "extra": dict(extra or {}),
                 "dataset_from_index": self._store.total_frames}
        json.dumps(start)  # raises TypeError on non-JSON extra before anything is written
        directory = inflight_dir(self.root, index)
        if directory.exists():
            shutil.rmtree(directory)
        directory.mkdir(parents=True)
        task_index = self._store.task_index(instruction)
        write_json(directory / START_FILE, start)
        sink = pa.OSFile(str(directory / LOG_FILE), "wb")
        encoder = None
        if self._videos:
            encoder = VideoEncoder(directory, tuple(self._videos.values()),
                                   fps=self._store.layout.fps, options=self._store.video_options)
        self._episode = _Episode(index=index, task_index=task_index, start=start,
                                 directory=directory, sink=sink,
                                 log=pa.ipc.new_stream(sink, self._arrow_schema), encoder=encoder)
        return index

    def add_step(self, row: Mapping[str, Any],
                 frames: Mapping[str, NDArray[np.uint8]] | None = None) -> None:
        """Record one step: ``row`` holds every non-bookkeeping column, ``frames`` one
        (H, W, 3) uint8 RGB image per video key. Raises ``ValueError`` naming the bad
        column or key; nothing is written for a rejected step."""
        episode = self._require_episode("add_step")
        if row.keys() != self._keys:
            self._reject_keys(row)
        values: dict[str, list[Any]] = {
            c.name: [_vector(c, row[c.name]) if c.is_vector else _scalar(c, row[c.name])]
            for c in self._columns}
        self._check_frames(frames)
        n = episode.steps
        values |= {"timestamp": [n / self._store.layout.fps], "frame_index": [n],
                   "episode_index": [episode.index],
                   "index": [episode.start["dataset_from_index"] + n],
                   "task_index": [episode.task_index]}
        episode.log.write_batch(pa.RecordBatch.from_pydict(values, schema=self._arrow_schema))
        episode.steps += 1
        if episode.encoder is not None and frames is not None:
            episode.encoder.submit(frames)

    def end_episode(self, *, success: bool | None, first_success_step: int | None,
                    extra: Mapping[str, Any] | None = None) -> EpisodeInfo:
        """Finalise the open episode into the dataset and return its metadata.

        ``success`` None means unknown; ``first_success_step`` is the ``frame_index``
        where the task first succeeded (None if never). Blocks until its videos are
        encoded. An episode without steps is discarded and ``ValueError`` raised.
        """
        episode = self._require_episode("end_episode")
        if success is not None and not isinstance(success, bool):
            raise ValueError(f"end_episode: success must be bool or None, got {success!r}")
        if first_success_step is not None and not 0 <= first_success_step < episode.steps:
            raise ValueError(f"end_episode: first_success_step {first_success_step} outside "
                             f"0..{episode.steps - 1}")
        json.dumps(dict(extra or {}))
        info = self._finish(success, first_success_step, dict(extra or {}), clean=True)
        if info is None:
            raise ValueError("end_episode: the episode has no steps and was discarded")
        return info

    def close(self) -> None:
        """Finish an open episode as interrupted (success unknown) and release the dataset."""
        if self._closed:
            return
        try:
            if self._episode is not None:
                self._finish(None, None, {}, clean=False)
        finally:
            self._closed = True
            self._lock.release()

    def __enter__(self) -> DatasetWriter:
        return self

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None,
                 tb: TracebackType | None) -> None:
        self.close()

    def _finish(self, success: bool | None, first_success_step: int | None,
                extra: dict[str, Any], *, clean: bool) -> EpisodeInfo | None:
        """Commit the open episode; None when it had no step (it is discarded)."""
        episode = self._require_episode("end_episode")
        self._episode = None
        episode.log.close()
        episode.sink.close()
        if episode.encoder is not None:
            try:
                episode.encoder.close()
            except RuntimeError:
                clean = False  # keep the steps; videos are rebuilt from what decodes
        steps = read_log(episode.directory / LOG_FILE, self._store.layout)
        if steps.num_rows == 0:
            shutil.rmtree(episode.directory)
            return None
        stats = episode.encoder.stats if episode.encoder is not None else {}
        info = self._store.commit(episode.directory, episode.start, steps, clean=clean,
                                  image_stats=stats, success=success,
                                  first_success_step=first_success_step, extra=extra)
        shutil.rmtree(episode.directory)
        return info

    def _require_episode(self, caller: str) -> _Episode:
        if self._episode is None:
            raise RuntimeError(f"{caller}: no episode is open (call start_episode first)")
        return self._episode

    def _reject_keys(self, row: Mapping[str, Any]) -> None:
        keys = set(row.keys())
        reserved = sorted(keys & set(BOOKKEEPING))
        if reserved:
            raise ValueError(f"add_step: columns {reserved} are filled by the writer")
        missing, unknown = sorted(self._keys - keys), sorted(keys - self._keys)
        raise ValueError(f"add_step: missing columns {missing}, unknown columns {unknown}")

    def _check_frames(self, frames: Mapping[str, NDArray[np.uint8]] | None) -> None:
        given = set(frames or {})
        if given != self._videos.keys():
            raise ValueError(f"add_step: frames for {sorted(given)}, "
                             f"expected one per video key {sorted(self._videos)}")
        for key, frame in (frames or {}).items():
            shape = self._videos[key].shape
            if not isinstance(frame, np.ndarray) or frame.dtype != np.uint8 or frame.shape != shape:
                got = getattr(frame, "shape", None), getattr(frame, "dtype", type(frame))
                raise ValueError(f"add_step: frame {key!r} must be uint8 {shape}, got {got}")


def _check_target(root: Path) -> None:
    """Refuse a directory that holds something other than a recording."""
    if root.exists() and not (root / INFO_PATH).exists():
        foreign = sorted(p.name for p in root.iterdir() if p.name != INFLIGHT_DIR)
        if foreign:
            raise FileExistsError(f"{root}: not a recording (no {INFO_PATH}) and not empty: "
                                  f"{foreign}")


def _open_store(root: Path, wanted: Layout, options: Mapping[str, str]) -> Store:
    if (root / INFO_PATH).exists():
        existing = read_layout(root)
        check_same_layout(root / INFO_PATH, existing, wanted)
        return Store(root, existing, options)
    return Store.create(root, wanted, options)


def recover(root: str | Path) -> tuple[int, ...]:
    """Turn episodes a crashed writer left in ``root`` into episodes marked interrupted.

    Takes the dataset lock (fails while a writer is recording); returns the recovered
    episode indices. Opening a :class:`DatasetWriter` does the same.
    """
    path = Path(root)
    layout = read_layout(path)
    lock = DirectoryLock(path)
    try:
        return tuple(recover_inflight(Store(path, layout, DEFAULT_OPTIONS)))
    finally:
        lock.release()
