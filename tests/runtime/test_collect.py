"""`vlaconf-sim collect`: demos recorded, labels kept with --all, resumable, bad input refused."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import yaml

from vlaconf.configs.loader import builtin_path
from vlaconf.runtime.dataset_reader import DatasetReader
from vlaconf.runtime.sim_cli import main


def short_task(tmp_path: Path, time_limit: float) -> Path:
    data = yaml.safe_load(builtin_path("tasks", "cup_on_table").read_text())
    data["time_limit_s"] = time_limit
    path = tmp_path / "cup_short.yaml"
    path.write_text(yaml.safe_dump(data))
    return path


@pytest.mark.slow
def test_collect_records_demos_and_resumes(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "demos"
    assert main(["collect", "--task", "cup_on_table", "--episodes", "2", "--out", str(out),
                 "--workers", "1"]) == 0
    reader = DatasetReader(out)
    assert [e.seed for e in reader.episodes] == [0, 1]
    for i, ep in enumerate(reader.episodes):
        assert ep.success is True and ep.first_success_step == ep.length - 1
        frames = reader.read_frames(i, "observation.images.scene")
        assert frames.shape == (ep.length, 180, 320, 3)
        steps = reader.read_steps(i)
        assert steps["observation.state"].shape == (ep.length, 8)
        # The cup's key point (the auxiliary target of the VLA): on the table, then lifted.
        env = steps["observation.environment_state"]
        assert env.shape == (ep.length, 12) and np.isnan(env[:, 3:]).all()
        assert abs(env[0, 2] - 0.045) < 0.005 and env[:, 2].max() > 0.1
    capsys.readouterr()
    # Interrupted or not, a second run keeps what is there and runs only the missing seeds.
    assert main(["collect", "--task", "cup_on_table", "--episodes", "3", "--out", str(out),
                 "--workers", "1"]) == 0
    assert "ran 1, succeeded 1, kept 1, skipped (already recorded) 2" in capsys.readouterr().out
    assert [e.seed for e in DatasetReader(out).episodes] == [0, 1, 2]


@pytest.mark.slow
def test_failures_are_dropped_unless_all(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    task = short_task(tmp_path, 1.0)  # too short for any pick and place
    out = tmp_path / "only_demos"
    assert main(["collect", "--task", str(task), "--episodes", "1", "--out", str(out),
                 "--workers", "1"]) == 0
    assert "succeeded 0, kept 0" in capsys.readouterr().out
    labelled = tmp_path / "labelled"
    assert main(["collect", "--task", str(task), "--episodes", "2", "--out", str(labelled),
                 "--workers", "2", "--all"]) == 0
    eps = DatasetReader(labelled).episodes
    assert sorted(e.seed for e in eps) == [0, 1]
    assert all(e.success is False and e.first_success_step is None for e in eps)
    assert all(e.extra["reason"] == "time_limit" for e in eps)


@pytest.mark.slow
def test_noise_records_the_expert_rows_beside_the_sent_ones(tmp_path: Path,
                                                            capsys: pytest.CaptureFixture[str]
                                                            ) -> None:
    from vlaconf.policies.noisy_expert import OUPath

    out = tmp_path / "dart"
    assert main(["collect", "--task", "cup_on_table", "--episodes", "1", "--seed", "3",
                 "--out", str(out), "--workers", "1", "--noise", "0.01", "--all"]) == 0
    reader = DatasetReader(out)
    assert reader.episodes[0].extra["expert_noise_rad"] == 0.01
    steps = reader.read_steps(0)
    sent, expert = steps["action"], steps["action.expert"]
    ok = np.isfinite(sent).all(1)
    assert ok[:-1].all()  # only the final hold row is NaN
    # The difference is the episode's OU path, step by step (row i of a chunk is meant for
    # step origin + i): the same path NoisyExpert draws from the seed.
    path = OUPath(7, 0.01, 1.0, 1 / 15, seed=3).at(np.arange(len(sent)))
    np.testing.assert_allclose((sent - expert)[ok, :7], path[ok], atol=2e-6)
    np.testing.assert_array_equal(sent[ok, 7], expert[ok, 7])
    capsys.readouterr()
    # Plain demos are not appended to noise-injected ones (the column would be missing).
    assert main(["collect", "--task", "cup_on_table", "--episodes", "1", "--seed", "4",
                 "--out", str(out), "--workers", "1"]) == 2
    assert "recorded with --noise" in capsys.readouterr().err
    assert len(DatasetReader(out).episodes) == 1


@pytest.mark.slow
def test_miss_records_the_retry_labelled_by_the_real_expert(tmp_path: Path) -> None:
    out = tmp_path / "miss"
    # Seed 5000 of duck_into_cooker: both grasps missed (knob high, duck beside), both retried.
    assert main(["collect", "--task", "duck_into_cooker", "--episodes", "1", "--seed", "5000",
                 "--out", str(out), "--workers", "1", "--miss", "1", "--all"]) == 0
    reader = DatasetReader(out)
    ep = reader.episodes[0]
    assert ep.extra["expert_miss_share"] == 1.0 and ep.extra["expert_noise_rad"] == 0.0
    steps = reader.read_steps(0)
    sent, label = steps["action"], steps["action.expert"]
    ok = np.isfinite(sent).all(1)
    closes = [int(np.sum(np.diff(a[ok, 7]) > 0)) for a in (sent, label)]
    assert closes[0] > closes[1]  # the sent rows closed on air where the expert would not
    differ = np.flatnonzero(np.abs(sent[ok] - label[ok]).max(1) > 1e-5)
    assert len(differ) > 30
    # After the last miss the two copies agree to the end of the episode.
    assert differ[-1] < ok.sum() - 60
    assert ep.success


def test_bad_arguments_exit_2(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["collect", "--task", "cup_on_table", "--episodes", "0", "--out",
                 str(tmp_path / "x")]) == 2
    assert main(["collect", "--task", "cup_on_table", "--episodes", "1", "--suite", "fog",
                 "--out", str(tmp_path / "x")]) == 2
    assert "no suite 'fog'" in capsys.readouterr().err
    assert main(["collect", "--task", "cup_on_table", "--episodes", "1", "--noise", "0.5",
                 "--out", str(tmp_path / "x")]) == 2
    assert "--noise must be in [0, 0.05]" in capsys.readouterr().err
    assert main(["collect", "--task", "cup_on_table", "--episodes", "1", "--miss", "1",
                 "--out", str(tmp_path / "x")]) == 2
    assert "built for ['duck_into_cooker', 'fold_towel'], not 'cup_on_table'" in capsys.readouterr().err
    assert main(["collect", "--task", "fold_towel", "--episodes", "1", "--miss", "1.5",
                 "--out", str(tmp_path / "x")]) == 2
    assert "--miss must be a probability in [0, 1]" in capsys.readouterr().err
    assert main(["collect", "--task", "fold_towel", "--episodes", "1", "--miss", "1",
                 "--noise", "0.01", "--out", str(tmp_path / "x")]) == 2
    assert "--noise and --miss" in capsys.readouterr().err
    assert not (tmp_path / "x").exists()
