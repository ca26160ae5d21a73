"""`vlaconf-deploy`: exit status 2 with file and key for bad config, a real run otherwise."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest
import yaml

from vlaconf.configs.loader import builtin_path
from vlaconf.runtime.cli import main


def task_yaml(tmp_path: Path, change: dict[str, object], drop: str | None = None) -> Path:
    data = yaml.safe_load(builtin_path("tasks", "cup_on_table").read_text())
    for dotted, value in change.items():
        node = data
        *parents, leaf = dotted.split(".")
        for p in parents:
            node = node[p]
        node[leaf] = value
    if drop:
        del data[drop]
    path = tmp_path / "task.yaml"
    path.write_text(yaml.safe_dump(data))
    return path


@pytest.mark.parametrize(
    ("change", "key", "words"),
    [
        ({"cup.colour": [1, 0, 0, 1]}, "cup.colour", "unknown key"),
        ({"time_limit_s": "soon"}, "time_limit_s", "valid number"),
        ({"cup.radius": 0.5}, "cup.radius", "less than or equal"),
        ({"cup.x_range": [0.7, 0.4]}, "cup.x_range", "low <= high"),
        ({"cameras.scene.width": 8}, "cameras.scene.width", "greater than or equal"),
    ],
)
def test_bad_task_config_exits_2_naming_file_and_key(tmp_path: Path, capsys: pytest.CaptureFixture[str],
                                                    change: dict[str, object], key: str,
                                                    words: str) -> None:
    path = task_yaml(tmp_path, change)
    assert main(["--task", str(path), "--episodes", "1"]) == 2
    err = capsys.readouterr()
    assert f"{path}: {key}" in err.err
    assert words in err.err
    assert "episode" not in err.out  # refused before any episode ran


def test_missing_required_key_is_named(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    path = task_yaml(tmp_path, {}, drop="region")
    assert main(["--task", str(path)]) == 2
    assert f"{path}: region: Field required" in capsys.readouterr().err


def test_bad_robot_and_loop_configs_exit_2(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    robot = yaml.safe_load(builtin_path("robots", "fr3").read_text())
    robot["limits"]["dq_max"] = [1.0] * 6
    rpath = tmp_path / "robot.yaml"
    rpath.write_text(yaml.safe_dump(robot))
    assert main(["--task", "cup_on_table", "--robot-config", str(rpath)]) == 2
    assert f"{rpath}: limits.dq_max" in capsys.readouterr().err
    lpath = tmp_path / "loop.yaml"
    lpath.write_text("control_hz: 15\nwatchdog_timeout_s: 0.01\n")
    assert main(["--task", "cup_on_table", "--loop-config", str(lpath)]) == 2
    assert "watchdog_timeout_s must exceed one control period" in capsys.readouterr().err


def test_unknown_task_and_broken_yaml(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["--task", "juggle"]) == 2
    assert "no tasks config named 'juggle'" in capsys.readouterr().err
    bad = tmp_path / "bad.yaml"
    bad.write_text("name: cup_on_table\ncup: [unclosed\n")
    assert main(["--task", str(bad)]) == 2
    assert "invalid YAML" in capsys.readouterr().err


def test_help_explains_every_flag() -> None:
    out = subprocess.run([sys.executable, "-m", "vlaconf.runtime.cli", "--help"],
                         capture_output=True, text=True, check=True).stdout
    for flag in ("--task", "--episodes", "--seed", "--realtime", "--policy", "--record",
                 "--robot-config", "--loop-config", "--json"):
        assert flag in out


def test_two_episodes_run_and_summarise(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    out_json = tmp_path / "run.json"
    assert main(["--task", "cup_on_table", "--episodes", "2", "--seed", "10",
                 "--json", str(out_json)]) == 0
    text = capsys.readouterr().out
    assert text.count("episode ") == 2 and "summary" in text
    data = json.loads(out_json.read_text())
    assert [e["seed"] for e in data["episodes"]] == [10, 11]
    assert data["summary"]["success_rate"] == 1.0
    assert data["summary"]["starved_cycles"] == 0


def test_record_writes_a_readable_lerobot_episode(tmp_path: Path) -> None:
    from vlaconf.runtime.dataset_reader import DatasetReader

    root = tmp_path / "rec"
    assert main(["--task", "cup_on_table", "--episodes", "1", "--seed", "3",
                 "--record", str(root)]) == 0
    reader = DatasetReader(root)
    (ep,) = reader.episodes
    assert ep.success is True and ep.seed == 3 and ep.task == "cup_on_table"
    assert ep.first_success_step == ep.length - 1  # the judged observation is the last row
    steps = reader.read_steps(0)
    sources = list(steps["command_source"])
    assert set(sources[:-1]) == {"policy"} and sources[-1] == "hold"
    assert not steps["starved"].any()
    assert steps["observation.state"].shape == (ep.length, 8)
    frames = reader.read_frames(0, "observation.images.scene")
    assert frames.shape == (ep.length, 180, 320, 3)


def test_assist_hands_off_and_records_the_supervisor_state(tmp_path: Path,
                                                           capsys: pytest.CaptureFixture[str]) -> None:
    from vlaconf.runtime.dataset_reader import DatasetReader

    root = tmp_path / "assisted"
    assert main(["--task", "cup_on_table", "--episodes", "1", "--assist", "--trigger-script",
                 "40-45", "--record", str(root)]) == 0
    line = capsys.readouterr().out
    assert "success" in line and "handoffs 1 teleop steps 32" in line  # K = 4 chunks of 8
    steps = DatasetReader(root).read_steps(0)
    states = list(steps["supervisor_state"])
    assert states.count("teleop") == 32 and "engaging" in states and "returning" in states
    teleop = [s == "teleop" for s in steps["command_source"]]
    assert teleop == list(steps["intervention"])
    assert sum(teleop) == 32


def test_assist_without_a_confidence_source_exits_2(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["--task", "cup_on_table", "--assist"]) == 2
    assert "needs exactly one confidence source" in capsys.readouterr().err
    assert main(["--task", "cup_on_table", "--assist", "--trigger-script", "5-9",
                 "--leader", "gello"]) == 2
    assert "--leader-port and --gello-calibration" in capsys.readouterr().err


def test_builtin_policy_needs_its_checkpoint(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["--task", "cup_on_table", "--policy", "builtin"]) == 2
    assert "needs --checkpoint" in capsys.readouterr().err
    missing = tmp_path / "none.safetensors"
    assert main(["--task", "cup_on_table", "--policy", "builtin", "--checkpoint", str(missing)]) == 2
    assert f"checkpoint error: {missing}: field '<file>': does not exist" in capsys.readouterr().err


@pytest.mark.slow
def test_the_main_job_is_assisted_by_default_and_rescues_seed_1(tmp_path: Path,
                                                                capsys: pytest.CaptureFixture[str]) -> None:
    """The README's plain `vlaconf-deploy --task fold_towel`, seed 1 only (lockstep, so the
    same run every time): the profile's noisy expert fails it alone and succeeds assisted."""
    alone, helped = tmp_path / "alone.json", tmp_path / "helped.json"
    assert main(["--task", "fold_towel", "--episodes", "1", "--seed", "1", "--no-assist",
                 "--json", str(alone)]) == 0
    assert main(["--task", "fold_towel", "--episodes", "1", "--seed", "1", "--json", str(helped)]) == 0
    out = capsys.readouterr().out
    assert "main job (fold_towel.yaml)" in out and "simulated teleoperator" in out
    assert json.loads(alone.read_text())["episodes"][0]["success"] is False
    assert json.loads(helped.read_text())["episodes"][0]["success"] is True
    assert "handoffs 2 teleop steps 64" in out  # two takeovers of K = 4 chunks
