"""Round trip, append and LeRobot v3 layout of the episode recorder."""

from __future__ import annotations

import json
import time
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow.parquet as pq
import pytest

from vlaconf.runtime.dataset_reader import DatasetReader
from vlaconf.runtime.dataset_schema import (
    CONFIDENCE,
    SUPERVISOR_STATE,
    StepSchema,
    base_schema,
    feature_column,
)
from vlaconf.runtime.dataset_writer import DatasetWriter

SOURCES = ("policy", "teleop", "transition", "hold")
INSTRUCTION = "put the cup on the black table"


def make_row(i: int, schema: StepSchema) -> dict[str, Any]:
    """A deterministic row for step ``i`` holding every recorded column of ``schema``."""
    row: dict[str, Any] = {
        "observation.state": np.linspace(-1.0, 1.0, 8) + 0.01 * i,
        "action": np.arange(8, dtype=np.float32) * 0.1 - 0.001 * i,
        "elapsed_s": i / 15.0 + 0.0003, "command_source": SOURCES[i % 4],
        "cycle_time_ms": 1.0 + 0.5 * i, "starved": i % 3 == 0, "intervention": i % 5 == 1,
    }
    names = set(schema.names)
    if "confidence" in names:
        row["confidence"] = float("nan") if i < 2 else 0.5 + 0.01 * i
    if "supervisor_state" in names:
        row["supervisor_state"] = "nominal" if i % 2 else "slowed"
    if "features.backbone" in names:
        row["features.backbone"] = np.full(16, float(i), dtype=np.float32)
    return row


def record(root: Path, schema: StepSchema, lengths: list[int], *,
           instruction: str = INSTRUCTION) -> list[Any]:
    """Record one episode per entry of ``lengths``; returns their EpisodeInfo."""
    infos = []
    with DatasetWriter(root, schema=schema, fps=15, robot_type="fr3") as writer:
        for n in lengths:
            writer.start_episode(task="cup_on_table", instruction=instruction, seed=n,
                                 extra={"policy": "scripted"})
            for i in range(n):
                writer.add_step(make_row(i, schema))
            infos.append(writer.end_episode(success=n % 2 == 0, first_success_step=n - 2,
                                            extra={"note": "ok"}))
    return infos


def test_round_trip_every_column(tmp_path: Path) -> None:
    schema = base_schema().with_columns(CONFIDENCE, SUPERVISOR_STATE,
                                        feature_column("features.backbone", 16))
    record(tmp_path, schema, [12, 7])
    reader = DatasetReader(tmp_path)
    assert reader.schema == schema and reader.fps == 15 and len(reader) == 2
    ep = reader.episode(1)
    assert (ep.task, ep.instruction, ep.seed, ep.length) == ("cup_on_table", INSTRUCTION, 7, 7)
    assert (ep.success, ep.first_success_step, ep.interrupted) == (False, 5, False)
    assert ep.extra == {"policy": "scripted", "note": "ok"} and ep.dataset_from_index == 12
    steps = reader.read_steps(1)
    for i in range(7):
        row = make_row(i, schema)
        for name, value in row.items():
            got = steps[name][i]
            if isinstance(value, str):
                assert got == value, name
            else:
                np.testing.assert_allclose(got, np.asarray(value, dtype=np.float32), rtol=1e-6,
                                           err_msg=name)
    np.testing.assert_array_equal(steps["frame_index"], np.arange(7))
    np.testing.assert_array_equal(steps["index"], 12 + np.arange(7))
    np.testing.assert_allclose(steps["timestamp"], np.arange(7) / 15, rtol=1e-6)
    assert steps["observation.state"].shape == (7, 8) and steps["starved"].dtype == np.bool_


def test_append_keeps_indices_and_tasks(tmp_path: Path) -> None:
    schema = base_schema()
    record(tmp_path, schema, [5, 6])
    record(tmp_path, schema, [4], instruction="pick up the cup")
    reader = DatasetReader(tmp_path)
    assert [e.length for e in reader.episodes] == [5, 6, 4]
    assert [e.dataset_from_index for e in reader.episodes] == [0, 5, 11]
    assert reader.tasks == (INSTRUCTION, "pick up the cup")
    steps = reader.read_steps(2)
    np.testing.assert_array_equal(steps["task_index"], np.ones(4))
    np.testing.assert_array_equal(steps["episode_index"], np.full(4, 2))
    info = json.loads((tmp_path / "meta/info.json").read_text())
    assert (info["total_episodes"], info["total_frames"], info["total_tasks"]) == (3, 15, 2)
    assert info["splits"] == {"train": "0:3"}


def test_lerobot_v3_layout(tmp_path: Path) -> None:
    record(tmp_path, base_schema(), [5, 3])
    info = json.loads((tmp_path / "meta/info.json").read_text())
    assert info["codebase_version"] == "v3.0" and info["fps"] == 15
    assert info["data_path"] == "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
    assert info["features"]["observation.state"] == {
        "dtype": "float32", "shape": [8],
        "names": ["q1", "q2", "q3", "q4", "q5", "q6", "q7", "gripper_width"]}
    assert info["features"]["frame_index"] == {"dtype": "int64", "shape": [1], "names": None}
    data = pq.read_table(tmp_path / "data/chunk-000/file-001.parquet")
    assert data.column_names == list(info["features"])
    episodes = pq.read_table(tmp_path / "meta/episodes/chunk-000/file-000.parquet").to_pylist()
    assert episodes[1]["dataset_from_index"] == 5 and episodes[1]["dataset_to_index"] == 8
    assert episodes[1]["tasks"] == [INSTRUCTION] and episodes[1]["data/file_index"] == 1
    tasks = pq.read_table(tmp_path / "meta/tasks.parquet")
    assert json.loads(tasks.schema.metadata[b"pandas"])["index_columns"] == ["task"]
    assert tasks.to_pylist() == [{"task_index": 0, "task": INSTRUCTION}]
    stats = json.loads((tmp_path / "meta/stats.json").read_text())
    assert stats["frame_index"]["count"] == [8] and stats["frame_index"]["max"] == [4.0]
    np.testing.assert_allclose(stats["cycle_time_ms"]["mean"], [np.mean(
        [1.0 + 0.5 * i for i in (*range(5), *range(3))])])


def test_close_with_open_episode_marks_it_interrupted(tmp_path: Path) -> None:
    schema = base_schema()
    with DatasetWriter(tmp_path, schema=schema, fps=15, robot_type="fr3") as writer:
        writer.start_episode(task="cup_on_table", instruction=INSTRUCTION, seed=None)
        for i in range(4):
            writer.add_step(make_row(i, schema))
    ep = DatasetReader(tmp_path).episode(0)
    assert (ep.length, ep.success, ep.interrupted, ep.seed) == (4, None, True, None)


def test_episode_end_checks(tmp_path: Path) -> None:
    schema = base_schema()
    with DatasetWriter(tmp_path, schema=schema, fps=15, robot_type="fr3") as writer:
        writer.start_episode(task="cup_on_table", instruction=INSTRUCTION, seed=1)
        with pytest.raises(ValueError, match="no steps"):
            writer.end_episode(success=None, first_success_step=None)
        writer.start_episode(task="cup_on_table", instruction=INSTRUCTION, seed=1)
        writer.add_step(make_row(0, schema))
        with pytest.raises(ValueError, match="first_success_step 1"):
            writer.end_episode(success=True, first_success_step=1)
        with pytest.raises(RuntimeError, match="already open"):
            writer.start_episode(task="cup_on_table", instruction=INSTRUCTION, seed=1)
        assert writer.end_episode(success=True, first_success_step=0).index == 0
        with pytest.raises(RuntimeError, match="another DatasetWriter"):
            DatasetWriter(tmp_path, schema=schema, fps=15, robot_type="fr3")


def test_add_step_cost_without_video(tmp_path: Path) -> None:
    """add_step must stay far below the 66 ms cycle; the target is < 1 ms per step."""
    schema = base_schema().with_columns(CONFIDENCE)
    rows = [make_row(i, schema) for i in range(2000)]
    with DatasetWriter(tmp_path, schema=schema, fps=15, robot_type="fr3") as writer:
        writer.start_episode(task="cup_on_table", instruction=INSTRUCTION, seed=0)
        costs = []
        for row in rows:
            t0 = time.perf_counter()
            writer.add_step(row)
            costs.append(time.perf_counter() - t0)
        writer.end_episode(success=True, first_success_step=None)
    ms = np.array(costs) * 1e3
    print(f"add_step_mean_ms={ms.mean():.4f} add_step_p99_ms={np.percentile(ms, 99):.4f}")
    assert ms.mean() < 1.0
