"""Episode metadata: ``meta/episodes/chunk-000/file-000.parquet``, one row per episode.

The LeRobot v3 columns (``episode_index``, ``tasks``, ``length``, data and video
file indices, ``dataset_from_index``/``dataset_to_index``, ``videos/<key>/from_timestamp``
and ``to_timestamp``, ``stats/<feature>/<stat>``) are followed by the project columns
``task_name``, ``instruction``, ``seed``, ``success``, ``first_success_step``,
``interrupted``, ``lost_video_frames`` and ``extra`` (JSON).
"""

from __future__ import annotations

import json
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import pyarrow as pa

from .dataset_meta import EPISODES_PATH, DatasetFormatError, Layout, read_parquet
from .dataset_stats import STAT_KEYS, Stats


@dataclass(frozen=True, kw_only=True)
class EpisodeInfo:
    """One finished (or recovered) episode.

    ``length`` is in steps, ``first_success_step`` a ``frame_index`` (None when the
    task never succeeded or is unknown), ``success`` None when unknown (interrupted).
    ``lost_video_frames`` counts frames per camera that a crash lost and that were
    filled by repeating the last decodable frame.
    """

    index: int
    task: str
    instruction: str
    seed: int | None
    success: bool | None
    first_success_step: int | None
    length: int
    interrupted: bool = False
    lost_video_frames: int = 0
    dataset_from_index: int = 0
    extra: Mapping[str, Any] = field(default_factory=dict)
    stats: Stats = field(default_factory=dict)


def stats_keys(layout: Layout) -> list[str]:
    """Features with statistics: numeric columns and video keys."""
    numeric = [c.name for c in layout.schema.columns if c.dtype != "string"]
    return numeric + [v.name for v in layout.videos]


def episodes_schema(layout: Layout) -> Any:
    """The pyarrow schema of the episodes parquet for ``layout``."""
    i64, f64 = pa.int64(), pa.float64()
    fields = [("episode_index", i64), ("tasks", pa.list_(pa.string())), ("length", i64),
              ("data/chunk_index", i64), ("data/file_index", i64),
              ("dataset_from_index", i64), ("dataset_to_index", i64)]
    for video in layout.videos:
        prefix = f"videos/{video.name}/"
        fields += [(prefix + "chunk_index", i64), (prefix + "file_index", i64),
                   (prefix + "from_timestamp", f64), (prefix + "to_timestamp", f64)]
    fields += [("meta/episodes/chunk_index", i64), ("meta/episodes/file_index", i64),
               ("task_name", pa.string()), ("instruction", pa.string()), ("seed", i64),
               ("success", pa.bool_()), ("first_success_step", i64), ("interrupted", pa.bool_()),
               ("lost_video_frames", i64), ("extra", pa.string())]
    for key in stats_keys(layout):
        fields += [(f"stats/{key}/{s}", pa.list_(i64 if s == "count" else f64)) for s in STAT_KEYS]
    return pa.schema(fields)


def episode_row(episode: EpisodeInfo, layout: Layout) -> dict[str, Any]:
    """The parquet row of ``episode``; video files span the whole episode from t = 0 s."""
    chunk, file = layout.chunk_file(episode.index)
    row: dict[str, Any] = {
        "episode_index": episode.index, "tasks": [episode.instruction], "length": episode.length,
        "data/chunk_index": chunk, "data/file_index": file,
        "dataset_from_index": episode.dataset_from_index,
        "dataset_to_index": episode.dataset_from_index + episode.length,
        "meta/episodes/chunk_index": 0, "meta/episodes/file_index": 0,
        "task_name": episode.task, "instruction": episode.instruction, "seed": episode.seed,
        "success": episode.success, "first_success_step": episode.first_success_step,
        "interrupted": episode.interrupted, "lost_video_frames": episode.lost_video_frames,
        "extra": json.dumps(dict(episode.extra), sort_keys=True),
    }
    for video in layout.videos:
        prefix = f"videos/{video.name}/"
        row |= {prefix + "chunk_index": chunk, prefix + "file_index": file,
                prefix + "from_timestamp": 0.0,
                prefix + "to_timestamp": episode.length / layout.fps}
    for key in stats_keys(layout):
        entry = episode.stats.get(key)
        for s in STAT_KEYS:
            value = None if entry is None else entry[s]
            row[f"stats/{key}/{s}"] = [int(v) for v in value] if s == "count" and value else value
    return row


def episodes_table(episodes: Sequence[EpisodeInfo], layout: Layout) -> Any:
    """The whole episodes parquet table."""
    rows = [episode_row(e, layout) for e in episodes]
    return pa.Table.from_pylist(rows, schema=episodes_schema(layout))


def read_episodes(root: Path, layout: Layout) -> list[EpisodeInfo]:
    """Parse and validate the episodes parquet of ``root``."""
    path = root / EPISODES_PATH
    if not path.exists():
        return []
    table = read_parquet(path)
    expected = episodes_schema(layout)
    for item in expected:
        if item.name not in table.column_names:
            raise DatasetFormatError(path, item.name, "column missing")
        actual = table.schema.field(item.name).type
        if actual != item.type:
            raise DatasetFormatError(path, item.name, f"type {actual}, expected {item.type}")
    episodes: list[EpisodeInfo] = []
    for position, row in enumerate(table.select(expected.names).to_pylist()):
        start = episodes[-1].dataset_from_index + episodes[-1].length if episodes else 0
        episodes.append(_episode(row, position, start, layout, path))
    return episodes


def _episode(row: Mapping[str, Any], position: int, start: int, layout: Layout,
             path: Path) -> EpisodeInfo:
    where = f"[row {position}]"
    checks = {"episode_index": position, "dataset_from_index": start,
              "dataset_to_index": start + (row["length"] or 0)}
    for name, wanted in checks.items():
        if row[name] != wanted:
            raise DatasetFormatError(path, f"{name}{where}", f"is {row[name]}, expected {wanted}")
    if row["tasks"] != [row["instruction"]]:
        raise DatasetFormatError(path, f"tasks{where}", "must be [instruction]")
    try:
        extra = json.loads(row["extra"] or "{}")
    except json.JSONDecodeError as exc:
        raise DatasetFormatError(path, f"extra{where}", f"not JSON ({exc})") from exc
    stats: Stats = {}
    for key in stats_keys(layout):
        if row[f"stats/{key}/count"] is not None:
            stats[key] = {s: [float(v) for v in row[f"stats/{key}/{s}"]] for s in STAT_KEYS}
    return EpisodeInfo(
        index=position, task=row["task_name"] or "", instruction=row["instruction"] or "",
        seed=row["seed"], success=row["success"], first_success_step=row["first_success_step"],
        length=row["length"], interrupted=bool(row["interrupted"]),
        lost_video_frames=row["lost_video_frames"] or 0, dataset_from_index=start,
        extra=extra, stats=stats)
