"""Bad rows, schema mismatch and bad or foreign files get errors naming the field."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from vlaconf.runtime.dataset_reader import DatasetFormatError, DatasetReader
from vlaconf.runtime.dataset_schema import CONFIDENCE, Column, StepSchema, base_schema
from vlaconf.runtime.dataset_writer import DatasetWriter

INSTRUCTION = "put the cup on the black table"


def good_row() -> dict[str, Any]:
    return {"observation.state": np.zeros(8), "action": np.zeros(8), "elapsed_s": 0.0,
            "command_source": "policy", "cycle_time_ms": 1.0, "starved": False,
            "intervention": False}


@pytest.fixture
def dataset(tmp_path: Path) -> Path:
    with DatasetWriter(tmp_path, schema=base_schema(), fps=15, robot_type="fr3") as writer:
        writer.start_episode(task="cup_on_table", instruction=INSTRUCTION, seed=0)
        for _ in range(3):
            writer.add_step(good_row())
        writer.end_episode(success=True, first_success_step=2)
    return tmp_path


def edit_json(path: Path, **changes: Any) -> None:
    data = json.loads(path.read_text())
    for dotted, value in changes.items():
        *parents, last = dotted.split("__")
        node = data
        for key in parents:
            node = node[key]
        node[last] = value
    path.write_text(json.dumps(data))


@pytest.mark.parametrize(("change", "message"), [
    ({"observation.state": np.zeros(7)}, "'observation.state': expected shape (8,)"),
    ({"command_source": "autopilot"}, "'command_source': expected string in"),
    ({"starved": 1}, "'starved': expected bool"),
    ({"cycle_time_ms": "fast"}, "'cycle_time_ms': expected float32"),
    ({"frame_index": 3}, "['frame_index'] are filled by the writer"),
    ({"surprise": 1.0}, "unknown columns ['surprise']"),
])
def test_bad_row_names_the_column_and_writes_nothing(tmp_path: Path, change: dict[str, Any],
                                                     message: str) -> None:
    with DatasetWriter(tmp_path, schema=base_schema(), fps=15, robot_type="fr3") as writer:
        writer.start_episode(task="cup_on_table", instruction=INSTRUCTION, seed=0)
        writer.add_step(good_row())
        with pytest.raises(ValueError) as err:
            writer.add_step(good_row() | change)
        assert message in str(err.value)
        writer.add_step(good_row())
        assert writer.end_episode(success=None, first_success_step=None).length == 2


def test_missing_column_is_named(tmp_path: Path) -> None:
    row = good_row()
    del row["intervention"]
    with DatasetWriter(tmp_path, schema=base_schema(), fps=15, robot_type="fr3") as writer:
        writer.start_episode(task="cup_on_table", instruction=INSTRUCTION, seed=0)
        with pytest.raises(ValueError, match=r"missing columns \['intervention'\]"):
            writer.add_step(row)


@pytest.mark.parametrize(("kwargs", "field"), [
    ({"schema": base_schema().with_columns(CONFIDENCE)}, "features.confidence"),
    ({"fps": 30}, "'fps'"),
    ({"robot_type": "panda"}, "'robot_type'"),
])
def test_append_with_other_layout_fails(dataset: Path, kwargs: dict[str, Any],
                                        field: str) -> None:
    args: dict[str, Any] = {"schema": base_schema(), "fps": 15, "robot_type": "fr3"} | kwargs
    with pytest.raises(DatasetFormatError, match=r"meta/info\.json") as err:
        DatasetWriter(dataset, **args)
    assert field in str(err.value)
    DatasetWriter(dataset, schema=base_schema(), fps=15, robot_type="fr3").close()  # lock freed


def test_schema_rejects_bad_columns() -> None:
    with pytest.raises(ValueError, match="duplicate columns"):
        base_schema().with_columns(Column(name="action", dtype="float32"))
    with pytest.raises(ValueError, match="string columns must have shape"):
        Column(name="s", dtype="string", shape=(2,))
    with pytest.raises(ValueError, match="lacks bookkeeping column 'index'"):
        StepSchema(columns=tuple(c for c in base_schema().columns if c.name != "index"))


@pytest.mark.parametrize(("file", "changes", "field"), [
    ("meta/info.json", {"codebase_version": "v2.1"}, "codebase_version"),
    ("meta/info.json", {"features__action__dtype": "float64"}, "features.action.dtype"),
    ("meta/info.json", {"features__action__shape": "eight"}, "features.action.shape"),
    ("meta/info.json", {"fps": "15"}, "'fps'"),
    ("meta/info.json", {"total_frames": 99}, "total_frames"),
    ("meta/vlaconf.json", {"format": "something-else"}, "'format'"),
])
def test_bad_metadata_names_file_and_field(dataset: Path, file: str, changes: dict[str, Any],
                                           field: str) -> None:
    edit_json(dataset / file, **changes)
    with pytest.raises(DatasetFormatError) as err:
        DatasetReader(dataset)
    assert file in str(err.value) and field in str(err.value)


def test_foreign_lerobot_dataset_without_vlaconf_meta(dataset: Path) -> None:
    (dataset / "meta/vlaconf.json").unlink()
    with pytest.raises(DatasetFormatError, match=r"meta/vlaconf.json: field '<file>': missing"):
        DatasetReader(dataset)


def test_not_json_and_not_parquet(dataset: Path) -> None:
    (dataset / "meta/tasks.parquet").write_bytes(b"PK\x03\x04 not parquet")
    with pytest.raises(DatasetFormatError, match=r"tasks\.parquet: field '<file>': not a readable"):
        DatasetReader(dataset)
    (dataset / "meta/info.json").write_text("{not json")
    with pytest.raises(DatasetFormatError, match=r"info\.json: field '<file>': not valid JSON"):
        DatasetReader(dataset)


def test_bad_data_column_type_is_named(dataset: Path) -> None:
    path = dataset / "data/chunk-000/file-000.parquet"
    table = pq.read_table(path)
    index = table.column_names.index("action")
    wrong = pa.array([[0.0] * 8] * 3, type=pa.list_(pa.float64(), 8))
    pq.write_table(table.set_column(index, "action", wrong), path)
    with pytest.raises(DatasetFormatError) as err:
        DatasetReader(dataset).read_steps(0)
    assert "file-000.parquet: field 'action': type" in str(err.value)


def test_episodes_missing_column_is_named(dataset: Path) -> None:
    path = dataset / "meta/episodes/chunk-000/file-000.parquet"
    pq.write_table(pq.read_table(path).drop_columns(["success"]), path)
    message = r"file-000\.parquet: field 'success': column missing"
    with pytest.raises(DatasetFormatError, match=message):
        DatasetReader(dataset)


def test_writer_refuses_a_foreign_directory(tmp_path: Path) -> None:
    (tmp_path / "notes.txt").write_text("not a dataset")
    with pytest.raises(FileExistsError, match="not a recording"):
        DatasetWriter(tmp_path, schema=base_schema(), fps=15, robot_type="fr3")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["notes.txt"]
