"""Demo loading from a real recording (written by the runtime's writer), targets, training CLI."""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
import torch

from vlaconf.policies import vla_checkpoint as ck
from vlaconf.policies.vla_cli import main
from vlaconf.policies.vla_data import DemoFormatError, load_demos
from vlaconf.policies.vla_layouts import Layouts
from vlaconf.policies.vla_model import key_point_loss
from vlaconf.policies.vla_targets import Batcher, Normaliser
from vlaconf.policies.vla_train import TrainConfig, train
from vlaconf.policies.vla_vocab import Vocab
from vlaconf.runtime.dataset_schema import ACTION_EXPERT, ENVIRONMENT_STATE, VideoKey, base_schema
from vlaconf.runtime.dataset_writer import DatasetWriter
from vlaconf.tests.policies.test_vla_model import TINY

INSTR = "put the cup on the black area of the table"


def write_demos(root: Path, lengths: tuple[int, ...] = (12, 9, 7),
                success: tuple[bool, ...] = (True, False, True),
                teleop: tuple[range, ...] = (), dart_offset: float | None = None,
                env: bool = False) -> None:
    """teleop: per episode, the steps recorded as interventions (source 'teleop');
    dart_offset: record `action.expert` as the sent action minus this on the joints;
    env: record a cup key point per step (observation.environment_state)."""
    key = VideoKey(name="observation.images.scene", height=48, width=64)
    schema = base_schema() if dart_offset is None else base_schema().with_columns(ACTION_EXPERT)
    if env:
        schema = schema.with_columns(ENVIRONMENT_STATE)
    with DatasetWriter(root, schema=schema, fps=15, robot_type="fr3",
                       video_keys=(key,)) as w:
        for e, (n, ok) in enumerate(zip(lengths, success, strict=True)):
            w.start_episode(task="cup_on_table", instruction=INSTR, seed=e)
            for i in range(n):
                q = np.full(8, 0.1 * e + 0.01 * i, np.float32)
                a = q + np.float32(0.05)
                a[7] = float(i > n // 2)
                last = i == n - 1  # recordings end on a 'hold' row with a NaN action
                if last:
                    a[:] = np.nan
                frame = np.full((48, 64, 3), 20 * i % 255, np.uint8)
                helped = e < len(teleop) and i in teleop[e] and not last
                source = "hold" if last else "teleop" if helped else "policy"
                row = {"observation.state": q, "action": a, "elapsed_s": i / 15,
                       "command_source": source,
                       "cycle_time_ms": 1.0, "starved": False, "intervention": helped}
                if env:
                    point = np.full(12, np.nan, np.float32)
                    point[:3] = (0.4 + 0.02 * e, 0.1 - 0.01 * i, 0.045)
                    row[ENVIRONMENT_STATE.name] = point
                if dart_offset is not None:
                    expert = a.copy()
                    expert[:7] -= np.float32(dart_offset)
                    row[ACTION_EXPERT.name] = expert
                w.add_step(row, frames={"observation.images.scene": frame})
            w.end_episode(success=ok, first_success_step=n - 1 if ok else None)


@pytest.fixture(autouse=True)
def _one_thread() -> None:
    torch.set_num_threads(1)


def test_loads_successful_episodes_with_resized_frames(demo_dir: Path) -> None:
    d = load_demos([demo_dir], 32)
    # the failed episode is skipped, the NaN 'hold' row at each end dropped
    assert len(d) == 11 + 6 and d.tasks == ["cup_on_table", "cup_on_table"]
    assert d.frames.shape == (17, 32, 32, 3) and d.frames.dtype == np.uint8
    assert d.state.shape == d.action.shape == (17, 8) and np.isfinite(d.action).all()
    np.testing.assert_allclose(d.state[11, 0], 0.2, atol=1e-6)  # episode 2, step 0
    assert d.episode_end.tolist() == [11] * 11 + [17] * 6
    assert d.instructions == [INSTR]
    idx, valid = d.chunk_indices(4)
    assert idx[9].tolist() == [9, 10, 10, 10] and valid[9].tolist() == [True, True, False, False]
    assert idx[11].tolist() == [11, 12, 13, 14] and valid[11].all()


def test_targets_round_trip_through_the_normaliser(demo_dir: Path) -> None:
    d = load_demos([demo_dir], 32)
    norm = Normaliser.fit(d, 4)
    b = Batcher(d, norm, Vocab.from_texts([INSTR]), horizon=4, max_words=6)
    idx = np.arange(len(d))
    out = b.batch(idx, None)
    assert out["image"].shape == (17, 3, 32, 32) and float(out["image"].max()) <= 1.0
    assert out["words"].shape == (17, 6) and bool(out["word_mask"].all())
    back = norm.absolute(out["actions"].numpy(), d.state)
    np.testing.assert_allclose(back, np.clip(d.action[b.space.chunk_idx], norm.action_low,
                                             norm.action_high), atol=1e-5)
    shifted = b.batch(idx, np.random.default_rng(0))["image"]
    assert shifted.shape == out["image"].shape


def test_missing_dataset_and_camera_are_named(tmp_path: Path, demo_dir: Path) -> None:
    with pytest.raises(DemoFormatError, match="info.json"):
        load_demos([tmp_path], 32)
    with pytest.raises(DemoFormatError, match="features.observation.images.wrist"):
        load_demos([demo_dir], 32, camera="observation.images.wrist")


def test_train_then_resume_continues_the_count(tmp_path: Path, demo_dir: Path) -> None:
    cfg = TrainConfig(minutes=None, max_steps=3, batch=4, bf16=False, progress=False, model=TINY)
    out = tmp_path / "m.safetensors"
    r1 = train([demo_dir], out, cfg, command="test")
    assert r1.steps == 3 and out.is_file() and ck.train_state_path(out).is_file()
    r2 = train([demo_dir], out, cfg, resume=True)
    assert r2.steps == 6 and r2.samples == 24
    loaded = ck.load(out)
    assert loaded.train["train_steps"] == 6 and loaded.train["episodes"] == 2
    assert loaded.train["gripper_levels_by_instruction"] == {INSTR: [0.0, 1.0]}
    assert [h["from_step"] for h in loaded.train["history"]] == [0, 3]
    assert loaded.model.cfg.tap_layer == TINY.tap_layer


def _blob_layouts(n: int, size: int) -> Layouts:
    """Synthetic layouts: a white square at the cup's (x, y), in the demos' range of both
    (learnable from pixels); z as the demos' (constant)."""
    rng = np.random.default_rng(1)
    env = np.full((n, 12), np.nan, np.float32)
    env[:, 0] = rng.uniform(0.40, 0.44, n)
    env[:, 1] = rng.uniform(0.0, 0.1, n)
    env[:, 2] = 0.045
    frames = np.zeros((n, size, size, 3), np.uint8)
    for k, (x, y) in enumerate(env[:, :2]):
        col, row = int((x - 0.40) / 0.04 * (size - 3)), int(y / 0.1 * (size - 3))
        frames[k, row: row + 3, col: col + 3] = 255
    return Layouts(frames=frames, env=env, tasks=np.full(n, "cup_on_table"),
                   seeds=np.arange(n, dtype=np.int64))


def test_layouts_add_their_key_point_loss(tmp_path: Path) -> None:
    """Trained with the layouts' loss, the keypoint path locates the layouts' cup better than
    the same run without them; the checkpoint names the layouts it saw."""
    demos = tmp_path / "env_demos"
    write_demos(demos, env=True)
    lay = _blob_layouts(64, TINY.input_size)
    lay.save(tmp_path / "lay.npz")
    model = replace(TINY, aux_points=1, keypoints=4)
    base = TrainConfig(minutes=None, max_steps=150, batch=4, bf16=False, progress=False, lr=3e-3,
                       model=model)
    losses = {}
    for name, cfg in (("with", replace(base, layouts=(tmp_path / "lay.npz",), layout_batch=32)),
                      ("without", base)):
        out = tmp_path / f"{name}.safetensors"
        train([demos], out, cfg)
        loaded = ck.load(out)
        env = torch.from_numpy(loaded.norm.norm_env(lay.env)[:, :3])
        img = torch.from_numpy(lay.frames).permute(0, 3, 1, 2).float() / 255.0
        with torch.no_grad():
            losses[name] = float(key_point_loss(loaded.model.locate(img), env))
        assert loaded.train["layout_frames"] == (64 if name == "with" else 0)
    assert losses["with"] < 0.5 * losses["without"], losses
    towel = replace(lay, tasks=np.full(len(lay), "fold_towel"))
    towel.save(tmp_path / "towel.npz")
    with pytest.raises(ValueError, match=r"tasks the demos lack: \['fold_towel'\]"):
        train([demos], tmp_path / "t.safetensors", replace(base, layouts=(tmp_path / "towel.npz",)))
    with pytest.raises(ValueError, match="aux_points > 0"):
        train([demos], tmp_path / "x.safetensors",
              replace(base, model=TINY, layouts=(tmp_path / "lay.npz",)))


def test_cli_train_and_info(tmp_path: Path, demo_dir: Path, capsys: pytest.CaptureFixture[str]
                            ) -> None:
    out = tmp_path / "c.safetensors"
    assert main(["train", "--demos", str(demo_dir), "--out", str(out), "--max-steps", "1",
                 "--batch", "2", "--no-bf16"]) == 0
    assert "train_steps=1" in capsys.readouterr().out
    assert main(["info", str(out)]) == 0
    assert '"parameters"' in capsys.readouterr().out
    assert main(["info", str(tmp_path / "missing.safetensors")]) == 2
    assert "does not exist" in capsys.readouterr().err


def test_corrections_keep_only_intervention_runs(tmp_path: Path, demo_dir: Path) -> None:
    fix = tmp_path / "dagger"
    # episode 0: two runs (2-4, 8-9) and a lone row (6, too short to train on); episode 1
    # failed but its run (0-3) is still the expert's correction; episode 2: none.
    write_demos(fix, teleop=(range(2, 5), range(0, 4), range(0)))
    none = tmp_path / "unhelped"
    write_demos(none)
    with pytest.raises(DemoFormatError, match="no usable"):
        load_demos([], 32, corrections=(none,))  # rollouts without interventions add nothing
    d = load_demos([demo_dir], 32, corrections=(fix,))
    base = load_demos([demo_dir], 32)
    assert len(d) == len(base) + 3 + 4
    extra = slice(len(base), None)
    assert d.corrected is not None and not d.corrected[:len(base)].any() and d.corrected[extra].all()
    np.testing.assert_allclose(d.state[extra][:3, 0], [0.02, 0.03, 0.04], atol=1e-6)
    np.testing.assert_allclose(d.state[extra][3:, 0], [0.1, 0.11, 0.12, 0.13], atol=1e-6)
    # the frames land in the single frame array beside their own rows (grey level 20 i)
    grey = d.frames[extra].reshape(7, -1).mean(1)
    np.testing.assert_allclose(grey, [40, 60, 80, 0, 20, 40, 60], atol=3)
    np.testing.assert_allclose(d.frames[:len(base)].reshape(len(base), -1).mean(1),
                               base.frames.reshape(len(base), -1).mean(1))
    # each run is its own episode: chunks never run past it
    idx, valid = d.chunk_indices(4)
    first = len(base)
    assert idx[first].tolist() == [first, first + 1, first + 2, first + 2]
    assert valid[first].tolist() == [True, True, True, False]


def test_corrections_need_the_intervention_column(tmp_path: Path) -> None:
    root = tmp_path / "old"
    write_demos(root)
    import pyarrow.parquet as pq

    data = sorted((root / "data").rglob("*.parquet"))[0]
    pq.write_table(pq.ParquetFile(data).read().drop_columns(["intervention"]), data)
    with pytest.raises(DemoFormatError, match="intervention"):
        load_demos([], 32, corrections=(root,))


def test_dart_demos_train_on_the_expert_rows_from_the_sent_base(tmp_path: Path,
                                                               demo_dir: Path) -> None:
    root = tmp_path / "dart"
    write_demos(root, dart_offset=0.02)
    plain, dart = load_demos([demo_dir], 32), load_demos([root], 32)
    assert len(plain) == len(dart)
    # targets: the expert's own rows; the gripper column is the expert's too
    np.testing.assert_allclose(dart.action[:, :7], plain.action[:, :7] - 0.02, atol=1e-6)
    np.testing.assert_array_equal(dart.action[:, 7], plain.action[:, 7])
    # the chunk's base is the target in force: what was sent, not what the expert wanted
    assert dart.commanded is not None and plain.commanded is not None
    np.testing.assert_array_equal(dart.commanded, plain.commanded)
