"""Operator labelling: keys to labels, reset confirmation, and a --collect session end to end."""

from __future__ import annotations

import io
import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

from vlaconf.runtime.episode import EpisodeResult, EpisodeSpec
from vlaconf.runtime.operator import OperatorLabeller, OperatorStop


def _spec(i: int = 0) -> EpisodeSpec:
    return EpisodeSpec(index=i, seed=i, task="cup_on_table", instruction="x",
                       start_pose=(0.0,) * 7, time_limit_s=1.0)


def _result(success: bool | None) -> EpisodeResult:
    return EpisodeResult(spec=_spec(), success=success, first_success_step=5 if success else None,
                         steps=10, sim_duration_s=1.0, wall_duration_s=1.0, reason="time_limit")


def _labeller(keys: str) -> tuple[OperatorLabeller, io.StringIO]:
    out = io.StringIO()
    return OperatorLabeller(stream=io.StringIO(keys), prompt=out), out


def test_keys_become_labels_and_the_judge_is_kept() -> None:
    lab, _ = _labeller("n\nY\nu\n")
    results = [_result(True), _result(False), _result(True)]
    for r in results:
        lab.on_episode_end(r)
    assert [r.success for r in results] == [False, True, None]
    assert results[0].first_success_step is None  # the operator said it failed
    assert results[0].notes["label"] == {"source": "operator", "operator": False, "judge": True}
    assert lab.labels == [False, True, None] and not lab.stop_requested


def test_unknown_keys_are_asked_again_and_q_stops() -> None:
    lab, out = _labeller("maybe\n\nq\n")
    r = _result(None)
    lab.on_episode_end(r)
    assert "'maybe' is not one of" in out.getvalue()
    assert lab.stop_requested and r.success is None  # kept, unlabelled


def test_reset_waits_for_enter_and_stops_on_q_or_end_of_input() -> None:
    lab, out = _labeller("x\n\nq\n")
    lab.confirm_reset(_spec(1))  # 'x' re-asked, Enter goes
    assert out.getvalue().count("reset the scene") == 2
    with pytest.raises(OperatorStop):
        lab.confirm_reset(_spec(2))
    with pytest.raises(OperatorStop):
        lab.confirm_reset(_spec(3))  # end of input: nobody there


@pytest.mark.slow
def test_collect_session_records_the_operator_labels(tmp_path: Path) -> None:
    """Episode 0 labelled success, the reset confirmed, episode 1 labelled failure, then
    q at the next reset prompt: two episodes recorded with those labels, the third never run."""
    out = tmp_path / "rollouts"
    cmd = [sys.executable, "-m", "vlaconf.runtime.cli", "--task", "cup_on_table", "--episodes", "3",
           "--collect", "--record", str(out), "--json", str(tmp_path / "r.json")]
    env = {**os.environ, "MUJOCO_GL": "egl"}
    proc = subprocess.run(cmd, input="y\n\nn\nq\n", capture_output=True, text=True, timeout=300,
                          env=env, check=False)
    assert proc.returncode == 0, proc.stderr
    assert proc.stderr.count("Label: y = success") == 2
    from vlaconf.runtime.dataset_reader import DatasetReader

    eps = DatasetReader(out).episodes
    assert [e.success for e in eps] == [True, False]
    summary = json.loads((tmp_path / "r.json").read_text())
    assert len(summary["episodes"]) == 2


def test_collect_needs_record_and_no_assist() -> None:
    from vlaconf.runtime.cli import main

    assert main(["--task", "cup_on_table", "--collect"]) == 2


class FaultedArm:
    """A stand-in for a faulted `FrankaArm` (only `fault` and `recover` are read here; the real
    reflex path runs against franky-sim in tests/drivers/test_franka.py)."""

    def __init__(self) -> None:
        self.fault: str | None = "cartesian_reflex"
        self.recovered = 0

    async def recover(self) -> None:
        self.recovered += 1
        self.fault = None


class _Loop:
    def __init__(self, arm: FaultedArm) -> None:
        self.arm = arm


def test_a_faulted_arm_recovers_only_when_the_operator_asks() -> None:
    import asyncio

    from vlaconf.drivers.base import DriverError
    from vlaconf.runtime.cli import _recovered

    arm = FaultedArm()
    with pytest.raises(DriverError, match="cartesian_reflex"):
        asyncio.run(_recovered(_Loop(arm), None))  # type: ignore[arg-type]  # nobody to ask
    assert arm.recovered == 0
    lab, out = _labeller("x\nq\n")
    with pytest.raises(DriverError, match="stopped"):
        asyncio.run(_recovered(_Loop(arm), lab))  # type: ignore[arg-type]
    assert arm.recovered == 0 and "arm fault: cartesian_reflex" in out.getvalue()
    lab, _ = _labeller("r\n")
    asyncio.run(_recovered(_Loop(arm), lab))  # type: ignore[arg-type]
    assert arm.recovered == 1 and arm.fault is None
