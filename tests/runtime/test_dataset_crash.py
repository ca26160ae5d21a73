"""Crash safety: a writer killed with SIGKILL mid-episode loses no finished step."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from vlaconf.runtime.dataset_reader import DatasetReader
from vlaconf.runtime.dataset_writer import DatasetWriter, recover

HELPERS = """
import numpy as np
from vlaconf.runtime.dataset_schema import CONFIDENCE, VideoKey, base_schema

SCHEMA = base_schema().with_columns(CONFIDENCE)
SCENE = VideoKey(name="observation.images.scene", height=48, width=64)

def row(i):
    return {"observation.state": np.full(8, 0.001 * i), "action": np.arange(8) + i,
            "elapsed_s": i / 15, "command_source": ("policy", "hold")[i % 2],
            "cycle_time_ms": float(i), "starved": i % 7 == 0, "intervention": False,
            "confidence": float("nan") if i % 3 else i / 1000}

def frame(i):
    ys, xs = np.mgrid[0:48, 0:64]
    return np.stack([(xs + ys + 3 * i) % 256] * 3, axis=-1).astype(np.uint8)
"""

CHILD = HELPERS + """
import sys, time
from vlaconf.runtime.dataset_writer import DatasetWriter

root, mode, count = sys.argv[1], sys.argv[2], int(sys.argv[3])
writer = DatasetWriter(root, schema=SCHEMA, fps=15, robot_type="fr3", video_keys=(SCENE,))
writer.start_episode(task="cup_on_table", instruction="put the cup", seed=1)
for i in range(8):
    writer.add_step(row(i), {SCENE.name: frame(i)})
writer.end_episode(success=True, first_success_step=3)
writer.start_episode(task="cup_on_table", instruction="put the cup", seed=2, extra={"run": 7})
i = 0
while mode == "stream" or i < count:
    writer.add_step(row(i), {SCENE.name: frame(i)})
    print(i, flush=True)
    i += 1
    time.sleep(0.001)
print("paused", flush=True)
time.sleep(60)
"""

helpers: dict[str, Any] = {}
exec(HELPERS, helpers)


def run_and_kill(root: Path, mode: str, count: int, kill_after: int) -> int:
    """Run the child, SIGKILL it once it reports ``kill_after`` finished steps.

    Returns the highest step index the child reported as finished (-1 for none).
    """
    proc = subprocess.Popen([sys.executable, "-c", CHILD, str(root), mode, str(count)],
                            stdout=subprocess.PIPE, text=True)
    assert proc.stdout is not None
    lines = []
    for line in proc.stdout:
        lines.append(line.strip())
        if line.strip() == "paused" or (line.strip().isdigit() and int(line) >= kill_after):
            break
    os.kill(proc.pid, signal.SIGKILL)
    rest, _ = proc.communicate(timeout=30)
    assert proc.returncode == -signal.SIGKILL
    finished = [int(x) for x in [*lines, *rest.split()] if x.isdigit()]
    return max(finished, default=-1)


def check_steps(reader: DatasetReader, episode: int, count: int) -> None:
    steps = reader.read_steps(episode)
    for i in range(count):
        expected = helpers["row"](i)
        for name, value in expected.items():
            if isinstance(value, str):
                assert steps[name][i] == value, (name, i)
            else:
                np.testing.assert_allclose(steps[name][i], np.float32(value), err_msg=name)


def test_sigkill_mid_episode_keeps_every_finished_step(tmp_path: Path) -> None:
    last = run_and_kill(tmp_path, "stream", 0, kill_after=40)
    assert last >= 40
    before = DatasetReader(tmp_path)
    assert len(before) == 1 and len(before.pending()) == 1
    assert recover(tmp_path) == (1,)
    reader = DatasetReader(tmp_path)
    episode = reader.episode(1)
    assert episode.length >= last + 1  # steps written after the last report may be there too
    assert (episode.interrupted, episode.success, episode.first_success_step) == (True, None, None)
    assert episode.extra == {"run": 7} and reader.pending() == []
    check_steps(reader, 1, episode.length)
    check_steps(reader, 0, 8)
    frames = reader.read_frames(1, helpers["SCENE"].name)
    assert len(frames) == episode.length
    assert episode.lost_video_frames < episode.length // 2
    kept = episode.length - episode.lost_video_frames
    for i in range(kept):
        error = np.abs(frames[i].astype(np.int16) - helpers["frame"](i)).mean()
        assert error < 6.0, (i, error)
    for i in range(kept, episode.length):  # a crash gap repeats the last decodable frame
        assert np.abs(frames[i].astype(np.int16) - frames[kept - 1]).mean() < 1.0, i


def test_cut_step_log_keeps_complete_steps(tmp_path: Path) -> None:
    assert run_and_kill(tmp_path, "pause", 12, kill_after=10**9) == 11
    log = next((tmp_path / ".inflight").glob("episode-*")) / "steps.arrows"
    size = log.stat().st_size
    os.truncate(log, size - 40)  # as if the kill hit the middle of the 12th write
    video = log.with_name(helpers["SCENE"].name + ".mp4")
    os.truncate(video, video.stat().st_size // 2)  # and the encoder had written half
    with DatasetWriter(tmp_path, schema=helpers["SCHEMA"], fps=15, robot_type="fr3",
                       video_keys=(helpers["SCENE"],)) as writer:
        assert writer.recovered == (1,)
        assert writer.episodes[1].length == 11
    reader = DatasetReader(tmp_path)
    check_steps(reader, 1, 11)
    frames = reader.read_frames(1, helpers["SCENE"].name)
    lost = reader.episode(1).lost_video_frames
    assert len(frames) == 11 and 0 < lost < 11
    for i in range(11 - lost, 11):  # the gap repeats the last frame that survived
        assert np.abs(frames[i].astype(np.int16) - frames[10 - lost]).mean() < 1.0


@pytest.mark.parametrize("mode", ["pause"])
def test_kill_before_first_step_discards_the_empty_episode(tmp_path: Path, mode: str) -> None:
    assert run_and_kill(tmp_path, mode, 0, kill_after=10**9) == -1
    assert recover(tmp_path) == ()
    reader = DatasetReader(tmp_path)
    assert len(reader) == 1 and reader.pending() == []
