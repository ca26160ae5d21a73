"""Layout, ``meta/`` files and validation of a VLAConf recording (LeRobotDataset v3).

Everything that names a path or a metadata field lives here, so the writer and the
reader agree on one layout. Bad or foreign input raises :class:`DatasetFormatError`
naming the file and the field.
"""

from __future__ import annotations

import json
import os
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import pyarrow as pa
import pyarrow.parquet as pq

from .dataset_schema import DTYPES, Column, StepSchema, VideoKey

CODEBASE_VERSION = "v3.0"
FORMAT_NAME = "vlaconf-recording"
FORMAT_VERSION = 1
CHUNKS_SIZE = 1000  # files per chunk directory, as in LeRobot
VIDEO_CODEC = "h264"

INFO_PATH = "meta/info.json"
STATS_PATH = "meta/stats.json"
TASKS_PATH = "meta/tasks.parquet"
VLACONF_PATH = "meta/vlaconf.json"
EPISODES_PATH = "meta/episodes/chunk-000/file-000.parquet"
DATA_PATH = "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
VIDEO_PATH = "videos/{video_key}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4"
INFLIGHT_DIR = ".inflight"


class DatasetFormatError(ValueError):
    """A dataset file is missing, foreign or malformed; names the file and the field."""

    def __init__(self, path: str | Path, field: str, problem: str) -> None:
        self.path = str(path)
        self.field = field
        super().__init__(f"{self.path}: field '{field}': {problem}")


@dataclass(frozen=True, kw_only=True)
class Layout:
    """What ``meta/info.json`` and ``meta/vlaconf.json`` fix for a whole dataset."""

    schema: StepSchema
    fps: int
    robot_type: str
    videos: tuple[VideoKey, ...]

    def chunk_file(self, episode_index: int) -> tuple[int, int]:
        """(chunk_index, file_index) of an episode: one data and one video file per episode."""
        return divmod(episode_index, CHUNKS_SIZE)

    def data_path(self, episode_index: int) -> str:
        """Relative path of the episode's data parquet."""
        chunk, file = self.chunk_file(episode_index)
        return DATA_PATH.format(chunk_index=chunk, file_index=file)

    def video_path(self, key: str, episode_index: int) -> str:
        """Relative path of the episode's mp4 for camera ``key``."""
        chunk, file = self.chunk_file(episode_index)
        return VIDEO_PATH.format(video_key=key, chunk_index=chunk, file_index=file)


# --------------------------------------------------------------------------- atomic files


def atomic_write(path: Path, write: Callable[[Path], object]) -> None:
    """Write ``path`` via a temporary sibling, fsync it and rename it into place."""
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.tmp")
    write(tmp)
    fd = os.open(tmp, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)
    os.replace(tmp, path)


def write_json(path: Path, data: Mapping[str, Any]) -> None:
    """Atomically write ``data`` as indented JSON."""
    text = json.dumps(data, indent=2) + "\n"
    atomic_write(path, lambda p: p.write_text(text))


def write_parquet(path: Path, table: Any) -> None:
    """Atomically write a pyarrow table as parquet."""
    atomic_write(path, lambda p: pq.write_table(table, p))


def read_json(path: Path) -> dict[str, Any]:
    """Read a JSON object, raising :class:`DatasetFormatError` when absent or malformed."""
    if not path.is_file():
        raise DatasetFormatError(path, "<file>", "missing; not a VLAConf recording")
    try:
        data = json.loads(path.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise DatasetFormatError(path, "<file>", f"not valid JSON ({exc})") from exc
    if not isinstance(data, dict):
        raise DatasetFormatError(path, "<root>", f"expected an object, got {type(data).__name__}")
    return data


def read_parquet(path: Path) -> Any:
    """Read a parquet table, raising :class:`DatasetFormatError` when absent or unreadable."""
    if not path.is_file():
        raise DatasetFormatError(path, "<file>", "missing")
    try:
        return pq.read_table(path)
    except (pa.ArrowException, OSError) as exc:
        raise DatasetFormatError(path, "<file>", f"not a readable parquet file ({exc})") from exc


def field_of(data: Mapping[str, Any], key: str, kind: type | tuple[type, ...],
             path: Path, prefix: str = "") -> Any:
    """``data[key]`` checked against ``kind``; errors name ``prefix + key``."""
    name = prefix + key
    if key not in data:
        raise DatasetFormatError(path, name, "missing")
    value = data[key]
    if isinstance(value, bool) and bool not in (kind if isinstance(kind, tuple) else (kind,)):
        raise DatasetFormatError(path, name, f"expected {kind}, got bool")
    if not isinstance(value, kind):
        raise DatasetFormatError(path, name, f"expected {kind}, got {type(value).__name__}")
    return value


# --------------------------------------------------------------------------- info.json


def build_info(layout: Layout, *, total_episodes: int, total_frames: int,
               total_tasks: int) -> dict[str, Any]:
    """The LeRobot v3 ``meta/info.json`` object."""
    features: dict[str, Any] = {c.name: c.feature() for c in layout.schema.columns}
    for video in layout.videos:
        features[video.name] = {
            "dtype": "video", "shape": list(video.shape), "names": ["height", "width", "channels"],
            "info": {"video.height": video.height, "video.width": video.width,
                     "video.codec": VIDEO_CODEC, "video.pix_fmt": "yuv420p",
                     "video.is_depth_map": False, "video.fps": layout.fps,
                     "video.channels": 3, "has_audio": False},
        }
    return {
        "codebase_version": CODEBASE_VERSION, "robot_type": layout.robot_type,
        "total_episodes": total_episodes, "total_frames": total_frames,
        "total_tasks": total_tasks, "chunks_size": CHUNKS_SIZE,
        "data_files_size_in_mb": 100, "video_files_size_in_mb": 500, "fps": layout.fps,
        "splits": {"train": f"0:{total_episodes}"}, "data_path": DATA_PATH,
        "video_path": VIDEO_PATH if layout.videos else None, "features": features,
    }


def build_vlaconf(layout: Layout) -> dict[str, Any]:
    """The project-side ``meta/vlaconf.json``: format tag, column units and meanings."""
    return {"format": FORMAT_NAME, "format_version": FORMAT_VERSION,
            "columns": {c.name: c.doc() for c in layout.schema.columns}}


def read_layout(root: Path) -> Layout:
    """Parse and validate ``meta/info.json`` and ``meta/vlaconf.json`` of ``root``."""
    info_path, doc_path = root / INFO_PATH, root / VLACONF_PATH
    info = read_json(info_path)
    version = field_of(info, "codebase_version", str, info_path)
    if version != CODEBASE_VERSION:
        raise DatasetFormatError(info_path, "codebase_version",
                                 f"is {version!r}, expected {CODEBASE_VERSION!r}")
    fps = field_of(info, "fps", int, info_path)
    if fps <= 0:
        raise DatasetFormatError(info_path, "fps", f"must be positive, got {fps}")
    for key, template in (("data_path", DATA_PATH), ("chunks_size", CHUNKS_SIZE)):
        if info.get(key) != template:
            raise DatasetFormatError(info_path, key, f"is {info.get(key)!r}, expected {template!r}")
    robot_type = field_of(info, "robot_type", str, info_path)
    features = field_of(info, "features", dict, info_path)
    docs = _read_docs(doc_path)
    columns: list[Column] = []
    videos: list[VideoKey] = []
    for name, feature in features.items():
        if not isinstance(feature, dict):
            raise DatasetFormatError(info_path, f"features.{name}", "expected an object")
        if feature.get("dtype") == "video":
            videos.append(_video_key(name, feature, info_path))
        else:
            columns.append(_column(name, feature, docs, info_path, doc_path))
    if videos and info.get("video_path") != VIDEO_PATH:
        raise DatasetFormatError(info_path, "video_path", f"expected {VIDEO_PATH!r}")
    try:
        schema = StepSchema(columns=tuple(columns))
    except ValueError as exc:
        raise DatasetFormatError(info_path, "features", str(exc)) from exc
    return Layout(schema=schema, fps=fps, robot_type=robot_type, videos=tuple(videos))


def _read_docs(doc_path: Path) -> dict[str, Any]:
    docs = read_json(doc_path)
    if docs.get("format") != FORMAT_NAME:
        raise DatasetFormatError(doc_path, "format",
                                 f"is {docs.get('format')!r}, expected {FORMAT_NAME!r}")
    version = field_of(docs, "format_version", int, doc_path)
    if version != FORMAT_VERSION:
        raise DatasetFormatError(doc_path, "format_version",
                                 f"is {version}, this reader knows {FORMAT_VERSION}")
    columns: dict[str, Any] = field_of(docs, "columns", dict, doc_path)
    return columns


def _column(name: str, feature: dict[str, Any], docs: Mapping[str, Any],
            info_path: Path, doc_path: Path) -> Column:
    prefix = f"features.{name}."
    dtype = field_of(feature, "dtype", str, info_path, prefix)
    if dtype not in DTYPES:
        raise DatasetFormatError(info_path, prefix + "dtype", f"{dtype!r} is not one of {DTYPES}")
    shape = field_of(feature, "shape", list, info_path, prefix)
    names = feature.get("names")
    doc = field_of(docs, name, dict, doc_path, "columns.")
    choices = doc.get("choices")
    try:
        return Column(name=name, dtype=dtype, shape=tuple(shape),
                      names=tuple(names) if isinstance(names, list) else None,
                      unit=str(doc.get("unit", "")), description=str(doc.get("description", "")),
                      choices=tuple(choices) if isinstance(choices, list) else None)
    except (ValueError, TypeError) as exc:
        raise DatasetFormatError(info_path, f"features.{name}", str(exc)) from exc


def _video_key(name: str, feature: dict[str, Any], info_path: Path) -> VideoKey:
    shape = field_of(feature, "shape", list, info_path, f"features.{name}.")
    if len(shape) != 3 or shape[2] != 3:
        raise DatasetFormatError(info_path, f"features.{name}.shape", f"{shape} is not [H, W, 3]")
    try:
        return VideoKey(name=name, height=shape[0], width=shape[1])
    except ValueError as exc:
        raise DatasetFormatError(info_path, f"features.{name}.shape", str(exc)) from exc


def check_same_layout(path: Path, existing: Layout, wanted: Layout) -> None:
    """Raise :class:`DatasetFormatError` naming the first field where two layouts differ."""
    for attr in ("fps", "robot_type"):
        if getattr(existing, attr) != getattr(wanted, attr):
            raise DatasetFormatError(path, attr, f"dataset has {getattr(existing, attr)!r}, "
                                     f"writer asked for {getattr(wanted, attr)!r}")
    old = {c.name: c for c in existing.schema.columns} | {v.name: v for v in existing.videos}
    new = {c.name: c for c in wanted.schema.columns} | {v.name: v for v in wanted.videos}
    for name in sorted(old.keys() | new.keys()):
        if old.get(name) != new.get(name):
            raise DatasetFormatError(path, f"features.{name}", f"dataset has {old.get(name)}, "
                                     f"writer schema has {new.get(name)}")
    if existing.schema.names != wanted.schema.names:
        raise DatasetFormatError(path, "features", "same columns in a different order")


# --------------------------------------------------------------------------- tasks.parquet


def tasks_table(tasks: Sequence[str]) -> Any:
    """``meta/tasks.parquet``: the task string is the pandas index, as LeRobot expects."""
    pandas_meta = {
        "index_columns": ["task"],
        "column_indexes": [{"name": None, "field_name": None, "pandas_type": "unicode",
                            "numpy_type": "object", "metadata": {"encoding": "UTF-8"}}],
        "columns": [
            {"name": "task_index", "field_name": "task_index", "pandas_type": "int64",
             "numpy_type": "int64", "metadata": None},
            {"name": "task", "field_name": "task", "pandas_type": "unicode",
             "numpy_type": "object", "metadata": None},
        ],
        "creator": {"library": "pyarrow", "version": pa.__version__},
        "pandas_version": "2.2.3",
    }
    schema = pa.schema([("task_index", pa.int64()), ("task", pa.string())],
                       metadata={b"pandas": json.dumps(pandas_meta).encode()})
    return pa.table({"task_index": list(range(len(tasks))), "task": list(tasks)}, schema=schema)


def read_tasks(root: Path) -> list[str]:
    """The task strings of ``meta/tasks.parquet``, by task_index."""
    path = root / TASKS_PATH
    table = read_parquet(path)
    for name, kind in (("task_index", pa.int64()), ("task", pa.string())):
        if name not in table.column_names or table.schema.field(name).type != kind:
            raise DatasetFormatError(path, name, f"missing or not {kind}")
    if table.column("task_index").to_pylist() != list(range(table.num_rows)):
        raise DatasetFormatError(path, "task_index", "not 0..n-1 in order")
    tasks: list[str] = table.column("task").to_pylist()
    return tasks
