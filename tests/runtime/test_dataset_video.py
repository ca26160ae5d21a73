"""Video frames round trip through the background encoder and the v3 mp4 layout."""

from __future__ import annotations

import json
from pathlib import Path

import av
import numpy as np
import pytest
from numpy.typing import NDArray

from vlaconf.runtime.dataset_reader import DatasetFormatError, DatasetReader
from vlaconf.runtime.dataset_schema import VideoKey, base_schema
from vlaconf.runtime.dataset_writer import DatasetWriter

SCENE = VideoKey(name="observation.images.scene", height=48, width=64)
WRIST = VideoKey(name="observation.images.wrist", height=32, width=32)


def frame(key: VideoKey, i: int) -> NDArray[np.uint8]:
    """A smooth gradient whose brightness encodes the step ``i`` (codec-friendly)."""
    ys, xs = np.mgrid[0:key.height, 0:key.width]
    base = (xs * 2 + ys) % 64 + 8 * i
    rgb = np.stack([base, base // 2 + 40, 200 - base // 2], axis=-1)
    return np.clip(rgb, 0, 255).astype(np.uint8)


def row(i: int) -> dict[str, object]:
    return {"observation.state": np.zeros(8), "action": np.full(8, 0.1 * i), "elapsed_s": i / 15,
            "command_source": "policy", "cycle_time_ms": 2.0, "starved": False,
            "intervention": False}


def record(root: Path, lengths: list[int]) -> None:
    with DatasetWriter(root, schema=base_schema(), fps=15, robot_type="fr3",
                       video_keys=(SCENE, WRIST)) as writer:
        for n in lengths:
            writer.start_episode(task="cup_on_table", instruction="put the cup", seed=n)
            for i in range(n):
                writer.add_step(row(i), {k.name: frame(k, i) for k in (SCENE, WRIST)})
            writer.end_episode(success=True, first_success_step=None)


def test_frames_round_trip(tmp_path: Path) -> None:
    record(tmp_path, [20, 9])
    reader = DatasetReader(tmp_path)
    assert reader.video_keys == (SCENE, WRIST)
    for episode, n in ((0, 20), (1, 9)):
        for key in (SCENE, WRIST):
            frames = reader.read_frames(episode, key.name)
            assert frames.shape == (n, key.height, key.width, 3)
            expected = np.stack([frame(key, i) for i in range(n)]).astype(np.int16)
            error = np.abs(frames.astype(np.int16) - expected).mean(axis=(1, 2, 3))
            assert error.max() < 4.0, error  # lossy H.264, but every frame in its place
        assert reader.episode(episode).lost_video_frames == 0


def test_video_metadata_matches_lerobot(tmp_path: Path) -> None:
    record(tmp_path, [15, 6])
    info = json.loads((tmp_path / "meta/info.json").read_text())
    feature = info["features"][SCENE.name]
    assert feature["dtype"] == "video" and feature["shape"] == [48, 64, 3]
    assert feature["info"]["video.fps"] == 15 and feature["info"]["video.codec"] == "h264"
    path = tmp_path / "videos" / SCENE.name / "chunk-000" / "file-001.mp4"
    with av.open(str(path)) as container:
        stream = container.streams.video[0]
        times = [float(f.time) for f in container.decode(stream)]
    np.testing.assert_allclose(times, np.arange(6) / 15, atol=1e-6)
    episode = DatasetReader(tmp_path).episode(1)
    assert episode.stats[SCENE.name]["count"] == [6.0]
    stats = json.loads((tmp_path / "meta/stats.json").read_text())[SCENE.name]
    assert np.array(stats["mean"]).shape == (3, 1, 1) and stats["count"] == [21]
    assert 0.0 <= np.min(stats["min"]) <= np.max(stats["max"]) <= 1.0


def test_frames_are_checked(tmp_path: Path) -> None:
    with DatasetWriter(tmp_path, schema=base_schema(), fps=15, robot_type="fr3",
                       video_keys=(SCENE,)) as writer:
        writer.start_episode(task="cup_on_table", instruction="put the cup", seed=0)
        with pytest.raises(ValueError, match="expected one per video key"):
            writer.add_step(row(0))
        with pytest.raises(ValueError, match=r"must be uint8 \(48, 64, 3\)"):
            writer.add_step(row(0), {SCENE.name: np.zeros((48, 64, 3), dtype=np.float32)})
        writer.add_step(row(0), {SCENE.name: frame(SCENE, 0)})
        assert writer.end_episode(success=None, first_success_step=None).length == 1


def test_corrupt_video_names_the_file(tmp_path: Path) -> None:
    record(tmp_path, [4])
    path = tmp_path / "videos" / WRIST.name / "chunk-000" / "file-000.mp4"
    path.write_bytes(b"\x00\x00\x00\x18ftypmp42 garbage" * 10)
    reader = DatasetReader(tmp_path)
    with pytest.raises(DatasetFormatError, match=r"file-000.mp4: field '<file>': not a decodable"):
        reader.read_frames(0, WRIST.name)
    with pytest.raises(KeyError, match="no video key"):
        reader.read_frames(0, "observation.images.top")
