"""Episode datasets on disk: the LeRobotDataset v3 layout the project records.

  DIR/meta/info.json                         codebase_version "v3.0", fps, features
  DIR/meta/tasks.parquet                     task_index, task
  DIR/meta/episodes/chunk-000/file-000.parquet
      episode_index, length, tasks, success, first_success_step (-1 = none), uid
  DIR/data/chunk-*/file-*.parquet            one row per step:
      index, episode_index, frame_index, timestamp, task_index, observation.state,
      observation.features.visual, observation.features.language (pooled, float32)

The estimator reads observation.state as proprio and the two feature columns; it
ignores other columns (actions, command source, ...). The reader validates the
schema and raises DatasetError naming the missing file, column or episode.
Column names live in `COLUMNS` so they follow `docs/dataset.md` in one place.
"""

from __future__ import annotations

import json
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from .episodes import Episode

COLUMNS = {
    "state": "observation.state",
    "visual": "observation.features.visual",
    "language": "observation.features.language",
}
EPISODE_COLUMNS = ("episode_index", "length", "success", "first_success_step")
STEP_COLUMNS = ("episode_index", "frame_index", *COLUMNS.values())


class DatasetError(ValueError):
    """A dataset that cannot be read; the message names what is missing or wrong."""


def _pa() -> Any:
    import pyarrow as pa
    import pyarrow.parquet as pq

    return pa, pq


def _feature(dim: int) -> dict[str, Any]:
    return {"dtype": "float32", "shape": [dim]}


def write(root: str | Path, episodes: Sequence[Episode], *, fps: float = 15.0) -> None:
    """Write episodes (overwrites DIR's meta/ and data/chunk-000)."""
    pa, pq = _pa()
    root = Path(root)
    tasks = sorted({e.task for e in episodes})
    task_index = {t: i for i, t in enumerate(tasks)}
    rows: dict[str, list[Any]] = {k: [] for k in ("index", "episode_index", "frame_index",
                                                  "timestamp", "task_index", *COLUMNS.values())}
    meta: dict[str, list[Any]] = {k: [] for k in (*EPISODE_COLUMNS, "tasks", "uid")}
    index = 0
    for ei, e in enumerate(episodes):
        for k in range(e.length):
            rows["index"].append(index)
            rows["episode_index"].append(ei)
            rows["frame_index"].append(k)
            rows["timestamp"].append(k / fps)
            rows["task_index"].append(task_index[e.task])
            rows[COLUMNS["state"]].append(e.proprio[k].tolist())
            rows[COLUMNS["visual"]].append(e.visual[k].tolist())
            rows[COLUMNS["language"]].append(e.language[k].tolist())
            index += 1
        for key, val in (("episode_index", ei), ("length", e.length), ("success", e.success),
                         ("first_success_step", e.first_success_step or -1), ("tasks", [e.task]),
                         ("uid", e.uid)):
            meta[key].append(val)
    f32 = pa.list_(pa.float32())
    schema = {c: f32 for c in COLUMNS.values()}
    (root / "data/chunk-000").mkdir(parents=True, exist_ok=True)
    (root / "meta/episodes/chunk-000").mkdir(parents=True, exist_ok=True)
    table = pa.table({k: pa.array(v, type=schema.get(k)) for k, v in rows.items()})
    pq.write_table(table, root / "data/chunk-000/file-000.parquet")
    pq.write_table(pa.table(meta), root / "meta/episodes/chunk-000/file-000.parquet")
    pq.write_table(pa.table({"task_index": list(range(len(tasks))), "task": tasks}),
                   root / "meta/tasks.parquet")
    e0 = episodes[0]
    info = {
        "codebase_version": "v3.0",
        "fps": fps,
        "total_episodes": len(episodes),
        "total_frames": index,
        "total_tasks": len(tasks),
        "features": {
            COLUMNS["state"]: _feature(e0.proprio.shape[1]),
            COLUMNS["visual"]: _feature(e0.visual.shape[1]),
            COLUMNS["language"]: _feature(e0.language.shape[1]),
        },
    }
    (root / "meta/info.json").write_text(json.dumps(info, indent=2))


def _read_table(pq: Any, paths: list[Path], what: str) -> Any:
    if not paths:
        raise DatasetError(f"dataset has no {what} parquet files")
    try:
        import pyarrow as pa

        return pa.concat_tables([pq.read_table(p) for p in paths])
    except Exception as exc:
        raise DatasetError(f"cannot read {what} parquet ({exc})") from exc


def _need(table: Any, cols: Sequence[str], where: str) -> None:
    for c in cols:
        if c not in table.column_names:
            raise DatasetError(f"{where} is missing column '{c}'")


def _info(root: Path) -> dict[str, Any]:
    path = root / "meta/info.json"
    if not path.is_file():
        raise DatasetError(f"{root}: not an episode dataset (meta/info.json is missing)")
    info: dict[str, Any] = json.loads(path.read_text())
    for key in ("codebase_version", "features"):
        if key not in info:
            raise DatasetError(f"{path}: missing field '{key}'")
    for col in COLUMNS.values():
        if col not in info["features"]:
            raise DatasetError(f"{path}: features has no '{col}' (the estimator needs it)")
    return info


def _matrix(values: list[Any], dim: int, col: str, ep: int) -> np.ndarray:
    try:
        arr = np.asarray(values, dtype=np.float32)
    except ValueError as exc:
        raise DatasetError(f"episode {ep}: column '{col}' has ragged rows") from exc
    if arr.ndim != 2 or arr.shape[1] != dim:
        raise DatasetError(f"episode {ep}: column '{col}' rows have shape {arr.shape[1:]}, "
                           f"info.json says [{dim}]")
    return arr


def read(root: str | Path) -> list[Episode]:
    """Read and validate every episode of a dataset."""
    _, pq = _pa()
    root = Path(root)
    info = _info(root)
    dims = {k: int(info["features"][c]["shape"][0]) for k, c in COLUMNS.items()}
    ep_t = _read_table(pq, sorted(root.glob("meta/episodes/chunk-*/file-*.parquet")), "episode")
    _need(ep_t, EPISODE_COLUMNS, "meta/episodes")
    data = _read_table(pq, sorted(root.glob("data/chunk-*/file-*.parquet")), "data")
    _need(data, STEP_COLUMNS, "data")
    eps = ep_t.to_pydict()
    cols = {
        c: data.column(c).to_numpy(zero_copy_only=False) for c in ("episode_index", "frame_index")
    }
    order = np.lexsort((cols["frame_index"], cols["episode_index"]))
    ep_idx = cols["episode_index"][order]
    starts = np.searchsorted(ep_idx, np.asarray(eps["episode_index"]), side="left")
    ends = np.searchsorted(ep_idx, np.asarray(eps["episode_index"]), side="right")
    feats = {k: data.column(c).to_pylist() for k, c in COLUMNS.items()}
    tasks = eps.get("tasks") or [["task"]] * len(eps["episode_index"])
    out = []
    for i, ei in enumerate(eps["episode_index"]):
        rows = order[starts[i] : ends[i]]
        if len(rows) != eps["length"][i]:
            raise DatasetError(f"episode {ei}: meta says length {eps['length'][i]}, data has "
                               f"{len(rows)} steps (truncated file?)")
        arrays = {k: _matrix([feats[k][r] for r in rows], dims[k], COLUMNS[k], ei) for k in COLUMNS}
        fs = int(eps["first_success_step"][i])
        uid = eps["uid"][i] if "uid" in eps else f"{root.name}/{ei}"
        out.append(Episode(uid=str(uid), task=str(tasks[i][0]), success=bool(eps["success"][i]),
                           first_success_step=fs if fs > 0 else None, visual=arrays["visual"],
                           language=arrays["language"], proprio=arrays["state"]))
    return out
