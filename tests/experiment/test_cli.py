"""`vlaconf-experiment --quick` end to end on every task: every stage runs, the report holds
the tables and figures, a rerun resumes without running an episode, bad input exits 2."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from vlaconf.experiment.cli import main

pytestmark = pytest.mark.slow


@pytest.fixture(scope="module")
def quick_run(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("experiment") / "results"
    assert main(["--quick", "--task", "all", "--out", str(out), "--workers", "2",
                 "--no-progress", "--publish", str(out.parent / "docs")]) == 0
    return out


def test_quick_run_writes_every_table_and_figure(quick_run: Path) -> None:
    text = (quick_run / "results.md").read_text()
    for heading in ("### Pre-Execution", "### Online @50 % (retrospective)",
                    "### Online causal (t <= T_min)", "## Shifted suites",
                    "### Retrospective coverage protocol", "### Leak-free online protocol"):
        assert heading in text
    for task in ("cup_on_table", "duck_into_cooker", "fold_towel"):
        assert f"{task} AUROC" in text and f"| {task} | layout |" in text
        assert (quick_run / "results_figures" / f"reliability_{task}_causal.png").is_file()
    for name in ("calibration_across_completion.png", "help_rate_curves.png"):
        assert (quick_run / "results_figures" / name).stat().st_size > 10_000
    assert (quick_run.parent / "docs" / "results.md").read_text() == text
    res = json.loads((quick_run / "assist" / "results.json").read_text())
    methods = {p["method"] for p in res["points"]}
    assert methods == {"VLAConf", "Logistic Regression", "Mahalanobis", "DeepSVDD", "Energy",
                       "Random", "Time", "Task-Prior"}
    assert {p["protocol"] for p in res["points"]} == {"retrospective", "online"}
    assert [p["method"] for p in res["references"]] == ["No Help", "Always Help", "Expert-only"]
    assert res["references"][1]["help_rate"] == 1.0
    assert 0 < res["max_teleop_steps"] <= 32 and res["max_handoffs"] == 1  # K = 4 chunks of 8
    assert 0 <= res["requests_without_takeover"] < res["assisted_runs"]
    for p in res["points"]:
        if p["protocol"] == "retrospective":  # exact coverage of the fixed test set
            assert p["help_rate"] == pytest.approx(round(p["budget"] * res["test_episodes"])
                                                   / res["test_episodes"], abs=1e-9) or \
                p["method"] == "Random"


def test_rerun_resumes_without_new_episodes(quick_run: Path) -> None:
    log = quick_run / "assist" / "runs.jsonl"
    before = log.read_text()
    assert main(["--quick", "--task", "all", "--out", str(quick_run), "--no-progress"]) == 0
    assert log.read_text() == before


def test_another_config_on_the_same_out_exits_2(quick_run: Path,
                                                 capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["--quick", "--task", "cup_on_table", "--out", str(quick_run)]) == 2
    assert "differs in tasks" in capsys.readouterr().err


def test_fresh_refuses_to_delete_a_directory_that_is_not_an_experiment_output(
        tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    keep = tmp_path / "runs" / "episode.parquet"
    keep.parent.mkdir()
    keep.write_bytes(b"recorded data")
    assert main(["--quick", "--out", str(keep.parent), "--fresh"]) == 2
    assert "not an experiment output" in capsys.readouterr().err
    assert keep.read_bytes() == b"recorded data"


def test_unknown_task_exits_2(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["--task", "cup", "--out", str(tmp_path / "x")]) == 2
    assert "tasks" in capsys.readouterr().err
    assert not (tmp_path / "x").exists()


def test_a_checkpoint_that_is_missing_or_untrained_on_a_task_exits_2(
        tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    from vlaconf.policies.vla_checkpoint import save
    from vlaconf.tests.policies.test_vla_policy import tiny_checkpoint

    assert main(["--quick", "--out", str(tmp_path / "x"), "--checkpoint",
                 str(tmp_path / "none.safetensors")]) == 2
    assert "no such file" in capsys.readouterr().err
    ck = tiny_checkpoint()
    ck.train["tasks"] = ["cup_on_table"]
    save(ck, tmp_path / "cup.safetensors")
    assert main(["--quick", "--out", str(tmp_path / "x"), "--checkpoint",
                 str(tmp_path / "cup.safetensors")]) == 2
    assert "not on ['duck_into_cooker', 'fold_towel']" in capsys.readouterr().err
    assert not (tmp_path / "x").exists()
