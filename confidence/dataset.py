"""Episode datasets on disk, in the project's recording layout (LeRobotDataset v3).

The estimator reads the recorder's files (`runtime/dataset_*.py`, `docs/dataset.md`)
without importing the runtime:

  meta/info.json          "features" must declare observation.state and the two
                          pooled feature columns below, each {"shape": [n]}
  meta/episodes/chunk-000/file-000.parquet
                          episode_index, length, task_name, success (null =
                          unknown), first_success_step (a frame_index, null = never),
                          extra (JSON; an "uid" there overrides the code id)
  data/chunk-*/file-*.parquet
                          episode_index, frame_index, observation.state,
                          features.visual, features.language (float32 lists)

Proprio is observation.state. The feature columns are what the estimator adds to
a recording (pooled visual / language token states of the policy's tap).
Episodes whose success is unknown (interrupted) are skipped. `write` produces
the same files minus the recorder's statistics and videos; `read` raises
DatasetError naming the missing file, column or episode.
"""

from __future__ import annotations

import json
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from .episodes import Episode

STATE, VISUAL, LANGUAGE = "observation.state", "features.visual", "features.language"
FEATURES = {"proprio": STATE, "visual": VISUAL, "language": LANGUAGE}
EPISODE_COLUMNS = ("episode_index", "length", "task_name", "success", "first_success_step")
STEP_COLUMNS = ("episode_index", "frame_index", STATE, VISUAL, LANGUAGE)
EPISODES_PATH = "meta/episodes/chunk-000/file-000.parquet"
CHUNK_SIZE = 1000  # episodes per data chunk directory, as the recorder and LeRobot


class DatasetError(ValueError):
    """A dataset that cannot be read; the message names what is missing or wrong."""


def _pq() -> Any:
    import pyarrow.parquet as pq

    return pq


def _data_path(index: int) -> str:
    chunk, file = divmod(index, CHUNK_SIZE)
    return f"data/chunk-{chunk:03d}/file-{file:03d}.parquet"


def _episode_table(e: Episode, index: int, start: int) -> Any:
    import pyarrow as pa

    n = e.length

    def vec(a: np.ndarray) -> Any:
        return pa.FixedSizeListArray.from_arrays(pa.array(a.reshape(-1), pa.float32()), a.shape[1])

    return pa.table({
        STATE: vec(e.proprio), "timestamp": pa.array(np.arange(n) / 15.0, pa.float32()),
        "frame_index": pa.array(np.arange(n), pa.int64()),
        "episode_index": pa.array(np.full(n, index), pa.int64()),
        "index": pa.array(start + np.arange(n), pa.int64()),
        "task_index": pa.array(np.zeros(n, np.int64)), VISUAL: vec(e.visual),
        LANGUAGE: vec(e.language),
    })


def write(root: str | Path, episodes: Sequence[Episode], *, fps: int = 15) -> None:
    """Write episodes as a new dataset at `root` (one data file per episode)."""
    import pyarrow as pa

    root = Path(root)
    if (root / "meta/info.json").exists():
        raise DatasetError(f"{root}: a dataset already exists there")
    pq = _pq()
    rows: dict[str, list[Any]] = {k: [] for k in (*EPISODE_COLUMNS, "tasks", "instruction",
                                                  "dataset_from_index", "dataset_to_index", "extra")}
    start = 0
    for i, e in enumerate(episodes):
        path = root / _data_path(i)
        path.parent.mkdir(parents=True, exist_ok=True)
        pq.write_table(_episode_table(e, i, start), path)
        fs = None if e.first_success_step is None else e.first_success_step - 1
        for key, val in (("episode_index", i), ("length", e.length), ("task_name", e.task),
                         ("success", e.success), ("first_success_step", fs), ("tasks", [e.task]),
                         ("instruction", e.task), ("dataset_from_index", start),
                         ("dataset_to_index", start + e.length),
                         ("extra", json.dumps({"uid": e.uid}))):
            rows[key].append(val)
        start += e.length
    (root / EPISODES_PATH).parent.mkdir(parents=True, exist_ok=True)
    pq.write_table(pa.table(rows), root / EPISODES_PATH)
    e0 = episodes[0]
    shapes = {STATE: e0.proprio.shape[1], VISUAL: e0.visual.shape[1], LANGUAGE: e0.language.shape[1]}
    info = {
        "codebase_version": "v3.0", "fps": fps, "total_episodes": len(episodes),
        "total_frames": start,
        "features": {k: {"dtype": "float32", "shape": [n], "names": None} for k, n in shapes.items()},
    }
    (root / "meta/info.json").write_text(json.dumps(info, indent=2))


def _info_dims(root: Path) -> dict[str, int]:
    path = root / "meta/info.json"
    if not path.is_file():
        raise DatasetError(f"{root}: not an episode dataset (meta/info.json is missing)")
    try:
        info = json.loads(path.read_text())
        features = info["features"]
    except (json.JSONDecodeError, KeyError, TypeError) as exc:
        raise DatasetError(f"{path}: field 'features' is missing or not JSON ({exc})") from exc
    dims = {}
    for key, col in FEATURES.items():
        if col not in features:
            raise DatasetError(f"{path}: features has no '{col}' column (the estimator needs it)")
        dims[key] = int(features[col]["shape"][0])
    return dims


def _read(path: Path, columns: Sequence[str]) -> Any:
    if not path.is_file():
        raise DatasetError(f"{path}: file is missing")
    try:
        table = _pq().read_table(path)
    except Exception as exc:  # pyarrow raises several types for a damaged file
        raise DatasetError(f"{path}: not a readable parquet file ({exc})") from exc
    for c in columns:
        if c not in table.column_names:
            raise DatasetError(f"{path}: column '{c}' is missing")
    return table


def _matrix(table: Any, col: str, dim: int, path: Path) -> np.ndarray:
    arr = table.column(col).combine_chunks()
    flat = np.array(arr.flatten().to_numpy(zero_copy_only=False), dtype=np.float32)  # writable
    if len(flat) != dim * table.num_rows:
        raise DatasetError(f"{path}: column '{col}' rows are not {dim} wide as info.json says")
    return flat.reshape(table.num_rows, dim)


def _uid(extra: Any, task: str, index: int) -> str:
    try:
        uid = json.loads(extra or "{}").get("uid")
    except (json.JSONDecodeError, AttributeError):
        uid = None
    return str(uid) if uid else f"{task}/{index}"


def read(root: str | Path) -> list[Episode]:
    """Every episode with a known outcome, validated against meta/info.json."""
    root = Path(root)
    dims = _info_dims(root)
    meta = _read(root / EPISODES_PATH, EPISODE_COLUMNS).to_pydict()
    by_episode: dict[int, Path] = {}
    for path in sorted(root.glob("data/chunk-*/file-*.parquet")):
        table = _read(path, STEP_COLUMNS)
        for ei in set(table.column("episode_index").to_pylist()):
            by_episode[int(ei)] = path
    out = []
    for i, ei in enumerate(meta["episode_index"]):
        if meta["success"][i] is None:
            continue
        where = root / _data_path(int(ei))
        path = by_episode.get(int(ei), where)
        table = _read(path, STEP_COLUMNS)
        mask = np.asarray(table.column("episode_index").to_numpy()) == ei
        table = table.filter(mask).sort_by("frame_index")
        if table.num_rows != meta["length"][i]:
            raise DatasetError(f"{path}: episode {ei} has {table.num_rows} steps, meta/episodes "
                               f"says length {meta['length'][i]} (truncated file?)")
        arrays = {k: _matrix(table, c, dims[k], path) for k, c in FEATURES.items()}
        fs = meta["first_success_step"][i]
        task = str(meta["task_name"][i] or "")
        extra = meta["extra"][i] if "extra" in meta else None
        out.append(Episode(uid=_uid(extra, task, int(ei)), task=task, success=bool(meta["success"][i]),
                           first_success_step=None if fs is None else int(fs) + 1, **arrays))
    if not out:
        raise DatasetError(f"{root}: no episode with a known outcome")
    return out
