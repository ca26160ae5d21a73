"""Dataset I/O: round trip, the recorder's files, and errors naming what is wrong."""

from __future__ import annotations

import json

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from vlaconf.confidence import dataset
from vlaconf.confidence.dataset import DatasetError
from vlaconf.confidence.synth import SynthConfig, generate


@pytest.fixture
def episodes():
    eps, _ = generate(SynthConfig(episodes=6, failure_rate=0.5, visual_dim=5, language_dim=3,
                                  min_length=4, max_length=7, seed=3))
    return eps


def test_round_trip(tmp_path, episodes) -> None:
    dataset.write(tmp_path / "d", episodes)
    back = dataset.read(tmp_path / "d")
    assert len(back) == len(episodes)
    for a, b in zip(episodes, back, strict=True):
        assert (a.uid, a.task, a.success, a.first_success_step) == (
            b.uid, b.task, b.success, b.first_success_step)
        for name in ("visual", "language", "proprio"):
            np.testing.assert_array_equal(getattr(a, name), getattr(b, name))
    with pytest.raises(DatasetError, match="already exists"):
        dataset.write(tmp_path / "d", episodes)


def test_reads_the_recorders_files(tmp_path, episodes) -> None:
    """A dataset written by the runtime's DatasetWriter with the two feature columns."""
    from vlaconf.runtime.dataset_schema import base_schema, feature_column
    from vlaconf.runtime.dataset_writer import DatasetWriter

    schema = base_schema().with_columns(feature_column("features.visual", 5),
                                        feature_column("features.language", 3))
    with DatasetWriter(tmp_path / "rec", schema=schema, fps=15, robot_type="fr3") as w:
        for e in episodes:
            w.start_episode(task=e.task, instruction="put the cup on the table", seed=1)
            for k in range(e.length):
                x = np.concatenate([e.proprio[k, :7], e.proprio[k, 7:]])
                w.add_step({"observation.state": x, "action": x, "elapsed_s": k / 15,
                            "command_source": "policy", "cycle_time_ms": 1.0, "starved": False,
                            "intervention": False, "features.visual": e.visual[k],
                            "features.language": e.language[k]})
            fs = None if e.first_success_step is None else e.first_success_step - 1
            w.end_episode(success=e.success, first_success_step=fs)
    back = dataset.read(tmp_path / "rec")
    assert [b.success for b in back] == [e.success for e in episodes]
    assert [b.first_success_step for b in back] == [e.first_success_step for e in episodes]
    assert [b.uid for b in back] == [f"{e.task}/{i}" for i, e in enumerate(episodes)]
    np.testing.assert_array_equal(back[2].visual, episodes[2].visual)


def test_foreign_directory(tmp_path) -> None:
    (tmp_path / "x").mkdir()
    with pytest.raises(DatasetError, match=r"meta/info.json is missing"):
        dataset.read(tmp_path / "x")


def test_missing_feature_column(tmp_path, episodes) -> None:
    dataset.write(tmp_path / "d", episodes)
    info_path = tmp_path / "d/meta/info.json"
    info = json.loads(info_path.read_text())
    del info["features"]["features.language"]
    info_path.write_text(json.dumps(info))
    with pytest.raises(DatasetError, match="'features.language'"):
        dataset.read(tmp_path / "d")


def test_missing_step_column(tmp_path, episodes) -> None:
    dataset.write(tmp_path / "d", episodes)
    path = tmp_path / "d/data/chunk-000/file-001.parquet"
    pq.write_table(pq.read_table(path).drop_columns(["observation.state"]), path)
    with pytest.raises(DatasetError, match="column 'observation.state' is missing"):
        dataset.read(tmp_path / "d")


def test_truncated_episode(tmp_path, episodes) -> None:
    dataset.write(tmp_path / "d", episodes)
    path = tmp_path / "d/data/chunk-000/file-002.parquet"
    table = pq.read_table(path)
    pq.write_table(table.slice(0, table.num_rows - 1), path)
    with pytest.raises(DatasetError, match="episode 2 has .* steps.*truncated"):
        dataset.read(tmp_path / "d")
    path.write_bytes(path.read_bytes()[:40])
    with pytest.raises(DatasetError, match="not a readable parquet"):
        dataset.read(tmp_path / "d")


def test_wrong_width(tmp_path, episodes) -> None:
    dataset.write(tmp_path / "d", episodes)
    info_path = tmp_path / "d/meta/info.json"
    info = json.loads(info_path.read_text())
    info["features"]["features.visual"]["shape"] = [6]
    info_path.write_text(json.dumps(info))
    with pytest.raises(DatasetError, match="'features.visual' rows are not 6 wide"):
        dataset.read(tmp_path / "d")


def test_unknown_outcomes_are_skipped(tmp_path, episodes) -> None:
    dataset.write(tmp_path / "d", episodes)
    path = tmp_path / "d/meta/episodes/chunk-000/file-000.parquet"
    table = pq.read_table(path)
    success = table.column("success").to_pylist()
    success[0] = None
    table = table.set_column(table.column_names.index("success"), "success",
                             pa.array(success, pa.bool_()))
    pq.write_table(table, path)
    assert len(dataset.read(tmp_path / "d")) == len(episodes) - 1
