"""Resumption: the run log survives a torn last line, shards are whole, and a resumed run with
another config is refused; config errors name the field."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from pydantic import ValidationError

from vlaconf.confidence.episodes import Episode
from vlaconf.experiment.config import ExperimentConfig, quick, save_or_check
from vlaconf.experiment.rollouts import Run
from vlaconf.experiment.store import RunLog, read_shards, write_shard


def test_run_log_round_trips_and_drops_a_torn_last_line(tmp_path: Path) -> None:
    log = RunLog(tmp_path / "runs.jsonl")
    log.add("assisted", [Run(task="a", suite="standard", seed=3, success=True, steps=40,
                             help_step=12, alert_step=12, handoffs=1, teleop_steps=32)])
    with (tmp_path / "runs.jsonl").open("a") as f:
        f.write('{"task": "a", "suite": "stan')  # killed mid-write
    again = RunLog(tmp_path / "runs.jsonl")
    r = again.get("a", "standard", "assisted", 3, 12)
    assert r is not None and r.success and r.teleop_steps == 32
    assert again.get("a", "standard", "assisted", 3, 13) is None
    assert again.get("a", "standard", "expert", 3, 12) is None


def test_shards_are_read_back_in_seed_order(tmp_path: Path) -> None:
    def ep(seed: int) -> Episode:
        z = np.full((3, 2), seed, np.float32)
        return Episode(uid=f"t/standard/{seed}", task="t", success=seed % 2 == 0,
                       first_success_step=3 if seed % 2 == 0 else None, visual=z, language=z,
                       proprio=z)

    write_shard(tmp_path, "000010_2", [ep(10), ep(11)])
    write_shard(tmp_path, "000002_1", [ep(2)])
    (tmp_path / "shards" / ".000020_2.tmp").mkdir()  # an interrupted write is ignored
    got = read_shards(tmp_path)
    assert [e.uid for e in got] == ["t/standard/2", "t/standard/10", "t/standard/11"]
    assert [e.success for e in got] == [True, True, False]


def test_a_resumed_run_with_another_config_is_refused(tmp_path: Path) -> None:
    save_or_check(quick(("cup_on_table",)), tmp_path)
    save_or_check(quick(("cup_on_table",)), tmp_path)  # the same config resumes
    other = ExperimentConfig(**{**quick(("cup_on_table",)).model_dump(), "rollouts": 30})
    with pytest.raises(ValueError, match="differs in rollouts"):
        save_or_check(other, tmp_path)


@pytest.mark.parametrize(("kw", "field"), [({"tasks": ("cup",)}, "tasks"),
                                           ({"suites": ("fog",)}, "suites"),
                                           ({"policy": "builtin"}, "policy"),
                                           ({"checkpoint": "vla.safetensors"}, "checkpoint"),
                                           ({"baselines": ("svm",)}, "baselines"),
                                           ({"budgets": (0.1, 1.5)}, "budgets")])
def test_bad_config_names_the_field(kw: dict, field: str) -> None:
    with pytest.raises(ValidationError, match=field):
        ExperimentConfig(**kw)
